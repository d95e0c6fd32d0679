#include "fixed.h"
#include "tables.h"

#include <math.h>

namespace fx {

int32_t mul(int32_t a, int32_t b, uint8_t shift) {
    bool negative = (a < 0) != (b < 0);
    uint32_t ua = a < 0 ? (uint32_t)0 - (uint32_t)a : (uint32_t)a;
    uint32_t ub = b < 0 ? (uint32_t)0 - (uint32_t)b : (uint32_t)b;
    uint16_t a1 = (uint16_t)(ua >> 16), a0 = (uint16_t)ua, b1 = (uint16_t)(ub >> 16), b0 = (uint16_t)ub;
    uint32_t ll = (uint32_t)a0 * b0, hh = (uint32_t)a1 * b1;
    uint32_t m1 = (uint32_t)a0 * b1, m2 = (uint32_t)a1 * b0;
    uint32_t mid = m1 + m2;
    uint32_t w[3];  // the magnitude as little-endian 32-bit words, w[2] = 0 guard
    w[1] = hh + (mid >> 16) + (mid < m1 ? 0x10000UL : 0);
    w[0] = ll + (mid << 16);
    if (w[0] < ll) ++w[1];
    w[2] = 0;
    // add 2^(shift-1): round the magnitude to nearest, ties away from zero
    uint8_t h = (uint8_t)(shift - 1);
    if (h < 32) {
        uint32_t add = 1UL << h, lo = w[0] + add;
        if (lo < w[0]) ++w[1];
        w[0] = lo;
    } else {
        w[1] += 1UL << (h - 32);
    }
    // bytewise shift right by shift: take bytes [shift/8, shift/8 + 5) then shift by shift%8 bits
    const uint8_t* by = (const uint8_t*)w;  // little-endian words (AVR and x86 alike)
    uint8_t k = shift >> 3, bits = shift & 7;
    uint32_t r = 0;
    for (int8_t i = 3; i >= 0; --i) r = (r << 8) | by[k + i];
    uint8_t g = by[k + 4];
    if (bits) r = (r >> bits) | ((uint32_t)g << (32 - bits));
    // saturate when the magnitude needs more than 32 bits
    uint8_t over = (uint8_t)(g >> bits);
    for (uint8_t i = k + 5; i < 8; ++i) over |= by[i];
    if (over) return negative ? INT32_MIN : INT32_MAX;
    if (negative) return r > 0x80000000UL ? INT32_MIN : (int32_t)((uint32_t)0 - r);
    return r > (uint32_t)INT32_MAX ? INT32_MAX : (int32_t)r;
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
    if (z >= 0) return lut(fx_sig_table, FX_SIG_N, z, FX_SIG_SHIFT);
    // sigmoid(-z) = 1 - sigmoid(z); the table's value at |z| is >= 0.5
    int32_t m = (z == INT32_MIN) ? INT32_MAX : -z;
    return (uint16_t)(65536UL - lut(fx_sig_table, FX_SIG_N, m, FX_SIG_SHIFT));
}

uint16_t gauss(int32_t t) {
    int32_t m = t >= 0 ? t : ((t == INT32_MIN) ? INT32_MAX : -t);
    if (((uint32_t)m >> FX_GAU_SHIFT) >= (uint32_t)(FX_GAU_N - 1)) return 0;
    return lut(fx_gau_table, FX_GAU_N, m, FX_GAU_SHIFT);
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
        a = lut(fx_atan_table, FX_ATAN_N, z, FX_ATAN_SHIFT);
    } else {
        int32_t z = udiv_frac(ax, ay, 16);
        a = HALF_PI_Q16 - (int32_t)lut(fx_atan_table, FX_ATAN_N, z, FX_ATAN_SHIFT);
    }
    if (x < 0) a = PI_Q16 - a;
    if (y < 0) a = -a;
    return mul(a, DEG_PER_RAD_Q22, 16);
}

}  // namespace fx
