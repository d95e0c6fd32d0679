// Fixed-point primitives of the core: saturating int32 arithmetic, round-to-nearest products.
//
// Rules every core file follows:
// - each quantity has one named Q format (the FXQ_* constants below; docs/fixed_point.md says why);
// - add/sub/mul saturate to [INT32_MIN, INT32_MAX]: no result ever wraps;
// - rounding is to nearest, ties toward +infinity: products (mulq, mul, mulw, mulw24, mul16_shr8),
//   shifts (rshift_round, lut); the divisions round ties away from zero; gcc defines >> of a
//   negative value as arithmetic on every target we use;
// - widths are written explicitly (int32_t, int16_t): int is 16 bits on the AVR.
#ifndef FX_FIXED_H
#define FX_FIXED_H
#include <stdint.h>

#ifdef __AVR__
#include <avr/pgmspace.h>
#define FX_PROGMEM PROGMEM
#define FX_READ_U8(p) pgm_read_byte(p)
#define FX_READ_U16(p) pgm_read_word(p)
#define FX_READ_I32(p) ((int32_t)pgm_read_dword(p))
#else
#define FX_READ_I32(p) (*(p))
#define FX_PROGMEM
#define FX_READ_U8(p) (*(p))
#define FX_READ_U16(p) (*(p))
#endif

// Q formats (number of fraction bits) per quantity.
#define FXQ_DEG 22     // Kalman angle (deg), rate and bias (deg/s): int32, +-512, LSB 2.4e-7
#define FXQ_P 30       // Kalman covariance and gains: int32, +-2, LSB 9.3e-10
#define FXQ_DT 31      // time step (s): int32 in [0, 1), LSB 4.7e-10 s
#define FXQ_RAD 28     // roll, steer, e, de, u, delta_ref, centres, sigmas (rad): +-8, LSB 3.7e-9
#define FXQ_A 22       // consequents a0j,a1j,a2j: +-512 (default a2 reaches -150), LSB 2.4e-7
#define FXQ_K 24       // critic gains k1, k2 and learning rate eta: +-128, LSB 6.0e-8
#define FXQ_Z 16       // normalized membership argument z = slope*(x-c), t=(x-c)/sigma; slopes, 1/sigma
#define FXQ_W 16       // memberships, firing strengths, normalized weights: uint16, 1.0 -> 65535
#define FXQ_G 20       // PID gains: +-2048, LSB 9.5e-7
#define FXQ_OUT 16     // PID output and integral (torque N m or PWM steps): +-32768, LSB 1.5e-5
#define FXQ_DRATE 20   // PID derivative of the measurement (rad/s): +-2048, LSB 9.5e-7

// Status codes of every setter (never stores a rejected value).
#define FX_OK 0
#define FX_ERR_NONFINITE (-1)
#define FX_ERR_RANGE (-2)
#define FX_ERR_INDEX (-3)

#define FX_INLINE inline __attribute__((always_inline))

// The core objects' constructors (KalmanQ, FuzzyQ, PidQ, AccelRollQ, ControlStep). The firmware builds
// with FX_CONSTEXPR_INIT=1 (platformio.ini): constexpr, so that a static ControlStep is
// constant-initialized (its bytes in .data, no constructor code: about 1 KB of flash less than run as
// code). The firmware's own ControlStep is zero-initialized (.bss) and set up by its boot instead (app.cpp:
// 569 B less again); its boot-state test's reference build constant-initializes it (BIKE_CTL_IMAGE). Elsewhere
// (the cycle benchmark and the vector programs on the simulated AVR, the host library) an ordinary
// out-of-line constructor: a local instance built by a constexpr constructor is copied from a constant
// image, which avr-gcc keeps in RAM (a ControlStep image is 561 B of the 2 KiB), not run as code.
#if FX_CONSTEXPR_INIT
#define FX_CTOR constexpr
#else
#define FX_CTOR __attribute__((noinline))
#endif

namespace fx {

static inline int32_t sat64(int64_t v) {
    if (v > (int64_t)INT32_MAX) return INT32_MAX;
    if (v < (int64_t)INT32_MIN) return INT32_MIN;
    return (int32_t)v;
}

// Full 64-bit product of two unsigned 32-bit values, as (hi, lo) words.
static inline __attribute__((always_inline)) void umul32x32(uint32_t a, uint32_t b, uint32_t* hi, uint32_t* lo) {
#ifdef __AVR__
    uint32_t l, h;
    uint8_t z;
    // Column-wise schoolbook product: 16 MULs; column k adds into bytes k, k+1, k+2. Byte k+2 is
    // still zero when column k starts and gathers at most 4 carries, so no carry leaves it.
    __asm__(
        "clr %[z]\n\t"
        "clr %C[l]\n\t" "clr %D[l]\n\t" "clr %A[h]\n\t" "clr %B[h]\n\t" "clr %C[h]\n\t" "clr %D[h]\n\t"
        // column 0
        "mul %A[a], %A[b]\n\t" "movw %A[l], r0\n\t"
        // column 1
        "mul %A[a], %B[b]\n\t" "add %B[l], r0\n\t" "adc %C[l], r1\n\t" "adc %D[l], %[z]\n\t"
        "mul %B[a], %A[b]\n\t" "add %B[l], r0\n\t" "adc %C[l], r1\n\t" "adc %D[l], %[z]\n\t"
        // column 2
        "mul %A[a], %C[b]\n\t" "add %C[l], r0\n\t" "adc %D[l], r1\n\t" "adc %A[h], %[z]\n\t"
        "mul %B[a], %B[b]\n\t" "add %C[l], r0\n\t" "adc %D[l], r1\n\t" "adc %A[h], %[z]\n\t"
        "mul %C[a], %A[b]\n\t" "add %C[l], r0\n\t" "adc %D[l], r1\n\t" "adc %A[h], %[z]\n\t"
        // column 3
        "mul %A[a], %D[b]\n\t" "add %D[l], r0\n\t" "adc %A[h], r1\n\t" "adc %B[h], %[z]\n\t"
        "mul %B[a], %C[b]\n\t" "add %D[l], r0\n\t" "adc %A[h], r1\n\t" "adc %B[h], %[z]\n\t"
        "mul %C[a], %B[b]\n\t" "add %D[l], r0\n\t" "adc %A[h], r1\n\t" "adc %B[h], %[z]\n\t"
        "mul %D[a], %A[b]\n\t" "add %D[l], r0\n\t" "adc %A[h], r1\n\t" "adc %B[h], %[z]\n\t"
        // column 4
        "mul %B[a], %D[b]\n\t" "add %A[h], r0\n\t" "adc %B[h], r1\n\t" "adc %C[h], %[z]\n\t"
        "mul %C[a], %C[b]\n\t" "add %A[h], r0\n\t" "adc %B[h], r1\n\t" "adc %C[h], %[z]\n\t"
        "mul %D[a], %B[b]\n\t" "add %A[h], r0\n\t" "adc %B[h], r1\n\t" "adc %C[h], %[z]\n\t"
        // column 5
        "mul %C[a], %D[b]\n\t" "add %B[h], r0\n\t" "adc %C[h], r1\n\t" "adc %D[h], %[z]\n\t"
        "mul %D[a], %C[b]\n\t" "add %B[h], r0\n\t" "adc %C[h], r1\n\t" "adc %D[h], %[z]\n\t"
        // column 6
        "mul %D[a], %D[b]\n\t" "add %C[h], r0\n\t" "adc %D[h], r1\n\t"
        "clr r1\n\t"
        : [l] "=&r"(l), [h] "=&r"(h), [z] "=&r"(z)
        : [a] "r"(a), [b] "r"(b)
        : "r0");
    *hi = h;
    *lo = l;
#else
    uint64_t p = (uint64_t)a * b;
    *hi = (uint32_t)(p >> 32);
    *lo = (uint32_t)p;
#endif
}



#ifdef __AVR__
// On signed overflow the 32-bit result has the wrong sign bit s: MAX when it is set (the true result is
// positive), else MIN. The bytes as s's extension (sbc of the carry), the top one shifted right (7F for
// MAX; 00 for MIN, which takes its top bit from a set carry): 10 instructions, inlined at every add and sub
// (13 before: 6 B more at each of ~20 sites). 6 cycles without overflow (gcc's __builtin_add_overflow
// sequence is about 25 instructions).
#define FX_ASM_SAT_TAIL \
    "brvc 1f\n\t" "lsl %D[r]\n\t" "sbc %A[r], %A[r]\n\t" "mov %B[r], %A[r]\n\t" \
    "mov %C[r], %A[r]\n\t" "mov %D[r], %A[r]\n\t" "lsr %D[r]\n\t" "brcs 1f\n\t" \
    "sec\n\t" "ror %D[r]\n\t" "1:"
static FX_INLINE int32_t add(int32_t a, int32_t b) {
    __asm__("add %A[r], %A[b]\n\t" "adc %B[r], %B[b]\n\t" "adc %C[r], %C[b]\n\t" "adc %D[r], %D[b]\n\t"
            FX_ASM_SAT_TAIL : [r] "+r"(a) : [b] "r"(b));
    return a;
}
static FX_INLINE int32_t sub(int32_t a, int32_t b) {
    __asm__("sub %A[r], %A[b]\n\t" "sbc %B[r], %B[b]\n\t" "sbc %C[r], %C[b]\n\t" "sbc %D[r], %D[b]\n\t"
            FX_ASM_SAT_TAIL : [r] "+r"(a) : [b] "r"(b));
    return a;
}
#else
static inline int32_t add(int32_t a, int32_t b) {
    int32_t r;
    if (__builtin_add_overflow(a, b, &r)) return a < 0 ? INT32_MIN : INT32_MAX;
    return r;
}

static inline int32_t sub(int32_t a, int32_t b) {
    int32_t r;
    if (__builtin_sub_overflow(a, b, &r)) return a < 0 ? INT32_MIN : INT32_MAX;
    return r;
}
#endif

static inline int32_t neg(int32_t a) { return a == INT32_MIN ? INT32_MAX : -a; }

static inline int32_t clamp(int32_t v, int32_t lo, int32_t hi) {
    return v < lo ? lo : (v > hi ? hi : v);
}

// Signed 64-bit product a*b as (hi, lo) words: the unsigned product of the two bit patterns, minus
// 2^32*b if a < 0 and 2^32*a if b < 0 (mod 2^64).
static FX_INLINE void smul32x32(int32_t a, int32_t b, uint32_t* hi, uint32_t* lo) {
    uint32_t h, l;
    umul32x32((uint32_t)a, (uint32_t)b, &h, &l);
    if (a < 0) h -= (uint32_t)b;
    if (b < 0) h -= (uint32_t)a;
    *hi = h;
    *lo = l;
}

#ifdef __AVR__
// x >> n for a compile-time n: avr-gcc -Os turns a constant 32-bit shift into a loop of n single-bit
// steps; whole bytes are register moves, so split n into bytes and at most 7 bits (1 to 4 usually).
#define FX_ASM_SHR1(w, g) __asm__("asr %[g]\n\tror %D[w]\n\tror %C[w]\n\tror %B[w]\n\tror %A[w]" : [w] "+r"(w), [g] "+r"(g))
#define FX_ASM_SHL1(w, g) __asm__("lsl %[g]\n\trol %A[w]\n\trol %B[w]\n\trol %C[w]\n\trol %D[w]" : [w] "+r"(w), [g] "+r"(g))
#endif

#ifdef __AVR__
// The signed 64-bit product, out of line and shared by every mulq<S> so that the 16-MUL body is in
// flash once: it leaves the product in fx_prod (avr-gcc would pass a 64-bit value through the
// stack). Not reentrant: the core is not called from interrupts.
extern uint32_t fx_prod[2] __asm__("fx_prod");  // lo, hi (an unmangled name: fixed.cpp's asm stores it)
extern "C" void fx_smul64(int32_t a, int32_t b);     // fixed.cpp: the body of fx_mulq28 / fx_mulq22
static FX_INLINE void smul64(int32_t a, int32_t b) {
    fx_smul64(a, b);
    // the compiler cannot see the asm's stores: fx_prod's address escapes here and memory changed (with
    // LTO it otherwise treats fx_prod as never written, and folded a product to 0 in the firmware)
    __asm__ volatile("" : : "i"(fx_prod) : "memory");
}
#endif

// round(a * b / 2^S), saturated, ties toward +infinity: floor((a*b + 2^(S-1)) / 2^S), 1 <= S <= 62,
// S a compile-time constant. On the AVR: the 64-bit product from 16 hardware MULs (smul64) with the
// sign corrected, the rounding constant added, then the 32-bit result taken at the nearest byte
// boundary and moved by at most 4 single bits (S = 8B + j: j in [-3, 4]). About 150 cycles with the call
// to smul64 (docs/fixed_point.md).
template <uint8_t S>
__attribute__((noinline)) int32_t mulq(int32_t a, int32_t b) {
    static_assert(S >= 1 && S <= 62, "shift out of range");
#ifdef __AVR__
    smul64(a, b);
    if (S == 32) {  // the high word plus the rounding bit; |a b| <= 2^62, so no overflow
        uint8_t round_bit = (uint8_t)(fx_prod[0] >> 31);
        return (int32_t)(fx_prod[1] + round_bit);
    }
    uint32_t h = fx_prod[1], l = fx_prod[0];
    // + 2^(S-1)
    if (S <= 32) {
        const uint32_t c = 1UL << ((S - 1) & 31);
        l += c;
        if (l < c) ++h;
    } else {
        h += 1UL << ((S - 33) & 31);
    }
    const uint8_t B = (uint8_t)((S + 3) / 8);        // nearest byte boundary, j = S - 8B in [-4, 3]
    const int8_t j = (int8_t)(S - 8 * B);
    // W = bytes B..B+3 of the 64-bit value, g = byte B+4 (j >= 0) or byte B-1 (j < 0), top = the rest
    uint32_t w;
    uint8_t g;
    int32_t top;  // (value >> 8(B+5)) as a signed number (j >= 0), or >> 8(B+4) (j < 0)
    switch (B) {  // constant: only one branch is compiled
    case 0: w = l; g = (uint8_t)h; top = (int32_t)h >> 8; break;
    case 1: w = (l >> 8) | (h << 24); g = (j < 0) ? (uint8_t)l : (uint8_t)(h >> 8); top = (int32_t)h >> (j < 0 ? 8 : 16); break;
    case 2: w = (l >> 16) | (h << 16); g = (j < 0) ? (uint8_t)(l >> 8) : (uint8_t)(h >> 16); top = (int32_t)h >> (j < 0 ? 16 : 24); break;
    case 3: w = (l >> 24) | (h << 8); g = (j < 0) ? (uint8_t)(l >> 16) : (uint8_t)(h >> 24); top = (j < 0) ? (int32_t)h >> 24 : ((int32_t)h >> 31); break;
    case 4: w = h; g = (j < 0) ? (uint8_t)(l >> 24) : (uint8_t)((int32_t)h >> 31); top = (int32_t)h >> 31; break;
    case 5: w = (uint32_t)((int32_t)h >> 8); g = (j < 0) ? (uint8_t)h : (uint8_t)((int32_t)h >> 31); top = (int32_t)h >> 31; break;
    case 6: w = (uint32_t)((int32_t)h >> 16); g = (j < 0) ? (uint8_t)(h >> 8) : (uint8_t)((int32_t)h >> 31); top = (int32_t)h >> 31; break;
    case 7: w = (uint32_t)((int32_t)h >> 24); g = (j < 0) ? (uint8_t)(h >> 16) : (uint8_t)((int32_t)h >> 31); top = (int32_t)h >> 31; break;
    default: w = (uint32_t)((int32_t)h >> 31); g = (uint8_t)(h >> 24); top = (int32_t)h >> 31; break;  // B = 8, j < 0
    }
    // the value is negative iff top < 0; it fits int32 iff every bit above the result's bit 31
    // equals the result's sign
    if (j >= 0) {
        // top and g must extend g's sign before the shift, g the result's sign after it
        bool ok = top == (int32_t)((int8_t)g >> 7);
        for (int8_t i = 0; i < j; ++i) FX_ASM_SHR1(w, g);
        ok = ok && (int8_t)g == (int8_t)((int32_t)w >> 31);
        if (!ok) return top < 0 ? INT32_MIN : INT32_MAX;
    } else {
        // the -j bits that leave w at the top and the new sign bit must all equal top
        int8_t out = (int8_t)((int8_t)(w >> 24) >> ((7 + j) & 7));  // 8-bit: no 32-bit shift loop
        for (int8_t i = 0; i < -j; ++i) FX_ASM_SHL1(w, g);
        if ((int32_t)out != top || (top != 0 && top != -1)) return top < 0 ? INT32_MIN : INT32_MAX;
    }
    return (int32_t)w;
#else
    int64_t p = (int64_t)a * (int64_t)b + ((int64_t)1 << (S - 1));
    return sat64(p >> S);
#endif
}

// The same with the shift at run time (the ctypes API and tests; not used on the AVR's hot paths).
int32_t mul(int32_t a, int32_t b, uint8_t shift);

// mulq<28> and mulq<22> bit for bit, on the AVR one asm body with the whole 64-bit product in
// registers (fixed.cpp; ~165 cycles with the call instead of ~270 through fx_prod): the compensated
// accelerometer roll's two products.
#ifdef __AVR__
extern "C" int32_t fx_mulq28(int32_t a, int32_t b);
extern "C" int32_t fx_mulq22(int32_t a, int32_t b);
static FX_INLINE int32_t mulq28(int32_t a, int32_t b) { return fx_mulq28(a, b); }
static FX_INLINE int32_t mulq22(int32_t a, int32_t b) { return fx_mulq22(a, b); }
#else
static inline int32_t mulq28(int32_t a, int32_t b) { return mulq<28>(a, b); }
static inline int32_t mulq22(int32_t a, int32_t b) { return mulq<22>(a, b); }
#endif

// The 48-bit product a * w + c of unsigned a, w and c < 2^16 as (bits 16..47, bits 0..15).
static FX_INLINE uint32_t umul32x16_c(uint32_t a, uint16_t w, uint16_t c, uint16_t* low) {
#ifdef __AVR__
    uint32_t r;
    uint16_t lo = c;  // bytes 0, 1 of the 48-bit sum start as the rounding constant
    uint8_t z;
    // Column-wise: column k adds into bytes k, k+1, k+2 (byte k+2 gathers at most 2 carries).
    __asm__(
        "clr %[z]\n\t"
        "clr %A[r]\n\t" "clr %B[r]\n\t" "clr %C[r]\n\t" "clr %D[r]\n\t"
        "mul %A[a], %A[w]\n\t" "add %A[lo], r0\n\t" "adc %B[lo], r1\n\t" "adc %A[r], %[z]\n\t"
        "mul %B[a], %A[w]\n\t" "add %B[lo], r0\n\t" "adc %A[r], r1\n\t" "adc %B[r], %[z]\n\t"
        "mul %A[a], %B[w]\n\t" "add %B[lo], r0\n\t" "adc %A[r], r1\n\t" "adc %B[r], %[z]\n\t"
        "mul %C[a], %A[w]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t" "adc %C[r], %[z]\n\t"
        "mul %B[a], %B[w]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t" "adc %C[r], %[z]\n\t"
        "mul %D[a], %A[w]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mul %C[a], %B[w]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mul %D[a], %B[w]\n\t" "add %C[r], r0\n\t" "adc %D[r], r1\n\t"
        "clr r1\n\t"
        : [r] "=&r"(r), [lo] "+&r"(lo), [z] "=&r"(z)
        : [a] "r"(a), [w] "r"(w)
        : "r0");
    *low = lo;
    return r;
#else
    uint64_t p = (uint64_t)a * w + c;
    *low = (uint16_t)p;
    return (uint32_t)(p >> 16);
#endif
}

// (a * w + c) >> 16 for unsigned a, w and a rounding constant c < 2^16 (the result fits 32 bits).
static FX_INLINE uint32_t umul32x16_hi(uint32_t a, uint16_t w, uint16_t c) {
    uint16_t lo;
    return umul32x16_c(a, w, c, &lo);
}

// round(k * x / 2^8) for a scale k >= 0 and a signed 16-bit x, saturated, ties toward +infinity:
// the sensor-count conversions (counts times a Q(q+8) scale). 8 hardware MULs on x's bit pattern,
// then minus 2^16 k when x < 0 (as mulw). On the AVR all in registers (about 55 cycles; the C form
// compiled to an out-of-line call of about 100): bytes 1..4 of the 48-bit product are the result,
// byte 5 must be byte 4's sign extension, else it saturates toward byte 5's sign (the true one).
static FX_INLINE int32_t mul16_shr8(uint32_t k, int16_t x) {
#ifdef __AVR__
    int32_t r;
    uint8_t p0, p5, z;
    __asm__(
        "ldi %[p0], 0x80\n\t" "clr %[z]\n\t"
        "clr %A[r]\n\t" "clr %B[r]\n\t" "clr %C[r]\n\t" "clr %D[r]\n\t" "clr %[p5]\n\t"
        "mul %A[k], %A[x]\n\t" "add %[p0], r0\n\t" "adc %A[r], r1\n\t" "adc %B[r], %[z]\n\t"
        "mul %B[k], %A[x]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t" "adc %C[r], %[z]\n\t"
        "mul %A[k], %B[x]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t" "adc %C[r], %[z]\n\t"
        "mul %C[k], %A[x]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mul %B[k], %B[x]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mul %D[k], %A[x]\n\t" "add %C[r], r0\n\t" "adc %D[r], r1\n\t" "adc %[p5], %[z]\n\t"
        "mul %C[k], %B[x]\n\t" "add %C[r], r0\n\t" "adc %D[r], r1\n\t" "adc %[p5], %[z]\n\t"
        "mul %D[k], %B[x]\n\t" "add %D[r], r0\n\t" "adc %[p5], r1\n\t"
        "clr r1\n\t"
        "sbrs %B[x], 7\n\t" "rjmp 1f\n\t"  // x < 0: minus 2^16 k (bytes 2..5)
        "sub %B[r], %A[k]\n\t" "sbc %C[r], %B[k]\n\t" "sbc %D[r], %C[k]\n\t" "sbc %[p5], %D[k]\n\t"
        "1:\n\t"
        "mov %[z], %D[r]\n\t" "lsl %[z]\n\t" "sbc %[z], %[z]\n\t"  // byte 4's sign extension
        "cp %[z], %[p5]\n\t" "breq 2f\n\t"
        // saturate toward byte 5's sign: MAX = 7F FF FF FF, MIN = 80 00 00 00
        "lsl %[p5]\n\t" "sbc %A[r], %A[r]\n\t" "com %A[r]\n\t" "mov %B[r], %A[r]\n\t"
        "mov %C[r], %A[r]\n\t" "mov %D[r], %A[r]\n\t" "ldi %[p0], 0x80\n\t" "eor %D[r], %[p0]\n\t"
        "2:"
        : [r] "=&r"(r), [p0] "=&d"(p0), [p5] "=&r"(p5), [z] "=&r"(z)
        : [k] "r"(k), [x] "r"(x)
        : "r0");
    return r;
#else
    uint16_t lo;
    int32_t h = (int32_t)umul32x16_c(k, (uint16_t)x, 0x80u, &lo);  // bits 16..47 of k x + 2^7
    if (x < 0) h -= (int32_t)k;
    if (h >= 0x800000L) return INT32_MAX;   // result >= 2^31
    if (h < -0x800000L) return INT32_MIN;
    return (int32_t)(((uint32_t)h << 8) | (uint8_t)(lo >> 8));
#endif
}

// round(a * w / 2^16) for a weight w in [0, 1), ties toward +infinity: floor((a w + 2^15) / 2^16).
// Exact, never overflows (|result| <= |a|). The inner-loop product of the fuzzy inference and the
// critic update, the Kalman gains: 8 hardware MULs on the AVR.
static FX_INLINE int32_t mulw(int32_t a, uint16_t w) {
    // the unsigned product of a's bit pattern, minus 2^32 w when a < 0 (2^16 w in the >> 16 result):
    // floor((a w + 2^15) / 2^16) for either sign without branches around the product
    uint32_t r = umul32x16_hi((uint32_t)a, w, 0x8000u);
    if (a < 0) r -= (uint32_t)w << 16;
    return (int32_t)r;
}

// round(a * w / 2^24) for a 16-bit w, ties toward +infinity: the 32x16 product for Q24 constants (dt).
// As mulw: the product of a's bit pattern, minus 2^16 w (in the >> 16 word) when a < 0; then
// (x + 2^23) >> 24 = ((x >> 16) + 128) >> 8, the low 16 bits cannot carry into bit 23.
static FX_INLINE int32_t mulw24(int32_t a, uint16_t w) {
    uint32_t r = umul32x16_hi((uint32_t)a, w, 0);
    if (a < 0) r -= (uint32_t)w << 16;
    return (int32_t)(r + 128u) >> 8;  // a shift by 8 is a byte move
}

// round(num * 2^16 / den) for 0 <= num < den <= 2^31 - 1, saturated to 65535: a 16-bit restoring
// division (about 300 cycles on the AVR, where the 32/32 libgcc division costs 600).
static inline uint16_t udiv_q16(uint32_t num, uint32_t den) {
    uint16_t q;
#ifdef __AVR__
    uint8_t n = 16;
    // q collects the inverted quotient bits: the carry of the comparison is 1 when no subtraction
    __asm__(
        "1:\n\t"
        "lsl %A[num]\n\t" "rol %B[num]\n\t" "rol %C[num]\n\t" "rol %D[num]\n\t"
        "cp %A[num], %A[den]\n\t" "cpc %B[num], %B[den]\n\t" "cpc %C[num], %C[den]\n\t" "cpc %D[num], %D[den]\n\t"
        "brcs 2f\n\t"
        "sub %A[num], %A[den]\n\t" "sbc %B[num], %B[den]\n\t" "sbc %C[num], %C[den]\n\t" "sbc %D[num], %D[den]\n\t"
        "2:\n\t"
        "rol %A[q]\n\t" "rol %B[q]\n\t"
        "dec %[n]\n\t" "brne 1b\n\t"
        "com %A[q]\n\t" "com %B[q]"
        : [num] "+r"(num), [q] "=&r"(q), [n] "+d"(n)
        : [den] "r"(den));
#else
    uint32_t qq = 0;
    for (uint8_t i = 0; i < 16; ++i) {
        num <<= 1;
        qq <<= 1;
        if (num >= den) { num -= den; qq |= 1; }
    }
    q = (uint16_t)qq;
#endif
    if ((num << 1) >= den && q != 0xFFFFu) ++q;  // round to nearest (num < den < 2^31: no bit lost)
    return q;
}

// udiv_q16 of two numerators by one denominator in one loop (the Kalman gains P00/S and |P01|/S):
// the shared loop control and operand loads save about 130 cycles on the AVR.
static inline void udiv2_q16(uint32_t n0, uint32_t n1, uint32_t den, uint16_t* q0, uint16_t* q1) {
#ifdef __AVR__
    uint16_t a, b;
    uint8_t n = 16;
    __asm__(
        "1:\n\t"
        "lsl %A[n0]\n\t" "rol %B[n0]\n\t" "rol %C[n0]\n\t" "rol %D[n0]\n\t"
        "cp %A[n0], %A[den]\n\t" "cpc %B[n0], %B[den]\n\t" "cpc %C[n0], %C[den]\n\t" "cpc %D[n0], %D[den]\n\t"
        "brcs 2f\n\t"
        "sub %A[n0], %A[den]\n\t" "sbc %B[n0], %B[den]\n\t" "sbc %C[n0], %C[den]\n\t" "sbc %D[n0], %D[den]\n\t"
        "2:\n\t"
        "rol %A[a]\n\t" "rol %B[a]\n\t"
        "lsl %A[n1]\n\t" "rol %B[n1]\n\t" "rol %C[n1]\n\t" "rol %D[n1]\n\t"
        "cp %A[n1], %A[den]\n\t" "cpc %B[n1], %B[den]\n\t" "cpc %C[n1], %C[den]\n\t" "cpc %D[n1], %D[den]\n\t"
        "brcs 3f\n\t"
        "sub %A[n1], %A[den]\n\t" "sbc %B[n1], %B[den]\n\t" "sbc %C[n1], %C[den]\n\t" "sbc %D[n1], %D[den]\n\t"
        "3:\n\t"
        "rol %A[b]\n\t" "rol %B[b]\n\t"
        "dec %[n]\n\t" "brne 1b\n\t"
        "com %A[a]\n\t" "com %B[a]\n\t" "com %A[b]\n\t" "com %B[b]"
        : [n0] "+r"(n0), [n1] "+r"(n1), [a] "=&r"(a), [b] "=&r"(b), [n] "+d"(n)
        : [den] "r"(den));
    if ((n0 << 1) >= den && a != 0xFFFFu) ++a;
    if ((n1 << 1) >= den && b != 0xFFFFu) ++b;
    *q0 = a;
    *q1 = b;
#else
    *q0 = udiv_q16(n0, den);
    *q1 = udiv_q16(n1, den);
#endif
}

// The exact signed product of two 16-bit values (4 hardware MULs on the AVR: the high bytes signed,
// the cross products signed by unsigned, each sign-extended through its MUL's carry, which is the
// product's bit 15; avr-gcc otherwise often widens to its 32x32 libgcc multiply).
static FX_INLINE int32_t smul16x16(int16_t a, int16_t b) {
#ifdef __AVR__
    int32_t r;
    uint8_t z;
    __asm__(
        "clr %[z]\n\t"
        "muls %B[a], %B[b]\n\t" "movw %C[r], r0\n\t"
        "mul %A[a], %A[b]\n\t" "movw %A[r], r0\n\t"
        "mulsu %B[a], %A[b]\n\t" "sbc %D[r], %[z]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mulsu %B[b], %A[a]\n\t" "sbc %D[r], %[z]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "clr r1"
        : [r] "=&r"(r), [z] "=&r"(z)
        : [a] "a"(a), [b] "a"(b)
        : "r0");
    return r;
#else
    return (int32_t)a * b;
#endif
}

// round(w1 * w2 / 2^16) for two weights.
static inline uint16_t mulww(uint16_t a, uint16_t b) {
#ifdef __AVR__
    // 4 MULs into a 32-bit sum that starts at the rounding constant 2^15; the high half is the result
    uint16_t lo = 0x8000u, hi, z;
    __asm__(
        "clr %A[z]\n\t" "clr %B[z]\n\t" "clr %A[hi]\n\t" "clr %B[hi]\n\t"
        "mul %A[a], %A[b]\n\t" "add %A[lo], r0\n\t" "adc %B[lo], r1\n\t" "adc %A[hi], %A[z]\n\t"
        "mul %A[a], %B[b]\n\t" "add %B[lo], r0\n\t" "adc %A[hi], r1\n\t" "adc %B[hi], %A[z]\n\t"
        "mul %B[a], %A[b]\n\t" "add %B[lo], r0\n\t" "adc %A[hi], r1\n\t" "adc %B[hi], %A[z]\n\t"
        "mul %B[a], %B[b]\n\t" "add %A[hi], r0\n\t" "adc %B[hi], r1\n\t"
        "clr r1"
        : [hi] "=&r"(hi), [lo] "+&r"(lo), [z] "=&r"(z)
        : [a] "r"(a), [b] "r"(b)
        : "r0");
    return hi;
#else
    return (uint16_t)(((uint32_t)a * (uint32_t)b + 0x8000UL) >> 16);
#endif
}

// x >> N (arithmetic) for a compile-time N, as whole-byte moves then at most 7 single-bit steps:
// avr-gcc -Os would run N single-bit iterations of a 32-bit shift (the empty asm keeps the two
// parts from being folded back into one shift).
template <uint8_t N>
static FX_INLINE int32_t asr_c(int32_t x) {
    if (N >= 8) {
        x >>= (N & ~7);
        __asm__("" : "+r"(x));
    }
    return x >> (N & 7);
}

// round(a / 2^n), ties toward +infinity, in 32-bit arithmetic (n >= 1):
// floor((a + 2^(n-1)) / 2^n) = floor((floor(a / 2^(n-1)) + 1) / 2), which cannot overflow.
static FX_INLINE int32_t rshift_round(int32_t a, uint8_t n) {
    return ((a >> (n - 1)) + 1) >> 1;
}

// The same for a compile-time n (no shift loop on the AVR).
template <uint8_t N>
static FX_INLINE int32_t rshift_round_c(int32_t a) {
    return (asr_c<N - 1>(a) + 1) >> 1;
}

// a << n saturated (0 <= n <= 30).
static FX_INLINE int32_t lshift_sat(int32_t a, uint8_t n) {
    int32_t lim = INT32_MAX >> n;
    if (a > lim) return INT32_MAX;
    if (a < -lim - 1) return INT32_MIN;
    return (int32_t)((uint32_t)a << n);
}

// round(num * 2^frac / den) for 0 <= num, 0 < den <= 2^31 - 1, result saturated to INT32_MAX.
// Restoring long division, one bit per iteration: cheaper on the AVR than a 64-bit division.
static inline int32_t udiv_frac(uint32_t num, uint32_t den, uint8_t frac) {
    uint32_t q = 0;
    // integer part by repeated subtraction: callers use ratios below a few units
    while (num >= den) {
        num -= den;
        if (++q > 0xFFFFu) return INT32_MAX;
    }
    for (uint8_t i = 0; i < frac; ++i) {
        num <<= 1;  // num < den <= 2^31 - 1, so no bit is lost
        q <<= 1;
        if (q & 0x80000000UL) return INT32_MAX;
        if (num >= den) {
            num -= den;
            q |= 1;
        }
    }
    if ((num << 1) >= den) ++q;  // round to nearest
    if (q > (uint32_t)INT32_MAX) return INT32_MAX;
    return (int32_t)q;
}

// Signed version: sign(num) * round(|num| * 2^frac / den), den > 0.
static inline int32_t div_frac(int32_t num, int32_t den, uint8_t frac) {
    if (num >= 0) return udiv_frac((uint32_t)num, (uint32_t)den, frac);
    uint32_t m = (uint32_t)0 - (uint32_t)num;
    return -udiv_frac(m, (uint32_t)den, frac);
}

// Linear interpolation in a Q16 table at a Q16.16 argument x >= 0 (index = x >> SHIFT, SHIFT <= 15).
// Beyond the last entry reads the last entry. Same arithmetic as gen_tables.py's interp(): a 16x16
// product of the step and the fraction, rounded, ties up.
template <uint8_t SHIFT, uint16_t N>
static FX_INLINE uint16_t lut(const uint16_t* tab, int32_t x) {
    static_assert(SHIFT >= 8 && SHIFT <= 15 && ((uint32_t)(N - 1) << SHIFT) <= (1UL << 24), "lut's 16-bit parts");
    if ((uint32_t)x >= ((uint32_t)(N - 1) << SHIFT)) return FX_READ_U16(&tab[N - 1]);
    // 0 <= x < 2^24 here: the index from bytes 1, 2 and the step's bits SHIFT..SHIFT+15 from bytes 1..3
    // of p, in 16-bit parts (the same bits as x >> SHIFT and p >> SHIFT; on the AVR no 32-bit shift loops)
    uint16_t idx = (uint16_t)((uint32_t)x >> 8) >> (SHIFT - 8);  // < N - 1
    uint16_t frac = (uint16_t)x & (uint16_t)((1u << SHIFT) - 1);
    uint16_t v0 = FX_READ_U16(&tab[idx]);
    int16_t d = (int16_t)(FX_READ_U16(&tab[idx + 1]) - v0);  // |step| < 2^15 in every table
    uint32_t p = (uint32_t)((int32_t)d * (int32_t)frac + (int32_t)(1L << (SHIFT - 1)));
    uint16_t step = (uint16_t)(((uint16_t)(p >> 8) >> (SHIFT - 8)) | ((uint16_t)(uint8_t)(p >> 24) << (24 - SHIFT)));
    return (uint16_t)(v0 + step);
}

// Conversion used by setters only (parameters arrive as floating point): round to nearest,
// saturate. Returns false for a non-finite value. (On the AVR f32_to_q, below, inline: a call of it.)
#ifndef __AVR__
bool from_real(double v, uint8_t q, int32_t* out);
#endif

// The setters' argument check: false and *err = FX_ERR_NONFINITE for NaN or beyond +-1e30, FX_ERR_RANGE
// outside [lo, hi].
bool finite_in(double v, double lo, double hi, int8_t* err);

// ---- float32 in integers. The parameters travel, are stored and reach the setters as float32 (the AVR's
// double); on the AVR every conversion and comparison of them is integer arithmetic on the float32's
// bits, exact (round half up of the true value, as the host's double arithmetic rounds these values), so
// the firmware links no soft-float library (about 1.3 KB of flash). The host's setters keep their
// doubles (the double reference's arguments are not float32); the firmware's own conversions
// (settings, reference, telemetry's consequents) use these on every target.
int32_t f32_order(float v);              // monotonic in v for every non-NaN value, +0 and -0 equal
bool f32_lt(float a, float b);           // a < b (no NaN)
bool f32_le(float a, float b);
bool f32_is_nan(float v);
// round(v k / 2^s) (ties toward +infinity), saturated to int32; false (nothing stored) for NaN and the
// infinities. A float32 is an exact 24-bit integer times a power of two: this is mul()'s product.
bool f32_mul(float v, int32_t k, int16_t s, int32_t* out);
// round(v 2^q), false for NaN, the infinities and |v| > 1e30: from_real's contract, exactly
bool f32_to_q(float v, uint8_t q, int32_t* out);
#ifdef __AVR__
static FX_INLINE bool from_real(double v, uint8_t q, int32_t* out) { return f32_to_q((float)v, q, out); }
#endif
// round(n / 2^nq / v 2^q) for v > 0 (false otherwise), 0 < n < 2^30: a constant over a parameter
// (1 / sigma, 2 pi / counts), saturated to INT32_MAX
bool f32_recip_q(float v, uint32_t n, uint8_t nq, uint8_t q, int32_t* out);
// round(v 2^q / den) for v >= 0 (0 for a negative or non-finite v), saturated to INT32_MAX (TRACK's
// phase step per tick)
uint32_t f32_per(float v, uint8_t q, uint16_t den);
float q_to_f32(int32_t a, uint8_t q);    // (float)a 2^-q: rounded to nearest even, as the conversion
int32_t f32_int(float v);                // an integral float32's value (an integer parameter), saturated

// A setter's double argument against a constant (lo, hi: double literals): the double comparison on the
// host, float32 order on the AVR (where both are float32): no soft-float call.
// And a setter's product or quotient with a constant: scale (num) as a double on the host, k (n) its
// value in Q kq (nq) on the AVR (the pair checked against each other by tests/firmware/test_core_f32.py).
#ifdef __AVR__
static FX_INLINE bool real_lt(double a, double b) { return f32_lt((float)a, (float)b); }
static FX_INLINE bool real_le(double a, double b) { return f32_le((float)a, (float)b); }
static FX_INLINE bool real_is_nan(double v) { return f32_is_nan((float)v); }
static FX_INLINE bool real_scaled(double v, double, int32_t k, uint8_t kq, uint8_t q, int32_t* out) {
    return f32_mul((float)v, k, (int16_t)(kq - q), out);  // round(v * scale * 2^q)
}
static FX_INLINE bool real_recip(double v, double, uint32_t n, uint8_t nq, uint8_t q, int32_t* out) {
    return f32_recip_q((float)v, n, nq, q, out);   // round(num / v * 2^q), v > 0
}
#else
static FX_INLINE bool real_lt(double a, double b) { return a < b; }
static FX_INLINE bool real_le(double a, double b) { return a <= b; }
static FX_INLINE bool real_is_nan(double v) { return !(v == v); }
static FX_INLINE bool real_scaled(double v, double scale, int32_t, uint8_t, uint8_t q, int32_t* out) {
    return from_real(v * scale, q, out);
}
static FX_INLINE bool real_recip(double v, double num, uint32_t, uint8_t, uint8_t q, int32_t* out) {
    return from_real(num / v, q, out);
}
#endif

// sigmoid(z) and exp(-t^2/2) for Q16.16 arguments; Q16 results (1.0 saturates to 65535).
uint16_t sigmoid(int32_t z);
uint16_t gauss(int32_t t);

// atan2(y, x) in degrees (FXQ_DEG) for integer inputs (accelerometer counts); 0 for (0, 0).
int32_t atan2_deg(int32_t y, int32_t x);

}  // namespace fx

#endif
