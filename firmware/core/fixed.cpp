#include "fixed.h"
#include "tables.h"

#include <math.h>

namespace fx {

int32_t mul(int32_t a, int32_t b, uint8_t shift) {
    bool negative = (a ^ b) < 0;
    uint32_t ua = a < 0 ? (uint32_t)0 - (uint32_t)a : (uint32_t)a;
    uint32_t ub = b < 0 ? (uint32_t)0 - (uint32_t)b : (uint32_t)b;
    // the magnitude as little-endian bytes, zero padded so that any 5-byte window is in bounds
    union { uint32_t w[4]; uint8_t b[16]; } p;
    umul32x32(ua, ub, &p.w[1], &p.w[0]);
    p.w[2] = p.w[3] = 0;
    uint8_t s1 = (uint8_t)(shift - 1), k = s1 >> 3, bits = s1 & 7;
    // W = floor(|ab| / 2^(shift-1)) as 40 bits (w, g); result = (W + 1) / 2: round to nearest, ties away
    uint32_t w = (uint32_t)p.b[k] | ((uint32_t)p.b[k + 1] << 8) | ((uint32_t)p.b[k + 2] << 16) |
                 ((uint32_t)p.b[k + 3] << 24);
    uint8_t g = p.b[k + 4], above = 0;
    for (uint8_t i = (uint8_t)(k + 5); i < 8; ++i) above |= p.b[i];
#ifdef __AVR__
    for (uint8_t i = 0; i < bits; ++i)
        __asm__("lsr %[g]\n\tror %D[w]\n\tror %C[w]\n\tror %B[w]\n\tror %A[w]" : [w] "+r"(w), [g] "+r"(g));
#else
    if (bits) {
        w = (w >> bits) | ((uint32_t)g << (32 - bits));
        g = (uint8_t)(g >> bits);
    }
#endif
    if (g > 1 || above) return negative ? INT32_MIN : INT32_MAX;  // W >= 2^33: |result| >= 2^32
    if (++w == 0) ++g;  // W + 1
    if (g > 1) return negative ? INT32_MIN : INT32_MAX;
    uint32_t r = (w >> 1) | ((uint32_t)g << 31);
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
