#include "kalman_q.h"

// Defaults of the paper (eq 28-29): q_angle 0.001, q_bias 0.003, r 0.03, in FXQ_P (Q30).
// round(0.001 * 2^30) = 1073742, round(0.003 * 2^30) = 3221225, round(0.03 * 2^30) = 32212255.
KalmanQ::KalmanQ() : q_angle(1073742L), q_bias(3221225L), r(32212255L), dt_cached(-1), qb_dt(0), dt24(0), p_steady(false) {
    reset();
}

void KalmanQ::reset() {
    angle = bias = rate = 0;
    P[0][0] = P[0][1] = P[1][0] = P[1][1] = 0;
    K0 = 0;
    K1 = 0;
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

// x * K1 (K1 in Q16, any sign and size): out of line, called twice per update
static __attribute__((noinline)) int32_t times_k1(int32_t x, int32_t k1) {
    uint32_t m = k1 >= 0 ? (uint32_t)k1 : (uint32_t)0 - (uint32_t)k1;
    if (m > 0xFFFFUL) return fx::mul(x, k1, 16);  // |K1| >= 1: only with extreme parameters
    int32_t p = fx::mulw(x, (uint16_t)m);
    return k1 >= 0 ? p : fx::neg(p);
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

int32_t KalmanQ::update(int32_t new_angle, int32_t new_rate, int32_t dt) {
    using namespace fx;
    if (dt != dt_cached) {  // the loop period is constant in practice: once per change
        qb_dt = mul(q_bias, dt, FXQ_DT);
        dt24 = (dt >= 0 && dt < (1L << 23) - 64) ? (uint16_t)((dt + 64) >> 7) : 0;  // dt Q24, or 0: use Q31
        dt_cached = dt;
        p_steady = false;
    }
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
}
