#include "float_twin.h"
#include <math.h>

void KalmanF::init() {
    angle = bias = rate = 0;
    P[0][0] = P[0][1] = P[1][0] = P[1][1] = 0;
    q_angle = 0.001f; q_bias = 0.003f; r = 0.03f;
}

float KalmanF::update(float new_angle, float new_rate, float dt) {
    rate = new_rate - bias;
    angle += dt * rate;
    float dtP11 = dt * P[1][1];
    P[0][0] += dt * (dtP11 - P[0][1] - P[1][0] + q_angle);
    P[0][1] -= dtP11;
    P[1][0] -= dtP11;
    P[1][1] += q_bias * dt;
    float S = P[0][0] + r;
    float K0 = P[0][0] / S, K1 = P[1][0] / S;
    float y = new_angle - angle;
    angle += K0 * y;
    bias += K1 * y;
    float P00t = P[0][0], P01t = P[0][1];
    P[0][0] -= K0 * P00t; P[0][1] -= K0 * P01t; P[1][0] -= K1 * P00t; P[1][1] -= K1 * P01t;
    return angle;
}

void FuzzyF::init() {
    static const float kps = 3.0f, kpl = 4.5f, kds = 120.0f, kdl = 150.0f;
    const float t[9][3] = {{0, -kpl, -kdl}, {0, -kpl, -kds}, {0, -kpl, -kdl}, {0, -kps, -kdl}, {0, -kps, -kds},
                           {0, -kps, -kdl}, {0, -kpl, -kdl}, {0, -kpl, -kds}, {0, -kpl, -kdl}};
    for (uint8_t j = 0; j < 9; ++j) {
        for (uint8_t m = 0; m < 3; ++m) a[j][m] = t[j][m];
        wn[j] = 1.0f / 9.0f;
    }
    slope[0] = slope[1] = 35.0f; centre[0] = 0.2f; centre[1] = 0.35f; sigma[0] = 0.05f; sigma[1] = 0.15f;
    k1 = 0.05f; k2 = 0.01f; eta = 0.5f; delta_max = 0.6f;
    e = de = e_prev = de_prev = r = u = delta_ref = 0;
    ticks = 0;
}

void FuzzyF::errors(float phi_ref, float phi) {
    e = phi_ref - phi;
    de = ticks ? e - e_prev : 0.0f;
}

void FuzzyF::adapt() {
    r = k1 * e + k2 * de;
    if (!ticks) return;
    float g = -eta * r;
    float gm[3] = {g, g * e_prev, g * de_prev};
    for (uint8_t j = 0; j < 9; ++j)
        for (uint8_t m = 0; m < 3; ++m) a[j][m] += gm[m] * wn[j];
}

static inline float sig(float z) { return 1.0f / (1.0f + expf(-z)); }

float FuzzyF::infer() {
    float me[3], md[3];
    me[0] = sig(-slope[0] * (e + centre[0]));
    me[1] = expf(-0.5f * (e / sigma[0]) * (e / sigma[0]));
    me[2] = sig(slope[0] * (e - centre[0]));
    md[0] = sig(-slope[1] * (de + centre[1]));
    md[1] = expf(-0.5f * (de / sigma[1]) * (de / sigma[1]));
    md[2] = sig(slope[1] * (de - centre[1]));
    float w[9], sum = 0;
    for (uint8_t i = 0; i < 3; ++i)
        for (uint8_t k = 0; k < 3; ++k) { w[3 * i + k] = me[i] * md[k]; sum += w[3 * i + k]; }
    float inv = sum < 1e-9f ? 0.0f : 1.0f / sum;
    float A[3] = {0, 0, 0};
    for (uint8_t j = 0; j < 9; ++j) {
        wn[j] = inv == 0.0f ? 1.0f / 9.0f : w[j] * inv;
        for (uint8_t m = 0; m < 3; ++m) A[m] += wn[j] * a[j][m];
    }
    u = A[0] + A[1] * e + A[2] * de;
    delta_ref = u > delta_max ? delta_max : (u < -delta_max ? -delta_max : u);
    return delta_ref;
}

void FuzzyF::finish() { e_prev = e; de_prev = de; if (ticks != 0xFFFFu) ++ticks; }

void PidF::init() {
    kp = 300; ki = 100; kd = 200; out_min = -2.5f; out_max = 2.5f;
    integral = output = prev_meas = 0; have_prev = false;
}

float PidF::update(float sp, float meas, float dt) {
    float err = sp - meas;
    integral += ki * err * dt;
    integral = integral > out_max ? out_max : (integral < out_min ? out_min : integral);
    float d = have_prev ? -(meas - prev_meas) / dt : 0.0f;
    float o = kp * err + integral + kd * d;
    output = o > out_max ? out_max : (o < out_min ? out_min : o);
    prev_meas = meas; have_prev = true;
    return output;
}

void ControlStepF::init() {
    kalman.init(); fuzzy.init(); pid.init();
    phi_ref = delta_ref = out = phi = 0; decimation = 10; phase = 0; seeded = false;
    speed = imu_height = gx_prev = 0; primed = false;
}

float ControlStepF::step(int16_t ay, int16_t az, int16_t gx, int32_t enc, uint16_t dt_us) {
    return step(ay, az, gx, 0, enc, dt_us);
}

float ControlStepF::step(int16_t ay, int16_t az, int16_t gx, int16_t gz, int32_t enc, uint16_t dt_us) {
    float dt = dt_us * 1e-6f;
    float rate = gx * (1.0f / 131.0f);
    float acc;
    if (speed != 0 || imu_height != 0) {  // accel_roll.py: A = (v psi' + h phi'') / g, psi' = -gz sec(phi)
        float sec = 1.0f + 0.5f * phi * phi;
        float a = -speed * gz * (1.0f / 131.0f) * sec;
        if (primed) a += imu_height * (rate - gx_prev) / dt;
        gx_prev = rate;
        primed = true;
        a *= 0.017453292f / 9.80665f;
        acc = atan2f(ay + a * az, az - a * ay) * 57.29578f;
    } else {
        acc = atan2f((float)ay, (float)az) * 57.29578f;
    }
    if (!seeded) { kalman.angle = acc; seeded = true; }
    phi = kalman.update(acc, rate, dt) * 0.017453292f;
    if (phase == 0) {
        fuzzy.errors(phi_ref, phi); fuzzy.adapt(); fuzzy.infer(); fuzzy.finish();
        delta_ref = fuzzy.delta_ref;
    }
    if (++phase >= decimation) phase = 0;
    out = pid.update(delta_ref, enc * (6.2831853f / 800.0f), dt);
    return out;
}
