#include "control_step.h"

static const int32_t RAD_PER_DEG_Q36 = 1199381129L;  // round(pi/180 * 2^36): deg Q22 -> rad Q28 (>> 30)

ControlStep::ControlStep()
    : phi_ref(0), decimation(10), dt_us_cached(0), gyro_k(8196502L), enc_k(539721508L) {
    reset();
}

void ControlStep::reset() {
    kalman.reset();
    fuzzy.reset();
    pid.reset();
    accel.reset();
    phi_acc = phi = delta = delta_ref = out = 0;
    phase = 0;
    outer_tick = false;
    seeded = false;
}

int8_t ControlStep::set_decimation(uint8_t n) {
    if (n < 1 || n > 100) return FX_ERR_RANGE;
    decimation = n;
    phase = 0;
    return FX_OK;
}

static bool finite_in(double v, double lo, double hi, int8_t* err) {
    if (!(v == v) || v > 1e30 || v < -1e30) { *err = FX_ERR_NONFINITE; return false; }
    if (v < lo || v > hi) { *err = FX_ERR_RANGE; return false; }
    return true;
}

int8_t ControlStep::set_phi_ref(double v) {
    int8_t err = FX_OK;
    if (!finite_in(v, -1.5, 1.5, &err)) return err;
    fx::from_real(v, FXQ_RAD, &phi_ref);
    return FX_OK;
}

int8_t ControlStep::set_gyro_scale(double lsb_per_dps) {
    int8_t err = FX_OK;
    if (!finite_in(lsb_per_dps, 1.0, 1000.0, &err)) return err;  // 1 LSB/(deg/s) or finer
    fx::from_real(1.0 / lsb_per_dps, FXQ_DEG + 8, &gyro_k);
    return FX_OK;
}

int8_t ControlStep::set_counts_per_rev(double counts) {
    int8_t err = FX_OK;
    if (!finite_in(counts, 16.0, 1e6, &err)) return err;
    fx::from_real(6.283185307179586 / counts, FXQ_RAD + 8, &enc_k);
    return FX_OK;
}

int8_t ControlStep::set_speed(double v) { return accel.set_speed(v); }
int8_t ControlStep::set_imu_height(double h) { return accel.set_imu_height(h); }

int32_t ControlStep::step(int16_t ay, int16_t az, int16_t gx, int32_t enc, uint16_t dt_us) {
    return step(ay, az, gx, 0, enc, dt_us);
}

int32_t ControlStep::step(int16_t ay, int16_t az, int16_t gx, int16_t gz, int32_t enc, uint16_t dt_us) {
    using namespace fx;
    if (dt_us != dt_us_cached) {  // round(dt_us * 2^31 / 1e6): once per change of the loop period
        dt_q = (int32_t)(((uint64_t)dt_us * 2147483648ULL + 500000ULL) / 1000000ULL);
        dt_us_cached = dt_us;
    }
    int32_t rate = mul(gx, gyro_k, 8);
    // compensated with the previous step's filtered roll (phi); the plain atan2 when speed = height = 0
    phi_acc = accel.update(ay, az, rate, mul(gz, gyro_k, 8), phi, dt_us);
    if (!seeded) {
        kalman.set_angle(phi_acc);
        seeded = true;
    }
    int32_t angle = kalman.update(phi_acc, rate, dt_q);
    phi = mul(angle, RAD_PER_DEG_Q36, FXQ_DEG + 36 - FXQ_RAD);
    outer_tick = (phase == 0);
    if (outer_tick) delta_ref = fuzzy.step(phi_ref, phi);
    if (++phase >= decimation) phase = 0;
    delta = mul(enc, enc_k, 8);
    out = pid.update(delta_ref, delta, dt_q);
    return out;
}
