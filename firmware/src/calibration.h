// Gyro bias calibration at start: CAL_SAMPLES consecutive samples whose X-gyro spread stays within
// CAL_SPREAD_LSB (2 deg/s: the bike is held still), averaged into the X (roll) and Z (yaw) biases that
// are removed before the core; restarted on motion, timed out after CAL_TIMEOUT_S (and tried again).
// Portable: no hardware, no clock; the tick feeds it samples and acts on what feed() returns.
#ifndef BIKE_CALIBRATION_H
#define BIKE_CALIBRATION_H
#include <stdint.h>

namespace calibration {
enum Result : uint8_t {
    RUNNING,    // window not full yet (or restarted on motion)
    DONE,       // biases set: the caller restarts the filter on them
    TIMED_OUT,  // CAL_TIMEOUT_S without a still window: the caller raises IMU_CAL_FAILED; the next starts
};
// One sample's X and Z gyro words, ticks_per_s = the loop rate (for the timeout). Only until done().
Result feed(int16_t gx, int16_t gz, uint16_t ticks_per_s);
bool done();
void retry();          // CLEAR_FAULTS: a window in progress starts again with a fresh timeout
int16_t bias_x_lsb();  // MPU6050 LSB; 0 before done()
int16_t bias_z_lsb();
}

#endif
