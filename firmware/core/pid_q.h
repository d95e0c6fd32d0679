// Steering PID with the Arduino PID library's behaviour, time passed in. Contract:
// hil_sim/control/pid.py. Setpoint and measurement in FXQ_RAD, output in FXQ_OUT, dt in FXQ_DT.
#ifndef FX_PID_Q_H
#define FX_PID_Q_H
#include "fixed.h"

#define PID_Q_KIDT 20   // ki*dt: ki <= 2000 times dt <= 65 ms fits; the products share kp's shift
#define PID_Q_KDDT 4    // kd/dt: kd <= 2000 over dt >= 16 us fits (saturates beyond)
// The derivative's window: the most periods, up to two, that fit in 2 ms (at least one). Two at 1 kHz,
// one at 500 Hz and slower. Why: on an 800-count encoder one count in 1 ms is a derivative kick twice
// the 2 ms one, which made the 1 kHz loop chatter with the gains tuned at 500 Hz (docs/controllers.md).
#define PID_Q_D_WINDOW_DT 2147484L  // FXQ_DT of 1 ms (ControlStep's dt for 1000 us): two periods fit

class PidQ {
public:
    // The paper's simulation gains 300/100/200 (FXQ_G) and limits +-2.5 N m (the bench motor's stall
    // torque), the state reset()'s; the bike firmware sets its own (FX_CTOR: fixed.h).
    FX_CTOR PidQ()
        : kp(314572800L), ki(104857600L), kd(209715200L), out_min(-163840L), out_max(163840L), integral(0),
          output(0), past_meas{0, 0}, have_prev(false), manual(false), d_window(1), dt_cached(-1), ki_dt(0),
          kd_dt(0) {}
    int8_t set_gains(double kp, double ki, double kd);      // each finite, in [0, 2000]
    int8_t set_limits(double out_min, double out_max);      // finite, |.| <= 30000, min < max
    void reset();
    void set_manual(int32_t output);                        // FXQ_OUT, clamped
    void set_auto();                                        // bumpless
    // out of line: the AVR body needs Y for the object, which a caller inlining it may not spare
    __attribute__((noinline)) int32_t update(int32_t sp, int32_t meas, int32_t dt);
    // ki*dt, the derivative's window and kd/(window dt) for dt (FXQ_DT) ahead of the updates
    // (ControlStep::set_loop_period): an update at that dt then computes none of them (one at another
    // dt still works: it recomputes them)
    void set_dt(int32_t dt);

    int32_t kp, ki, kd;           // FXQ_G
    int32_t out_min, out_max;     // FXQ_OUT
    int32_t integral, output;     // FXQ_OUT
    int32_t past_meas[2];         // FXQ_RAD: the last update's measurement, the one before
    bool have_prev, manual;       // have_prev false: the next update fills past_meas with its own
    uint8_t d_window;             // the derivative's window in periods (1 or 2), set with the dt
    // the cache for the last dt (set by update; public only so that the class is standard-layout
    // and the AVR update's asm can address the fields by offsetof)
    int32_t dt_cached;
    int32_t ki_dt;                // ki*dt for the cached dt, PID_Q_KIDT (+-2048, LSB 9.5e-7)
    int32_t kd_dt;                // kd/(d_window dt) for the cached dt, PID_Q_KDDT (+-1.3e8, LSB 0.06)
private:
    __attribute__((noinline)) int32_t update_new_dt(int32_t sp, int32_t meas, int32_t dt);
};

#endif
