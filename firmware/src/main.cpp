// Arduino entry point of the bike firmware: everything is in app.cpp (docs/firmware.md).
#include <Arduino.h>
#include "app.h"

void setup() { app::setup(); }
void loop() { app::loop(); }
