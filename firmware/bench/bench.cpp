// Cycle benchmark of the core on the ATmega328P (run on simavr): each stage and one whole control
// step, fixed point and float, timed with Timer1 at prescaler 1 (one count per CPU cycle) minus the
// cost of an empty measurement. Prints "cycles <stage> <fixed> <float>" lines (worst case over a
// realistic run), then "done". Stages are timed on their own objects fed with the same signals.
// The first step is reported on its own (control_step_first): it seeds the filter and computes every
// constant cached per loop period (dt), which the later steps reuse; the worst cases of every stage
// are over the other 399 steps. An outer tick's step starts the fuzzy tick, whose slices run on the
// steps that follow (control_step_inner).
#include <math.h>
#include "avr_io.h"
#include "float_twin.h"
#include "../core/control_step.h"

#ifdef __AVR__
#define T_START() (TCNT1 = 0)
#define T_READ() (TCNT1)
static void timer_init() { TCCR1A = 0; TCCR1B = (1 << CS10); }
#else
#define T_START() ((void)0)
#define T_READ() (0)
static void timer_init() {}
#endif

static ControlStep cs;
static ControlStepF csf;
static KalmanQ kq;
static KalmanF kf;
static FuzzyQ fq;
static FuzzyF ff;
static PidQ pq;
static PidF pf;

static AccelRollQ arq;   // the compensated accelerometer roll (accel_roll_q.h), on at the bench's 10 km/h
static float ar_gx_prev_f;

// The same in float (accel_roll.py's formula): A = (v psi' + h phi'') / g, atan2(ay + A az, az - A ay).
static float accel_comp_f(int16_t ay, int16_t az, float gx, float gz, float phi_prev, float dt) {
    float x2 = phi_prev * phi_prev;
    float sec = 1.0f + 0.5f * x2;
    float a = (-2.778f * gz * sec + 0.4f * (gx - ar_gx_prev_f) / dt) * (0.0174533f / 9.80665f);
    ar_gx_prev_f = gx;
    return atan2f(ay + a * az, az - a * ay) * 57.29578f;
}

enum { ST_ATAN, ST_KALMAN, ST_INFER, ST_CRITIC, ST_PID, ST_STEP, ST_STEP_INNER, ST_ACCEL_COMP, ST_STEP_FIRST, ST_N };
// Stage names in flash: the bench's RAM is tight (all the fixed and float objects at once), and a stack
// that runs into .bss corrupts the figures silently.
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
static const char N_FIRST[] FX_PROGMEM = "control_step_first";
static const char* const NAMES[ST_N] FX_PROGMEM = {N_ATAN, N_KALMAN, N_INFER, N_CRITIC, N_PID, N_STEP, N_INNER, N_COMP,
                                                   N_FIRST};
static void puts_flash(const char* p) {
    for (char c = NAME_READ_CHAR(p); c; c = NAME_READ_CHAR(++p)) io_putc(c);
}
static uint16_t worst[ST_N][2];
static uint16_t overhead;

static bool first;  // the first step: the whole step goes to ST_STEP_FIRST, the stages are not counted

#define MEASURE(stage, which, code)                       \
    do {                                                  \
        T_START();                                        \
        code;                                             \
        uint16_t t_ = (uint16_t)(T_READ() - overhead);    \
        uint8_t st_ = (uint8_t)(stage);                   \
        if (first) { st_ = ST_STEP_FIRST; if ((stage) != ST_STEP) t_ = 0; } \
        if (t_ > worst[st_][which]) worst[st_][which] = t_; \
    } while (0)

// a tilted bike falling back: deterministic synthetic sensor words around phi0 = -15 deg
static volatile int16_t in_ay, in_az, in_gx;
static volatile int32_t in_enc;

int main() {
    io_init();
    timer_init();
    {
        T_START();
        uint16_t t = T_READ();
        overhead = t;
    }
    csf.init(); kf.init(); ff.init(); pf.init();
    arq.set_speed(2.778);
    arq.set_imu_height(0.4);
    uint32_t lcg = 12345;
    int32_t phase_q = 0;
    float delta_ref_f = 0;
    int32_t delta_ref_q = 0;
    for (uint16_t i = 0; i < 400; ++i) {
        lcg = lcg * 1103515245UL + 12345UL;
        int16_t noise = (int16_t)((lcg >> 16) & 0x1FF) - 256;
        // roll sweeps between -15 and +5 deg: ay = g sin(phi), az = g cos(phi) in 16384 LSB/g
        int32_t phi_centi = -1500 + (int32_t)(i % 200) * 10;
        float ph = phi_centi * 0.01f * 0.0174533f;
        in_ay = (int16_t)(16384.0f * sinf(ph)) + noise;
        in_az = (int16_t)(16384.0f * cosf(ph)) - noise / 2;
        in_gx = (int16_t)(1310 + noise);
        in_enc = (int32_t)(i % 50) - 25;
        int16_t ay = in_ay, az = in_az, gx = in_gx;
        int32_t enc = in_enc;
        bool outer = (phase_q == 0);
        first = (i == 0);

        MEASURE(outer ? ST_STEP : ST_STEP_INNER, 0, cs.step(ay, az, gx, enc, 1000));
        MEASURE(outer ? ST_STEP : ST_STEP_INNER, 1, csf.step(ay, az, gx, enc, 1000));

        int32_t acc_q = 0;
        float acc_f = 0;
        MEASURE(ST_ATAN, 0, acc_q = fx::atan2_deg(ay, az));
        MEASURE(ST_ATAN, 1, acc_f = atan2f((float)ay, (float)az) * 57.29578f);
        {
            int32_t gz_q = (int32_t)noise * 4096L, phi_prev_q = fx::mul(kq.angle, 1199381129L, 30);
            float gz_f = noise * (1.0f / 1024.0f), phi_prev_f = kf.angle * 0.017453292f;
            volatile int32_t comp_q;
            volatile float comp_f;
            MEASURE(ST_ACCEL_COMP, 0, comp_q = arq.update(ay, az, fx::mul(gx, 8196502L, 8), gz_q, phi_prev_q, 1000));
            MEASURE(ST_ACCEL_COMP, 1, comp_f = accel_comp_f(ay, az, gx * (1.0f / 131.0f), gz_f, phi_prev_f, 0.001f));
            (void)comp_q;
            (void)comp_f;
        }
        int32_t rate_q = fx::mul(gx, 8196502L, 8);
        float rate_f = gx * (1.0f / 131.0f);
        if (i == 0) { kq.set_angle(acc_q); kf.angle = acc_f; }
        MEASURE(ST_KALMAN, 0, kq.update(acc_q, rate_q, 2147484L));
        MEASURE(ST_KALMAN, 1, kf.update(acc_f, rate_f, 0.001f));
        if (outer) {
            int32_t phi_q = fx::mul(kq.angle, 1199381129L, 30);
            float phi_f = kf.angle * 0.017453292f;
            fq.errors(0, phi_q);
            ff.errors(0.0f, phi_f);
            MEASURE(ST_CRITIC, 0, fq.adapt());
            MEASURE(ST_CRITIC, 1, ff.adapt());
            MEASURE(ST_INFER, 0, delta_ref_q = fq.infer());
            MEASURE(ST_INFER, 1, delta_ref_f = ff.infer());
            fq.finish();
            ff.finish();
        }
        int32_t delta_q = fx::mul(enc, 539721508L, 8);
        float delta_f = enc * (6.2831853f / 800.0f);
        MEASURE(ST_PID, 0, pq.update(delta_ref_q, delta_q, 2147484L));
        MEASURE(ST_PID, 1, pf.update(delta_ref_f, delta_f, 0.001f));
        if (++phase_q >= 10) phase_q = 0;
    }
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
