// Two-state roll / gyro-bias Kalman filter (paper eq 25-36, TKJ scalar form) in fixed point.
// Units as the reference hil_sim/control/kalman.py: deg, deg/s, s. Time is passed in.
#ifndef FX_KALMAN_Q_H
#define FX_KALMAN_Q_H
#include "fixed.h"

class KalmanQ {
public:
    // The state reset()'s (FX_CTOR: fixed.h), the parameters the paper's (eq 28-29): q_angle 0.001,
    // q_bias 0.003, r 0.03 in FXQ_P (Q30): round(0.001 * 2^30) = 1073742, 3221225, 32212255.
    FX_CTOR KalmanQ()
        : angle(0), bias(0), rate(0), P{{0, 0}, {0, 0}}, q_angle(1073742L), q_bias(3221225L), r(32212255L), K0(0),
          K1(0), dt_cached(-1), qb_dt(0), dt24(0), k1_mag(0), k1_neg(false), k1_large(false), p_steady(false) {}
    void reset();                                 // angle, bias, P to zero; parameters kept
    void set_angle(int32_t angle_deg_q);          // FXQ_DEG; bias and P kept
    // q_angle, q_bias per second, r in deg^2; each finite and in (0, 1]
    int8_t set_params(double q_angle, double q_bias, double r_measure);
    // one predict + update. new_angle, new_rate in FXQ_DEG, dt in FXQ_DT (s). Returns the angle.
    int32_t update(int32_t new_angle_deg_q, int32_t new_rate_dps_q, int32_t dt_q);
    // the per-dt constants ahead of the first update at that dt (ControlStep::set_loop_period): the same
    // bits as computing them in update(), without their cost in the first step
    void prepare_dt(int32_t dt_q) { if (dt_q != dt_cached) set_dt(this, dt_q); }

    int32_t angle, bias, rate;   // FXQ_DEG
    int32_t P[2][2];             // FXQ_P; P[1][0] == P[0][1] (symmetric, updated once)
    int32_t q_angle, q_bias, r;  // FXQ_P
    uint16_t K0;                 // gain of the last update, Q16 in [0, 1)
    int32_t K1;                  // Q16
private:
    void update_covariance(int32_t dt, uint16_t dt24);  // portable form (the host's)
    static void set_dt(KalmanQ* k, int32_t dt);
    int32_t dt_cached, qb_dt;    // q_bias*dt for the cached dt
    uint16_t dt24;               // the cached dt in Q24 if below 2^-8 s, else 0
    uint16_t k1_mag;             // |K1| when below 1, else 0 (the AVR's 32x16 product)
    bool k1_neg;                 // K1 < 0
    // |K1| >= 1 (a flag that is 0 by default: the firmware's zero-initialized ControlStep needs no code for it)
    bool k1_large;
    // P reached its fixed point for the cached dt and parameters (an update left it unchanged): P and
    // the gains depend on nothing else, so every later update would compute the same ones again
    bool p_steady;
};

#endif
