#include "pid_q.h"

#include <stddef.h>

int8_t PidQ::set_gains(double p, double i, double d) {
    int8_t err = FX_OK;
    if (!fx::finite_in(p, 0.0, 2000.0, &err) || !fx::finite_in(i, 0.0, 2000.0, &err) ||
        !fx::finite_in(d, 0.0, 2000.0, &err))
        return err;
    fx::from_real(p, FXQ_G, &kp);
    fx::from_real(i, FXQ_G, &ki);
    fx::from_real(d, FXQ_G, &kd);
    set_dt(dt_cached);  // the cached ki*dt and kd/dt follow the gains (dt_cached -1: none cached yet)
    return FX_OK;
}

int8_t PidQ::set_limits(double lo, double hi) {
    int8_t err = FX_OK;
    if (!fx::finite_in(lo, -30000.0, 30000.0, &err) || !fx::finite_in(hi, -30000.0, 30000.0, &err)) return err;
    if (!fx::real_lt(lo, hi)) return FX_ERR_RANGE;
    fx::from_real(lo, FXQ_OUT, &out_min);
    fx::from_real(hi, FXQ_OUT, &out_max);
    integral = fx::clamp(integral, out_min, out_max);
    output = fx::clamp(output, out_min, out_max);
    return FX_OK;
}

void PidQ::reset() {
    integral = fx::clamp(0, out_min, out_max);
    output = integral;
    have_prev = false;  // the next update fills past_meas
    manual = false;
}

void PidQ::set_manual(int32_t o) {
    output = fx::clamp(o, out_min, out_max);
    manual = true;
}

void PidQ::set_auto() {
    if (manual) {
        integral = fx::clamp(output, out_min, out_max);
        have_prev = false;
    }
    manual = false;
}

// The PID's three products: a gain g (kp, ki*dt, kd/dt: set-time values, 0 <= g < 2^31) times a
// signed Q28 value x, rounded to nearest (ties toward +infinity) at a byte boundary: bits 32..63
// (gain_mul_q32) or 16..47 (gain_mul_q16, saturated) of g x; the proportional term's product leaves
// out the lowest columns (gain_mul_q32_trunc). On the AVR one out-of-line asm body (flash: the MULs
// once) with entries that preload the rounding constant; every byte stays in registers (no 64-bit
// temporaries, no stack, no shift loop).
#ifdef __AVR__
// Register convention (own, called from the update's asm below; it leaves r16..r23 alone, where
// the update's arguments arrive): g in r6..r9, x in r12..r15, both kept; the sum g*x + c in bytes
// p1..p7 = r30, r10, r11, r24..r27 (p0 never matters: c's byte 0 is 0, so the low byte of column 0
// carries nothing; r31 is the zero register). Column k adds into bytes k, k+1, k+2; byte k+2
// starts at 0 or 0x80 and gathers at most 4 carries, so no carry is lost. Then x < 0 (x = its bit
// pattern - 2^32): subtract 2^32 g. Out: bytes p4..p7 = r24..r27 (q32), bytes p2..p5 = r10, r11,
// r24, r25 saturated (q16). Clobbers r0, r10, r11, r24..r27, r30, r31 (r1 back to 0).
#define GP_MAC(i, j, X, Y, Z) "mul r" #i ", r" #j "\n\t" "add " #X ", r0\n\t" "adc " #Y ", r1\n\t" "adc " #Z ", r31\n\t"
__asm__(
    ".section .text.pid_q_gain_product,\"ax\",@progbits\n"
    ".global pid_q_gain_q32\n"
    "pid_q_gain_q32:\n\t"  // c = 2^31: byte p3 = 0x80
    "clr r30\n\t" "clr r10\n\t" "ldi r31, 0x80\n\t" "mov r11, r31\n\t" "rjmp pid_q_gain_body\n"
    ".global pid_q_gain_q16\n"
    "pid_q_gain_q16:\n\t"  // c = 2^15: byte p1 = 0x80; then saturate bits 16..47 to int32
    "ldi r30, 0x80\n\t" "clr r10\n\t" "clr r11\n\t" "rcall pid_q_gain_body\n\t"
    // it fits iff bytes p6, p7 both extend p5's sign; else MAX (p7 >= 0) or MIN
    "mov r30, r25\n\t" "lsl r30\n\t" "sbc r30, r30\n\t"
    "cp r26, r30\n\t" "cpc r27, r30\n\t" "brne 2f\n\t" "ret\n"
    "2:\n\t"
    "ldi r24, 0xFF\n\t" "mov r10, r24\n\t" "mov r11, r24\n\t" "ldi r25, 0x7F\n\t" "sbrs r27, 7\n\t" "ret\n\t"
    "clr r10\n\t" "clr r11\n\t" "clr r24\n\t" "ldi r25, 0x80\n\t" "ret\n"
    ".global pid_q_gain_q32_trunc\n"
    "pid_q_gain_q32_trunc:\n\t"  // c = 2^31, columns 0..2 left out
    "ldi r31, 0x80\n\t" "mov r11, r31\n\t" "clr r24\n\t" "clr r25\n\t" "clr r26\n\t" "clr r27\n\t" "clr r31\n\t"
    "rjmp pid_q_gain_col3\n"
    "pid_q_gain_body:\n\t"
    "clr r24\n\t" "clr r25\n\t" "clr r26\n\t" "clr r27\n\t" "clr r31\n\t"
    "tst r9\n\t" "brne pid_q_gain_full\n\t"
    // g < 2^24 (ki*dt < 16; kd/dt < 2^20 / s): the 12 products of g's low 3 bytes are the whole
    // product, bit for bit
    "mul r6, r12\n\t" "add r30, r1\n\t" "adc r10, r31\n\t"
    GP_MAC(6, 13, r30, r10, r11) GP_MAC(7, 12, r30, r10, r11)
    GP_MAC(6, 14, r10, r11, r24) GP_MAC(7, 13, r10, r11, r24) GP_MAC(8, 12, r10, r11, r24)
    GP_MAC(6, 15, r11, r24, r25) GP_MAC(7, 14, r11, r24, r25) GP_MAC(8, 13, r11, r24, r25)
    GP_MAC(7, 15, r24, r25, r26) GP_MAC(8, 14, r24, r25, r26)
    GP_MAC(8, 15, r25, r26, r27)
    "rjmp pid_q_gain_sign\n"
    "pid_q_gain_full:\n\t"
    // column 0 (p1, p2): g0 x0
    "mul r6, r12\n\t" "add r30, r1\n\t" "adc r10, r31\n\t"
    // column 1 (p1, p2, p3)
    GP_MAC(6, 13, r30, r10, r11) GP_MAC(7, 12, r30, r10, r11)
    // column 2 (p2, p3, p4)
    GP_MAC(6, 14, r10, r11, r24) GP_MAC(7, 13, r10, r11, r24) GP_MAC(8, 12, r10, r11, r24)
    // column 3 (p3, p4, p5)
    "pid_q_gain_col3:\n\t"
    GP_MAC(6, 15, r11, r24, r25) GP_MAC(7, 14, r11, r24, r25) GP_MAC(8, 13, r11, r24, r25)
    GP_MAC(9, 12, r11, r24, r25)
    // column 4 (p4, p5, p6)
    GP_MAC(7, 15, r24, r25, r26) GP_MAC(8, 14, r24, r25, r26) GP_MAC(9, 13, r24, r25, r26)
    // column 5 (p5, p6, p7)
    GP_MAC(8, 15, r25, r26, r27) GP_MAC(9, 14, r25, r26, r27)
    // column 6 (p6, p7): the sum is below 2^64
    "mul r9, r15\n\t" "add r26, r0\n\t" "adc r27, r1\n"
    "pid_q_gain_sign:\n\t"
    "sbrs r15, 7\n\t" "rjmp 1f\n\t"
    "sub r24, r6\n\t" "sbc r25, r7\n\t" "sbc r26, r8\n\t" "sbc r27, r9\n"
    "1:\n\t"
    "clr r1\n\t"
    "ret\n\t"
    ".text\n");
#undef GP_MAC
#else
// The host's C of the same three products (the AVR update calls the asm entries above directly).

// round(g x / 2^32): exact and within int32 for g < 2^31 (|g x| < 2^62).
static inline int32_t gain_mul_q32(uint32_t g, int32_t x) {
    return (int32_t)(((int64_t)g * x + ((int64_t)1 << 31)) >> 32);
}

// The same without the partial products of bytes 0..2 (columns 0..2: 6 of the 16 MULs), for the
// proportional term only: they sum to less than 3.01 * 2^32, so the result is round(g x / 2^32)
// minus 0..3 (4.6e-5 in FXQ_OUT). Not for the integral, where a one-sided error would add up.
static inline int32_t gain_mul_q32_trunc(uint32_t g, int32_t x) {
    uint32_t ux = (uint32_t)x;
    uint64_t low = 0;  // the columns left out: g_i x_j with i + j <= 2, at their weights
    for (uint8_t i = 0; i < 3; ++i)
        for (uint8_t j = 0; i + j < 3; ++j)
            low += ((uint64_t)((g >> (8 * i)) & 0xFFu) * ((ux >> (8 * j)) & 0xFFu)) << (8 * (i + j));
    return (int32_t)(((int64_t)g * x - (int64_t)low + ((int64_t)1 << 31)) >> 32);
}

// round(g x / 2^16), saturated.
static inline int32_t gain_mul_q16(uint32_t g, int32_t x) {
    return fx::sat64(((int64_t)g * x + ((int64_t)1 << 15)) >> 16);
}
#endif

#ifdef __AVR__
// Building blocks of the automatic update's asm (fixed registers; the PidQ in Y, offsets as operands).
#define PID_LD4(a, b, c, d, off) "ldd " a ", Y+" off "\n\t" "ldd " b ", Y+" off "+1\n\t" \
    "ldd " c ", Y+" off "+2\n\t" "ldd " d ", Y+" off "+3\n\t"
#define PID_ST4(off, a, b, c, d) "std Y+" off ", " a "\n\t" "std Y+" off "+1, " b "\n\t" \
    "std Y+" off "+2, " c "\n\t" "std Y+" off "+3, " d "\n\t"
// after a 32-bit add/sub: on signed overflow the sign bit is wrong: MAX if it is set, else MIN. The sign
// bit into C, every byte = -C (0xFF or 0), then d = 0x7F (C from its bit 0: MAX) or, via sec/ror, 0x80 (MIN)
#define PID_SAT(a, b, c, d, L) "brvc " L "f\n\t" "lsl " d "\n\t" "sbc " a ", " a "\n\t" \
    "mov " b ", " a "\n\t" "mov " c ", " a "\n\t" "mov " d ", " a "\n\t" "lsr " d "\n\t" "brcs " L "f\n\t" \
    "sec\n\t" "ror " d "\n" L ":\n\t"
// fx::clamp(v, out_min, out_max): v < lo ? lo : (v > hi ? hi : v); r6..r9 (g) scratch
#define PID_CLAMP(a, b, c, d, L0, L1) PID_LD4("r6", "r7", "r8", "r9", "%[omin]") \
    "cp " a ", r6\n\t" "cpc " b ", r7\n\t" "cpc " c ", r8\n\t" "cpc " d ", r9\n\t" "brge " L0 "f\n\t" \
    "mov " a ", r6\n\t" "mov " b ", r7\n\t" "mov " c ", r8\n\t" "mov " d ", r9\n\t" "rjmp " L1 "f\n" \
    L0 ":\n\t" PID_LD4("r6", "r7", "r8", "r9", "%[omax]") \
    "cp r6, " a "\n\t" "cpc r7, " b "\n\t" "cpc r8, " c "\n\t" "cpc r9, " d "\n\t" "brge " L1 "f\n\t" \
    "mov " a ", r6\n\t" "mov " b ", r7\n\t" "mov " c ", r8\n\t" "mov " d ", r9\n" L1 ":\n\t"
#endif

// The products' factors for dt (the gains' set-time products, with the division).
__attribute__((noinline)) void PidQ::set_dt(int32_t dt) {
    using namespace fx;
    // dt <= 0 (no time passed): no integral and no derivative; the gains stay >= 0 for the products
    uint32_t span = (uint32_t)dt;  // the window, d_window dt (2 dt <= 2 ms: no overflow)
    d_window = 1;
    if (dt > 0 && dt <= PID_Q_D_WINDOW_DT) {
        d_window = 2;
        span += span;
    }
    int32_t inv_dt = dt > 0 ? udiv_frac(1UL << 16, span, FXQ_DT) : 0;  // 1/span in FXQ_Z
    ki_dt = dt > 0 ? mul(ki, dt, FXQ_G + FXQ_DT - PID_Q_KIDT) : 0;
    kd_dt = mul(kd, inv_dt, FXQ_G + FXQ_Z - PID_Q_KDDT);
    dt_cached = dt;
}

// A new dt: the products' factors for it, then the update. Out of line, so that the update itself
// makes no call after which its arguments would have to survive.
int32_t PidQ::update_new_dt(int32_t sp, int32_t meas, int32_t dt) {
    set_dt(dt);
    return update(sp, meas, dt);
}

int32_t PidQ::update(int32_t sp, int32_t meas, int32_t dt) {
    using namespace fx;
    if (manual) return output;  // the history restarts at set_auto: nothing to track
    if (dt != dt_cached) return update_new_dt(sp, meas, dt);  // the loop period is constant in practice
    // three products per step: (ki dt)*err, kp*err, (kd/(w dt))*(meas w periods ago - meas), w = d_window
#ifdef __AVR__
    // The same steps as the C below, in registers: sp and meas where they arrive (r20..r23,
    // r16..r19), err in x (r12..r15) for both products by err, the sum I + P (+ D) in o (sp's
    // registers once err is formed), one load or store per field.
    register int32_t o __asm__("r20") = sp;
    register int32_t m __asm__("r16") = meas;
    __asm__ volatile(
        // err = sub(sp, meas)
        "mov r12, %A[o]\n\t" "mov r13, %B[o]\n\t" "mov r14, %C[o]\n\t" "mov r15, %D[o]\n\t"
        "sub r12, %A[m]\n\t" "sbc r13, %B[m]\n\t" "sbc r14, %C[m]\n\t" "sbc r15, %D[m]\n\t"
        PID_SAT("r12", "r13", "r14", "r15", "1")
        // integral = clamp(add(integral, gain_mul_q32(ki_dt, err)), out_min, out_max)
        PID_LD4("r6", "r7", "r8", "r9", "%[kidt]")
        "call pid_q_gain_q32\n\t"
        PID_LD4("r6", "r7", "r8", "r9", "%[integ]")
        "add r24, r6\n\t" "adc r25, r7\n\t" "adc r26, r8\n\t" "adc r27, r9\n\t"
        PID_SAT("r24", "r25", "r26", "r27", "2")
        PID_CLAMP("r24", "r25", "r26", "r27", "3", "4")
        PID_ST4("%[integ]", "r24", "r25", "r26", "r27")
        "mov %A[o], r24\n\t" "mov %B[o], r25\n\t" "mov %C[o], r26\n\t" "mov %D[o], r27\n\t"
        // o = add(integral, gain_mul_q32_trunc(kp, err))
        PID_LD4("r6", "r7", "r8", "r9", "%[kp]")
        "call pid_q_gain_q32_trunc\n\t"
        "add %A[o], r24\n\t" "adc %B[o], r25\n\t" "adc %C[o], r26\n\t" "adc %D[o], r27\n\t"
        PID_SAT("%A[o]", "%B[o]", "%C[o]", "%D[o]", "5")
        // if have_prev: o = add(o, gain_mul_q16(kd_dt, sub(past_meas[d_window - 1], meas)));
        // else past_meas[0] = meas (so that the shift below fills both with it)
        "ldd r24, Y+%[hp]\n\t" "tst r24\n\t" "brne 9f\n\t"
        PID_ST4("%[past0]", "%A[m]", "%B[m]", "%C[m]", "%D[m]")
        "rjmp 8f\n"
        "9:\n\t"  // Z = &past_meas[d_window - 1] - past0 + this: Y + 4 d_window, the field at past0 - 4
        "ldd r30, Y+%[win]\n\t" "lsl r30\n\t" "lsl r30\n\t" "clr r31\n\t" "add r30, r28\n\t" "adc r31, r29\n\t"
        "ldd r12, Z+%[past0]-4\n\t" "ldd r13, Z+%[past0]-3\n\t" "ldd r14, Z+%[past0]-2\n\t" "ldd r15, Z+%[past0]-1\n\t"
        "sub r12, %A[m]\n\t" "sbc r13, %B[m]\n\t" "sbc r14, %C[m]\n\t" "sbc r15, %D[m]\n\t"
        PID_SAT("r12", "r13", "r14", "r15", "6")
        PID_LD4("r6", "r7", "r8", "r9", "%[kddt]")
        "call pid_q_gain_q16\n\t"
        "add %A[o], r10\n\t" "adc %B[o], r11\n\t" "adc %C[o], r24\n\t" "adc %D[o], r25\n\t"
        PID_SAT("%A[o]", "%B[o]", "%C[o]", "%D[o]", "7")
        "8:\n\t"
        // output = clamp(o, out_min, out_max); past_meas = {meas, past_meas[0]}; have_prev = true
        PID_CLAMP("%A[o]", "%B[o]", "%C[o]", "%D[o]", "3", "4")
        PID_ST4("%[out]", "%A[o]", "%B[o]", "%C[o]", "%D[o]")
        PID_LD4("r6", "r7", "r8", "r9", "%[past0]")
        PID_ST4("%[past1]", "r6", "r7", "r8", "r9")
        PID_ST4("%[past0]", "%A[m]", "%B[m]", "%C[m]", "%D[m]")
        "ldi r24, 1\n\t" "std Y+%[hp], r24"
        : [o] "+r"(o)
        : [m] "r"(m), [self] "y"(this), [kp] "n"(offsetof(PidQ, kp)), [kidt] "n"(offsetof(PidQ, ki_dt)),
          [kddt] "n"(offsetof(PidQ, kd_dt)), [omin] "n"(offsetof(PidQ, out_min)),
          [omax] "n"(offsetof(PidQ, out_max)), [integ] "n"(offsetof(PidQ, integral)),
          [out] "n"(offsetof(PidQ, output)), [past0] "n"(offsetof(PidQ, past_meas)),
          [past1] "n"(offsetof(PidQ, past_meas) + 4), [hp] "n"(offsetof(PidQ, have_prev)),
          [win] "n"(offsetof(PidQ, d_window))
        : "r0", "r6", "r7", "r8", "r9", "r10", "r11", "r12", "r13", "r14", "r15", "r24", "r25", "r26",
          "r27", "r30", "r31", "memory");
    return o;
#else
    int32_t err = sub(sp, meas);
    integral = clamp(add(integral, gain_mul_q32((uint32_t)ki_dt, err)), out_min, out_max);
    int32_t o = add(integral, gain_mul_q32_trunc((uint32_t)kp, err));
    if (have_prev) o = add(o, gain_mul_q16((uint32_t)kd_dt, sub(past_meas[d_window - 1], meas)));
    else past_meas[0] = meas;  // the history starts filled with the first measurement: d = 0
    output = clamp(o, out_min, out_max);
    past_meas[1] = past_meas[0];
    past_meas[0] = meas;
    have_prev = true;
    return output;
#endif
}
