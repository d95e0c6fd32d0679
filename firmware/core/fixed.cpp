#include "fixed.h"
#include "tables.h"

#include <math.h>

namespace fx {

int32_t mul(int32_t a, int32_t b, uint8_t shift) {
    // plain 64-bit arithmetic: the same result as mulq<shift> (tested), slow on the AVR
    int64_t p = (int64_t)a * (int64_t)b + ((int64_t)1 << (shift - 1));
    return sat64(p >> shift);
}

bool from_real(double v, uint8_t q, int32_t* out) {
    if (!(v == v) || v > 1e30 || v < -1e30) return false;  // NaN or infinite
    double s = ldexp(v, q);
    if (s >= 2147483647.0) *out = INT32_MAX;
    else if (s <= -2147483648.0) *out = INT32_MIN;
    else *out = (int32_t)floor(s + 0.5);
    return true;
}

uint16_t sigmoid(int32_t z) {
    if (z >= 0) return lut<FX_SIG_SHIFT, FX_SIG_N>(fx_sig_table, z);
    // sigmoid(-z) = 1 - sigmoid(z); the table's value at |z| is >= 0.5
    int32_t m = (z == INT32_MIN) ? INT32_MAX : -z;
    return (uint16_t)(65536UL - lut<FX_SIG_SHIFT, FX_SIG_N>(fx_sig_table, m));
}

uint16_t gauss(int32_t t) {
    int32_t m = t >= 0 ? t : ((t == INT32_MIN) ? INT32_MAX : -t);
    if ((uint32_t)m >= ((uint32_t)(FX_GAU_N - 1) << FX_GAU_SHIFT)) return 0;
    return lut<FX_GAU_SHIFT, FX_GAU_N>(fx_gau_table, m);
}

// 180/pi in Q22 of (deg per rad) scaled so that rad Q16 * K >> 16 = deg Q22:
// K = round(180/pi * 2^22) = 240315917 (fits int32).
static const int32_t DEG_PER_RAD_Q22 = 240315917L;
// pi/2 and pi in rad Q16
static const int32_t HALF_PI_Q16 = 102944L;
static const int32_t PI_Q16 = 205887L;

int32_t atan2_deg(int32_t y, int32_t x) {
    uint32_t ax = x >= 0 ? (uint32_t)x : (uint32_t)0 - (uint32_t)x;
    uint32_t ay = y >= 0 ? (uint32_t)y : (uint32_t)0 - (uint32_t)y;
    if (ax == 0 && ay == 0) return 0;
    // inputs are accelerometer counts (|v| <= 2^15 here, up to 2^16 allowed): keep the ratio's
    // numerator below 2^31 for udiv_frac
    while (ax >= 0x10000UL || ay >= 0x10000UL) { ax >>= 1; ay >>= 1; }
    int32_t a;  // rad Q16 in [0, pi/2]
    if (ay <= ax) {
        int32_t z = udiv_frac(ay, ax, 16);
        a = lut<FX_ATAN_SHIFT, FX_ATAN_N>(fx_atan_table, z);
    } else {
        int32_t z = udiv_frac(ax, ay, 16);
        a = HALF_PI_Q16 - (int32_t)lut<FX_ATAN_SHIFT, FX_ATAN_N>(fx_atan_table, z);
    }
    if (x < 0) a = PI_Q16 - a;
    if (y < 0) a = -a;
    return mulq<16>(a, DEG_PER_RAD_Q22);
}

}  // namespace fx
