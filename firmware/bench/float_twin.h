// The same control step in single-precision float (the AVR's double is a float too): the comparison
// for the cycle benchmark. Same structure and order of operations as firmware/core, libm for exp/atan2.
#ifndef FLOAT_TWIN_H
#define FLOAT_TWIN_H
#include <stdint.h>

struct KalmanF {
    float angle, bias, rate, P[2][2], q_angle, q_bias, r;
    void init();
    float update(float new_angle, float new_rate, float dt);
};

struct FuzzyF {
    float a[9][3], wn[9], e, de, e_prev, de_prev, r, u, delta_ref;
    float slope[2], centre[2], sigma[2], k1, k2, eta, delta_max;
    uint16_t ticks;
    void init();
    void errors(float phi_ref, float phi);
    void adapt();
    float infer();
    void finish();
};

struct PidF {
    float kp, ki, kd, out_min, out_max, integral, output, prev_meas;
    bool have_prev;
    void init();
    float update(float sp, float meas, float dt);
};

struct ControlStepF {
    KalmanF kalman;
    FuzzyF fuzzy;
    PidF pid;
    float phi_ref, delta_ref, out, phi;
    float speed, imu_height, gx_prev;  // the compensated accelerometer roll (off while both are 0)
    uint8_t decimation, phase;
    bool seeded, primed;
    void init();
    float step(int16_t ay, int16_t az, int16_t gx, int32_t enc, uint16_t dt_us);
    float step(int16_t ay, int16_t az, int16_t gx, int16_t gz, int32_t enc, uint16_t dt_us);
};

#endif
