// Cycle benchmark of the core on the ATmega328P (run on simavr): each stage and one whole control
// step, fixed point and float, timed with Timer1 at prescaler 1 (one count per CPU cycle) minus the
// cost of an empty measurement. Prints "cycles <stage> <fixed> <float>" lines (worst case over a
// realistic run), then "done". Stages are timed on their own objects fed with the same signals.
// The first step is reported on its own (control_step_first): it seeds the filter and computes every
// constant cached per loop period (dt), which the later steps reuse; the worst cases of every stage
// are over the other 399 steps. An outer tick's step starts the fuzzy tick, whose slices run on the
// steps that follow (control_step_inner). Then "phase <k> <cycles>": the fixed step's worst case at
// each step k of the outer period (k = 0: the outer tick), and "stack_margin <bytes>": RAM the stack
// never reached (the host rejects a run without margin: its figures would be corrupt).
#include <math.h>
#include "avr_io.h"
#include "float_twin.h"
#include "../core/control_step.h"

#include "bench_inputs.h"  // Timer1 cycle counter, the synthetic sensor words

static float ar_gx_prev_f;

// The same in float (accel_roll.py's formula): A = (v psi' + h phi'') / g, atan2(ay + A az, az - A ay).
static float accel_comp_f(int16_t ay, int16_t az, float gx, float gz, float phi_prev, float dt) {
    float x2 = phi_prev * phi_prev;
    float sec = 1.0f + 0.5f * x2;
    float a = (-2.778f * gz * sec + 0.4f * (gx - ar_gx_prev_f) / dt) * (0.0174533f / 9.80665f);
    ar_gx_prev_f = gx;
    return atan2f(ay + a * az, az - a * ay) * 57.29578f;
}

enum { ST_ATAN, ST_KALMAN, ST_INFER, ST_CRITIC, ST_PID, ST_STEP, ST_STEP_INNER, ST_ACCEL_COMP, ST_KALMAN_STEADY, ST_STEP_FIRST, ST_STEP_COMP, ST_STEP_ALL, ST_N };
// Stage names in flash: a stack that runs into .bss corrupts the figures silently (see run_fixed).
#ifdef __AVR__
#define NAME_READ_CHAR(p) ((char)pgm_read_byte(p))
#define NAME_READ_PTR(p) ((const char*)pgm_read_word(p))
#else
#define NAME_READ_CHAR(p) (*(p))
#define NAME_READ_PTR(p) (*(p))
#endif
static const char N_ATAN[] FX_PROGMEM = "accel_roll";
static const char N_KALMAN[] FX_PROGMEM = "kalman";
static const char N_INFER[] FX_PROGMEM = "membership_inference";
static const char N_CRITIC[] FX_PROGMEM = "critic_update";
static const char N_PID[] FX_PROGMEM = "pid";
static const char N_STEP[] FX_PROGMEM = "control_step";
static const char N_INNER[] FX_PROGMEM = "control_step_inner";
static const char N_COMP[] FX_PROGMEM = "accel_roll_compensated";
static const char N_KSTEADY[] FX_PROGMEM = "kalman_steady";
static const char N_FIRST[] FX_PROGMEM = "control_step_first";
static const char N_STEP_COMP[] FX_PROGMEM = "control_step_compensated";
static const char N_STEP_ALL[] FX_PROGMEM = "control_step_all_rules";
static const char* const NAMES[ST_N] FX_PROGMEM = {N_ATAN, N_KALMAN, N_INFER, N_CRITIC, N_PID, N_STEP, N_INNER, N_COMP, N_KSTEADY,
                                                   N_FIRST, N_STEP_COMP, N_STEP_ALL};
static void puts_flash(const char* p) {
    for (char c = NAME_READ_CHAR(p); c; c = NAME_READ_CHAR(++p)) io_putc(c);
}
static uint16_t worst[ST_N][2];
static uint16_t overhead;
static uint16_t phase_worst[10];  // fixed control step, worst per step of the outer period (phase 0: outer tick)
static uint8_t cur_phase;

static bool first;  // the first step: the whole step goes to ST_STEP_FIRST, the stages are not counted

#define MEASURE(stage, which, code)                       \
    do {                                                  \
        T_START();                                        \
        code;                                             \
        uint16_t t_ = (uint16_t)(T_READ() - overhead);    \
        uint8_t st_ = (uint8_t)(stage);                   \
        if (first) { st_ = ST_STEP_FIRST; if ((stage) != ST_STEP) t_ = 0; } \
        if (t_ > worst[st_][which]) worst[st_][which] = t_; \
        if (!first && (which) == 0 && ((stage) == ST_STEP || (stage) == ST_STEP_INNER) && t_ > phase_worst[cur_phase]) \
            phase_worst[cur_phase] = t_; \
    } while (0)

// The fixed and the float objects together (1,830 B of .data/.bss) left the stack ~200 B of the 2 KiB:
// it ran into the ControlStep and overwrote its gyro and encoder scales (and at times its cached dt)
// on every step, so the step ran on garbage constants. Each pass now owns its objects as locals: the
// two sets use the same RAM in turn (margin ~600 B). Both passes see the same inputs (the generator
// restarts), and each chain feeds only itself.
// The Kalman filter once its covariance has reached its fixed point (about 2,600 steps of 1 ms with
// the default parameters: KalmanQ skips the covariance and the gains from then on): worst of the
// last 100 of 2,600 more steps, on the same noisy inputs.
template <class K, class T>
static void kalman_steady(K& k, T dt, uint8_t which) {
    uint32_t lcg = 12345;
    Inputs in;
    first = false;
    for (uint16_t i = 0; i < 2600; ++i) {
        make_inputs(i, &lcg, &in);
        T ang = (T)k.angle + (T)(in.noise / 64), rate = (T)in.noise;
        if (i < 2500) k.update(ang, rate, dt);
        else MEASURE(ST_KALMAN_STEADY, which, k.update(ang, rate, dt));
    }
}

static __attribute__((noinline)) void run_fixed() {
    ControlStep cs;
    cs.set_loop_period(1000);  // as the firmware does where it sets the loop rate: the first step computes no per-dt constant
    KalmanQ kq;
    FuzzyQ fq;
    PidQ pq;
    AccelRollQ arq;  // the compensated accelerometer roll (accel_roll_q.h), on at the bench's 10 km/h
    arq.set_speed(2.778);
    arq.set_imu_height(0.4);
    uint32_t lcg = 12345;
    int32_t phase_q = 0;
    int32_t delta_ref_q = 0;
    Inputs in;
    for (uint16_t i = 0; i < 400; ++i) {
        make_inputs(i, &lcg, &in);
        bool outer = (phase_q == 0);
        first = (i == 0);
        cur_phase = (uint8_t)phase_q;
        MEASURE(outer ? ST_STEP : ST_STEP_INNER, 0, cs.step(in.ay, in.az, in.gx, in.enc, 1000));
        int32_t acc_q = 0;
        MEASURE(ST_ATAN, 0, acc_q = fx::atan2_deg(in.ay, in.az));
        {
            int32_t gz_q = (int32_t)in.noise * 4096L, phi_prev_q = fx::mul(kq.angle, 1199381129L, 30);
            volatile int32_t comp_q;
            int32_t gx_q = fx::mul(in.gx, 8196502L, 8);  // outside the measurement: not the stage's work
            MEASURE(ST_ACCEL_COMP, 0, comp_q = arq.update(in.ay, in.az, gx_q, gz_q, phi_prev_q, 1000));
            (void)comp_q;
        }
        int32_t rate_q = fx::mul(in.gx, 8196502L, 8);
        if (i == 0) kq.set_angle(acc_q);
        MEASURE(ST_KALMAN, 0, kq.update(acc_q, rate_q, 2147484L));
        if (outer) {
            int32_t phi_q = fx::mul(kq.angle, 1199381129L, 30);
            fq.errors(0, phi_q);
            MEASURE(ST_CRITIC, 0, fq.adapt());
            MEASURE(ST_INFER, 0, delta_ref_q = fq.infer());
            fq.finish();
        }
        int32_t delta_q = fx::mul(in.enc, 539721508L, 8);
        MEASURE(ST_PID, 0, pq.update(delta_ref_q, delta_q, 2147484L));
        if (++phase_q >= 10) phase_q = 0;
    }
    kalman_steady(kq, (int32_t)2147484L, 0);
}

// Two more whole-step rows, each its own pass (its objects reuse the RAM of the others), worst of every
// step but the first (outer tick or not); the yaw rate gz is read only when the compensation is on:
// - control_step_compensated: as a bike runs it, the accelerometer roll compensated for the lateral
//   acceleration (speed 10 km/h, IMU 0.4 m high, a small yaw rate);
// - control_step_all_rules: the fuzzy tick's worst case, memberships so wide (slope 0.5, sigma 4 rad:
//   the setters' limits) that all 9 rules fire on every tick, so that no zero-weight rule is skipped in
//   the critic update or the inference.
template <class C>
static void run_whole_steps(C& c, uint8_t stage, uint8_t which) {
    uint32_t lcg = 12345;
    Inputs in;
    for (uint16_t i = 0; i < 400; ++i) {
        make_inputs(i, &lcg, &in);
        first = false;
        int16_t gz = (int16_t)(in.noise / 4);
        if (i == 0) c.step(in.ay, in.az, in.gx, gz, in.enc, 1000);
        else MEASURE(stage, which, c.step(in.ay, in.az, in.gx, gz, in.enc, 1000));
    }
}
static __attribute__((noinline)) void run_fixed_compensated() {
    ControlStep c;
    c.set_speed(2.778);
    c.set_imu_height(0.4);
    c.set_loop_period(1000);
    run_whole_steps(c, ST_STEP_COMP, 0);
}
static __attribute__((noinline)) void run_float_compensated() {
    ControlStepF c;
    c.init();
    c.speed = 2.778f;
    c.imu_height = 0.4f;
    run_whole_steps(c, ST_STEP_COMP, 1);
}
static __attribute__((noinline)) void run_fixed_all_rules() {
    ControlStep c;
    c.set_loop_period(1000);
    c.fuzzy.set_membership(FX_INPUT_E, 0.5, 0.2, 4.0);
    c.fuzzy.set_membership(FX_INPUT_DE, 0.5, 0.35, 4.0);
    run_whole_steps(c, ST_STEP_ALL, 0);
}
static __attribute__((noinline)) void run_float_all_rules() {
    ControlStepF c;
    c.init();
    for (uint8_t k = 0; k < 2; ++k) { c.fuzzy.slope[k] = 0.5f; c.fuzzy.sigma[k] = 4.0f; }
    run_whole_steps(c, ST_STEP_ALL, 1);
}

static __attribute__((noinline)) void run_float() {
    ControlStepF csf;
    KalmanF kf;
    FuzzyF ff;
    PidF pf;
    csf.init(); kf.init(); ff.init(); pf.init();
    ar_gx_prev_f = 0;
    uint32_t lcg = 12345;
    int32_t phase_q = 0;
    float delta_ref_f = 0;
    Inputs in;
    for (uint16_t i = 0; i < 400; ++i) {
        make_inputs(i, &lcg, &in);
        bool outer = (phase_q == 0);
        first = (i == 0);
        MEASURE(outer ? ST_STEP : ST_STEP_INNER, 1, csf.step(in.ay, in.az, in.gx, in.enc, 1000));
        float acc_f = 0;
        MEASURE(ST_ATAN, 1, acc_f = atan2f((float)in.ay, (float)in.az) * 57.29578f);
        {
            float gz_f = in.noise * (1.0f / 1024.0f), phi_prev_f = kf.angle * 0.017453292f;
            volatile float comp_f;
            float gx_f = in.gx * (1.0f / 131.0f);
            MEASURE(ST_ACCEL_COMP, 1, comp_f = accel_comp_f(in.ay, in.az, gx_f, gz_f, phi_prev_f, 0.001f));
            (void)comp_f;
        }
        float rate_f = in.gx * (1.0f / 131.0f);
        if (i == 0) kf.angle = acc_f;
        MEASURE(ST_KALMAN, 1, kf.update(acc_f, rate_f, 0.001f));
        if (outer) {
            float phi_f = kf.angle * 0.017453292f;
            ff.errors(0.0f, phi_f);
            MEASURE(ST_CRITIC, 1, ff.adapt());
            MEASURE(ST_INFER, 1, delta_ref_f = ff.infer());
            ff.finish();
        }
        float delta_f = in.enc * (6.2831853f / 800.0f);
        MEASURE(ST_PID, 1, pf.update(delta_ref_f, delta_f, 0.001f));
        if (++phase_q >= 10) phase_q = 0;
    }
    kalman_steady(kf, 0.001f, 1);
}

#ifdef __AVR__
// Stack guard: the free RAM between the end of .bss and the stack is painted before the passes; the
// bytes still painted afterwards are the stack's margin, reported so that the host rejects a run
// whose stack reached the data (bench_cycles.py).
extern uint8_t __heap_start;
static const uint8_t PAINT = 0xA5;
static void paint_free_ram() {
    uint8_t* sp = (uint8_t*)SP;
    for (uint8_t* p = &__heap_start; p < sp - 16; ++p) *p = PAINT;
}
static uint16_t stack_margin() {
    uint16_t n = 0;
    for (const uint8_t* p = &__heap_start; *p == PAINT && p < (const uint8_t*)RAMEND; ++p) ++n;
    return n;
}
#else
static void paint_free_ram() {}
static uint16_t stack_margin() { return 0xFFFF; }
#endif

int main() {
    io_init();
    timer_init();
    {
        T_START();
        uint16_t t = T_READ();
        overhead = t;
    }
    paint_free_ram();
    run_fixed();
    run_float();
    run_fixed_compensated();
    run_float_compensated();
    run_fixed_all_rules();
    run_float_all_rules();
    for (uint8_t k = 0; k < 10; ++k) {
        io_puts("phase ");
        io_putl(k);
        io_putc(' ');
        io_putl(phase_worst[k]);
        io_putc('\n');
    }
    io_puts("stack_margin ");
    io_putl(stack_margin());
    io_putc('\n');
    io_puts("overhead ");
    io_putl(overhead);
    io_putc('\n');
    for (uint8_t s = 0; s < ST_N; ++s) {
        io_puts("cycles ");
        puts_flash(NAME_READ_PTR(&NAMES[s]));
        io_putc(' ');
        io_putl(worst[s][0]);
        io_putc(' ');
        io_putl(worst[s][1]);
        io_putc('\n');
    }
    io_puts("done\n");
    io_end();
    return 0;
}
