#include "kalman_q.h"
#include <string.h>

// angle, bias, rate and P lead the object: reset() clears them in one memset (~200 B less flash: reset
// is inlined in several places); the AVR's asm block addresses angle and rate by this layout too
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Winvalid-offsetof"  // plain data members, no virtuals: offsets are fixed
static_assert(__builtin_offsetof(KalmanQ, angle) == 0 && __builtin_offsetof(KalmanQ, rate) == 8 &&
              __builtin_offsetof(KalmanQ, bias) == 4 && __builtin_offsetof(KalmanQ, P) == 12 &&
              __builtin_offsetof(KalmanQ, q_angle) == 28, "KalmanQ layout: angle, bias, rate, P first");

void KalmanQ::reset() {
    memset(&angle, 0, __builtin_offsetof(KalmanQ, q_angle));
    K0 = 0;
    K1 = 0;
    k1_mag = 0;
    k1_neg = false;
    k1_large = false;
    p_steady = false;
}
#pragma GCC diagnostic pop

void KalmanQ::set_angle(int32_t a) { angle = a; }

int8_t KalmanQ::set_params(double qa, double qb, double rm) {
    int32_t a, b, c;
    if (!fx::from_real(qa, FXQ_P, &a) || !fx::from_real(qb, FXQ_P, &b) || !fx::from_real(rm, FXQ_P, &c))
        return FX_ERR_NONFINITE;
    // (0, 1]: the covariance stays inside Q30's +-2 for loop periods up to 65 ms; a zero
    // variance would make S = P00 + r vanish
    // rm from 1e-6 as float32 (the schema's minimum as the firmware stores it; S stays well above 0)
    if (!(fx::real_lt(0.0, qa) && fx::real_le(qa, 1.0) && fx::real_lt(0.0, qb) && fx::real_le(qb, 1.0) &&
          fx::real_le((double)1e-6f, rm) && fx::real_le(rm, 1.0)))
        return FX_ERR_RANGE;
    q_angle = a; q_bias = b; r = c;
    // the per-dt constants follow the parameters (q_bias*dt): recomputed now for a prepared loop period,
    // so that its first update stays cheap (the firmware sets the parameters after the loop rate)
    if (dt_cached != -1) set_dt(this, dt_cached);
    return FX_OK;
}

// A new loop period: the cached products of dt (the loop period is constant in practice: once per change).
// Static (a plain address): the AVR's asm block calls it.
__attribute__((noinline, used)) void KalmanQ::set_dt(KalmanQ* k, int32_t dt) {
    k->qb_dt = fx::mul(k->q_bias, dt, FXQ_DT);
    k->dt24 = (dt >= 0 && dt < (1L << 23) - 64) ? (uint16_t)((dt + 64) >> 7) : 0;  // dt Q24, or 0: use Q31
    k->dt_cached = dt;
    k->p_steady = false;
}

// x * K1 (K1 in Q16, any sign and size): out of line, called twice per update
static __attribute__((noinline)) int32_t times_k1(int32_t x, int32_t k1) {
    uint32_t m = k1 >= 0 ? (uint32_t)k1 : (uint32_t)0 - (uint32_t)k1;
    if (m > 0xFFFFUL) return fx::mul(x, k1, 16);  // |K1| >= 1: only with extreme parameters
    int32_t p = fx::mulw(x, (uint16_t)m);
    return k1 >= 0 ? p : fx::neg(p);
}

#ifdef __AVR__
// The cold cases of the AVR's update, called from its asm block: 0: x * dt with the Q31 dt (dt >=
// 2^-8 s), 1: x * K1 for |K1| >= 1, 2: K0 = udiv_q16(x, y), 3: |K1| = round(x 2^16 / y) when >= 1
// (update_covariance's div_frac on the magnitude)
static __attribute__((noinline, used)) int32_t kq_cold(int32_t x, int32_t y, uint8_t sel) {
    switch (sel) {
    case 0: return fx::mul(y, x, FXQ_DT);
    case 1: return times_k1(x, y);
    case 2: return fx::udiv_q16((uint32_t)x, (uint32_t)y);
    default: return fx::udiv_frac((uint32_t)x, (uint32_t)y, 16);
    }
}
static uint8_t kq_scratch[4];  // kq_cold's result while the asm block restores its registers
#else
// x * dt: a 32x16 product by dt in Q24 when dt < 3.9 ms (the loop periods in use), else 32x32 in Q31
static __attribute__((noinline)) int32_t times_dt(int32_t x, int32_t dt, uint16_t dt24) {
    return dt24 ? fx::mulw24(x, dt24) : fx::mul(dt, x, FXQ_DT);
}

// The covariance and the gains (predict + update of P): they depend on P, dt and the parameters only,
// never on the measurements. Sets p_steady when P comes out unchanged.
void KalmanQ::update_covariance(int32_t dt, uint16_t d24) {
    using namespace fx;
    // predict (P01 and P10 are equal: same start, same updates, kept as one value)
    int32_t P00 = P[0][0], P01 = P[0][1], P11 = P[1][1];
    int32_t dtP11 = times_dt(P11, dt, d24);
    P00 = add(P00, times_dt(add(sub(sub(dtP11, P01), P01), q_angle), dt, d24));
    P01 = sub(P01, dtP11);
    P11 = add(P11, qb_dt);
    // update: S = P00 + R >= R > 0; gains in Q16 (K0 in [0, 1)), two 16-bit divisions
    int32_t S = add(P00, r);
    uint32_t m00 = P00 > 0 ? (uint32_t)P00 : 0;
    uint32_t m01 = P01 >= 0 ? (uint32_t)P01 : (uint32_t)0 - (uint32_t)P01;
    uint16_t k0;
    int32_t k1;
    if (m01 < (uint32_t)S) {
        uint16_t q1;
        udiv2_q16(m00, m01, (uint32_t)S, &k0, &q1);
        k1 = P01 >= 0 ? (int32_t)q1 : -(int32_t)q1;
    } else {
        k0 = udiv_q16(m00, (uint32_t)S);
        k1 = div_frac(P01, S, 16);  // |K1| >= 1: only with extreme parameters
    }
    // each new P against the old one still in memory: one flag live across the products, no copies
    int32_t n = sub(P00, mulw(P00, k0));
    bool same = n == P[0][0];
    P[0][0] = n;
    n = sub(P01, mulw(P01, k0));  // = P01 - K1 P00 in exact arithmetic
    same = same && n == P[0][1];
    P[0][1] = P[1][0] = n;
    n = sub(P11, times_k1(P01, k1));
    same = same && n == P[1][1];
    P[1][1] = n;
    K0 = k0;
    K1 = k1;
    p_steady = same;
}

#endif

// One predict + update. The AVR runs it as one asm block, the same bits as the portable form in
// update_covariance and below (tests/firmware/test_core_kalman.py runs both): the values stay in
// registers (the predicted P on the stack across the gains), one 32x16 product subroutine serves
// the 8 products and one saturation subroutine the 15 additions; the gains are refined from the last
// update's (exact remainder, a few steps), the full division and the other cold cases (dt >= 2^-8 s,
// |K1| >= 1) call kq_cold. gcc -Os spilled the values around calls: 1,950 cycles in the transient
// before; 1,254 now (docs/fixed_point.md, Session 3: Kalman).
int32_t KalmanQ::update(int32_t new_angle, int32_t new_rate, int32_t dt) {
#ifdef __AVR__
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Winvalid-offsetof"  // plain data members, no virtuals: offsets are fixed
    int32_t x = dt, p;  // x: dt until the dt check (then scratch)
    uint16_t w;
    uint8_t lo, z, d;
// field access off `this` (every offset < 64: ldd/std reach it)
#define KQ_LD32(r, off) "ldd %A[" r "], %a[t]+" off "\n\t" "ldd %B[" r "], %a[t]+" off "+1\n\t" \
    "ldd %C[" r "], %a[t]+" off "+2\n\t" "ldd %D[" r "], %a[t]+" off "+3\n\t"
#define KQ_ST32(r, off) "std %a[t]+" off ", %A[" r "]\n\t" "std %a[t]+" off "+1, %B[" r "]\n\t" \
    "std %a[t]+" off "+2, %C[" r "]\n\t" "std %a[t]+" off "+3, %D[" r "]\n\t"
#define KQ_LD16(r, off) "ldd %A[" r "], %a[t]+" off "\n\t" "ldd %B[" r "], %a[t]+" off "+1\n\t"
#define KQ_ST16(r, off) "std %a[t]+" off ", %A[" r "]\n\t" "std %a[t]+" off "+1, %B[" r "]\n\t"
#define KQ_MOV32(d, s) "movw %A[" d "], %A[" s "]\n\t" "movw %C[" d "], %C[" s "]\n\t"
#define KQ_PUSH32(r) "push %A[" r "]\n\t" "push %B[" r "]\n\t" "push %C[" r "]\n\t" "push %D[" r "]\n\t"
#define KQ_POP32(r) "pop %D[" r "]\n\t" "pop %C[" r "]\n\t" "pop %B[" r "]\n\t" "pop %A[" r "]\n\t"
// g = g op s, saturated (subroutine 7 runs only on overflow)
#define KQ_OPG(op, opc, s) op " %A[g], %A[" s "]\n\t" opc " %B[g], %B[" s "]\n\t" \
    opc " %C[g], %C[" s "]\n\t" opc " %D[g], %D[" s "]\n\t" "brvc .+2\n\t" "rcall 7b\n\t"
// p = mulw's rounding of the product: + bit 15 (floor((x w + 2^15) / 2^16))
#define KQ_R16 "lsl %[lo]\n\t" "adc %A[p], %[z]\n\t" "adc %B[p], %[z]\n\t" "adc %C[p], %[z]\n\t" "adc %D[p], %[z]\n\t"
// g compared with the old value at off (d counts the values that changed), then stored there
#define KQ_CMPST(off) \
    "ldd %[lo], %a[t]+" off "\n\t" "cp %[lo], %A[g]\n\t" "ldd %[lo], %a[t]+" off "+1\n\t" "cpc %[lo], %B[g]\n\t" \
    "ldd %[lo], %a[t]+" off "+2\n\t" "cpc %[lo], %C[g]\n\t" "ldd %[lo], %a[t]+" off "+3\n\t" "cpc %[lo], %D[g]\n\t" \
    "breq .+2\n\t" "inc %[d]\n\t" KQ_ST32("g", off)
// round to nearest: ++q unless 2 rem < den or q = 0xFFFF (the increment's carry is borrowed back)
#define KQ_DIVROUND(n, q, L) "lsl %A[" n "]\n\t" "rol %B[" n "]\n\t" "rol %C[" n "]\n\t" "rol %D[" n "]\n\t" \
    "cp %A[" n "], %A[x]\n\t" "cpc %B[" n "], %B[x]\n\t" "cpc %C[" n "], %C[x]\n\t" "cpc %D[" n "], %D[x]\n\t" \
    "brcs " L "f\n\t" \
    "sec\n\t" "adc %A[" q "], %[z]\n\t" "adc %B[" q "], %[z]\n\t" "sbc %A[" q "], %[z]\n\t" "sbc %B[" q "], %[z]\n\t" \
    L ":\n\t"
    __asm__ volatile(
        "rjmp 9f\n\t"
        // subroutine 8: p = floor(x w / 2^16) and lo = bits 8..15 of x w, signed x, unsigned w: x times
        // w's low byte, then times its high byte (none when 0, x 2^8 when 1: the gains K0, |K1| stay
        // below 2^9 with the usual parameters), then minus 2^16 w when x < 0 (as mulw, mulw24). z = 0.
        "8:\n\t"
        "clr %A[p]\n\t" "clr %B[p]\n\t" "clr %C[p]\n\t" "clr %D[p]\n\t"
        "mul %A[x], %A[w]\n\t" "mov %[lo], r1\n\t"
        "mul %B[x], %A[w]\n\t" "add %[lo], r0\n\t" "adc %A[p], r1\n\t" "adc %B[p], %[z]\n\t"
        "mul %C[x], %A[w]\n\t" "add %A[p], r0\n\t" "adc %B[p], r1\n\t" "adc %C[p], %[z]\n\t"
        "mul %D[x], %A[w]\n\t" "add %B[p], r0\n\t" "adc %C[p], r1\n\t"  // x w.lo < 2^40: no carry out
        "mov r0, %B[w]\n\t" "lsr r0\n\t" "brne 81f\n\t" "brcc 82f\n\t"
        "add %[lo], %A[x]\n\t" "adc %A[p], %B[x]\n\t" "adc %B[p], %C[x]\n\t" "adc %C[p], %D[x]\n\t" "adc %D[p], %[z]\n\t"
        "82:\n\t"
        "clr r1\n\t"
        "sbrs %D[x], 7\n\t" "ret\n\t"
        "sub %C[p], %A[w]\n\t" "sbc %D[p], %B[w]\n\t"
        "ret\n\t"
        "81:\n\t"
        "mul %A[x], %B[w]\n\t" "add %[lo], r0\n\t" "adc %A[p], r1\n\t" "adc %B[p], %[z]\n\t" "adc %C[p], %[z]\n\t" "adc %D[p], %[z]\n\t"
        "mul %B[x], %B[w]\n\t" "add %A[p], r0\n\t" "adc %B[p], r1\n\t" "adc %C[p], %[z]\n\t" "adc %D[p], %[z]\n\t"
        "mul %C[x], %B[w]\n\t" "add %B[p], r0\n\t" "adc %C[p], r1\n\t" "adc %D[p], %[z]\n\t"
        "mul %D[x], %B[w]\n\t" "add %C[p], r0\n\t" "adc %D[p], r1\n\t"
        "clr r1\n\t"
        "sbrs %D[x], 7\n\t" "ret\n\t"
        "sub %C[p], %A[w]\n\t" "sbc %D[p], %B[w]\n\t"
        "ret\n\t"
        // subroutine 7: g after a signed overflow (its sign bit is wrong): INT32_MAX if that bit is
        // set, else INT32_MIN (as FX_ASM_SAT_TAIL)
        "7:\n\t"
        "bst %D[g], 7\n\t" "clr %A[g]\n\t" "dec %A[g]\n\t" "mov %B[g], %A[g]\n\t" "mov %C[g], %A[g]\n\t"
        "mov %D[g], %A[g]\n\t" "lsr %D[g]\n\t" "brts 1f\n\t"
        "com %A[g]\n\t" "com %B[g]\n\t" "com %C[g]\n\t" "com %D[g]\n\t"
        "1:\n\t" "ret\n\t"
        // subroutine 6: p = kq_cold(x, p, lo) through the C calling convention; every other register kept
        "6:\n\t"
        "push r16\n\t" "push r18\n\t" "push r19\n\t" "push r20\n\t" "push r21\n\t" "push r22\n\t" "push r23\n\t"
        "push r24\n\t" "push r25\n\t" "push r26\n\t" "push r27\n\t" "push r30\n\t" "push r31\n\t"
        "mov r0, %[lo]\n\t"
        KQ_PUSH32("x") KQ_PUSH32("p")
        "pop r21\n\t" "pop r20\n\t" "pop r19\n\t" "pop r18\n\t" "pop r25\n\t" "pop r24\n\t" "pop r23\n\t" "pop r22\n\t"
        "mov r16, r0\n\t"
        "call %x[cold]\n\t"
        "sts %[scr], r22\n\t" "sts %[scr]+1, r23\n\t" "sts %[scr]+2, r24\n\t" "sts %[scr]+3, r25\n\t"
        "pop r31\n\t" "pop r30\n\t" "pop r27\n\t" "pop r26\n\t" "pop r25\n\t" "pop r24\n\t" "pop r23\n\t"
        "pop r22\n\t" "pop r21\n\t" "pop r20\n\t" "pop r19\n\t" "pop r18\n\t" "pop r16\n\t"
        "lds %A[p], %[scr]\n\t" "lds %B[p], %[scr]+1\n\t" "lds %C[p], %[scr]+2\n\t" "lds %D[p], %[scr]+3\n\t"
        "ret\n\t"
        // subroutine 5: x = times_dt(x): mulw24(x, dt24), or the Q31 product when dt24 = 0
        "5:\n\t"
        KQ_LD16("w", "%[od]")
        "55:\n\t"  // (entry with w = dt24 still loaded)
        "cp %A[w], %[z]\n\t" "cpc %B[w], %[z]\n\t" "breq 1f\n\t"
        "rcall 8b\n\t"
        // (p + 2^7) >> 8: bytes 1..3 of p, its sign byte, plus bit 7 of byte 0
        "mov %A[x], %B[p]\n\t" "mov %B[x], %C[p]\n\t" "mov %C[x], %D[p]\n\t" "clr %D[x]\n\t"
        "sbrc %D[p], 7\n\t" "com %D[x]\n\t"
        "lsl %A[p]\n\t" "adc %A[x], %[z]\n\t" "adc %B[x], %[z]\n\t" "adc %C[x], %[z]\n\t" "adc %D[x], %[z]\n\t"
        "ret\n\t"
        "1:\n\t"
        KQ_LD32("p", "%[odt]")
        "ldi %[lo], 0\n\t" "rcall 6b\n\t"
        KQ_MOV32("x", "p")
        "ret\n\t"
        // subroutine 4: p = times_k1(x, K1) with T clear, or p = -times_k1(x, K1) = mulw(x, |K1|) with T set
        // when K1 < 0 (the caller adds or subtracts it: no negation); kq_cold when |K1| >= 1
        "4:\n\t"
        "ldd %[lo], %a[t]+%[olg]\n\t" "tst %[lo]\n\t" "brne 1f\n\t"
        KQ_LD16("w", "%[om]")
        "rcall 8b\n\t"
        KQ_R16
        "ldd %[lo], %a[t]+%[on]\n\t" "bst %[lo], 0\n\t"
        "ret\n\t"
        "1:\n\t"
        KQ_LD32("p", "%[ok1]")
        "ldi %[lo], 1\n\t" "rcall 6b\n\t"
        "clt\n\t" "ret\n\t"
        "26:\n\t"  // (subroutine 20's product for w >= 512: the high-byte MULs as in subroutine 8)
        "mul %A[x], %B[w]\n\t" "add %[lo], r0\n\t" "adc %A[p], r1\n\t" "adc %B[p], %[z]\n\t" "adc %C[p], %[z]\n\t" "adc %D[p], %[z]\n\t"
        "mul %B[x], %B[w]\n\t" "add %A[p], r0\n\t" "adc %B[p], r1\n\t" "adc %C[p], %[z]\n\t" "adc %D[p], %[z]\n\t"
        "mul %C[x], %B[w]\n\t" "add %B[p], r0\n\t" "adc %C[p], r1\n\t" "adc %D[p], %[z]\n\t"
        "mul %D[x], %B[w]\n\t" "add %C[p], r0\n\t" "adc %D[p], r1\n\t"
        "rjmp 27f\n\t"
        // subroutine 20: w = udiv_q16(g, x) (rounded as the division below) from a guess in w (the
        // last update's quotient: S and the numerators move slowly): the remainder R = g 2^16 - w x in
        // 48 bits (subroutine 8's product inline, x > 0, byte 0 kept in d), then w moved by one while
        // R < 0 or R >= x, at most 4 steps. Exact for 0 < x < 2^31, g < x. T set (w, g, p, lo, d
        // undefined) when R does not fit in 32 bits, more steps are needed or w would pass 0xFFFF: the
        // caller divides in full.
        "20:\n\t"
        "clr %A[p]\n\t" "clr %B[p]\n\t" "clr %C[p]\n\t" "clr %D[p]\n\t"
        "mul %A[x], %A[w]\n\t" "mov %[d], r0\n\t" "mov %[lo], r1\n\t"
        "mul %B[x], %A[w]\n\t" "add %[lo], r0\n\t" "adc %A[p], r1\n\t" "adc %B[p], %[z]\n\t"
        "mul %C[x], %A[w]\n\t" "add %A[p], r0\n\t" "adc %B[p], r1\n\t" "adc %C[p], %[z]\n\t"
        "mul %D[x], %A[w]\n\t" "add %B[p], r0\n\t" "adc %C[p], r1\n\t"
        "mov r0, %B[w]\n\t" "lsr r0\n\t" "brne 26b\n\t" "brcc 27f\n\t"
        "add %[lo], %A[x]\n\t" "adc %A[p], %B[x]\n\t" "adc %B[p], %C[x]\n\t" "adc %C[p], %D[x]\n\t" "adc %D[p], %[z]\n\t"
        "27:\n\t"
        "clr r1\n\t"
        // (g, 0, 0) - (p, lo, d): R in g (bytes 2..5), r0, d (byte 0); neg's carry is 0 - d's borrow,
        // clr keeps the carry
        "neg %[d]\n\t" "clr r0\n\t" "sbc r0, %[lo]\n\t"
        "sbc %A[g], %A[p]\n\t" "sbc %B[g], %B[p]\n\t" "sbc %C[g], %C[p]\n\t" "sbc %D[g], %D[p]\n\t"
        "mov %A[p], %[d]\n\t" "mov %B[p], r0\n\t" "movw %C[p], %A[g]\n\t"  // R's low 32 bits
        // R fits in 32 bits: bytes 4, 5 are the sign extension of byte 3
        "mov r0, %B[g]\n\t" "lsl r0\n\t" "sbc r0, r0\n\t"
        "cp %C[g], r0\n\t" "cpc %D[g], r0\n\t" "brne 25f\n\t"
        "ldi %[lo], 4\n\t"
        "21:\n\t"  // R < 0: --w, R += x
        "sbrs %D[p], 7\n\t" "rjmp 22f\n\t"
        "add %A[p], %A[x]\n\t" "adc %B[p], %B[x]\n\t" "adc %C[p], %C[x]\n\t" "adc %D[p], %D[x]\n\t"
        "sec\n\t" "sbc %A[w], %[z]\n\t" "sbc %B[w], %[z]\n\t"
        "dec %[lo]\n\t" "brne 21b\n\t" "rjmp 25f\n\t"
        "22:\n\t"  // R >= x: ++w, R -= x
        "cp %A[p], %A[x]\n\t" "cpc %B[p], %B[x]\n\t" "cpc %C[p], %C[x]\n\t" "cpc %D[p], %D[x]\n\t"
        "brcs 23f\n\t"
        "sub %A[p], %A[x]\n\t" "sbc %B[p], %B[x]\n\t" "sbc %C[p], %C[x]\n\t" "sbc %D[p], %D[x]\n\t"
        "sec\n\t" "adc %A[w], %[z]\n\t" "adc %B[w], %[z]\n\t" "brcs 25f\n\t"
        "dec %[lo]\n\t" "brne 22b\n\t" "rjmp 25f\n\t"
        "23:\n\t"
        KQ_DIVROUND("p", "w", "24")
        "clt\n\t" "ret\n\t"
        "25:\n\t" "set\n\t" "ret\n\t"
        // subroutine 10: set_dt(this, x) through the C calling convention; every register kept
        "10:\n\t"
        "push r18\n\t" "push r19\n\t" "push r20\n\t" "push r21\n\t" "push r22\n\t" "push r23\n\t"
        "push r24\n\t" "push r25\n\t" "push r26\n\t" "push r27\n\t" "push r30\n\t" "push r31\n\t"
        KQ_PUSH32("x")
        "pop r23\n\t" "pop r22\n\t" "pop r21\n\t" "pop r20\n\t"
        "movw r24, %A[t]\n\t"
        "call %x[sdt]\n\t"
        "pop r31\n\t" "pop r30\n\t" "pop r27\n\t" "pop r26\n\t" "pop r25\n\t" "pop r24\n\t"
        "pop r23\n\t" "pop r22\n\t" "pop r21\n\t" "pop r20\n\t" "pop r19\n\t" "pop r18\n\t"
        "ret\n\t"
        "9:\n\t"
        // a new loop period (dt != dt_cached): set_dt first (in C here: gcc kept the measurements
        // across its call in 8 more saved registers)
        KQ_LD32("p", "%[odt]")
        "cp %A[x], %A[p]\n\t" "cpc %B[x], %B[p]\n\t" "cpc %C[x], %C[p]\n\t" "cpc %D[x], %D[p]\n\t"
        "breq .+2\n\t" "rcall 10b\n\t"
        "clr %[z]\n\t"
        // g = rate = new_rate - bias, stored now (the covariance leaves bias alone): g is scratch then
        KQ_LD32("x", "%[ob]")
        KQ_OPG("sub", "sbc", "x")
        KQ_ST32("g", "%[ob]+4")  // rate follows bias
        "ldd %[lo], %a[t]+%[ops]\n\t"
        "sbrc %[lo], 0\n\t" "rjmp 50f\n\t"  // P at its fixed point: the state update only
        KQ_PUSH32("a")  // the measured angle: a is scratch until the state update
        // ---- predict. P11p = P11 + qb_dt, kept on the stack
        KQ_LD32("x", "%[op00]+12") KQ_LD32("p", "%[oqb]") KQ_MOV32("g", "x")
        KQ_OPG("add", "adc", "p")
        KQ_PUSH32("g")
        // a = dtP11 = times_dt(P11)
        "rcall 5b\n\t"
        KQ_MOV32("a", "x")
        // g = P00p = P00 + times_dt(dtP11 - P01 - P01 + q_angle), kept on the stack; p = P00p
        KQ_MOV32("g", "x")
        KQ_LD32("x", "%[op00]+4")
        KQ_OPG("sub", "sbc", "x") KQ_OPG("sub", "sbc", "x")
        KQ_LD32("x", "%[oqa]")
        KQ_OPG("add", "adc", "x")
        KQ_MOV32("x", "g")
        "rcall 55b\n\t"  // w = dt24 since the last call
        KQ_LD32("g", "%[op00]")
        KQ_OPG("add", "adc", "x")
        KQ_PUSH32("g")
        KQ_MOV32("p", "g")
        // x = S = P00p + r
        KQ_LD32("x", "%[or_]")
        KQ_OPG("add", "adc", "x")
        KQ_MOV32("x", "g")
        // p = m00 = max(P00p, 0)
        "sbrs %D[p], 7\n\t" "rjmp 1f\n\t"
        "clr %A[p]\n\t" "clr %B[p]\n\t" "clr %C[p]\n\t" "clr %D[p]\n\t"
        "1:\n\t"
        // g = P01p = P01 - dtP11, kept on the stack; a = m01 = |P01p|, k1_neg = (P01p < 0)
        KQ_LD32("g", "%[op00]+4")
        KQ_OPG("sub", "sbc", "a")
        KQ_PUSH32("g")
        KQ_MOV32("a", "g")
        "clr %[lo]\n\t"
        "sbrs %D[g], 7\n\t" "rjmp 2f\n\t"
        "inc %[lo]\n\t"
        "clr %A[a]\n\t" "clr %B[a]\n\t" "clr %C[a]\n\t" "clr %D[a]\n\t"
        "sub %A[a], %A[g]\n\t" "sbc %B[a], %B[g]\n\t" "sbc %C[a], %C[g]\n\t" "sbc %D[a], %D[g]\n\t"
        "2:\n\t"
        "std %a[t]+%[on], %[lo]\n\t"
        // ---- gains. |K1| >= 1 (m01 >= S, unsigned as update_covariance): kq_cold
        "cp %A[a], %A[x]\n\t" "cpc %B[a], %B[x]\n\t" "cpc %C[a], %C[x]\n\t" "cpc %D[a], %D[x]\n\t"
        "brcs .+2\n\t" "rjmp 40f\n\t"
        // K0 = m00 / S, |K1| = m01 / S from the last update's (subroutine 20) while S < 2^31
        "sbrc %D[x], 7\n\t" "rjmp 31f\n\t"
        KQ_MOV32("g", "p") KQ_LD16("w", "%[ok0]")
        "rcall 20b\n\t" "brts 31f\n\t"
        KQ_ST16("w", "%[ok0]")
        KQ_MOV32("g", "a") KQ_LD16("w", "%[om]")
        "rcall 20b\n\t" "brts 31f\n\t"
        "movw %A[g], %A[w]\n\t"
        "rjmp 32f\n\t"
        // else (the first update, S >= 2^31, a jump of the gains) K0 and |K1| by kq_cold: udiv_q16 each
        // (p = m00 again from P00p on the stack, under P01p)
        "31:\n\t"
        KQ_POP32("g") KQ_POP32("p") KQ_PUSH32("p") KQ_PUSH32("g")
        "sbrs %D[p], 7\n\t" "rjmp 1f\n\t"
        "clr %A[p]\n\t" "clr %B[p]\n\t" "clr %C[p]\n\t" "clr %D[p]\n\t"
        "1:\n\t"
        "ldi %[lo], 2\n\t" "rjmp 42f\n\t"
        "32:\n\t"
        KQ_ST16("g", "%[om]")
        // K1 = k1_neg ? -|K1| : |K1|
        "ldd %[lo], %a[t]+%[on]\n\t"
        "clr %C[g]\n\t" "clr %D[g]\n\t"
        "sbrs %[lo], 0\n\t" "rjmp 1f\n\t"
        "com %A[g]\n\t" "com %B[g]\n\t" "com %C[g]\n\t" "com %D[g]\n\t" "sec\n\t"
        "adc %A[g], %[z]\n\t" "adc %B[g], %[z]\n\t" "adc %C[g], %[z]\n\t" "adc %D[g], %[z]\n\t"
        "1:\n\t"
        KQ_ST32("g", "%[ok1]")
        "ldi %[lo], 0\n\t"  // k1_large off
        "rjmp 41f\n\t"
        "3:\n\t"  // (a local subroutine: g = -g)
        "com %A[g]\n\t" "com %B[g]\n\t" "com %C[g]\n\t" "com %D[g]\n\t" "sec\n\t"
        "adc %A[g], %[z]\n\t" "adc %B[g], %[z]\n\t" "adc %C[g], %[z]\n\t" "adc %D[g], %[z]\n\t"
        "ret\n\t"
        "40:\n\t"  // cold: x = S, p = m00, a = m01; d = kq_cold's case for |K1| (3: >= 1, 2: < 1)
        "ldi %[lo], 3\n\t"
        "42:\n\t"
        "mov %[d], %[lo]\n\t"
        KQ_PUSH32("x") KQ_MOV32("x", "p") KQ_POP32("p") KQ_PUSH32("p")
        "ldi %[lo], 2\n\t" "rcall 6b\n\t"
        KQ_ST16("p", "%[ok0]")
        KQ_POP32("p")
        KQ_MOV32("x", "a")
        "mov %[lo], %[d]\n\t" "rcall 6b\n\t"
        "sbrc %[d], 0\n\t" "rjmp 43f\n\t"
        "movw %A[g], %A[p]\n\t" "rjmp 32b\n\t"
        "43:\n\t"
        KQ_MOV32("g", "p")
        "ldd %[lo], %a[t]+%[on]\n\t"
        "sbrc %[lo], 0\n\t" "rcall 3b\n\t"
        KQ_ST32("g", "%[ok1]")
        "ldi %[lo], 0\n\t"
        "std %a[t]+%[om], %[lo]\n\t" "std %a[t]+%[om]+1, %[lo]\n\t"
        "ldi %[lo], 1\n\t"  // k1_large on
        "41:\n\t"
        "std %a[t]+%[olg], %[lo]\n\t"
        // ---- update P, each new value compared with the old one before it is stored
        "clr %[d]\n\t"
        KQ_POP32("x")  // P01p
        KQ_POP32("a")  // P00p
        KQ_POP32("g")  // P11p
        // P11 = P11p - times_k1(P01p, K1)
        "rcall 4b\n\t"
        "brts 1f\n\t" KQ_OPG("sub", "sbc", "p") "rjmp 2f\n\t"
        "1:\n\t" KQ_OPG("add", "adc", "p")
        "2:\n\t"
        KQ_CMPST("%[op00]+12")
        // P01 = P10 = P01p - mulw(P01p, K0)
        KQ_LD16("w", "%[ok0]")
        "rcall 8b\n\t"
        KQ_R16
        KQ_MOV32("g", "x")
        KQ_OPG("sub", "sbc", "p")
        KQ_CMPST("%[op00]+4")
        KQ_ST32("g", "%[op00]+8")
        // P00 = P00p - mulw(P00p, K0)
        KQ_MOV32("x", "a")
        "rcall 8b\n\t"
        KQ_R16
        KQ_MOV32("g", "a")
        KQ_OPG("sub", "sbc", "p")
        KQ_CMPST("%[op00]")
        // p_steady = no value changed
        "clr %[lo]\n\t" "tst %[d]\n\t" "brne .+2\n\t" "inc %[lo]\n\t"
        "std %a[t]+%[ops], %[lo]\n\t"
        KQ_POP32("a") KQ_LD32("g", "%[ob]+4")
        // ---- state update (g = rate)
        "50:\n\t"
        // x = times_dt(rate)
        KQ_MOV32("x", "g")
        "rcall 5b\n\t"
        // g = ang = angle + x, kept in p; g = y = new_angle - ang, kept in x; a = ang
        KQ_LD32("g", "0")  // angle leads the object
        KQ_OPG("add", "adc", "x")
        KQ_MOV32("p", "g")
        KQ_MOV32("g", "a")
        KQ_OPG("sub", "sbc", "p")
        KQ_MOV32("a", "p")
        KQ_MOV32("x", "g")
        // angle = ang + mulw(y, K0)
        KQ_LD16("w", "%[ok0]")
        "rcall 8b\n\t"
        KQ_R16
        KQ_MOV32("g", "a")
        KQ_OPG("add", "adc", "p")
        KQ_ST32("g", "0")
        KQ_MOV32("a", "g")  // the result (no reload after the block)
        // bias = bias + times_k1(y, K1)
        "rcall 4b\n\t"
        KQ_LD32("g", "%[ob]")
        "brts 1f\n\t" KQ_OPG("add", "adc", "p") "rjmp 2f\n\t"
        "1:\n\t" KQ_OPG("sub", "sbc", "p")
        "2:\n\t"
        KQ_ST32("g", "%[ob]")
        : [a] "+r"(new_angle), [g] "+r"(new_rate), [x] "+r"(x), [p] "=&r"(p), [w] "=&r"(w), [lo] "=&d"(lo),
          [z] "=&r"(z), [d] "=&r"(d)
        : [t] "b"(this), [ob] "n"(__builtin_offsetof(KalmanQ, bias)), [od] "n"(__builtin_offsetof(KalmanQ, dt24)),
          [odt] "n"(__builtin_offsetof(KalmanQ, dt_cached)),
          [op00] "n"(__builtin_offsetof(KalmanQ, P)), [oqa] "n"(__builtin_offsetof(KalmanQ, q_angle)), [or_] "n"(__builtin_offsetof(KalmanQ, r)),
          [oqb] "n"(__builtin_offsetof(KalmanQ, qb_dt)), [ok0] "n"(__builtin_offsetof(KalmanQ, K0)),
          [ok1] "n"(__builtin_offsetof(KalmanQ, K1)), [om] "n"(__builtin_offsetof(KalmanQ, k1_mag)),
          [on] "n"(__builtin_offsetof(KalmanQ, k1_neg)), [olg] "n"(__builtin_offsetof(KalmanQ, k1_large)),
          [ops] "n"(__builtin_offsetof(KalmanQ, p_steady)), [cold] "i"(kq_cold), [sdt] "i"(&KalmanQ::set_dt), [scr] "i"(kq_scratch)
        : "r0", "memory");
#undef KQ_LD32
#undef KQ_ST32
#undef KQ_LD16
#undef KQ_ST16
#undef KQ_MOV32
#undef KQ_PUSH32
#undef KQ_POP32
#undef KQ_OPG
#undef KQ_R16
#undef KQ_CMPST
#undef KQ_DIVROUND
#pragma GCC diagnostic pop
    return new_angle;  // the block leaves the new angle there
#else
    using namespace fx;
    if (dt != dt_cached) set_dt(this, dt);
    const uint16_t d24 = dt24;
    // once P has reached its fixed point, the same P and gains as the last update (~1,300 cycles less)
    if (!p_steady) update_covariance(dt, d24);
    int32_t rt = sub(new_rate, bias);
    rate = rt;
    int32_t ang = add(angle, times_dt(rt, dt, d24));
    int32_t y = sub(new_angle, ang);
    angle = add(ang, mulw(y, K0));
    bias = add(bias, times_k1(y, K1));
    return angle;
#endif
}
