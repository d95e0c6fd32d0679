#include "fixed.h"
#include "tables.h"

#include <math.h>
#include <string.h>

namespace fx {

#ifdef __AVR__
__attribute__((used)) uint32_t fx_prod[2];  // written by fx_smul64 (below: one asm body with fx_mulq28 / fx_mulq22)
#endif

#ifdef __AVR__
// fx_mulq28 / fx_mulq22 (a in r22..r25, b in r18..r21, result in r22..r25; the avr-gcc ABI): the
// unsigned 64-bit product of the bit patterns plus the rounding constant 2^(S-1), column by column
// into p1..p7 = r26, r27, r30, r31, r16, r17, r28 (byte 0 carries nothing: the constant's byte 0 is
// 0), r29 the zero register; column k adds into bytes k, k+1, k+2, and byte k+2 holds at most the
// constant's byte plus 4 carries then, so no carry is lost. Then the sign correction (smul32x32),
// the value shifted so that the result is bytes p3..p6, saturated unless every bit above it equals
// its sign. r16, r17, r28, r29 are callee-saved: pushed.
#define FM_MAC(i, j, X, Y, Z) "mul r" #i ", r" #j "\n\t" "add " #X ", r0\n\t" "adc " #Y ", r1\n\t" "adc " #Z ", r29\n\t"
#define FM_ASR5 "asr r28\n\t" "ror r17\n\t" "ror r16\n\t" "ror r31\n\t" "ror r30\n\t"
#define FM_LSL6 "lsl r27\n\t" "rol r30\n\t" "rol r31\n\t" "rol r16\n\t" "rol r17\n\t" "rol r28\n\t"
__asm__(
    ".section .text.fx_mulq_regs,\"ax\",@progbits\n"
    ".global fx_mulq28\n"
    "fx_mulq28:\n\t"  // + 2^27: byte 3 = 0x08; the result is bits 28..59: p3..p7 >> 4
    "push r16\n\t" "push r17\n\t" "push r28\n\t" "push r29\n\t"
    "clr r27\n\t" "ldi r30, 0x08\n\t" "rcall fx_mulq_body\n\t"
    FM_ASR5 FM_ASR5 FM_ASR5 FM_ASR5
    "mov r0, r28\n\t" "rjmp fx_mulq_out\n"
    ".global fx_smul64\n"
    "fx_smul64:\n\t"  // the whole product into fx_prod (no rounding constant; byte 0 apart)
    "push r16\n\t" "push r17\n\t" "push r28\n\t" "push r29\n\t"
    "clr r27\n\t" "clr r30\n\t" "rcall fx_mulq_body\n\t"
    "mul r22, r18\n\t" "sts fx_prod, r0\n\t" "sts fx_prod+1, r26\n\t" "sts fx_prod+2, r27\n\t"
    "sts fx_prod+3, r30\n\t" "sts fx_prod+4, r31\n\t" "sts fx_prod+5, r16\n\t" "sts fx_prod+6, r17\n\t"
    "sts fx_prod+7, r28\n\t" "rjmp 2f\n"
    ".global fx_mulq22\n"
    "fx_mulq22:\n\t"  // + 2^21: byte 2 = 0x20; the result is bits 22..53: p2..p7 << 2, bytes p3..p6
    "push r16\n\t" "push r17\n\t" "push r28\n\t" "push r29\n\t"
    "ldi r27, 0x20\n\t" "clr r30\n\t" "rcall fx_mulq_body\n\t"
    "mov r0, r28\n\t"  // bits 56..63: the two top bits leave in the shift
    FM_LSL6 FM_LSL6
    "fx_mulq_out:\n\t"
    // it fits iff p7 (and r0, the top byte before a left shift) extend the result's sign
    "mov r29, r17\n\t" "lsl r29\n\t" "sbc r29, r29\n\t"
    "cp r28, r29\n\t" "cpc r0, r29\n\t" "brne 1f\n\t"
    "movw r22, r30\n\t" "movw r24, r16\n\t" "rjmp 2f\n"
    "1:\n\t"  // MAX if the value is >= 0 (bit 63, r0's bit 7), else MIN
    "ldi r22, 0xFF\n\t" "ldi r23, 0xFF\n\t" "ldi r24, 0xFF\n\t" "ldi r25, 0x7F\n\t" "sbrs r0, 7\n\t" "rjmp 2f\n\t"
    "ldi r22, 0x00\n\t" "ldi r23, 0x00\n\t" "ldi r24, 0x00\n\t" "ldi r25, 0x80\n"
    "2:\n\t"
    "pop r29\n\t" "pop r28\n\t" "pop r17\n\t" "pop r16\n\t" "clr r1\n\t" "ret\n"
    "fx_mulq_body:\n\t"  // p2, p3 preset by the entry (the rounding constant)
    "clr r29\n\t" "clr r31\n\t" "clr r16\n\t" "clr r17\n\t" "clr r28\n\t"
    "mul r22, r18\n\t" "mov r26, r1\n\t"
    FM_MAC(22, 19, r26, r27, r30) FM_MAC(23, 18, r26, r27, r30)
    FM_MAC(22, 20, r27, r30, r31) FM_MAC(23, 19, r27, r30, r31) FM_MAC(24, 18, r27, r30, r31)
    FM_MAC(22, 21, r30, r31, r16) FM_MAC(23, 20, r30, r31, r16) FM_MAC(24, 19, r30, r31, r16)
    FM_MAC(25, 18, r30, r31, r16)
    FM_MAC(23, 21, r31, r16, r17) FM_MAC(24, 20, r31, r16, r17) FM_MAC(25, 19, r31, r16, r17)
    FM_MAC(24, 21, r16, r17, r28) FM_MAC(25, 20, r16, r17, r28)
    "mul r25, r21\n\t" "add r17, r0\n\t" "adc r28, r1\n\t"
    // signed: minus 2^32 b if a < 0, minus 2^32 a if b < 0 (bytes 4..7)
    "sbrs r25, 7\n\t" "rjmp 3f\n\t"
    "sub r31, r18\n\t" "sbc r16, r19\n\t" "sbc r17, r20\n\t" "sbc r28, r21\n"
    "3:\n\t"
    "sbrs r21, 7\n\t" "ret\n\t"
    "sub r31, r22\n\t" "sbc r16, r23\n\t" "sbc r17, r24\n\t" "sbc r28, r25\n\t"
    "ret\n\t"
    ".text\n");
#undef FM_MAC
#undef FM_ASR5
#undef FM_LSL6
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

// ---- float32 in integers
// float32(1e30) is above 1e30: a float32 beyond +-1e30 is one at or beyond its order
static const int32_t F32_ORDER_1E30 = 0x7149F2CAL;

int32_t f32_order(float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    int32_t mag = (int32_t)(u & 0x7FFFFFFFUL);
    return (u >> 31) ? -mag : mag;
}

bool f32_lt(float a, float b) { return f32_order(a) < f32_order(b); }
bool f32_le(float a, float b) { return f32_order(a) <= f32_order(b); }

bool f32_is_nan(float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    return (u & 0x7FFFFFFFUL) > 0x7F800000UL;
}

bool f32_mul(float v, int32_t k, int16_t s, int32_t* out) {
    uint32_t u;
    memcpy(&u, &v, 4);
    uint8_t be = (uint8_t)(u >> 23 & 0xFF);
    if (be == 0xFF) return false;
    // v = m 2^(be - 150) (a subnormal, below 2^-126, as 0), so v k / 2^s = m k / 2^(s + 150 - be): mul's
    // exact 55-bit product and rounding; a shift below 1 moves into k first (saturated beyond 2^31)
    int32_t m = be ? (int32_t)((u & 0x7FFFFFUL) | 0x800000UL) : 0;
    if (u >> 31) m = -m;
    int16_t shift = (int16_t)(s + 150 - be);
    if (shift > 62 || m == 0 || k == 0) {            // (|m k| < 2^55: below half an LSB)
        *out = 0;
        return true;
    }
    while (shift < 1) {                              // doubled into k, else into m, else beyond 2^31
        if (k < 0x40000000L && k > -0x40000000L) k *= 2;
        else if (m < 0x40000000L && m > -0x40000000L) m *= 2;
        else { *out = (m < 0) != (k < 0) ? INT32_MIN : INT32_MAX; return true; }
        shift++;
    }
    *out = mul(m, k, (uint8_t)shift);
    return true;
}

int32_t f32_int(float v) {
    int32_t r = 0;
    f32_mul(v, 1, 0, &r);
    return r;
}

bool f32_to_q(float v, uint8_t q, int32_t* out) {
    int32_t o = f32_order(v);
    if (o >= F32_ORDER_1E30 || o <= -F32_ORDER_1E30) return false;  // NaN, the infinities and |v| > 1e30
    return f32_mul(v, 1, -(int16_t)q, out);
}

// round(n 2^frac / m) for 0 < n < 2^30, 0 < m < 2^30, saturated to INT32_MAX: udiv_frac wants n < m <
// 2^31 and frac <= 31: m doubled (frac up) until above n; n doubled (frac down) while frac > 31, until it
// is not below m (then the quotient is at least 2^31)
static int32_t frac_div(uint32_t n, uint32_t m, int16_t frac) {
    while (n >= m) { m <<= 1; frac++; }              // m <= 2 n < 2^31
    while (frac > 31 && n < m) { n <<= 1; frac--; }
    return frac > 31 || n >= m ? INT32_MAX : frac < 0 ? 0 : udiv_frac(n, m, (uint8_t)frac);  // rounds half up
}

bool f32_recip_q(float v, uint32_t n, uint8_t nq, uint8_t q, int32_t* out) {
    uint32_t u;
    memcpy(&u, &v, 4);
    uint8_t be = (uint8_t)(u >> 23 & 0xFF);
    if ((u >> 31) || be == 0 || be == 0xFF || n == 0 || n >= 0x40000000UL) return false;
    // n / 2^nq / (m 2^(be - 150)) 2^q = n 2^(q - nq + 150 - be) / m
    *out = frac_div(n, (u & 0x7FFFFFUL) | 0x800000UL, (int16_t)(q - nq + 150 - be));
    return true;
}

uint32_t f32_per(float v, uint8_t q, uint16_t den) {
    uint32_t u;
    memcpy(&u, &v, 4);
    uint8_t be = (uint8_t)(u >> 23 & 0xFF);
    if ((u >> 31) || be == 0 || be == 0xFF || den == 0) return 0;
    return (uint32_t)frac_div((u & 0x7FFFFFUL) | 0x800000UL, den, (int16_t)(q + be - 150));  // m 2^(q + e) / den
}

float q_to_f32(int32_t a, uint8_t q) {
    uint32_t u = 0;
    if (a != 0) {
        uint32_t m = a < 0 ? (uint32_t)0 - (uint32_t)a : (uint32_t)a;
        uint8_t be = (uint8_t)(150 - q);             // a 2^-q = m 2^(be - 150)
        uint8_t sticky = 0, round = 0;
        while (m >= (1UL << 24)) {                   // to 24 bits: round to nearest even, as (float)a
            sticky |= round;
            round = (uint8_t)(m & 1);
            m >>= 1;
            be++;
        }
        if (round && (sticky || (m & 1)) && ++m == (1UL << 24)) { m >>= 1; be++; }
        while (!(m & 0x800000UL)) { m <<= 1; be--; }
        u = ((uint32_t)be << 23) | (m & 0x7FFFFFUL) | (a < 0 ? 0x80000000UL : 0);
    }
    float f;
    memcpy(&f, &u, 4);
    return f;
}

#ifdef __AVR__
bool finite_in(double v, double lo, double hi, int8_t* err) {
    int32_t o = f32_order((float)v);   // NaN and the infinities order beyond 1e30's
    if (o >= F32_ORDER_1E30 || o <= -F32_ORDER_1E30) { *err = FX_ERR_NONFINITE; return false; }
    if (o < f32_order((float)lo) || o > f32_order((float)hi)) { *err = FX_ERR_RANGE; return false; }
    return true;
}

#else
bool finite_in(double v, double lo, double hi, int8_t* err) {
    if (!(v == v) || v > 1e30 || v < -1e30) { *err = FX_ERR_NONFINITE; return false; }
    if (v < lo || v > hi) { *err = FX_ERR_RANGE; return false; }
    return true;
}

bool from_real(double v, uint8_t q, int32_t* out) {
    if (!(v == v) || v > 1e30 || v < -1e30) return false;  // NaN or infinite
    double s = ldexp(v, q);
    if (s >= 2147483647.0) *out = INT32_MAX;
    else if (s <= -2147483648.0) *out = INT32_MIN;
    else *out = (int32_t)floor(s + 0.5);
    return true;
}
#endif

uint16_t sigmoid(int32_t z) {
    // sigmoid(-z) = 1 - sigmoid(z); the table's value at |z| is >= 0.5. One lookup body for both signs
    // (fw/m4: 112 B less flash, about 20 cycles more a pair of memberships, two pairs per outer tick)
    int32_t m = z >= 0 ? z : (z == INT32_MIN) ? INT32_MAX : -z;
    uint16_t s = lut<FX_SIG_SHIFT, FX_SIG_N>(fx_sig_table, m);
    return z >= 0 ? s : (uint16_t)(65536UL - s);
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
