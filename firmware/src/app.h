// The bike application: the fixed-rate control loop, safety, parameters and the serial link, on top of
// hal.h (hardware), mpu6050.h (sensor), proto/link.h (protocol) and the core's ControlStep. No register
// is touched in the application's modules; BIKE_HIL=1 swaps the MPU6050 read and the motor write for
// HIL_SENSOR / HIL_ACTUATOR. Its modules (docs/firmware.md) each keep their own state; the three objects
// below are the ones they share: the controller, the parameter values and the safety latch.
#ifndef BIKE_APP_H
#define BIKE_APP_H
#include <stdint.h>
#include "control_step.h"
#include "params.h"
#include "safety.h"

#ifndef BIKE_HIL
#define BIKE_HIL 0
#endif

#define FW_VERSION_MAJOR 0
#define FW_VERSION_MINOR 1
#define FW_VERSION_PATCH 0

namespace app {
#ifndef BIKE_CTL_IMAGE
#define BIKE_CTL_IMAGE 0  // 1: ctl constant-initialized as before (its image in flash; the boot-state test's reference)
#endif
#if BIKE_CTL_IMAGE
extern ControlStep ctl;
#else
extern ControlStep& ctl;  // the fixed-point core: filter, outer fuzzy loop, PID (zero-initialized: app.cpp)
#endif
extern Params params;    // every parameter as set (float, the schema's table), saved to EEPROM as is
extern Safety safety;    // arming and the fault latch

// The critic tunes the consequents now (the ADAPTING status bit): armed, adaptation on, BALANCE or TRACK.
bool adapting();
uint8_t status_bits();   // PROTO_STATUS_* (TELEMETRY, HIL_ACTUATOR)

// Out of line: inlined into main(), setup()'s locals (the EEPROM image check) stayed in main()'s frame
// for good, under every handler's stack (main()'s frame was 208 B).
__attribute__((noinline)) void setup();
void loop();  // one pass: serial in, pending replies out, at most one control step
}

#endif
