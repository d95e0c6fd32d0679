#include "core_api.h"
#include "control_step.h"

extern "C" {

int32_t fxc_qinfo(int32_t w) {
    static const int8_t q[] = {FXQ_DEG, FXQ_P, FXQ_DT, FXQ_RAD, FXQ_A, FXQ_K, FXQ_Z, FXQ_W, FXQ_G, FXQ_OUT, FXQ_DRATE};
    return (w >= 0 && w < (int32_t)sizeof(q)) ? q[w] : -1;
}

int32_t fxc_atan2_deg(int32_t y, int32_t x) { return fx::atan2_deg(y, x); }
uint16_t fxc_sigmoid(int32_t z) { return fx::sigmoid(z); }
uint16_t fxc_gauss(int32_t t) { return fx::gauss(t); }
int32_t fxc_mul(int32_t a, int32_t b, int32_t s) { return (s >= 1 && s <= 62) ? fx::mul(a, b, (uint8_t)s) : 0; }
int32_t fxc_add(int32_t a, int32_t b) { return fx::add(a, b); }
int32_t fxc_sub(int32_t a, int32_t b) { return fx::sub(a, b); }
int32_t fxc_mulw(int32_t a, uint16_t w) { return fx::mulw(a, w); }
int32_t fxc_div_frac(int32_t n, int32_t d, int32_t f) {
    return (d > 0 && f >= 0 && f <= 31) ? fx::div_frac(n, d, (uint8_t)f) : 0;
}

// The objects are trivially copyable (no virtuals, no owned memory): assigning a freshly constructed
// one into the caller's bytes is how they are initialized (no placement new on avr-libc).
uint16_t fxc_kalman_size(void) { return sizeof(KalmanQ); }
void fxc_kalman_init(void* k) { *(KalmanQ*)k = KalmanQ(); }
int32_t fxc_kalman_set_params(void* k, double a, double b, double r) { return ((KalmanQ*)k)->set_params(a, b, r); }
void fxc_kalman_set_angle(void* k, int32_t a) { ((KalmanQ*)k)->set_angle(a); }
int32_t fxc_kalman_update(void* k, int32_t a, int32_t r, int32_t dt) { return ((KalmanQ*)k)->update(a, r, dt); }
void fxc_kalman_state(const void* kv, int32_t o[7]) {
    const KalmanQ* k = (const KalmanQ*)kv;
    o[0] = k->angle; o[1] = k->bias; o[2] = k->rate;
    o[3] = k->P[0][0]; o[4] = k->P[0][1]; o[5] = k->P[1][0]; o[6] = k->P[1][1];
}

uint16_t fxc_fuzzy_size(void) { return sizeof(FuzzyQ); }
void fxc_fuzzy_init(void* f, int32_t critic) { *(FuzzyQ*)f = FuzzyQ(critic != 0); }
void fxc_fuzzy_reset(void* f) { ((FuzzyQ*)f)->reset(); }
int32_t fxc_fuzzy_set_membership(void* f, int32_t i, double s, double c, double g) {
    return (i < 0 || i > 1) ? FX_ERR_INDEX : ((FuzzyQ*)f)->set_membership((uint8_t)i, s, c, g);
}
int32_t fxc_fuzzy_set_critic(void* f, double a, double b, double c) { return ((FuzzyQ*)f)->set_critic(a, b, c); }
int32_t fxc_fuzzy_set_delta_max(void* f, double v) { return ((FuzzyQ*)f)->set_delta_max(v); }
int32_t fxc_fuzzy_set_a_max(void* f, double v) { return ((FuzzyQ*)f)->set_a_max(v); }
int32_t fxc_fuzzy_set_consequent(void* f, int32_t j, int32_t m, double v) {
    return (j < 0 || j > 8 || m < 0 || m > 2) ? FX_ERR_INDEX : ((FuzzyQ*)f)->set_consequent((uint8_t)j, (uint8_t)m, v);
}
int32_t fxc_fuzzy_step(void* f, int32_t r, int32_t p) { return ((FuzzyQ*)f)->step(r, p); }
int32_t fxc_fuzzy_step_ext(void* f, int32_t r, int32_t p, int32_t rate, int32_t steer) {
    return ((FuzzyQ*)f)->step(r, p, rate, steer);
}
int32_t fxc_fuzzy_set_form(void* f, int32_t form) { return form < 0 || form > 255 ? FX_ERR_RANGE : ((FuzzyQ*)f)->set_form((uint8_t)form); }
int32_t fxc_fuzzy_set_speed(void* f, double v) { return ((FuzzyQ*)f)->set_speed(v); }
int32_t fxc_fuzzy_set_outer_period(void* f, int32_t dt_us, int32_t decimation) {
    if (dt_us < 1 || dt_us > 65535 || decimation < 1 || decimation > 100) return FX_ERR_RANGE;
    ((FuzzyQ*)f)->set_outer_period((uint16_t)dt_us, (uint8_t)decimation);
    return FX_OK;
}
void fxc_fuzzy_schedule(const void* fv, int32_t o[5]) {
    const FuzzyQ* f = (const FuzzyQ*)fv;
    o[0] = f->ext; o[1] = f->k_delta; o[2] = f->g_e; o[3] = f->g_de; o[4] = f->kT;
}
void fxc_fuzzy_consequents(const void* fv, int32_t o[27]) {
    const FuzzyQ* f = (const FuzzyQ*)fv;
    for (uint8_t j = 0; j < 9; ++j)
        for (uint8_t m = 0; m < 3; ++m) o[3 * j + m] = f->a[j][m];
}
void fxc_fuzzy_wn(const void* fv, uint16_t o[9]) {
    for (uint8_t j = 0; j < 9; ++j) o[j] = ((const FuzzyQ*)fv)->wn[j];
}
void fxc_fuzzy_state(const void* fv, int32_t o[4]) {
    const FuzzyQ* f = (const FuzzyQ*)fv;
    o[0] = f->e; o[1] = f->de; o[2] = f->r; o[3] = f->u;
}

uint16_t fxc_pid_size(void) { return sizeof(PidQ); }
void fxc_pid_init(void* p) { *(PidQ*)p = PidQ(); }
int32_t fxc_pid_set_gains(void* p, double a, double b, double c) { return ((PidQ*)p)->set_gains(a, b, c); }
int32_t fxc_pid_set_limits(void* p, double a, double b) { return ((PidQ*)p)->set_limits(a, b); }
void fxc_pid_reset(void* p) { ((PidQ*)p)->reset(); }
void fxc_pid_set_manual(void* p, int32_t o) { ((PidQ*)p)->set_manual(o); }
void fxc_pid_set_auto(void* p) { ((PidQ*)p)->set_auto(); }
int32_t fxc_pid_update(void* p, int32_t sp, int32_t m, int32_t dt) { return ((PidQ*)p)->update(sp, m, dt); }
int32_t fxc_pid_integral(const void* p) { return ((const PidQ*)p)->integral; }

uint16_t fxc_step_size(void) { return sizeof(ControlStep); }
void fxc_step_init(void* s) { *(ControlStep*)s = ControlStep(); }
void fxc_step_reset(void* s) { ((ControlStep*)s)->reset(); }
void* fxc_step_kalman(void* s) { return &((ControlStep*)s)->kalman; }
void* fxc_step_fuzzy(void* s) { return &((ControlStep*)s)->fuzzy; }
void* fxc_step_pid(void* s) { return &((ControlStep*)s)->pid; }
int32_t fxc_step_set_decimation(void* s, int32_t n) {
    return (n < 1 || n > 100) ? FX_ERR_RANGE : ((ControlStep*)s)->set_decimation((uint8_t)n);
}
int32_t fxc_step_set_phi_ref(void* s, double v) { return ((ControlStep*)s)->set_phi_ref(v); }
int32_t fxc_step_set_gyro_scale(void* s, double v) { return ((ControlStep*)s)->set_gyro_scale(v); }
int32_t fxc_step_set_counts_per_rev(void* s, double v) { return ((ControlStep*)s)->set_counts_per_rev(v); }
int32_t fxc_step_set_loop_period(void* s, int32_t dt_us) {
    return (dt_us < 1 || dt_us > 65535) ? FX_ERR_RANGE : ((ControlStep*)s)->set_loop_period((uint16_t)dt_us);
}
int32_t fxc_step(void* s, int32_t ay, int32_t az, int32_t gx, int32_t enc, int32_t dt_us) {
    // the core's types: int16 sensor words, 1..65535 us
    if (dt_us < 1) dt_us = 1;
    if (dt_us > 65535) dt_us = 65535;
    return ((ControlStep*)s)->step((int16_t)fx::clamp(ay, -32768, 32767), (int16_t)fx::clamp(az, -32768, 32767),
                                   (int16_t)fx::clamp(gx, -32768, 32767), enc, (uint16_t)dt_us);
}
void fxc_step_state(const void* sv, int32_t o[6]) {
    const ControlStep* s = (const ControlStep*)sv;
    o[0] = s->phi_acc; o[1] = s->phi; o[2] = s->delta; o[3] = s->delta_ref; o[4] = s->out; o[5] = s->outer_tick;
}

int32_t fxc_step_set_speed(void* s, double v) { return ((ControlStep*)s)->set_speed(v); }
int32_t fxc_step_set_imu_height(void* s, double h) { return ((ControlStep*)s)->set_imu_height(h); }
static int16_t word(int32_t v) { return (int16_t)fx::clamp(v, -32768, 32767); }
static uint16_t dt_word(int32_t dt_us) { return (uint16_t)fx::clamp(dt_us, 1, 65535); }
int32_t fxc_step_gz(void* s, int32_t ay, int32_t az, int32_t gx, int32_t gz, int32_t enc, int32_t dt_us) {
    return ((ControlStep*)s)->step(word(ay), word(az), word(gx), word(gz), enc, dt_word(dt_us));
}
void* fxc_step_accel(void* s) { return &((ControlStep*)s)->accel; }
uint16_t fxc_accel_size(void) { return sizeof(AccelRollQ); }
void fxc_accel_init(void* a) { *(AccelRollQ*)a = AccelRollQ(); }
void fxc_accel_reset(void* a) { ((AccelRollQ*)a)->reset(); }
int32_t fxc_accel_set_params(void* av, double v, double h) {
    AccelRollQ* a = (AccelRollQ*)av;
    AccelRollQ keep = *a;  // all or nothing: a rejected value stores neither
    int8_t err = a->set_speed(v);
    if (!err) err = a->set_imu_height(h);
    if (err) *a = keep;
    return err;
}
int32_t fxc_accel_update(void* a, int32_t ay, int32_t az, int32_t gx, int32_t gz, int32_t phi_prev, int32_t dt_us) {
    return ((AccelRollQ*)a)->update(word(ay), word(az), gx, gz, phi_prev, dt_word(dt_us));
}
int32_t fxc_accel_a_over_g(const void* a) { return ((const AccelRollQ*)a)->a_over_g; }

}  // extern "C"
