#include "accel_roll_q.h"

namespace {
const double DEG_PER_G = 0.017453292519943295 / 9.80665;   // (pi/180) / g: see accel_roll.py G_MPS2
const int32_t ONE_Q28 = 268435456L;
const int32_t HALF_Q28 = 134217728L;
const int32_t FIVE_24_Q28 = 55924053L;     // round(5/24 * 2^28)
const int32_t SEC_LIMIT_Q28 = 214748365L;  // round(0.8 * 2^28): SEC_PHI_LIMIT_RAD
}  // namespace

AccelRollQ::AccelRollQ() : k_yaw(0), k_h(0), dt_us_cached(0), k_h_dt(0) { reset(); }

void AccelRollQ::reset() {
    gx_prev = a_over_g = 0;
    primed = false;
}

// Range checks written out (NaN fails every comparison): a rejected value is not stored.
int8_t AccelRollQ::set_speed(double v) {
    if (!(v >= 0.0 && v <= 20.0)) return (v == v) ? FX_ERR_RANGE : FX_ERR_NONFINITE;
    fx::from_real(v * DEG_PER_G, 34, &k_yaw);
    return FX_OK;
}

int8_t AccelRollQ::set_imu_height(double h) {
    if (!(h >= 0.0 && h <= 2.0)) return (h == h) ? FX_ERR_RANGE : FX_ERR_NONFINITE;
    fx::from_real(h * DEG_PER_G, 38, &k_h);
    dt_us_cached = 0;
    return FX_OK;
}

int32_t AccelRollQ::update(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev, uint16_t dt_us) {
    using namespace fx;
    int32_t y = ay, z = az;  // compensation off (speed = height = 0): the paper's plain atan2(ay, az)
    a_over_g = 0;
    if (k_yaw != 0 || k_h != 0) {
        // yaw rate psi' = -gz sec(phi_prev): A_yaw = -k_yaw * gz * sec
        int32_t x = clamp(phi_prev, -SEC_LIMIT_Q28, SEC_LIMIT_Q28);
        int32_t x2 = mul(x, x, FXQ_RAD);
        // |x| <= 0.8: sec < 1.41, no sum here can overflow (plain + instead of the saturating add)
        int32_t sec = ONE_Q28 + mul(x2, HALF_Q28 + mul(x2, FIVE_24_Q28, FXQ_RAD), FXQ_RAD);
        int32_t a = neg(mul(mul(gz, sec, FXQ_RAD), k_yaw, FXQ_DEG + 34 - FXQ_RAD));
        // roll acceleration h phi'' = k_h (gx - gx_prev) / dt
        if (dt_us != dt_us_cached) {  // once per change of the loop period: k_h / dt, Q28
            int32_t inv_dt_q8 = (int32_t)((256000000UL + dt_us / 2) / dt_us);   // 1/dt in Hz, Q8
            k_h_dt = mul(k_h, inv_dt_q8, 38 + 8 - FXQ_RAD);
            dt_us_cached = dt_us;
        }
        if (primed) a = add(a, mul(sub(gx, gx_prev), k_h_dt, FXQ_DEG));
        gx_prev = gx;
        primed = true;
        a_over_g = a;
        // the measured vector rotated back by A, in counts Q8 (atan2_deg rescales). |A| <= 8 (Q28
        // saturates there), so |A az| < 2^26 and the plain sums cannot overflow.
        y = (int32_t)ay * 256L + mul(a, az, FXQ_RAD - 8);
        z = (int32_t)az * 256L - mul(a, ay, FXQ_RAD - 8);
    }
    return atan2_deg(y, z);
}
