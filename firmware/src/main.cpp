// Arduino entry point: instantiates the fixed-point core. The "Bike firmware" issue fills in the
// drivers (MPU6050 over I2C, encoder interrupts, H-bridge PWM, Timer2 control tick, serial link).
#include <Arduino.h>
#include "../core/control_step.h"

static ControlStep controller;

void setup() {
    controller.reset();
}

void loop() {
    // Placeholder until the drivers land: the control step is called from the control tick with the
    // raw sensor words, e.g. controller.step(ay, az, gx, encoder_counts, dt_us).
}
