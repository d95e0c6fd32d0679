#include "accel_roll_q.h"

namespace {
const double DEG_PER_G = 0.017453292519943295 / 9.80665;   // (pi/180) / g: see accel_roll.py G_MPS2
const int32_t ONE_Q28 = 268435456L;
const int32_t SEC_LIMIT_Q28 = 214748365L;  // round(0.8 * 2^28): SEC_PHI_LIMIT_RAD
}  // namespace

AccelRollQ::AccelRollQ() : k_yaw(0), k_h(0), on(false), dt_us_cached(0), k_h_dt(0) { reset(); }

void AccelRollQ::reset() {
    gx_prev = a_over_g = 0;
    primed = false;
}

// One setter body for both gains (flash is tight): range check written out (NaN fails every comparison),
// then gain = scale * v in Q`q`. A rejected value is not stored.
static int8_t set_gain(double v, double max, double scale, uint8_t q, int32_t* out) {
    if (!(v >= 0.0 && v <= max)) return (v == v) ? FX_ERR_RANGE : FX_ERR_NONFINITE;
    fx::from_real(v * scale, q, out);
    return FX_OK;
}

int8_t AccelRollQ::set_speed(double v) {
    int8_t err = set_gain(v, 20.0, -DEG_PER_G, 34, &k_yaw);  // negative: psi' = -gz sec(phi)
    on = (k_yaw | k_h) != 0;
    return err;
}

int8_t AccelRollQ::set_imu_height(double h) {
    dt_us_cached = 0;  // k_h / dt is recomputed at the next update
    int8_t err = set_gain(h, 2.0, DEG_PER_G, 38, &k_h);
    on = (k_yaw | k_h) != 0;
    return err;
}

// The products are the shared out-of-line mulq<S> instances (22, 28: no new code in flash, the
// firmware has no room for inline 32x16 ones); the rotated vector in counts Q1, which atan2_deg takes
// without shifting (it keeps 16 bits): no 7-bit normalization loop as with the former counts Q8.
int32_t AccelRollQ::update(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev, uint16_t dt_us) {
    using namespace fx;
    if (!enabled()) return atan2_deg(ay, az);  // the paper's plain atan2(ay, az)
    // yaw rate psi' = -gz sec(phi_prev), sec ~ 1 + x^2/2: A_yaw = k_yaw gz + (k_yaw gz) x^2/2 (k_yaw < 0)
    int32_t x = clamp(phi_prev, -SEC_LIMIT_Q28, SEC_LIMIT_Q28);
    int32_t a = mulq<FXQ_RAD>(gz, k_yaw);                               // deg/s Q22 x Q34 -> Q28
    a = add(a, mulq<FXQ_RAD>(a, mulq<FXQ_RAD>(x, x) >> 1));             // times sec (x^2/2 <= 0.32)
    // roll acceleration h phi'' = k_h (gx - gx_prev) / dt
    if (dt_us != dt_us_cached) {  // once per change of the loop period: k_h / dt, Q28
        k_h_dt = mul(k_h, (int32_t)((256000000UL + dt_us / 2) / dt_us), 38 + 8 - FXQ_RAD);  // 1/dt: Hz, Q8
        dt_us_cached = dt_us;
    }
    if (primed) a = add(a, mulq<FXQ_DEG>(sub(gx, gx_prev), k_h_dt));
    gx_prev = gx;
    primed = true;
    a_over_g = a;
    // the measured vector rotated back by A, in counts Q1: |A| <= 8 (Q28 saturates there), so
    // |A az| < 2^19 and the sums cannot overflow; atan2_deg takes words below 2^16 as they are
    // (its own 16-bit precision), larger ones are shifted down together
    int32_t y = (int32_t)ay * 2 + mulq<FXQ_RAD>(a, (int32_t)az * 2);
    int32_t z = (int32_t)az * 2 - mulq<FXQ_RAD>(a, (int32_t)ay * 2);
    return atan2_deg(y, z);
}
