// Accelerometer roll of a moving, steering bike with the lateral acceleration removed, in fixed point.
// Reference: hil_sim/control/accel_roll.py (AccelRoll), step for step; the derivation is there and in
// docs/controllers.md. With A = (v psi' + h phi'') / g:
//     phi_acc = atan2(ay + A az, az - A ay),   psi' = -gz sec(phi_prev),   phi'' = (gx - gx_prev) / dt
// (unfiltered: the Kalman filter averages its noise; a low-pass lags it, docs/controllers.md).
// Speed 0 and height 0 (the defaults) switch it off: then it is exactly atan2_deg(ay, az), at no cost.
#ifndef FX_ACCEL_ROLL_Q_H
#define FX_ACCEL_ROLL_Q_H
#include "fixed.h"

class AccelRollQ {
public:
    // Off (both gains 0: the plain atan2), the state reset()'s (FX_CTOR: fixed.h).
    FX_CTOR AccelRollQ()
        : k_yaw(0), k_h(0), gx_prev(0), a_over_g(0), primed(false), compensating(false), dt_us_cached(0), k_h_dt(0) {}
    void reset();                           // forget the previous gyro rate
    int8_t set_speed(double v_mps);         // forward speed, [0, 20] m/s
    int8_t set_imu_height(double h_m);      // IMU height above the ground, [0, 2] m
    // ay, az: raw accelerometer words; gx, gz: bias-corrected rates (FXQ_DEG deg/s); phi_prev: the
    // filtered roll of the previous step (FXQ_RAD); dt_us: the time step.
    // Returns the roll in FXQ_DEG.
    int32_t update(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev, uint16_t dt_us);
    // speed or height set: update() compensates (else it is the plain atan2_deg(ay, az))
    bool enabled() const { return compensating; }
    // update() when enabled() (ControlStep tests it itself)
    int32_t update_compensated(int16_t ay, int16_t az, int32_t gx, int32_t gz, int32_t phi_prev, uint16_t dt_us);
    // k_h / dt for dt_us (1..65535) ahead of the updates (ControlStep::set_loop_period); an update at
    // another dt recomputes it
    void set_dt(uint16_t dt_us);

    int32_t k_yaw;      // -v * (pi/180) / g: A per deg/s of gz, Q34 (psi' = -gz sec(phi))
    int32_t k_h;        // h * (pi/180) / g: A per deg/s^2 of roll acceleration, Q38
    int32_t gx_prev;    // FXQ_DEG
    int32_t a_over_g;   // A of the last compensated step (kept while off), FXQ_RAD (Q28)
    bool primed;        // gx_prev holds a rate
    bool compensating;  // (k_yaw | k_h) != 0, kept by the setters (a flag: one byte for the step to test)
private:
    uint16_t dt_us_cached;
    int32_t k_h_dt;     // k_h / dt: A per deg/s of gyro change in one step, Q28
    void update_compensating();  // the flag from the gains (one copy for both setters)
};

#endif
