#include "kalman_q.h"

// Defaults of the paper (eq 28-29): q_angle 0.001, q_bias 0.003, r 0.03, in FXQ_P (Q30).
// round(0.001 * 2^30) = 1073742, round(0.003 * 2^30) = 3221225, round(0.03 * 2^30) = 32212255.
KalmanQ::KalmanQ() : q_angle(1073742L), q_bias(3221225L), r(32212255L), dt_cached(-1), qb_dt(0) {
    reset();
}

void KalmanQ::reset() {
    angle = bias = rate = 0;
    P[0][0] = P[0][1] = P[1][0] = P[1][1] = 0;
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

int32_t KalmanQ::update(int32_t new_angle, int32_t new_rate, int32_t dt) {
    using namespace fx;
    if (dt != dt_cached) {  // the loop period is constant in practice: one product saved per step
        qb_dt = mulq<FXQ_DT>(q_bias, dt);
        dt_cached = dt;
    }
    // predict
    rate = sub(new_rate, bias);
    angle = add(angle, mulq<FXQ_DT>(dt, rate));
    int32_t dtP11 = mulq<FXQ_DT>(dt, P[1][1]);
    P[0][0] = add(P[0][0], mulq<FXQ_DT>(dt, add(sub(sub(dtP11, P[0][1]), P[1][0]), q_angle)));
    P[0][1] = sub(P[0][1], dtP11);
    P[1][0] = sub(P[1][0], dtP11);
    P[1][1] = add(P[1][1], qb_dt);
    // update: S = P00 + R >= R > 0
    int32_t S = add(P[0][0], r);
    int32_t K0 = div_frac(P[0][0], S, FXQ_P);
    int32_t K1 = div_frac(P[1][0], S, FXQ_P);
    int32_t y = sub(new_angle, angle);
    angle = add(angle, mulq<FXQ_P>(K0, y));
    bias = add(bias, mulq<FXQ_P>(K1, y));
    int32_t P00t = P[0][0], P01t = P[0][1];
    P[0][0] = sub(P[0][0], mulq<FXQ_P>(K0, P00t));
    P[0][1] = sub(P[0][1], mulq<FXQ_P>(K0, P01t));
    P[1][0] = sub(P[1][0], mulq<FXQ_P>(K1, P00t));
    P[1][1] = sub(P[1][1], mulq<FXQ_P>(K1, P01t));
    return angle;
}
