#include "pid_q.h"

// Defaults: the paper's simulation gains 300/100/200 (FXQ_G) and limits +-2.5 N m (the bench motor's
// stall torque); the bike firmware sets its own.
PidQ::PidQ()
    : kp(314572800L), ki(104857600L), kd(209715200L), out_min(-163840L), out_max(163840L),
      dt_cached(-1), ki_dt(0), kd_dt(0) {
    reset();
}

static bool finite_in(double v, double lo, double hi, int8_t* err) {
    if (!(v == v) || v > 1e30 || v < -1e30) { *err = FX_ERR_NONFINITE; return false; }
    if (v < lo || v > hi) { *err = FX_ERR_RANGE; return false; }
    return true;
}

int8_t PidQ::set_gains(double p, double i, double d) {
    int8_t err = FX_OK;
    if (!finite_in(p, 0.0, 2000.0, &err) || !finite_in(i, 0.0, 2000.0, &err) ||
        !finite_in(d, 0.0, 2000.0, &err))
        return err;
    fx::from_real(p, FXQ_G, &kp);
    fx::from_real(i, FXQ_G, &ki);
    fx::from_real(d, FXQ_G, &kd);
    dt_cached = -1;  // the cached ki*dt and kd/dt follow the gains
    return FX_OK;
}

int8_t PidQ::set_limits(double lo, double hi) {
    int8_t err = FX_OK;
    if (!finite_in(lo, -30000.0, 30000.0, &err) || !finite_in(hi, -30000.0, 30000.0, &err)) return err;
    if (!(lo < hi)) return FX_ERR_RANGE;
    fx::from_real(lo, FXQ_OUT, &out_min);
    fx::from_real(hi, FXQ_OUT, &out_max);
    integral = fx::clamp(integral, out_min, out_max);
    output = fx::clamp(output, out_min, out_max);
    return FX_OK;
}

void PidQ::reset() {
    integral = fx::clamp(0, out_min, out_max);
    output = integral;
    prev_meas = 0;
    have_prev = false;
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

int32_t PidQ::update(int32_t sp, int32_t meas, int32_t dt) {
    using namespace fx;
    if (manual) {
        prev_meas = meas;
        have_prev = true;
        return output;
    }
    if (dt != dt_cached) {  // the loop period is constant in practice: once per change of dt or gains
        int32_t inv_dt = dt > 0 ? udiv_frac(1UL << 16, (uint32_t)dt, FXQ_DT) : 0;  // (1/dt) in FXQ_Z
        ki_dt = mul(ki, dt, FXQ_G + FXQ_DT - PID_Q_KIDT);
        kd_dt = mul(kd, inv_dt, FXQ_G + FXQ_Z - PID_Q_KDDT);
        dt_cached = dt;
    }
    // three products per step: kp*err, (ki dt)*err, (kd/dt)*(meas - prev_meas)
    int32_t err = sub(sp, meas);
    integral = clamp(add(integral, mulq<PID_Q_KIDT + FXQ_RAD - FXQ_OUT>(ki_dt, err)), out_min, out_max);
    int32_t dterm = 0;
    if (have_prev) dterm = neg(mulq<PID_Q_KDDT + FXQ_RAD - FXQ_OUT>(kd_dt, sub(meas, prev_meas)));
    output = clamp(add(add(mulq<FXQ_G + FXQ_RAD - FXQ_OUT>(kp, err), integral), dterm), out_min, out_max);
    prev_meas = meas;
    have_prev = true;
    return output;
}
