#include "accel_roll_q.h"

namespace {
const double DEG_PER_G = 0.017453292519943295 / 9.80665;   // (pi/180) / g: see accel_roll.py G_MPS2
const int32_t DEG_PER_G_Q40 = 1956845413L;                   // round(DEG_PER_G 2^40): the AVR's form
const int16_t SEC_LIMIT_Q14 = 13107;  // 0.8 * 2^14 = 13107.2: SEC_PHI_LIMIT_RAD (round(0.8 * 2^28) / 2^14 rounds to it)
}  // namespace

void AccelRollQ::reset() {
    gx_prev = a_over_g = 0;
    primed = false;
}

// One setter body for both gains (flash is tight): range check written out (NaN fails every comparison),
// then gain = scale * v in Q`q`. A rejected value is not stored.
static int8_t set_gain(double v, double max, bool negative, uint8_t q, int32_t* out) {
    if (fx::real_is_nan(v)) return FX_ERR_NONFINITE;
    if (!(fx::real_le(0.0, v) && fx::real_le(v, max))) return FX_ERR_RANGE;
    fx::real_scaled(v, negative ? -DEG_PER_G : DEG_PER_G, negative ? -DEG_PER_G_Q40 : DEG_PER_G_Q40, 40, q, out);
    return FX_OK;
}

__attribute__((noinline)) void AccelRollQ::update_compensating() { compensating = (k_yaw | k_h) != 0; }

int8_t AccelRollQ::set_speed(double v) {
    int8_t err = set_gain(v, 20.0, true, 34, &k_yaw);  // negative: psi' = -gz sec(phi)
    update_compensating();
    return err;
}

int8_t AccelRollQ::set_imu_height(double h) {
    int8_t err = set_gain(h, 2.0, false, 38, &k_h);
    update_compensating();
    if (!err && dt_us_cached) set_dt(dt_us_cached);  // k_h / dt follows k_h (0: no dt cached yet)
    return err;
}

// once per change of the loop period: k_h / dt, Q28 (1/dt in Hz, Q8)
__attribute__((noinline)) void AccelRollQ::set_dt(uint16_t dt_us) {
    k_h_dt = fx::mul(k_h, (int32_t)((256000000UL + dt_us / 2) / dt_us), 38 + 8 - FXQ_RAD);
    dt_us_cached = dt_us;
}

// round(x / 2^14) saturated to 16 bits (toward x's sign): a Q28 value (|x| < 2) as the Q14 factor of
// the 16x16 products below; for A, |A| >= 2 means more than 2 g of lateral acceleration, beyond the
// accelerometer's own range. t = x + 2^13; the result is bits 14..29 of t, which fit iff t's high
// word is in [-8192, 8191].
__attribute__((noinline)) static int16_t q14_sat(int32_t x) {
#ifdef __AVR__
    int16_t r;
    __asm__(
        "mov %B[r], %D[x]\n\t"                                              // x's sign byte
        "subi %B[x], 0xE0\n\t" "sbci %C[x], 0xFF\n\t" "sbci %D[x], 0xFF\n\t"  // t = x + 2^13
        "mov %A[r], %D[x]\n\t" "subi %A[r], 0xE0\n\t" "cpi %A[r], 0x40\n\t"  // byte 3 + 32 in [0, 63]?
        "brsh 1f\n\t"
        "lsl %B[x]\n\t" "rol %C[x]\n\t" "rol %D[x]\n\t" "lsl %B[x]\n\t" "rol %C[x]\n\t" "rol %D[x]\n\t"
        "mov %A[r], %C[x]\n\t" "mov %B[r], %D[x]\n\t" "rjmp 2f\n\t"
        "1:\n\t"
        "lsl %B[r]\n\t" "ldi %A[r], 0xFF\n\t" "ldi %B[r], 0x7F\n\t" "brcc 2f\n\t"  // x >= 0: 32767
        "ldi %A[r], 0x00\n\t" "ldi %B[r], 0x80\n\t"                                // x < 0: -32768
        "2:"
        : [r] "=&d"(r), [x] "+d"(x));
    return r;
#else
    uint32_t t = (uint32_t)x + (1UL << 13);
    int16_t h = (int16_t)(t >> 16);
    if (h > 8191 || h < -8192) return x < 0 ? -32768 : 32767;
    return (int16_t)(((uint16_t)h << 2) | ((uint8_t)(t >> 8) >> 6));
#endif
}

// the 16x16 product out of line: one copy in flash for its four uses
__attribute__((noinline)) static int32_t prod16(int16_t a, int16_t b) { return fx::smul16x16(a, b); }

// round(a * c / 2^13) for a Q14 factor a and counts c: counts Q1
__attribute__((noinline)) static int32_t times_q14_q1(int16_t a, int16_t c) {
    return fx::rshift_round_c<13>(prod16(a, c));
}

// Two 32x32 products (k_yaw gz and k_h / dt times the gyro change: the rates and gains need their
// precision); the rest are 16x16 products of Q14 factors (smul16x16, ~30 cycles with the call): the correction
// A_yaw x^2/2 of sec ~ 1 + x^2/2 (error < 3e-5 of A) and the rotation of the accelerometer words by A
// (< 1 count Q1 of error, within atan2_deg's own 16-bit resolution). The rotated vector is in counts
// Q1, which atan2_deg takes without shifting.
int32_t AccelRollQ::update(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev, uint16_t dt_us) {
    if (!enabled()) return fx::atan2_deg(ay, az);  // the paper's plain atan2(ay, az)
    return update_compensated(ay, az, gx, gz, phi_prev, dt_us);
}

int32_t AccelRollQ::update_compensated(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev,
                                       uint16_t dt_us) {
    using namespace fx;
    // yaw rate psi' = -gz sec(phi_prev), sec ~ 1 + x^2/2: A_yaw = k_yaw gz + (k_yaw gz x) x / 2 (k_yaw < 0)
    // |x| <= 0.8 (SEC_PHI_LIMIT_RAD)
    int16_t x14 = q14_sat(phi_prev);
    if (x14 > SEC_LIMIT_Q14) x14 = SEC_LIMIT_Q14;
    if (x14 < -SEC_LIMIT_Q14) x14 = -SEC_LIMIT_Q14;
    int32_t a = mulq28(gz, k_yaw);                                         // deg/s Q22 x Q34 -> Q28
    int16_t ax14 = q14_sat(prod16(q14_sat(a), x14));                       // A_yaw x, Q28 -> Q14
    a = add(a, prod16(ax14, x14) >> 1);                                    // Q28 (floor: < 4e-9)
    // roll acceleration h phi'' = k_h (gx - gx_prev) / dt
    if (dt_us != dt_us_cached) set_dt(dt_us);  // not prepared (set_loop_period) for this dt
    if (primed) a = add(a, mulq22(sub(gx, gx_prev), k_h_dt));
    gx_prev = gx;
    primed = true;
    a_over_g = a;
    // the measured vector rotated back by A
    int16_t a14 = q14_sat(a);
    int32_t y = (int32_t)ay * 2 + times_q14_q1(a14, az);
    int32_t z = (int32_t)az * 2 - times_q14_q1(a14, ay);
    return atan2_deg(y, z);
}
