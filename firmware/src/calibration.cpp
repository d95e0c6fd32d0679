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

// The window's statics are read into locals once and written back once: each access of a static is a 4-B
// lds/sts per byte on the AVR (read and written in place, each several times: 62 B more flash).
Result feed(int16_t gx, int16_t gz, uint16_t ticks_per_s) {
    uint16_t n = cal_n;
    int32_t sum = cal_sum, sum_z = cal_sum_z;
    int16_t lo = cal_min, hi = cal_max;
    if (n == 0) { sum = 0; sum_z = 0; lo = hi = gx; }
    sum_z += gz;
    if (gx < lo) lo = gx;
    if (gx > hi) hi = gx;
    sum += gx;
    n++;
    uint16_t ticks = (uint16_t)(cal_ticks + 1);
    Result r = RUNNING;
    // hi >= lo: their difference is exact as an unsigned 16-bit value
    if ((uint16_t)((uint16_t)hi - (uint16_t)lo) > (uint16_t)CAL_SPREAD_LSB) n = 0;  // moved: start again
    else if (n >= CAL_SAMPLES) {
        gyro_bias_lsb = mean256(sum);
        gyro_z_bias_lsb = mean256(sum_z);
        calibrated = true;
        r = DONE;
    }
    if (r == RUNNING && ticks >= (uint16_t)CAL_TIMEOUT_S * ticks_per_s) {
        n = 0;
        ticks = 0;
        r = TIMED_OUT;
    }
    cal_n = n;
    cal_ticks = ticks;
    cal_sum = sum;
    cal_sum_z = sum_z;
    cal_min = lo;
    cal_max = hi;
    return r;
}

bool done() { return calibrated; }

void retry() {
    if (!calibrated) { cal_n = 0; cal_ticks = 0; }
}

int16_t bias_x_lsb() { return gyro_bias_lsb; }
int16_t bias_z_lsb() { return gyro_z_bias_lsb; }

}  // namespace calibration
