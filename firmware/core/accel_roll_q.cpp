#include "accel_roll_q.h"

namespace {
const double DEG_PER_G = 0.017453292519943295 / 9.80665;   // (pi/180) / g: see accel_roll.py G_MPS2
const int32_t ONE_Q28 = 268435456L;
const int32_t HALF_Q28 = 134217728L;
const int32_t FIVE_24_Q28 = 55924053L;     // round(5/24 * 2^28)
const int32_t SEC_LIMIT_Q28 = 214748365L;  // round(0.8 * 2^28): SEC_PHI_LIMIT_RAD

bool in_range(double v, double lo, double hi, int8_t* err) {
    if (!(v == v) || v > 1e30 || v < -1e30) { *err = FX_ERR_NONFINITE; return false; }
    if (v < lo || v > hi) { *err = FX_ERR_RANGE; return false; }
    return true;
}
}  // namespace

AccelRollQ::AccelRollQ() : k_yaw(0), k_h(0), tau(21474836L), dt_cached(-1), c_q16(0), inv_dt_q8(0) {
    // tau default: round(0.01 * 2^31), DEFAULT_RATE_TAU_S
    reset();
}

void AccelRollQ::reset() {
    gx_prev = dgx_f = a_over_g = 0;
    primed = false;
}

int8_t AccelRollQ::set_speed(double v) {
    int8_t err = FX_OK;
    if (!in_range(v, 0.0, 20.0, &err)) return err;
    fx::from_real(v * DEG_PER_G, 34, &k_yaw);
    return FX_OK;
}

int8_t AccelRollQ::set_imu_height(double h) {
    int8_t err = FX_OK;
    if (!in_range(h, 0.0, 2.0, &err)) return err;
    fx::from_real(h * DEG_PER_G, 38, &k_h);
    return FX_OK;
}

int8_t AccelRollQ::set_rate_tau(double t) {
    int8_t err = FX_OK;
    if (!in_range(t, 0.0, 0.999, &err)) return err;
    fx::from_real(t, FXQ_DT, &tau);
    dt_cached = -1;
    return FX_OK;
}

int32_t AccelRollQ::update(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev, int32_t dt_q,
                           uint16_t dt_us) {
    using namespace fx;
    if (k_yaw == 0 && k_h == 0) {  // compensation off: the paper's plain accelerometer roll
        a_over_g = 0;
        return atan2_deg(ay, az);
    }
    // yaw rate psi' = -gz sec(phi_prev): A_yaw = -k_yaw * gz * sec
    int32_t x = clamp(phi_prev, -SEC_LIMIT_Q28, SEC_LIMIT_Q28);
    int32_t x2 = mul(x, x, FXQ_RAD);
    int32_t sec = add(ONE_Q28, mul(x2, add(HALF_Q28, mul(x2, FIVE_24_Q28, FXQ_RAD)), FXQ_RAD));
    int32_t a = neg(mul(mul(gz, sec, FXQ_RAD), k_yaw, FXQ_DEG + 34 - FXQ_RAD));
    if (k_h != 0) {
        if (dt_q != dt_cached) {  // once per change of the loop period
            uint32_t den = (uint32_t)tau + (uint32_t)dt_q;
            c_q16 = (den > (uint32_t)INT32_MAX) ? 0 : udiv_frac((uint32_t)dt_q, den, 16);
            inv_dt_q8 = (int32_t)((256000000UL + dt_us / 2) / dt_us);
            dt_cached = dt_q;
        }
        if (primed) dgx_f = add(dgx_f, mul(sub(sub(gx, gx_prev), dgx_f), c_q16, 16));
        int32_t phi_ddot = mul(dgx_f, inv_dt_q8, FXQ_DEG + 8 - 16);         // deg/s^2, Q16
        a = add(a, mul(phi_ddot, k_h, 16 + 38 - FXQ_RAD));
    }
    gx_prev = gx;
    primed = true;
    a_over_g = a;
    // the measured vector rotated back by A, in counts Q8 (atan2_deg rescales)
    int32_t y = add((int32_t)ay * 256L, mul(a, az, FXQ_RAD - 8));
    int32_t z = sub((int32_t)az * 256L, mul(a, ay, FXQ_RAD - 8));
    return atan2_deg(y, z);
}
