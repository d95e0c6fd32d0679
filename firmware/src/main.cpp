// Entry point of the bike firmware: everything is in app.cpp (docs/firmware.md). Our own main() instead of
// the Arduino core's: its init() sets up Timer0 for millis() (an interrupt every 1.024 ms that would jitter
// the control loop) and every timer for analogWrite, none of which this firmware uses; hal_avr.cpp sets up
// each peripheral it needs itself. Nothing of the Arduino core is linked.
#include <avr/interrupt.h>
#include "app.h"

int main() {
    sei();
    app::setup();
    for (;;) app::loop();
}
