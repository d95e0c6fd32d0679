// extern "C" API of the core for host tests (ctypes) and test programs. Objects live in memory the
// caller provides (size from *_size()); values are the raw Q words of fixed.h, setters take doubles.
#ifndef FX_CORE_API_H
#define FX_CORE_API_H
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

int32_t fxc_qinfo(int32_t which);  // 0 DEG, 1 P, 2 DT, 3 RAD, 4 A, 5 K, 6 Z, 7 W, 8 G, 9 OUT, 10 DRATE

int32_t fxc_atan2_deg(int32_t y, int32_t x);
uint16_t fxc_sigmoid(int32_t z_q16);
uint16_t fxc_gauss(int32_t t_q16);
int32_t fxc_mul(int32_t a, int32_t b, int32_t shift);
int32_t fxc_add(int32_t a, int32_t b);
int32_t fxc_sub(int32_t a, int32_t b);
int32_t fxc_mulw(int32_t a, uint16_t w);
int32_t fxc_div_frac(int32_t num, int32_t den, int32_t frac);

uint16_t fxc_kalman_size(void);
void fxc_kalman_init(void* k);
int32_t fxc_kalman_set_params(void* k, double q_angle, double q_bias, double r);
void fxc_kalman_set_angle(void* k, int32_t angle);
int32_t fxc_kalman_update(void* k, int32_t new_angle, int32_t new_rate, int32_t dt);
void fxc_kalman_state(const void* k, int32_t out[7]);  // angle, bias, rate, P00, P01, P10, P11

uint16_t fxc_fuzzy_size(void);
void fxc_fuzzy_init(void* f, int32_t critic);
void fxc_fuzzy_reset(void* f);
int32_t fxc_fuzzy_set_membership(void* f, int32_t input, double slope, double centre, double sigma);
int32_t fxc_fuzzy_set_critic(void* f, double k1, double k2, double eta);
int32_t fxc_fuzzy_set_delta_max(void* f, double delta_max);
int32_t fxc_fuzzy_set_a_max(void* f, double a_max);
int32_t fxc_fuzzy_set_consequent(void* f, int32_t j, int32_t m, double value);
int32_t fxc_fuzzy_step(void* f, int32_t phi_ref, int32_t phi);
// the low-speed extension: a tick with the roll rate (FXQ_DEG) and steering angle (FXQ_RAD); form, speed, T;
// the schedule in force: ext, k_delta, g_e, g_de (FXQ_K), the gyro de's factor T pi/180 2^30
int32_t fxc_fuzzy_step_ext(void* f, int32_t phi_ref, int32_t phi, int32_t rate, int32_t steer);
int32_t fxc_fuzzy_set_form(void* f, int32_t form);
int32_t fxc_fuzzy_set_speed(void* f, double v_mps);
int32_t fxc_fuzzy_set_outer_period(void* f, int32_t dt_us, int32_t decimation);
void fxc_fuzzy_schedule(const void* f, int32_t out[5]);
void fxc_fuzzy_consequents(const void* f, int32_t out[27]);
void fxc_fuzzy_wn(const void* f, uint16_t out[9]);
void fxc_fuzzy_state(const void* f, int32_t out[4]);  // e, de, r, u

uint16_t fxc_pid_size(void);
void fxc_pid_init(void* p);
int32_t fxc_pid_set_gains(void* p, double kp, double ki, double kd);
int32_t fxc_pid_set_limits(void* p, double out_min, double out_max);
void fxc_pid_reset(void* p);
void fxc_pid_set_manual(void* p, int32_t output);
void fxc_pid_set_auto(void* p);
int32_t fxc_pid_update(void* p, int32_t sp, int32_t meas, int32_t dt);
int32_t fxc_pid_integral(const void* p);

uint16_t fxc_step_size(void);
void fxc_step_init(void* s);
void fxc_step_reset(void* s);
void* fxc_step_kalman(void* s);  // the embedded objects, for their setters and state
void* fxc_step_fuzzy(void* s);
void* fxc_step_pid(void* s);
int32_t fxc_step_set_decimation(void* s, int32_t n);
int32_t fxc_step_set_phi_ref(void* s, double phi_ref_rad);
int32_t fxc_step_set_gyro_scale(void* s, double lsb_per_dps);
int32_t fxc_step_set_counts_per_rev(void* s, double counts);
int32_t fxc_step_set_loop_period(void* s, int32_t dt_us);  // 1..65535, else FX_ERR_RANGE
int32_t fxc_step(void* s, int32_t ay, int32_t az, int32_t gx, int32_t enc, int32_t dt_us);
void fxc_step_state(const void* s, int32_t out[6]);  // phi_acc(deg), phi, delta, delta_ref, out, outer
// accelerometer-roll compensation (accel_roll_q.h)
int32_t fxc_step_set_speed(void* s, double v_mps);
int32_t fxc_step_set_imu_height(void* s, double h_m);
int32_t fxc_step_gz(void* s, int32_t ay, int32_t az, int32_t gx, int32_t gz, int32_t enc, int32_t dt_us);
void* fxc_step_accel(void* s);
uint16_t fxc_accel_size(void);
void fxc_accel_init(void* a);
void fxc_accel_reset(void* a);
int32_t fxc_accel_set_params(void* a, double v_mps, double h_m);
int32_t fxc_accel_update(void* a, int32_t ay, int32_t az, int32_t gx, int32_t gz, int32_t phi_prev, int32_t dt_us);
int32_t fxc_accel_a_over_g(const void* a);  // A of the last update, Q28

#ifdef __cplusplus
}
#endif
#endif
