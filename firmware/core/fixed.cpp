#include "fixed.h"
#include "tables.h"

#include <math.h>

namespace fx {

#ifdef __AVR__
uint32_t fx_prod[2];

// Column-wise schoolbook product with a rotating 3-byte accumulator (x, y, z = bytes k, k+1, k+2
// of column k): a byte is final after its column and is stored at once, so the whole product needs
// 4 scratch registers and no stack. Then the sign correction of the high word (see smul32x32).
void smul64(int32_t a, int32_t b) {
    uint8_t r0_, r1_, r2_, z;
#define COL_ADD(i, j, X, Y, Z) "mul %" #i "[a], %" #j "[b]\n\t" "add %[" X "], r0\n\t" "adc %[" Y "], r1\n\t" "adc %[" Z "], %[z]\n\t"
    __asm__ volatile(
        "clr %[z]\n\t"
        // column 0: x = R0, y = R1, z = R2
        "mul %A[a], %A[b]\n\t" "mov %[R0], r0\n\t" "mov %[R1], r1\n\t" "clr %[R2]\n\t"
        "sts %[p], %[R0]\n\t" "clr %[R0]\n\t"
        // column 1: x = R1, y = R2, z = R0
        COL_ADD(A, B, "R1", "R2", "R0") COL_ADD(B, A, "R1", "R2", "R0")
        "sts %[p]+1, %[R1]\n\t" "clr %[R1]\n\t"
        // column 2: x = R2, y = R0, z = R1
        COL_ADD(A, C, "R2", "R0", "R1") COL_ADD(B, B, "R2", "R0", "R1") COL_ADD(C, A, "R2", "R0", "R1")
        "sts %[p]+2, %[R2]\n\t" "clr %[R2]\n\t"
        // column 3: x = R0, y = R1, z = R2
        COL_ADD(A, D, "R0", "R1", "R2") COL_ADD(B, C, "R0", "R1", "R2") COL_ADD(C, B, "R0", "R1", "R2")
        COL_ADD(D, A, "R0", "R1", "R2")
        "sts %[p]+3, %[R0]\n\t" "clr %[R0]\n\t"
        // column 4: x = R1, y = R2, z = R0
        COL_ADD(B, D, "R1", "R2", "R0") COL_ADD(C, C, "R1", "R2", "R0") COL_ADD(D, B, "R1", "R2", "R0")
        "mov r0, %[R1]\n\t" "clr %[R1]\n\t" "push r0\n\t"
        // column 5: x = R2, y = R0, z = R1
        COL_ADD(C, D, "R2", "R0", "R1") COL_ADD(D, C, "R2", "R0", "R1")
        // column 6: x = R0, y = R1
        "mul %D[a], %D[b]\n\t" "add %[R0], r0\n\t" "adc %[R1], r1\n\t"
        // high word (bytes 4..7) = (pop, R2, R0, R1): minus b if a < 0, minus a if b < 0
        "pop %[z]\n\t"
        "sbrs %D[a], 7\n\t" "rjmp 1f\n\t"
        "sub %[z], %A[b]\n\t" "sbc %[R2], %B[b]\n\t" "sbc %[R0], %C[b]\n\t" "sbc %[R1], %D[b]\n\t"
        "1:\n\t"
        "sbrs %D[b], 7\n\t" "rjmp 2f\n\t"
        "sub %[z], %A[a]\n\t" "sbc %[R2], %B[a]\n\t" "sbc %[R0], %C[a]\n\t" "sbc %[R1], %D[a]\n\t"
        "2:\n\t"
        "sts %[p]+4, %[z]\n\t" "sts %[p]+5, %[R2]\n\t" "sts %[p]+6, %[R0]\n\t" "sts %[p]+7, %[R1]\n\t"
        "clr r1"
        : [R0] "=&r"(r0_), [R1] "=&r"(r1_), [R2] "=&r"(r2_), [z] "=&r"(z)
        : [a] "r"(a), [b] "r"(b), [p] "i"(fx_prod)
        : "r0", "memory");
#undef COL_ADD
}
#endif

#ifdef __AVR__
// 64-bit arithmetic shift right by one bit of the pair (h, l)
#define FX_ASM_SHR64(H, L) __asm__("asr %D[h]\n\tror %C[h]\n\tror %B[h]\n\tror %A[h]\n\t" \
                                   "ror %D[l]\n\tror %C[l]\n\tror %B[l]\n\tror %A[l]" : [h] "+r"(H), [l] "+r"(L))
#endif

int32_t mul(int32_t a, int32_t b, uint8_t shift) {
#ifdef __AVR__
    // compact and slower than mulq<S> (run-time loops): cold paths only. floor((a b + 2^(s-1)) / 2^s) =
    // floor((floor(a b / 2^(s-1)) + 1) / 2): the 64-bit product shifted by s - 1 (whole bytes, then
    // single bits), plus one, shifted once more (|a b| <= 2^62: nothing overflows)
    smul64(a, b);
    uint32_t lo = fx_prod[0], hi = fx_prod[1];
    uint8_t n = (uint8_t)(shift - 1);
    for (; n >= 8; n -= 8) {
        lo = (lo >> 8) | (hi << 24);
        hi = (uint32_t)((int32_t)hi >> 8);
    }
    for (; n; --n) FX_ASM_SHR64(hi, lo);
    if (++lo == 0) ++hi;
    FX_ASM_SHR64(hi, lo);
    if (hi != (uint32_t)((int32_t)lo >> 31)) return (int32_t)hi < 0 ? INT32_MIN : INT32_MAX;
    return (int32_t)lo;
#else
    int64_t p = (int64_t)a * (int64_t)b + ((int64_t)1 << (shift - 1));
    return sat64(p >> shift);
#endif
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

// round(num * 2^16 / den) for num < den < 2^16: the same bits as udiv_q16(num, den), with a 16-bit
// partial remainder (its 17th bit is the carry of the shift), about 200 cycles on the AVR instead of
// 300. No saturation: num <= den - 1 gives at most 65534 before rounding.
static inline uint16_t udiv16_q16(uint16_t num, uint16_t den) {
#ifdef __AVR__
    uint16_t q;
    uint8_t n = 8;
    // q collects the inverted quotient bits (the carry of the comparison is 1 when no subtraction);
    // two bits per pass (the loop control on half of them: -24 cycles for 28 B)
    __asm__(
        "1:\n\t"
        "lsl %A[num]\n\t" "rol %B[num]\n\t"
        "brcs 3f\n\t"
        "cp %A[num], %A[den]\n\t" "cpc %B[num], %B[den]\n\t"
        "brcs 2f\n\t"
        "sub %A[num], %A[den]\n\t" "sbc %B[num], %B[den]\n\t"
        "2:\n\t"
        "rol %A[q]\n\t" "rol %B[q]\n\t"
        "lsl %A[num]\n\t" "rol %B[num]\n\t"
        "brcs 5f\n\t"
        "cp %A[num], %A[den]\n\t" "cpc %B[num], %B[den]\n\t"
        "brcs 6f\n\t"
        "sub %A[num], %A[den]\n\t" "sbc %B[num], %B[den]\n\t"
        "6:\n\t"
        "rol %A[q]\n\t" "rol %B[q]\n\t"
        "dec %[n]\n\t" "brne 1b\n\t"
        "rjmp 4f\n\t"
        "3:\n\t"
        "sub %A[num], %A[den]\n\t" "sbc %B[num], %B[den]\n\t" "clc\n\t" "rjmp 2b\n\t"
        "5:\n\t"
        "sub %A[num], %A[den]\n\t" "sbc %B[num], %B[den]\n\t" "clc\n\t" "rjmp 6b\n\t"
        "4:\n\t"
        "com %A[q]\n\t" "com %B[q]\n\t"
        // round to nearest: + 1 if 2 num >= den
        "lsl %A[num]\n\t" "rol %B[num]\n\t"
        "brcs 7f\n\t"
        "cp %A[num], %A[den]\n\t" "cpc %B[num], %B[den]\n\t"
        "brcs 8f\n\t"
        "7:\n\t"
        "subi %A[q], 0xFF\n\t" "sbci %B[q], 0xFF\n\t"
        "8:"
        : [num] "+r"(num), [q] "=&d"(q), [n] "+r"(n)
        : [den] "r"(den));
    return q;
#else
    return udiv_q16(num, den);
#endif
}

// atan(z) in units of 45 deg, Q16, for z = lo/hi in Q16: lut<FX_ATAN_SHIFT, FX_ATAN_N> bit for bit
// (z < 2^16 never reaches the last entry) with the step times fraction as a 16x8 product.
static inline uint16_t atan_lut(uint16_t z) {
    uint8_t idx = (uint8_t)(z >> 8), frac = (uint8_t)z;
    uint16_t v0 = FX_READ_U16(&fx_atan_table[idx]);
    uint16_t d = (uint16_t)(FX_READ_U16(&fx_atan_table[idx + 1]) - v0);  // >= 0: atan increases
#ifdef __AVR__
    uint16_t r;  // (d frac + 2^7) >> 8: the low byte's bit 7 is the rounding carry
    __asm__(
        "mul %A[d], %[f]\n\t" "lsl r0\n\t" "mov %A[r], r1\n\t" "clr %B[r]\n\t"
        "adc %A[r], %B[r]\n\t" "adc %B[r], %B[r]\n\t"
        "mul %B[d], %[f]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t"
        "clr r1"
        : [r] "=&r"(r)
        : [d] "r"(d), [f] "r"(frac)
        : "r0");
    return (uint16_t)(v0 + r);
#else
    return (uint16_t)(v0 + (uint16_t)(((uint32_t)d * frac + 128u) >> 8));
#endif
}

int32_t atan2_deg(int32_t y, int32_t x) {
    uint32_t ax = x >= 0 ? (uint32_t)x : (uint32_t)0 - (uint32_t)x;
    uint32_t ay = y >= 0 ? (uint32_t)y : (uint32_t)0 - (uint32_t)y;
    uint32_t m = ax | ay;
    if (m == 0) return 0;
    // keep both below 2^16 (shifted together until neither reaches 2^16, i.e. until m does); the
    // accelerometer's words and the compensated roll's (counts Q1) rarely need it
    while (m >= 0x10000UL) { ax >>= 1; ay >>= 1; m >>= 1; }
    uint16_t ux = (uint16_t)ax, uy = (uint16_t)ay;
    int32_t a;  // deg in [0, 90]
    if (uy == ux) {
        a = DEG45_Q22;
    } else {
        bool steep = uy > ux;
        uint16_t lo = steep ? ux : uy, hi = steep ? uy : ux;
        a = (int32_t)((uint32_t)atan_lut(udiv16_q16(lo, hi)) * 2880u);  // ratio in [0, 1), Q16
        if (steep) a = DEG90_Q22 - a;
    }
    if (x < 0) a = DEG180_Q22 - a;
    if (y < 0) a = -a;
    return a;
}

}  // namespace fx
