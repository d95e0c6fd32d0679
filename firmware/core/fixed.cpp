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

// 45, 90 and 180 deg in FXQ_DEG; the atan table is in units of 45 deg (Q16): times 2880 = 45 * 2^6
static const int32_t DEG45_Q22 = 45L << FXQ_DEG, DEG90_Q22 = 90L << FXQ_DEG, DEG180_Q22 = 180L << FXQ_DEG;

int32_t atan2_deg(int32_t y, int32_t x) {
    uint32_t ax = x >= 0 ? (uint32_t)x : (uint32_t)0 - (uint32_t)x;
    uint32_t ay = y >= 0 ? (uint32_t)y : (uint32_t)0 - (uint32_t)y;
    if (ax == 0 && ay == 0) return 0;
    // inputs are accelerometer counts (|v| <= 2^15 here, up to 2^16 allowed): keep both below 2^16
    while (ax >= 0x10000UL || ay >= 0x10000UL) { ax >>= 1; ay >>= 1; }
    int32_t a;  // deg in [0, 90]
    if (ay == ax) {
        a = DEG45_Q22;
    } else {
        bool steep = ay > ax;
        uint16_t z = steep ? udiv_q16(ax, ay) : udiv_q16(ay, ax);  // ratio in [0, 1), Q16
        a = (int32_t)((uint32_t)lut<FX_ATAN_SHIFT, FX_ATAN_N>(fx_atan_table, z) * 2880u);
        if (steep) a = DEG90_Q22 - a;
    }
    if (x < 0) a = DEG180_Q22 - a;
    if (y < 0) a = -a;
    return a;
}

}  // namespace fx
