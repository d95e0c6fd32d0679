#include "settings.h"
#include "app.h"
#include "hal.h"
#include "proto/link.h"
#include "reference.h"
#include "sensor.h"
#include "tick.h"

namespace settings {
namespace {
TickValues v_;
bool adaptation_on = true;

// The parameters that are a TickValues uint16_t as they are: (parameter id, the field's offset)
const uint8_t U16[][2] FX_PROGMEM = {
    {PROTO_PARAM_MOTOR_DUTY_LIMIT, __builtin_offsetof(TickValues, duty_limit)},
    {PROTO_PARAM_MOTOR_SLEW_LIMIT, __builtin_offsetof(TickValues, slew_limit)},
    {PROTO_PARAM_TELEMETRY_DIVIDER, __builtin_offsetof(TickValues, telemetry_divider)},
    {PROTO_PARAM_MAX_OVERRUNS, __builtin_offsetof(TickValues, max_overruns)},
    {PROTO_PARAM_HIL_TIMEOUT_MS, __builtin_offsetof(TickValues, hil_timeout_ms)},
    {PROTO_PARAM_MOTOR_TEST_DUTY, __builtin_offsetof(TickValues, test_duty)},
    {PROTO_PARAM_MOTOR_TEST_MAX_COUNTS, __builtin_offsetof(TickValues, test_max_counts)},
};

// Applies parameter id to the subsystem it configures. FX_OK, or the core setter's error.
int8_t apply(uint8_t id) {
    ControlStep& ctl = app::ctl;
    const Params& params = app::params;
    float v = params.get(id);
    int32_t iv = fx::f32_int(v);  // an integer parameter's value (no float conversion: fixed.h)
    switch (id) {
    case PROTO_PARAM_PID_KP: case PROTO_PARAM_PID_KI: case PROTO_PARAM_PID_KD:
        return ctl.pid.set_gains(params.get(PROTO_PARAM_PID_KP), params.get(PROTO_PARAM_PID_KI),
                                 params.get(PROTO_PARAM_PID_KD));
    case PROTO_PARAM_ETA: case PROTO_PARAM_CRITIC_K1: case PROTO_PARAM_CRITIC_K2:
        return ctl.fuzzy.set_critic(params.get(PROTO_PARAM_CRITIC_K1), params.get(PROTO_PARAM_CRITIC_K2),
                                    params.get(PROTO_PARAM_ETA));
    case PROTO_PARAM_MF_E_CENTRE: case PROTO_PARAM_MF_E_SLOPE: case PROTO_PARAM_MF_E_SIGMA:
        return ctl.fuzzy.set_membership(FX_INPUT_E, params.get(PROTO_PARAM_MF_E_SLOPE),
                                        params.get(PROTO_PARAM_MF_E_CENTRE), params.get(PROTO_PARAM_MF_E_SIGMA));
    case PROTO_PARAM_MF_DE_CENTRE: case PROTO_PARAM_MF_DE_SLOPE: case PROTO_PARAM_MF_DE_SIGMA:
        return ctl.fuzzy.set_membership(FX_INPUT_DE, params.get(PROTO_PARAM_MF_DE_SLOPE),
                                        params.get(PROTO_PARAM_MF_DE_CENTRE), params.get(PROTO_PARAM_MF_DE_SIGMA));
    case PROTO_PARAM_DELTA_MAX: return ctl.fuzzy.set_delta_max(v);
    case PROTO_PARAM_ADAPTATION: adaptation_on = iv != 0; return FX_OK;
    case PROTO_PARAM_LOOP_RATE_HZ:
        if (!hal::tick_init((uint16_t)iv)) return FX_ERR_RANGE;
        ctl.set_loop_period(hal::tick_period_us());  // the core's per-dt constants now, not in a step
        tick::resync();
        reference::prepare();
        // fall through: the stale limit is in ticks
    case PROTO_PARAM_IMU_TIMEOUT_MS: {
        uint32_t t = (uint32_t)params.get_int(PROTO_PARAM_IMU_TIMEOUT_MS) * hal::tick_rate() / 1000u;
        sensor::set_stale_ticks(t < 2 ? 2 : (uint16_t)t);
        return FX_OK;
    }
    case PROTO_PARAM_OUTER_DECIMATION: return ctl.set_decimation((uint8_t)iv);
    case PROTO_PARAM_FALL_LIMIT_DEG: v_.fall_limit_q = deg_to_rad_q(v); return FX_OK;
    case PROTO_PARAM_ARM_ROLL_LIMIT_DEG: v_.arm_limit_q = deg_to_rad_q(v); return FX_OK;
    case PROTO_PARAM_IMU_DLPF: sensor::set_dlpf((uint8_t)iv); return FX_OK;
    case PROTO_PARAM_KALMAN_Q_ANGLE: case PROTO_PARAM_KALMAN_Q_BIAS: case PROTO_PARAM_KALMAN_R:
        return ctl.kalman.set_params(params.get(PROTO_PARAM_KALMAN_Q_ANGLE), params.get(PROTO_PARAM_KALMAN_Q_BIAS),
                                     params.get(PROTO_PARAM_KALMAN_R));
    case PROTO_PARAM_STEER_COUNTS_PER_REV: return ctl.set_counts_per_rev(v);
    case PROTO_PARAM_SPEED_MPS: return ctl.set_speed(v);  // the compensated roll and the extension's schedule
    case PROTO_PARAM_CONTROLLER_FORM: return ctl.fuzzy.set_form((uint8_t)iv);  // 0 the paper's, 1 ours
    case PROTO_PARAM_IMU_HEIGHT_M: return ctl.set_imu_height(v);
    case PROTO_PARAM_IMU_ADDRESS: sensor::set_address((uint8_t)iv); return FX_OK;
    case PROTO_PARAM_IMU_YAW_DEG: case PROTO_PARAM_IMU_UPSIDE_DOWN:
        sensor::set_mount((uint8_t)((uint16_t)params.get_int(PROTO_PARAM_IMU_YAW_DEG) / 90u),
                          params.get_int(PROTO_PARAM_IMU_UPSIDE_DOWN) != 0);
        return FX_OK;
    case PROTO_PARAM_ENCODER_REVERSE: v_.encoder_reverse = iv != 0; return FX_OK;
    case PROTO_PARAM_MOTOR_REVERSE: v_.motor_reverse = iv != 0; return FX_OK;
    default:
        // the plain 16-bit integers the tick reads, by table (a case each was 20 B)
        for (uint8_t k = 0; k < sizeof U16 / sizeof U16[0]; k++)
            if (FX_READ_U8(&U16[k][0]) == id) *(uint16_t*)((uint8_t*)&v_ + FX_READ_U8(&U16[k][1])) = (uint16_t)iv;
        return FX_OK;
    }
}

// Checks beyond the schema's: what this firmware can do with the value.
uint8_t firmware_check(uint8_t id, float v) {
    uint16_t rate = hal::tick_rate(), div = v_.telemetry_divider;
    if (id == PROTO_PARAM_LOOP_RATE_HZ) rate = (uint16_t)fx::f32_int(v);          // (both integral and in
    else if (id == PROTO_PARAM_TELEMETRY_DIVIDER) div = (uint16_t)fx::f32_int(v);  // range: checked first)
    if (div != 0 && rate > (uint32_t)PROTO_MAX_TELEMETRY_HZ * div) return PROTO_ERROR_OUT_OF_RANGE;  // no room
    return 0;
}
}  // namespace

const TickValues& values() { return v_; }
bool adaptation() { return adaptation_on; }

uint8_t set(uint8_t id, float v) {
    Params& params = app::params;
    uint8_t err = proto_param_check(id, v, app::safety.armed);
    if (!err) err = firmware_check(id, v);
    if (!err) {
        float old = params.get(id);
        params.put(id, v);
        if (apply(id) != FX_OK) {  // the core refused it after all: put the old value back
            params.put(id, old);
            apply(id);
            err = PROTO_ERROR_OUT_OF_RANGE;
        }
    }
    return err;
}

uint8_t set_consequents(uint8_t rule, const int32_t a[3], uint8_t* detail) {
    if (app::safety.armed) return PROTO_ERROR_BAD_STATE;
    if (rule > 8) return PROTO_ERROR_BAD_ARGUMENT;
    const int32_t limit = 500L << FXQ_A;  // FuzzyQ::set_consequent's +-500, and load_eeprom's check
    for (uint8_t k = 0; k < 3; k++) {
        *detail = k;
        if (a[k] > limit || a[k] < -limit) return PROTO_ERROR_OUT_OF_RANGE;
    }
    for (uint8_t k = 0; k < 3; k++) app::ctl.fuzzy.a_init[rule][k] = app::ctl.fuzzy.a[rule][k] = a[k];
    *detail = 0;
    return 0;
}

void apply_all() {
    for (uint8_t i = 0; i < PROTO_PARAM_COUNT; i++) apply(i);
}

void load_defaults() {
    app::params.load_defaults();
    apply_all();
}

// Callers pass documented values only (parameter and field ranges: a few hundred degrees at most, well
// inside FXQ_RAD's +-8 rad after saturation); 0 rather than an unwritten value should one ever be refused.
int32_t deg_to_rad_q(float deg) {
    int32_t q = 0;
    fx::f32_mul(deg, 1199381129L, 36 - FXQ_RAD, &q);  // deg round(pi / 180 2^36) / 2^36, rounded once
    return q;
}

}  // namespace settings
