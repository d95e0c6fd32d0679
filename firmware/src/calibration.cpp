#include "calibration.h"

namespace calibration {
namespace {
const uint16_t CAL_SAMPLES = 256;  // mean256() divides by it
const int16_t CAL_SPREAD_LSB = 262;
const uint8_t CAL_TIMEOUT_S = 3;

bool calibrated;
int16_t gyro_bias_lsb;
int16_t gyro_z_bias_lsb;  // yaw gyro bias, for the accelerometer-roll compensation (same still window)
uint16_t cal_n, cal_ticks;
int32_t cal_sum, cal_sum_z;
int16_t cal_min, cal_max;

// round(sum / 256) for the calibration window (CAL_SAMPLES = 256): a shift, no 32-bit division
int16_t mean256(int32_t sum) { return (int16_t)((sum + 128) >> 8); }
}  // namespace

Result feed(int16_t gx, int16_t gz, uint16_t ticks_per_s) {
    if (cal_n == 0) { cal_sum = 0; cal_sum_z = 0; cal_min = cal_max = gx; }
    cal_sum_z += gz;
    if (gx < cal_min) cal_min = gx;
    if (gx > cal_max) cal_max = gx;
    cal_sum += gx;
    cal_n++;
    cal_ticks++;
    if ((int32_t)cal_max - cal_min > CAL_SPREAD_LSB) cal_n = 0;  // moved: start the window again
    else if (cal_n >= CAL_SAMPLES) {
        gyro_bias_lsb = mean256(cal_sum);
        gyro_z_bias_lsb = mean256(cal_sum_z);
        calibrated = true;
        return DONE;
    }
    if (cal_ticks >= (uint16_t)CAL_TIMEOUT_S * ticks_per_s) {
        cal_n = 0;
        cal_ticks = 0;
        return TIMED_OUT;
    }
    return RUNNING;
}

bool done() { return calibrated; }

void retry() {
    if (!calibrated) { cal_n = 0; cal_ticks = 0; }
}

int16_t bias_x_lsb() { return gyro_bias_lsb; }
int16_t bias_z_lsb() { return gyro_z_bias_lsb; }

}  // namespace calibration
