#include "fuzzy_q.h"
#include <math.h>

static const uint16_t UNIFORM_W = FX_UNIFORM_W;

void FuzzyQ::reset() {
    for (uint8_t j = 0; j < 9; ++j) {
        for (uint8_t m = 0; m < 3; ++m) a[j][m] = a_init[j][m];
        wn[j] = UNIFORM_W;
    }
    e = de = e_prev = de_prev = r = u = delta_ref = 0;
    ticks = 0;
    slice = FX_FUZZY_SLICES;
    adapt_on = false;
}

int8_t FuzzyQ::set_membership(uint8_t input, double slope, double centre, double sigma) {
    int8_t err = FX_OK;
    if (input > FX_INPUT_DE) return FX_ERR_INDEX;
    // slope*(x-c) and x/sigma must reach the tables' ends (|z| = 16, t = 8) well inside Q16.16
    // the lower bounds as float32, as parameters arrive (float32(1e-4) is below the double 1e-4)
    if (!fx::finite_in(slope, 0.5, 1000.0, &err) || !fx::finite_in(centre, (double)1e-4f, 4.0, &err) ||
        !fx::finite_in(sigma, 1e-3, 4.0, &err))
        return err;
    MembershipQ m;
    fx::from_real(slope, FXQ_MF, &m.slope);
    fx::from_real(centre, FXQ_RAD, &m.centre);
    fx::real_recip(sigma, 1.0, 1UL << 22, 22, FXQ_MF, &m.inv_sigma);
    m.zc = fx::mul(m.slope, m.centre, FXQ_MF + FXQ_RAD - FXQ_Z);
    mf[input] = m;
    return FX_OK;
}

int8_t FuzzyQ::set_critic(double nk1, double nk2, double neta) {
    int8_t err = FX_OK;
    if (!fx::finite_in(nk1, 0.0, 100.0, &err) || !fx::finite_in(nk2, 0.0, 100.0, &err) ||
        !fx::finite_in(neta, 0.0, 100.0, &err))
        return err;
    fx::from_real(nk1, FXQ_K, &k1);
    fx::from_real(nk2, FXQ_K, &k2);
    fx::from_real(neta, FXQ_K, &eta);
    return FX_OK;
}

int8_t FuzzyQ::set_delta_max(double v) {
    int8_t err = FX_OK;
    if (!fx::finite_in(v, 1e-6, 4.0, &err)) return err;
    if (fx::real_le(v, 0.0)) return FX_ERR_RANGE;
    fx::from_real(v, FXQ_RAD, &delta_max);
    return FX_OK;
}

int8_t FuzzyQ::set_a_max(double v) {
    int8_t err = FX_OK;
    if (!fx::finite_in(v, 0.0, 500.0, &err)) return err;
    fx::from_real(v, FXQ_A, &a_max);
    // the critic update skips zero-weight rules, so the limit is applied to the whole table here
    if (a_max)
        for (uint8_t j = 0; j < 9; ++j)
            for (uint8_t m = 0; m < 3; ++m) a[j][m] = fx::clamp(a[j][m], -a_max, a_max);
    return FX_OK;
}

int8_t FuzzyQ::set_consequent(uint8_t j, uint8_t m, double v) {
    int8_t err = FX_OK;
    if (j > 8 || m > 2) return FX_ERR_INDEX;
    if (!fx::finite_in(v, -500.0, 500.0, &err)) return err;
    fx::from_real(v, FXQ_A, &a_init[j][m]);
    a[j][m] = a_init[j][m];
    return FX_OK;
}

void FuzzyQ::errors(int32_t phi_ref, int32_t phi) {
    e = fx::sub(phi_ref, phi);
    de = ticks ? fx::sub(e, e_prev) : 0;
}

// round(a * b / 2^24), saturated, ties toward +infinity (= fx::mulq<24>, bit for bit). On the AVR one asm
// body with the whole product in registers (fx::mulq<S> goes through fx_prod in RAM and a generic
// byte window: ~250 cycles; this ~110): columns of the 16 MULs (column k adds into bytes k, k+1, k+2;
// byte 0 is never needed, byte 2 starts at 0x80, the rounding constant 2^23), the signed correction of
// bytes 4..7 (as fx::smul32x32), then bytes 3..6 are the result if byte 7 is their sign extension.
static __attribute__((noinline)) int32_t mulq24(int32_t a, int32_t b) {
#ifdef __AVR__
    uint32_t w;  // bytes 3..6
    uint8_t b1, b2, b7, z;
    __asm__(
        "ldi %[b2], 0x80\n\t" "clr %[z]\n\t"
        "clr %A[w]\n\t" "clr %B[w]\n\t" "clr %C[w]\n\t" "clr %D[w]\n\t" "clr %[b7]\n\t"
        // column 0: only its high byte (byte 1) matters
        "mul %A[a], %A[b]\n\t" "mov %[b1], r1\n\t"
        // column 1: bytes 1, 2, 3
        "mul %A[a], %B[b]\n\t" "add %[b1], r0\n\t" "adc %[b2], r1\n\t" "adc %A[w], %[z]\n\t"
        "mul %B[a], %A[b]\n\t" "add %[b1], r0\n\t" "adc %[b2], r1\n\t" "adc %A[w], %[z]\n\t"
        // column 2: bytes 2, 3, 4
        "mul %A[a], %C[b]\n\t" "add %[b2], r0\n\t" "adc %A[w], r1\n\t" "adc %B[w], %[z]\n\t"
        "mul %B[a], %B[b]\n\t" "add %[b2], r0\n\t" "adc %A[w], r1\n\t" "adc %B[w], %[z]\n\t"
        "mul %C[a], %A[b]\n\t" "add %[b2], r0\n\t" "adc %A[w], r1\n\t" "adc %B[w], %[z]\n\t"
        // column 3: bytes 3, 4, 5
        "mul %A[a], %D[b]\n\t" "add %A[w], r0\n\t" "adc %B[w], r1\n\t" "adc %C[w], %[z]\n\t"
        "mul %B[a], %C[b]\n\t" "add %A[w], r0\n\t" "adc %B[w], r1\n\t" "adc %C[w], %[z]\n\t"
        "mul %C[a], %B[b]\n\t" "add %A[w], r0\n\t" "adc %B[w], r1\n\t" "adc %C[w], %[z]\n\t"
        "mul %D[a], %A[b]\n\t" "add %A[w], r0\n\t" "adc %B[w], r1\n\t" "adc %C[w], %[z]\n\t"
        // column 4: bytes 4, 5, 6
        "mul %B[a], %D[b]\n\t" "add %B[w], r0\n\t" "adc %C[w], r1\n\t" "adc %D[w], %[z]\n\t"
        "mul %C[a], %C[b]\n\t" "add %B[w], r0\n\t" "adc %C[w], r1\n\t" "adc %D[w], %[z]\n\t"
        "mul %D[a], %B[b]\n\t" "add %B[w], r0\n\t" "adc %C[w], r1\n\t" "adc %D[w], %[z]\n\t"
        // column 5: bytes 5, 6, 7
        "mul %C[a], %D[b]\n\t" "add %C[w], r0\n\t" "adc %D[w], r1\n\t" "adc %[b7], %[z]\n\t"
        "mul %D[a], %C[b]\n\t" "add %C[w], r0\n\t" "adc %D[w], r1\n\t" "adc %[b7], %[z]\n\t"
        // column 6: bytes 6, 7
        "mul %D[a], %D[b]\n\t" "add %D[w], r0\n\t" "adc %[b7], r1\n\t"
        "clr r1\n\t"
        // signed: minus 2^32 b if a < 0, minus 2^32 a if b < 0 (bytes 4..7)
        "sbrs %D[a], 7\n\t" "rjmp 1f\n\t"
        "sub %B[w], %A[b]\n\t" "sbc %C[w], %B[b]\n\t" "sbc %D[w], %C[b]\n\t" "sbc %[b7], %D[b]\n\t"
        "1:\n\t"
        "sbrs %D[b], 7\n\t" "rjmp 2f\n\t"
        "sub %B[w], %A[a]\n\t" "sbc %C[w], %B[a]\n\t" "sbc %D[w], %C[a]\n\t" "sbc %[b7], %D[a]\n\t"
        "2:\n\t"
        // fits int32 iff byte 7 = the sign extension of byte 6; else MAX (byte 7 >= 0) or MIN
        "mov %[z], %D[w]\n\t" "lsl %[z]\n\t" "sbc %[z], %[z]\n\t" "cp %[z], %[b7]\n\t" "breq 3f\n\t"
        "ldi %[b2], 0xFF\n\t" "mov %A[w], %[b2]\n\t" "mov %B[w], %[b2]\n\t" "mov %C[w], %[b2]\n\t"
        "ldi %[b2], 0x7F\n\t" "mov %D[w], %[b2]\n\t" "sbrs %[b7], 7\n\t" "rjmp 3f\n\t"
        "com %A[w]\n\t" "com %B[w]\n\t" "com %C[w]\n\t" "com %D[w]\n\t"
        "3:"
        : [w] "=&r"(w), [b1] "=&r"(b1), [b2] "=&d"(b2), [b7] "=&r"(b7), [z] "=&r"(z)
        : [a] "r"(a), [b] "r"(b)
        : "r0");
    return (int32_t)w;
#else
    return fx::mulq<24>(a, b);
#endif
}

// fx::rshift_round_c<6> and x >> 4 without gcc's loop of single-bit 32-bit shifts (~7 cycles a bit): the
// rounded shift by 6 as (x >> 8) << 2 with x's bits 7, 6 shifted in and bit 5 added (~20 cycles, ~45 in C).
static FX_INLINE int32_t round_shr6(int32_t x) {
#ifdef __AVR__
    int32_t r;
    uint8_t lo = (uint8_t)x;
    __asm__("mov %A[r], %B[x]\n\t" "mov %B[r], %C[x]\n\t" "mov %C[r], %D[x]\n\t"
            "mov %D[r], %D[x]\n\t" "lsl %D[r]\n\t" "sbc %D[r], %D[r]\n\t"  // x >> 8
            "lsl %[lo]\n\t" "rol %A[r]\n\t" "rol %B[r]\n\t" "rol %C[r]\n\t" "rol %D[r]\n\t"
            "lsl %[lo]\n\t" "rol %A[r]\n\t" "rol %B[r]\n\t" "rol %C[r]\n\t" "rol %D[r]\n\t"
            "lsl %[lo]\n\t" "adc %A[r], __zero_reg__\n\t" "adc %B[r], __zero_reg__\n\t"
            "adc %C[r], __zero_reg__\n\t" "adc %D[r], __zero_reg__"
            : [r] "=&r"(r), [lo] "+r"(lo)
            : [x] "r"(x));
    return r;
#else
    return fx::rshift_round_c<6>(x);
#endif
}
static FX_INLINE int32_t asr4(int32_t x) {
#ifdef __AVR__
    __asm__("asr %D[x]\n\t" "ror %C[x]\n\t" "ror %B[x]\n\t" "ror %A[x]\n\t"
            "asr %D[x]\n\t" "ror %C[x]\n\t" "ror %B[x]\n\t" "ror %A[x]\n\t"
            "asr %D[x]\n\t" "ror %C[x]\n\t" "ror %B[x]\n\t" "ror %A[x]\n\t"
            "asr %D[x]\n\t" "ror %C[x]\n\t" "ror %B[x]\n\t" "ror %A[x]"
            : [x] "+r"(x));
    return x;
#else
    return x >> 4;
#endif
}
static_assert(FXQ_RAD - FXQ_A == 6, "round_shr6 is the FXQ_RAD -> FXQ_A rounding");

// Rules with a zero normalized weight are skipped in the critic update and the inference: their
// terms are exactly 0 (mulw(x, 0) = 0 and the rounded shift of 0 is 0), so skipping changes no bit.
// A consequent outside a_max is still clamped: set_a_max clamps the table when the limit shrinks.
void FuzzyQ::critic_r() {
    using namespace fx;
    adapt_on = false;
    if (!critic) { r = 0; return; }  // the fixed FIS has no critic (as the reference: r = 0)
    // r = k1 e + k2 de (eq 15), FXQ_RAD
    r = add(mulq24(k1, e), mulq24(k2, de));  // FXQ_K = 24
    adapt_on = ticks != 0;  // on the first tick there is no previous action to judge yet
}

void FuzzyQ::critic_g() {
    using namespace fx;
    if (!adapt_on) return;
    // g = s * eta * r, then a[j][m] += g * x_prev[m] * wn_prev[j] with x_prev = (1, e_prev, de_prev)
    int32_t g = mulq24(eta, r);
    if (s < 0) g = neg(g);
    // g_m in FXQ_RAD (rad of delta per unit of coefficient), then rounded to the consequents' FXQ_A
    // once, so that each rule's increment is one 32x16 product by its weight
    gm[0] = round_shr6(g);
    // g x_prev / 2^28 as g (x_prev / 2^4) / 2^24: x_prev in Q24 (6e-8 rad) for the fast product,
    // saturating where the Q28 product did
    gm[1] = round_shr6(mulq24(g, asr4(e_prev)));
    gm[2] = round_shr6(mulq24(g, asr4(de_prev)));
}

// The multiply-accumulates of n consecutive rules (a = &a[j0][0], w: their weights), zero weights
// skipped (their terms are exactly 0): the inference's A_m = add(A_m, mulw(a_jm, w_j)) (k = A), or with
// FX_MAC_UPDATE in n the critic's a_jm = add(a_jm, mulw(g_m, w_j)) (k = gm); rule by rule, m = 0..2.
// On the AVR one asm loop over the rules and m (Z: a, X: w, Y: k; T: the mode), ~87 cycles a term
// (a call per rule cost ~40 more): the 32x16 product with the rounding constant 2^15 (as
// fx::umul32x16_c; byte 0 of the sum never carries, so only byte 1 is kept), mulw's sign correction,
// the saturating add (as fx::add).
#define FX_MAC_UPDATE 0x80
static __attribute__((noinline)) void mac_rules(int32_t* a, const uint16_t* w, uint8_t n, int32_t* k) {
#ifdef __AVR__
    // registers chosen so that most are call-clobbered (gcc saves 12, Y included, instead of 16)
    register uint32_t x asm("r18");
    register uint32_t t asm("r22");
    register uint32_t r asm("r12");
    register uint16_t wj asm("r10");
    register uint8_t lo asm("r16");
    register uint8_t m asm("r17");
    register uint8_t z asm("r9");
    __asm__ volatile(
        "clr %[z]\n\t" "bst %[n], 7\n\t" "lsl %[n]\n\t" "lsr %[n]\n\t"
        "1:\n\t"
        "ld %A[wj], X+\n\t" "ld %B[wj], X+\n\t"
        "cp %A[wj], %[z]\n\t" "cpc %B[wj], %[z]\n\t" "brne 2f\n\t"
        "adiw r30, 12\n\t" "rjmp 8f\n\t"
        "2:\n\t" "ldi %[m], 3\n\t"
        "3:\n\t"
        "brts 4f\n\t"
        "ld %A[x], Z+\n\t" "ld %B[x], Z+\n\t" "ld %C[x], Z+\n\t" "ld %D[x], Z+\n\t"   // x = a_jm
        "ld %A[t], Y\n\t" "ldd %B[t], Y+1\n\t" "ldd %C[t], Y+2\n\t" "ldd %D[t], Y+3\n\t"  // t = A_m
        "rjmp 5f\n\t"
        "4:\n\t"
        "ld %A[x], Y\n\t" "ldd %B[x], Y+1\n\t" "ldd %C[x], Y+2\n\t" "ldd %D[x], Y+3\n\t"  // x = g_m
        "ld %A[t], Z\n\t" "ldd %B[t], Z+1\n\t" "ldd %C[t], Z+2\n\t" "ldd %D[t], Z+3\n\t"  // t = a_jm
        "5:\n\t"
        "ldi %[lo], 0x80\n\t"
        "clr %A[r]\n\t" "clr %B[r]\n\t" "clr %C[r]\n\t" "clr %D[r]\n\t"
        "mul %A[x], %A[wj]\n\t" "add %[lo], r1\n\t" "adc %A[r], %[z]\n\t"
        "mul %B[x], %A[wj]\n\t" "add %[lo], r0\n\t" "adc %A[r], r1\n\t" "adc %B[r], %[z]\n\t"
        "mul %A[x], %B[wj]\n\t" "add %[lo], r0\n\t" "adc %A[r], r1\n\t" "adc %B[r], %[z]\n\t"
        "mul %C[x], %A[wj]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t" "adc %C[r], %[z]\n\t"
        "mul %B[x], %B[wj]\n\t" "add %A[r], r0\n\t" "adc %B[r], r1\n\t" "adc %C[r], %[z]\n\t"
        "mul %D[x], %A[wj]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mul %C[x], %B[wj]\n\t" "add %B[r], r0\n\t" "adc %C[r], r1\n\t" "adc %D[r], %[z]\n\t"
        "mul %D[x], %B[wj]\n\t" "add %C[r], r0\n\t" "adc %D[r], r1\n\t"
        // x < 0: the product of its bit pattern is 2^32 w too large (2^16 w after the >> 16)
        "sbrs %D[x], 7\n\t" "rjmp 6f\n\t" "sub %C[r], %A[wj]\n\t" "sbc %D[r], %B[wj]\n\t"
        "6:\n\t"
        "add %A[t], %A[r]\n\t" "adc %B[t], %B[r]\n\t" "adc %C[t], %C[r]\n\t" "adc %D[t], %D[r]\n\t"
        // signed overflow: the sign bit is wrong; MAX (FF FF FF 7F) when it is set, else MIN (00 00 00 80)
        "brvc 7f\n\t"
        "ldi %[lo], 0xFF\n\t" "sbrs %D[t], 7\n\t" "ldi %[lo], 0\n\t"
        "mov %A[t], %[lo]\n\t" "mov %B[t], %[lo]\n\t" "mov %C[t], %[lo]\n\t" "subi %[lo], 0x80\n\t"
        "mov %D[t], %[lo]\n\t"
        "7:\n\t"
        "brts 9f\n\t"
        "st Y, %A[t]\n\t" "std Y+1, %B[t]\n\t" "std Y+2, %C[t]\n\t" "std Y+3, %D[t]\n\t" "rjmp 10f\n\t"
        "9:\n\t"
        "st Z+, %A[t]\n\t" "st Z+, %B[t]\n\t" "st Z+, %C[t]\n\t" "st Z+, %D[t]\n\t"
        "10:\n\t"
        "adiw r28, 4\n\t"
        "dec %[m]\n\t" "breq 11f\n\t" "rjmp 3b\n\t"
        "11:\n\t" "sbiw r28, 12\n\t"
        "8:\n\t"
        "dec %[n]\n\t" "breq 12f\n\t" "rjmp 1b\n\t"
        "12:\n\t" "clr r1"
        : [x] "=&r"(x), [t] "=&r"(t), [r] "=&r"(r), [wj] "=&r"(wj), [lo] "=&d"(lo), [z] "=&r"(z), [m] "=&d"(m),
          [n] "+r"(n), "+z"(a), "+x"(w), "+y"(k)
        :
        : "r0", "memory");
#else
    bool update = n & FX_MAC_UPDATE;
    for (n &= (uint8_t)~FX_MAC_UPDATE; n; --n, a += 3) {
        uint16_t wj = *w++;
        if (!wj) continue;
        for (uint8_t m = 0; m < 3; ++m) {
            if (update) a[m] = fx::add(a[m], fx::mulw(k[m], wj));
            else k[m] = fx::add(k[m], fx::mulw(a[m], wj));
        }
    }
#endif
}

void FuzzyQ::adapt_rules(uint8_t j0, uint8_t j1) {
    if (!adapt_on) return;
    mac_rules(a[j0], &wn[j0], (uint8_t)((j1 - j0) | FX_MAC_UPDATE), gm);
    if (a_max)
        for (int32_t* p = a[j0]; p < a[j1]; ++p) *p = fx::clamp(*p, -a_max, a_max);
}

// Rules with a zero normalized weight are skipped in the critic update and the inference: their
// terms are exactly 0 (mulw(x, 0) = 0), so skipping changes no bit. A consequent outside a_max is
// still clamped: set_a_max clamps the table when the limit shrinks.
void FuzzyQ::adapt() {
    critic_r();
    critic_g();
    adapt_rules(0, 9);
}

// N(x) = sigmoid(-slope (x + c)), P(x) = sigmoid(slope (x - c)): one product slope*x for both
// sigmoids, slope*c is cached
static void memberships_np(int32_t x, const MembershipQ& p, uint16_t mu[3]) {
    using namespace fx;
    int32_t z = mulq24(p.slope, x);  // FXQ_MF + FXQ_RAD - 24 = FXQ_Z
    mu[0] = sigmoid(neg(add(z, p.zc)));
    mu[2] = sigmoid(sub(z, p.zc));
}

// Z(x) = exp(-(x/sigma)^2 / 2)
static void membership_z(int32_t x, const MembershipQ& p, uint16_t mu[3]) {
    mu[1] = fx::gauss(mulq24(p.inv_sigma, x));
}

// w_(3i+k) = mulww(mu_e[i], mu_de[k]) and their sum (< 2^20). On the AVR one asm loop per i over the
// three mu_de: the 16x16 product with the rounding constant 2^15 (as fx::mulww: byte 0 never carries,
// so byte 1 starts at 0x80), stored, added to the 3-byte sum: ~32 cycles a weight (~65 in C).
__attribute__((noinline)) uint32_t FuzzyQ::weights() {
    uint32_t sum = 0;
    uint16_t* wp = w;
    for (uint8_t i = 0; i < 3; ++i) {
        uint16_t mi = mu_e[i];
#ifdef __AVR__
        const uint16_t* dp = mu_de;
        uint8_t n = 3, b1, z;
        uint16_t b, v;
        __asm__ volatile(
            "clr %[z]\n\t"
            "1:\n\t"
            "ld %A[b], Z+\n\t" "ld %B[b], Z+\n\t"
            "ldi %[b1], 0x80\n\t" "clr %A[v]\n\t" "clr %B[v]\n\t"
            "mul %A[m], %A[b]\n\t" "add %[b1], r1\n\t" "adc %A[v], %[z]\n\t"
            "mul %A[m], %B[b]\n\t" "add %[b1], r0\n\t" "adc %A[v], r1\n\t" "adc %B[v], %[z]\n\t"
            "mul %B[m], %A[b]\n\t" "add %[b1], r0\n\t" "adc %A[v], r1\n\t" "adc %B[v], %[z]\n\t"
            "mul %B[m], %B[b]\n\t" "add %A[v], r0\n\t" "adc %B[v], r1\n\t"
            "st X+, %A[v]\n\t" "st X+, %B[v]\n\t"
            "add %A[s], %A[v]\n\t" "adc %B[s], %B[v]\n\t" "adc %C[s], %[z]\n\t"
            "dec %[n]\n\t" "brne 1b\n\t"
            "clr r1"
            : [s] "+r"(sum), [b] "=&r"(b), [v] "=&r"(v), [b1] "=&d"(b1), [z] "=&r"(z), [n] "+r"(n),
              "+z"(dp), "+x"(wp)
            : [m] "r"(mi)
            : "r0", "memory");
#else
        for (uint8_t k = 0; k < 3; ++k) {
            uint16_t v = fx::mulww(mi, mu_de[k]);
            *wp++ = v;
            sum += v;
        }
#endif
    }
    return sum;
}

// floor((2^32 - 1) / sum) for 2^15 <= sum < 2^20 (normalize scales a smaller sum up). The long
// division's leading quotient bits are zero while the bits taken from the numerator (all ones) stay below
// sum, so it starts from N >> t = 2^(32-t) - 1 < sum: t = 16 for sum >= 2^16, else 17 (libgcc's 32/32
// division runs 32 steps). The quotient is below 2^17 and the partial remainder below 2^21: 3 bytes each.
static uint32_t recip_sum(uint32_t sum) {
    uint32_t rem = 0xFFFFu;  // N >> 16
    uint8_t t = 16;
    if (sum <= 0xFFFFu) {
        rem = 0x7FFFu;
        t = 17;
    }
#ifdef __AVR__
    uint32_t q = 0xFFFFFFFFUL;  // the leading bits that are not shifted in end as 0
    // q collects the inverted quotient bits (as fx::udiv_q16): the carry of the comparison is 1
    // when sum does not fit
    __asm__(
        "1:\n\t"
        "sec\n\t" "rol %A[rem]\n\t" "rol %B[rem]\n\t" "rol %C[rem]\n\t"
        "cp %A[rem], %A[sum]\n\t" "cpc %B[rem], %B[sum]\n\t" "cpc %C[rem], %C[sum]\n\t"
        "brcs 2f\n\t"
        "sub %A[rem], %A[sum]\n\t" "sbc %B[rem], %B[sum]\n\t" "sbc %C[rem], %C[sum]\n\t"
        "2:\n\t"
        "rol %A[q]\n\t" "rol %B[q]\n\t" "rol %C[q]\n\t"
        "dec %[t]\n\t" "brne 1b\n\t"
        "com %A[q]\n\t" "com %B[q]\n\t" "com %C[q]\n\t" "clr %D[q]"
        : [rem] "+r"(rem), [q] "+r"(q), [t] "+d"(t)
        : [sum] "r"(sum));
    return q;
#else
    uint32_t q = 0;
    for (; t; --t) {
        rem = (rem << 1) | 1u;
        q <<= 1;
        if (rem >= sum) { rem -= sum; q |= 1u; }
    }
    return q;
#endif
}

// wn_j = round(w_j 2^16 / sum) through one reciprocal: inv = floor((2^32 - 1) / sum), wn = round(w inv /
// 2^16), saturated. A sum below 2^15 (firing strength below 0.5) is first scaled by 2^k into [2^15, 2^16)
// together with the weights (w_j <= sum, so they stay below 2^16): the quotient is then always below
// 2^17, w inv = w inv_lo + 2^16 w inv_hi with inv_hi 0 or 1, one 16x16 product a weight. (The error
// stays below one LSB of wn: |w 2^k| < 2^16.)
__attribute__((flatten)) void FuzzyQ::normalize() {
    uint32_t sum = weights();
    if (sum == 0) {  // total firing strength below 2^-17: uniform weights (as WEIGHT_SUM_EPS)
        for (uint8_t j = 0; j < 9; ++j) wn[j] = UNIFORM_W;
        return;
    }
    uint8_t k = 0;
    while (sum < 0x8000u) {
        sum <<= 1;
        ++k;
    }
    uint32_t inv = recip_sum(sum);
    uint16_t lo = (uint16_t)inv;
    uint8_t hi = inv >= 0x10000UL;
#ifdef __AVR__
    // One asm loop over the 9 weights (~40 cycles a weight; ~80 in C): w << k, the 16x16 product with
    // the rounding constant 2^15 (as fx::mulww: byte 0 never carries, byte 1 starts at 0x80), + w when
    // inv >= 2^16, saturated to 0xFFFF; zero weights stored as 0. Z reads w, X writes wn.
    const uint16_t* rp = w;
    uint16_t* wp = wn;
    uint16_t v, q;
    uint8_t b1, t, z, n = 9;
    __asm__ volatile(
        "clr %[z]\n\t"
        "1:\n\t"
        "ld %A[v], Z+\n\t" "ld %B[v], Z+\n\t"
        "cp %A[v], %[z]\n\t" "cpc %B[v], %[z]\n\t" "breq 5f\n\t"
        "mov %[t], %[k]\n\t" "tst %[t]\n\t" "breq 3f\n\t"
        "2:\n\t" "lsl %A[v]\n\t" "rol %B[v]\n\t" "dec %[t]\n\t" "brne 2b\n\t"
        "3:\n\t"
        "ldi %[b1], 0x80\n\t" "clr %A[q]\n\t" "clr %B[q]\n\t"
        "mul %A[v], %A[lo]\n\t" "add %[b1], r1\n\t" "adc %A[q], %[z]\n\t"
        "mul %A[v], %B[lo]\n\t" "add %[b1], r0\n\t" "adc %A[q], r1\n\t" "adc %B[q], %[z]\n\t"
        "mul %B[v], %A[lo]\n\t" "add %[b1], r0\n\t" "adc %A[q], r1\n\t" "adc %B[q], %[z]\n\t"
        "mul %B[v], %B[lo]\n\t" "add %A[q], r0\n\t" "adc %B[q], r1\n\t"
        "sbrs %[hi], 0\n\t" "rjmp 4f\n\t"
        "add %A[q], %A[v]\n\t" "adc %B[q], %B[v]\n\t" "brcc 4f\n\t"
        "clr %A[q]\n\t" "dec %A[q]\n\t" "mov %B[q], %A[q]\n\t"  // above 0xFFFF: 0xFFFF
        "4:\n\t"
        "st X+, %A[q]\n\t" "st X+, %B[q]\n\t"
        "dec %[n]\n\t" "brne 1b\n\t" "rjmp 6f\n\t"
        "5:\n\t"
        "st X+, %[z]\n\t" "st X+, %[z]\n\t"
        "dec %[n]\n\t" "brne 1b\n\t"
        "6:\n\t" "clr r1"
        : [v] "=&r"(v), [q] "=&r"(q), [b1] "=&d"(b1), [t] "=&r"(t), [z] "=&r"(z), [n] "+r"(n),
          "+z"(rp), "+x"(wp)
        : [k] "r"(k), [lo] "r"(lo), [hi] "r"(hi)
        : "r0", "memory");
#else
    for (uint8_t j = 0; j < 9; ++j) {
        wn[j] = 0;
        if (w[j] == 0) continue;  // often most of them (an input near one membership's centre)
        uint16_t wj = (uint16_t)(w[j] << k);
        uint32_t v = (uint32_t)fx::mulww(wj, lo) + (hi ? wj : 0u);
        wn[j] = v > 0xFFFFUL ? 0xFFFFu : (uint16_t)v;
    }
#endif
}

// A_m = sum_j wn_j a_mj over rules j0..j1-1 (accumulated in A; normalize() has written this tick's wn)
__attribute__((always_inline)) inline void FuzzyQ::accumulate(uint8_t j0, uint8_t j1) {
    if (j0 == 0) A[0] = A[1] = A[2] = 0;
    mac_rules(a[j0], &wn[j0], (uint8_t)(j1 - j0), A);
}

// u = sum_j wn_j (a0j + a1j e + a2j de) = A0 + A1 e + A2 de, summed in Q26 (the products A_m x / 2^24
// of the fast mulq24: +-32 rad before the sum saturates), then saturated to FXQ_RAD
int32_t FuzzyQ::output() {
    using namespace fx;
    int32_t u26 = add(add(lshift_sat(A[0], FXQ_RAD - 2 - FXQ_A), mulq24(A[1], e)), mulq24(A[2], de));
    u = lshift_sat(u26, 2);
    delta_ref = clamp(u, neg(delta_max), delta_max);
    return delta_ref;
}

int32_t FuzzyQ::infer() {
    memberships_np(e, mf[FX_INPUT_E], mu_e);
    membership_z(e, mf[FX_INPUT_E], mu_e);
    memberships_np(de, mf[FX_INPUT_DE], mu_de);
    membership_z(de, mf[FX_INPUT_DE], mu_de);
    normalize();
    accumulate(0, 9);
    return output();
}

void FuzzyQ::finish() {
    e_prev = e;
    de_prev = de;
    if (ticks != 0xFFFFu) ++ticks;
}

void FuzzyQ::begin(int32_t phi_ref, int32_t phi) {
    while (busy()) run_slice();  // a tick still in progress (e.g. the decimation changed) ends first
    errors(phi_ref, phi);
    slice = 0;
}

// Slices balanced by their WORST cost (bench row control_step_all_rules: all 9 rules fire, ~280 cycles a
// rule in the critic update and in the inference), docs/fixed_point.md. Order: the critic (r, g, its
// update of rules 0..2 / 3..5 / 6..8) reads the previous tick's wn and ends before normalize() replaces
// them (slice 6); the inference reads a[j] after its update. The e memberships and finish() (which only
// the next tick's errors() and critic read) fill slice 5; rules 0..2 / 3..6 / 7..8 and u: the output
// slice takes one rule fewer.
bool FuzzyQ::run_slice() {
    switch (slice) {
    case 0: memberships_np(de, mf[FX_INPUT_DE], mu_de); membership_z(de, mf[FX_INPUT_DE], mu_de); break;
    case 1: critic_r(); critic_g(); break;
    case 2: adapt_rules(0, 3); break;
    case 3: adapt_rules(3, 6); break;
    case 4: adapt_rules(6, 9); break;
    case 5: memberships_np(e, mf[FX_INPUT_E], mu_e); membership_z(e, mf[FX_INPUT_E], mu_e); finish(); break;
    case 6: normalize(); break;
    case 7: accumulate(0, 3); break;
    case 8: accumulate(3, 7); break;
    case 9: accumulate(7, 9); output(); break;
    default: return false;
    }
    ++slice;
    return slice == FX_FUZZY_SLICES;
}

int32_t FuzzyQ::step(int32_t phi_ref, int32_t phi) {
    begin(phi_ref, phi);
    while (!run_slice()) {}
    return delta_ref;
}
