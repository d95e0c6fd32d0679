// One whole control step: accelerometer roll + Kalman -> outer fuzzy (every `decimation` steps) -> PID.
// The outer fuzzy tick is spread over FX_FUZZY_SLICES steps from the outer tick on (one slice per
// step); its delta_ref applies from the step that completes it (see step()).
// Inputs are the raw sensor words (MPU6050 counts, encoder counts) and the time step in microseconds,
// so the drivers only read registers; nothing here reads a clock.
#ifndef FX_CONTROL_STEP_H
#define FX_CONTROL_STEP_H
#include "fixed.h"
#include "kalman_q.h"
#include "fuzzy_q.h"
#include "pid_q.h"
#include "accel_roll_q.h"

class ControlStep {
public:
    // Decimation 10, the MPU6050's 131 LSB/(deg/s) (gyro_k: 1/131 deg/s in Q30) and 800 counts per
    // revolution (enc_k: 2 pi / 800 rad in Q36), the state reset()'s. FX_CTOR (fixed.h): constexpr in
    // the firmware build (a static instance constant-initialized, no constructor code); the firmware's own
    // instance is zero-initialized and gets these defaults from its boot (firmware/src/app.cpp).
    FX_CTOR ControlStep()
        : phi_ref(0), phi_acc(0), phi(0), delta(0), delta_ref(0), out(0), dt_q(0), decimation(10), phase(0),
          outer_tick(false), seeded(false), dt_us_cached(0), gyro_k(8196502L), enc_k(539721508L), in_enc(0), in_ay(0),
          in_az(0), in_gx(0), in_gz(0), in_dt_us(0), kalman(), fuzzy(), pid(), accel() {}
    void reset();                              // filter, controller state, consequents, PID
    int8_t set_decimation(uint8_t n);          // outer ticks every n steps, 1..100
    int8_t set_phi_ref(double phi_ref_rad);    // |phi_ref| <= 1.5 rad
    int8_t set_gyro_scale(double lsb_per_dps); // MPU6050: 131 at +-250 deg/s; (1, 1000]
    int8_t set_counts_per_rev(double counts);  // steering encoder counts per revolution (x4 decoding)
    // Accelerometer-roll compensation (accel_roll_q.h); both 0 (the default): the plain atan2(ay, az).
    int8_t set_speed(double v_mps);            // forward speed, [0, 20] m/s (live)
    int8_t set_imu_height(double h_m);         // IMU height above the ground, [0, 2] m
    // The loop period ahead, 1..65535 us: every constant the step caches per dt (its FXQ_DT dt, the
    // Kalman's q_bias*dt and Q24 dt, the PID's ki*dt and kd/dt, the compensated roll's k_h/dt) is
    // computed here, so that a step at dt_us computes none of them (the first one included); a step
    // at another dt recomputes them. Kept across reset() and the gain setters. FX_ERR_RANGE for 0.
    int8_t set_loop_period(uint16_t dt_us);

    // ay, az: accelerometer Y (left), Z (up); gx: gyro X (forward) = roll rate; enc: steering counts;
    // dt_us: time since the previous step (1..65535 us). Returns the PID output (FXQ_OUT).
    int32_t step(int16_t ay, int16_t az, int16_t gx, int32_t enc, uint16_t dt_us) {
        return step(ay, az, gx, 0, enc, dt_us);
    }
    // The same with the Z gyro (yaw rate; chip Z up), which the compensation needs.
    int32_t step(int16_t ay, int16_t az, int16_t gx, int16_t gz, int32_t enc, uint16_t dt_us) {
        in_ay = ay;
        in_az = az;
        in_gx = gx;
        in_gz = gz;
        in_enc = enc;
        in_dt_us = dt_us;
        return run_step();
    }

    // The step's own scalars first: on the AVR they are then within reach of displacement addressing
    // (offsets below 64 from the object), which saves a pointer computation per access.
    int32_t phi_ref;        // FXQ_RAD
    int32_t phi_acc;        // FXQ_DEG: accelerometer roll of the last step
    int32_t phi;            // FXQ_RAD: filtered roll of the last step
    int32_t delta;          // FXQ_RAD: steering angle of the last step
    int32_t delta_ref;      // FXQ_RAD: held between outer ticks (updated when the fuzzy tick completes)
    int32_t out;            // FXQ_OUT
    int32_t dt_q;           // FXQ_DT for dt_us_cached
    uint8_t decimation, phase;
    bool outer_tick;        // whether the last step started an outer tick (sampled phi for the fuzzy)
    bool seeded;            // first step seeds the filter with the accelerometer roll (TKJ practice)
private:
    uint16_t dt_us_cached;
    int32_t gyro_k;         // deg/s per LSB in Q30 (FXQ_DEG + 8 bits)
    int32_t enc_k;          // rad per count in Q36 (FXQ_RAD + 8 bits)
    void set_dt(uint16_t dt_us);
    int32_t run_step();     // step() on the inputs below
    int32_t accel_compensated();
    int32_t in_enc;         // the inputs of the step in progress
    int16_t in_ay, in_az, in_gx, in_gz;
    uint16_t in_dt_us;
public:
    KalmanQ kalman;
    FuzzyQ fuzzy;
    PidQ pid;
    AccelRollQ accel;
};

#endif
