#include "kalman_q.h"

// Defaults of the paper (eq 28-29): q_angle 0.001, q_bias 0.003, r 0.03, in FXQ_P (Q30).
// round(0.001 * 2^30) = 1073742, round(0.003 * 2^30) = 3221225, round(0.03 * 2^30) = 32212255.
KalmanQ::KalmanQ() : q_angle(1073742L), q_bias(3221225L), r(32212255L), dt_cached(-1), qb_dt(0), dt24(0), k1_mag(0), k1_neg(false), fast(false), p_steady(false) {
    reset();
}

void KalmanQ::reset() {
    angle = bias = rate = 0;
    P[0][0] = P[0][1] = P[1][0] = P[1][1] = 0;
    K0 = 0;
    K1 = 0;
    k1_mag = 0;
    k1_neg = false;
    fast = false;
    p_steady = false;
}

void KalmanQ::set_angle(int32_t a) { angle = a; }

int8_t KalmanQ::set_params(double qa, double qb, double rm) {
    int32_t a, b, c;
    if (!fx::from_real(qa, FXQ_P, &a) || !fx::from_real(qb, FXQ_P, &b) || !fx::from_real(rm, FXQ_P, &c))
        return FX_ERR_NONFINITE;
    // (0, 1]: the covariance stays inside Q30's +-2 for loop periods up to 65 ms; a zero
    // variance would make S = P00 + r vanish
    if (!(qa > 0.0 && qa <= 1.0 && qb > 0.0 && qb <= 1.0 && rm > 1e-6 && rm <= 1.0)) return FX_ERR_RANGE;
    q_angle = a; q_bias = b; r = c;
    dt_cached = -1;
    return FX_OK;
}

// x * dt: a 32x16 product by dt in Q24 when dt < 3.9 ms (the loop periods in use), else 32x32 in Q31
static __attribute__((noinline)) int32_t times_dt(int32_t x, int32_t dt, uint16_t dt24) {
    return dt24 ? fx::mulw24(x, dt24) : fx::mul(dt, x, FXQ_DT);
}

// x * K1 (K1 in Q16, any sign and size): the cold path for |K1| >= 1 or the Q31 dt
static __attribute__((noinline)) int32_t times_k1(int32_t x, int32_t k1) {
    uint32_t m = k1 >= 0 ? (uint32_t)k1 : (uint32_t)0 - (uint32_t)k1;
    if (m > 0xFFFFUL) return fx::mul(x, k1, 16);  // |K1| >= 1: only with extreme parameters
    int32_t p = fx::mulw(x, (uint16_t)m);
    return k1 >= 0 ? p : fx::neg(p);
}

// The products of the fast path out of line once each (flash: ~100 B per inline copy)
static __attribute__((noinline)) int32_t mulw_k(int32_t x, uint16_t w) { return fx::mulw(x, w); }
static __attribute__((noinline)) int32_t mulw24_k(int32_t x, uint16_t w) { return fx::mulw24(x, w); }

// -mulw(x, w) if neg, else mulw(x, w): x * K1 for |K1| < 1 as a product by |K1| (times_k1's rounding;
// |mulw| < 2^31, so the negation is exact)
static __attribute__((noinline)) int32_t mulw_signed(int32_t x, uint16_t w, bool neg) {
    int32_t p = fx::mulw(x, w);
    return neg ? -p : p;
}

// The covariance and the gains (predict + update of P): they depend on P, dt and the parameters only,
// never on the measurements. Sets p_steady when P comes out unchanged.
__attribute__((noinline)) void KalmanQ::update_covariance(int32_t dt, uint16_t d24) {
    using namespace fx;
    // predict (P01 and P10 are equal: same start, same updates, kept as one value)
    int32_t P00 = P[0][0], P01 = P[0][1], P11 = P[1][1];
    int32_t dtP11 = d24 ? mulw24_k(P11, d24) : times_dt(P11, dt, 0);
    int32_t t = add(sub(sub(dtP11, P01), P01), q_angle);
    P00 = add(P00, d24 ? mulw24_k(t, d24) : times_dt(t, dt, 0));
    P01 = sub(P01, dtP11);
    P11 = add(P11, qb_dt);
    // update: S = P00 + R >= R > 0; gains in Q16 (K0 in [0, 1)), two 16-bit divisions
    int32_t S = add(P00, r);
    uint32_t m00 = P00 > 0 ? (uint32_t)P00 : 0;
    bool neg = P01 < 0;
    uint32_t m01 = neg ? (uint32_t)0 - (uint32_t)P01 : (uint32_t)P01;
    uint16_t k0, q1 = 0;
    int32_t k1;
    bool small = m01 < (uint32_t)S;
    if (small) {
        udiv2_q16(m00, m01, (uint32_t)S, &k0, &q1);
        k1 = neg ? -(int32_t)q1 : (int32_t)q1;
    } else {
        k0 = udiv_q16(m00, (uint32_t)S);
        k1 = div_frac(P01, S, 16);  // |K1| >= 1: only with extreme parameters
    }
    // each new P against the old one still in memory: one flag live across the products, no copies
    int32_t n = sub(P00, mulw_k(P00, k0));
    bool same = n == P[0][0];
    P[0][0] = n;
    n = sub(P01, mulw_k(P01, k0));  // = P01 - K1 P00 in exact arithmetic
    same = same && n == P[0][1];
    P[0][1] = P[1][0] = n;
    n = sub(P11, small ? mulw_signed(P01, q1, neg) : times_k1(P01, k1));
    same = same && n == P[1][1];
    P[1][1] = n;
    K0 = k0;
    K1 = k1;
    k1_mag = q1;
    k1_neg = neg;
    fast = small && d24 != 0;
    p_steady = same;
}

// The state update of the fast path (dt24 != 0, |K1| < 1), the same bits as the portable form below:
//   rate = new_rate - bias; ang = angle + mulw24(rate, dt24); y = new_angle - ang;
//   angle = ang + mulw(y, K0); bias = bias -+ mulw(y, |K1|)   (each add/sub saturated)
// On the AVR one asm block keeps the values in registers and shares one 32x16 product subroutine
// between the three products (gcc -Os spills them around three calls: ~470 cycles).
FX_INLINE int32_t KalmanQ::update_state_fast(int32_t new_angle, int32_t new_rate) {
#ifdef __AVR__
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Winvalid-offsetof"  // plain data members, no virtuals: offsets are fixed
    int32_t x, p;
    uint16_t w;
    uint8_t lo, z;  // lo: bits 8..15 of the product (byte 0 is not needed)
// saturate r after an add/sub that set V: as fx::add/sub (FX_ASM_SAT_TAIL), label L
#define KQ_SAT(r, L) \
    "brvc " L "f\n\t" "bst %D[" r "], 7\n\t" "clr %A[" r "]\n\t" "dec %A[" r "]\n\t" "mov %B[" r "], %A[" r "]\n\t" \
    "mov %C[" r "], %A[" r "]\n\t" "mov %D[" r "], %A[" r "]\n\t" "lsr %D[" r "]\n\t" "brts " L "f\n\t" \
    "com %A[" r "]\n\t" "com %B[" r "]\n\t" "com %C[" r "]\n\t" "com %D[" r "]\n\t" L ":\n\t"
#define KQ_LD32(r, off) "ldd %A[" r "], %a[t]+%[" off "]\n\t" "ldd %B[" r "], %a[t]+%[" off "]+1\n\t" \
    "ldd %C[" r "], %a[t]+%[" off "]+2\n\t" "ldd %D[" r "], %a[t]+%[" off "]+3\n\t"
#define KQ_ST32(r, off) "std %a[t]+%[" off "], %A[" r "]\n\t" "std %a[t]+%[" off "]+1, %B[" r "]\n\t" \
    "std %a[t]+%[" off "]+2, %C[" r "]\n\t" "std %a[t]+%[" off "]+3, %D[" r "]\n\t"
#define KQ_LD16(r, off) "ldd %A[" r "], %a[t]+%[" off "]\n\t" "ldd %B[" r "], %a[t]+%[" off "]+1\n\t"
#define KQ_OP32(op, opc, r, s) op " %A[" r "], %A[" s "]\n\t" opc " %B[" r "], %B[" s "]\n\t" \
    opc " %C[" r "], %C[" s "]\n\t" opc " %D[" r "], %D[" s "]\n\t"
// p = the mulw rounding of the product: + bit 15 of the low word (floor((x w + 2^15) / 2^16))
#define KQ_ROUND16 "lsl %[lo]\n\t" "adc %A[p], %[z]\n\t" "adc %B[p], %[z]\n\t" "adc %C[p], %[z]\n\t" "adc %D[p], %[z]\n\t"
    __asm__ volatile(
        "rjmp 9f\n\t"
        // subroutine: (p, lo) = x * w, signed x, unsigned w (48 bits; p = floor(x w / 2^16)), as
        // fx::umul32x16_c column by column, then minus 2^16 w in p when x < 0 (mulw, mulw24)
        "8:\n\t"
        "clr %A[p]\n\t" "clr %B[p]\n\t" "clr %C[p]\n\t" "clr %D[p]\n\t"
        "mul %A[x], %A[w]\n\t" "mov %[lo], r1\n\t"
        "mul %B[x], %A[w]\n\t" "add %[lo], r0\n\t" "adc %A[p], r1\n\t" "adc %B[p], %[z]\n\t"
        "mul %A[x], %B[w]\n\t" "add %[lo], r0\n\t" "adc %A[p], r1\n\t" "adc %B[p], %[z]\n\t"
        "mul %C[x], %A[w]\n\t" "add %A[p], r0\n\t" "adc %B[p], r1\n\t" "adc %C[p], %[z]\n\t"
        "mul %B[x], %B[w]\n\t" "add %A[p], r0\n\t" "adc %B[p], r1\n\t" "adc %C[p], %[z]\n\t"
        "mul %D[x], %A[w]\n\t" "add %B[p], r0\n\t" "adc %C[p], r1\n\t" "adc %D[p], %[z]\n\t"
        "mul %C[x], %B[w]\n\t" "add %B[p], r0\n\t" "adc %C[p], r1\n\t" "adc %D[p], %[z]\n\t"
        "mul %D[x], %B[w]\n\t" "add %C[p], r0\n\t" "adc %D[p], r1\n\t"
        "clr r1\n\t"
        "sbrs %D[x], 7\n\t" "ret\n\t"
        "sub %C[p], %A[w]\n\t" "sbc %D[p], %B[w]\n\t"
        "ret\n\t"
        "9:\n\t"
        "clr %[z]\n\t"
        // rate = new_rate - bias
        KQ_LD32("x", "ob")
        KQ_OP32("sub", "sbc", "g", "x") KQ_SAT("g", "10")
        KQ_ST32("g", "orate")
        // x = mulw24(rate, dt24) = (p + 2^7) >> 8: bytes 1..3 of p, the sign byte, plus bit 7 of byte 0
        "movw %A[x], %A[g]\n\t" "movw %C[x], %C[g]\n\t"
        KQ_LD16("w", "od")
        "rcall 8b\n\t"
        "mov %A[x], %B[p]\n\t" "mov %B[x], %C[p]\n\t" "mov %C[x], %D[p]\n\t" "clr %D[x]\n\t"
        "sbrc %D[p], 7\n\t" "com %D[x]\n\t"
        "lsl %A[p]\n\t" "adc %A[x], %[z]\n\t" "adc %B[x], %[z]\n\t" "adc %C[x], %[z]\n\t" "adc %D[x], %[z]\n\t"
        // g = ang = angle + x; a = y = new_angle - ang
        KQ_LD32("g", "oa")
        KQ_OP32("add", "adc", "g", "x") KQ_SAT("g", "11")
        KQ_OP32("sub", "sbc", "a", "g") KQ_SAT("a", "12")
        // angle = ang + mulw(y, K0)
        "movw %A[x], %A[a]\n\t" "movw %C[x], %C[a]\n\t"
        KQ_LD16("w", "ok")
        "rcall 8b\n\t"
        KQ_ROUND16
        KQ_OP32("add", "adc", "g", "p") KQ_SAT("g", "13")
        KQ_ST32("g", "oa")
        // bias = bias + mulw(y, |K1|), or minus it when K1 < 0 (times_k1: sub(b, p) = add(b, -p))
        KQ_LD16("w", "om")
        "rcall 8b\n\t"
        KQ_ROUND16
        KQ_LD32("a", "ob")
        "ldd %[z], %a[t]+%[on]\n\t"
        "tst %[z]\n\t"
        "brne 15f\n\t"
        KQ_OP32("add", "adc", "a", "p") KQ_SAT("a", "14")
        "rjmp 16f\n\t"
        "15:\n\t"
        KQ_OP32("sub", "sbc", "a", "p") KQ_SAT("a", "17")
        "16:\n\t"
        KQ_ST32("a", "ob")
        : [a] "+r"(new_angle), [g] "+r"(new_rate), [x] "=&r"(x), [p] "=&r"(p), [lo] "=&r"(lo), [w] "=&r"(w),
          [z] "=&r"(z)
        : [t] "b"(this), [oa] "n"(__builtin_offsetof(KalmanQ, angle)), [ob] "n"(__builtin_offsetof(KalmanQ, bias)),
          [orate] "n"(__builtin_offsetof(KalmanQ, rate)), [od] "n"(__builtin_offsetof(KalmanQ, dt24)),
          [ok] "n"(__builtin_offsetof(KalmanQ, K0)), [om] "n"(__builtin_offsetof(KalmanQ, k1_mag)),
          [on] "n"(__builtin_offsetof(KalmanQ, k1_neg))
        : "r0", "memory");
#undef KQ_SAT
#undef KQ_LD32
#undef KQ_ST32
#undef KQ_LD16
#undef KQ_OP32
#undef KQ_ROUND16
#pragma GCC diagnostic pop
    return new_rate;  // g: the new angle
#else
    using namespace fx;
    int32_t rt = sub(new_rate, bias);
    rate = rt;
    int32_t ang = add(angle, mulw24(rt, dt24));
    int32_t y = sub(new_angle, ang);
    angle = add(ang, mulw(y, K0));
    int32_t p = mulw(y, k1_mag);
    bias = k1_neg ? sub(bias, p) : add(bias, p);
    return angle;
#endif
}

// A new dt (the loop period is constant in practice: once per change), then the covariance and the gains
// unless P is at its fixed point
__attribute__((noinline)) void KalmanQ::prepare(int32_t dt) {
    if (dt != dt_cached) {
        qb_dt = fx::mul(q_bias, dt, FXQ_DT);
        dt24 = (dt >= 0 && dt < (1L << 23) - 64) ? (uint16_t)((dt + 64) >> 7) : 0;  // dt Q24, or 0: use Q31
        dt_cached = dt;
        p_steady = false;
    }
    if (!p_steady) update_covariance(dt, dt24);
}

// The state update for dt >= 2^-8 s or |K1| >= 1 (cold)
__attribute__((noinline)) int32_t KalmanQ::update_state_slow(int32_t new_angle, int32_t new_rate) {
    using namespace fx;
    int32_t rt = sub(new_rate, bias);
    rate = rt;
    int32_t ang = add(angle, times_dt(rt, dt_cached, dt24));
    int32_t y = sub(new_angle, ang);
    angle = add(ang, mulw_k(y, K0));
    bias = add(bias, times_k1(y, K1));
    return angle;
}

int32_t KalmanQ::update(int32_t new_angle, int32_t new_rate, int32_t dt) {
    // once P has reached its fixed point, the same P and gains as the last update (~1,300 cycles less)
    if (dt != dt_cached || !p_steady) prepare(dt);
    if (!fast) return update_state_slow(new_angle, new_rate);
    return update_state_fast(new_angle, new_rate);
}
