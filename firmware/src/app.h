// The bike application: the fixed-rate control loop, safety, parameters and the serial link, on top of
// hal.h (hardware), mpu6050.h (sensor), proto/link.h (protocol) and the core's ControlStep. No register
// is touched here; BIKE_HIL=1 swaps the MPU6050 read and the motor write for HIL_SENSOR / HIL_ACTUATOR.
#ifndef BIKE_APP_H
#define BIKE_APP_H
#include <stdint.h>

#define FW_VERSION_MAJOR 0
#define FW_VERSION_MINOR 1
#define FW_VERSION_PATCH 0

namespace app {
void setup();
void loop();  // one pass: serial in, pending replies out, at most one control step
}

#endif
