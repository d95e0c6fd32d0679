#include "app.h"
#include <math.h>
#include "control_step.h"
#include "hal.h"
#include "mpu6050.h"
#include "params.h"
#include "pins.h"
#include "proto/link.h"
#include "safety.h"

#ifndef BIKE_HIL
#define BIKE_HIL 0
#endif

namespace app {
namespace {

// Gyro bias calibration at start: CAL_SAMPLES consecutive samples whose X-gyro spread stays within
// CAL_SPREAD_LSB (2 deg/s: the bike is held still); restarted on motion, failed after CAL_TIMEOUT_S.
const uint16_t CAL_SAMPLES = 256;  // mean256() divides by it
const int16_t CAL_SPREAD_LSB = 262;
const uint8_t CAL_TIMEOUT_S = 3;
const uint16_t IMU_RETRY_TICKS = 250;  // re-probe an absent MPU6050 this often (while disarmed)

ControlStep ctl;
Params params;
Safety safety;
mpu6050::Mpu6050 imu(MPU6050_ADDR);
ProtoSender tx;
void on_msg(const ProtoMsg* m, void* ctx);
ProtoReceiver rx(on_msg, 0);

uint8_t mode = PROTO_MODE_BALANCE;
// The roll reference of TRACK, in integers on the tick: SET_MODE converts its floats once (prepare_reference).
struct Reference {
    uint8_t shape;
    float freq_hz, delay_s;         // as commanded (kept to re-derive the tick values at another loop rate)
    int32_t ref_q, amp_q;           // FXQ_RAD (MANUAL: ref_q is the steering angle)
    uint32_t phase, phase_inc;      // sine phase, 2^32 = one turn; per tick
    uint32_t delay_ticks, ticks;    // STEP: ticks from the command until ref_q applies; ticks since the command
} ref;

bool imu_init_ok, imu_ok, calibrated;
bool adaptation_param = true;  // the `adaptation` parameter; the critic learns only when adapting() too
int16_t gyro_bias_lsb;
int16_t gyro_z_bias_lsb;  // yaw gyro bias, for the accelerometer-roll compensation (same still window)
int32_t cal_sum_z;
uint16_t cal_n, cal_ticks;
int32_t cal_sum;
int16_t cal_min, cal_max;
mpu6050::Sample last_sample;
uint16_t same_ticks, stale_ticks, retry_ticks;

uint32_t last_tick, tick_no;
uint32_t tick_ms;           // millis() at the start of the current control step (TELEMETRY.time_ms)
uint16_t overruns, telem_phase;
uint8_t load_max_half_pct;  // the longest whole tick since the last TELEMETRY, 0.5 % of the period
bool reboot_pending;        // REBOOT acknowledged: reset once the ACK has left the TX ring
int16_t duty_signed;        // last motor output, signed duty counts (slew limit)
int32_t fall_limit_q, arm_limit_q;  // FXQ_RAD
// Integer parameters the tick reads, converted once by apply() (not a float conversion per tick)
uint16_t duty_limit, slew_limit, tel_divider, max_overruns, hil_timeout_ms;

uint8_t dump_param = 0xFF;  // next PARAM_VALUE of a PARAM_GET 255, 0xFF: none
uint8_t dump_cons = 0xFF, dump_cons_end;

#if BIKE_HIL
bool hil_pending;
ProtoHilSensor hil_in;
uint32_t hil_last_ms;
bool hil_seen;
#endif

// ------------------------------------------------------------------ sending
uint8_t txbuf[PROTO_TX_MAX_ENCODED + 1];

void send(uint8_t id, const void* msg) {
    uint8_t n = tx.encode(id, msg, txbuf, sizeof txbuf);
    if (n) hal::serial_write(txbuf, n);
}

void send_ack(const ProtoMsg* m) {
    ProtoAck a = {m->id, m->seq};
    send(PROTO_ID_ACK, &a);
}

void send_error(const ProtoMsg* m, uint8_t code, uint8_t detail) {
    ProtoError e = {m->id, m->seq, code, detail};
    send(PROTO_ID_ERROR, &e);
}

void send_param(uint8_t id) {
    ProtoParamValue v = {id, PROTO_PARAM_COUNT, params.get(id)};
    send(PROTO_ID_PARAM_VALUE, &v);
}

void send_version(uint16_t nonce) {
    ProtoVersion v;
    v.nonce = nonce;
    v.protocol_version = PROTO_VERSION;
    v.schema_hash = PROTO_SCHEMA_HASH;
    v.fw_major = FW_VERSION_MAJOR;
    v.fw_minor = FW_VERSION_MINOR;
    v.fw_patch = FW_VERSION_PATCH;
    v.variant = BIKE_HIL ? PROTO_VARIANT_HIL : PROTO_VARIANT_BIKE;
    v.loop_rate_hz = hal::tick_rate();
    v.reset_cause = hal::reset_cause();
    v.param_source = params.source;
    v.uptime_ms = hal::millis_now();
    v.param_count = PROTO_PARAM_COUNT;
    send(PROTO_ID_VERSION, &v);
}

void send_consequents(uint8_t group) {
    ProtoConsequents c;
    c.group = group;
    for (uint8_t k = 0; k < 9; k++) {
        uint8_t j = (uint8_t)(3 * group + k / 3);
        c.a[k] = (float)ctl.fuzzy.a[j][k % 3] * (1.0f / 4194304.0f);  // FXQ_A = 22
    }
    send(PROTO_ID_CONSEQUENTS, &c);
}

// round((q << pre) * w / 2^31) saturated to int16: the scaled TELEMETRY fields from the core's fixed-point
// values. pre (a saturating left shift) and w in [2^15, 2^16) bring each scale to w / 2^31. One 32x16
// hardware product, no float (the float form, (float)q * k and lroundf, took about 1,300 cycles a field).
int16_t scaled(int32_t q, uint16_t w, uint8_t pre = 0) {
    uint32_t m = q < 0 ? (uint32_t)0 - (uint32_t)q : (uint32_t)q;
    if (m > (0x7FFFFFFFUL >> pre)) return q < 0 ? (int16_t)-32768 : (int16_t)32767;  // far beyond the field
    m = fx::umul32x16_hi(m << pre, w, 0);               // m w / 2^16: the core's 8-MUL product
    m = ((m + 0x4000UL) << 1) >> 16;                    // round(m / 2^15): a 1-bit shift and a word move
    if (q < 0) return m >= 32768UL ? (int16_t)-32768 : -(int16_t)m;
    return m >= 32767UL ? (int16_t)32767 : (int16_t)m;
}

// Scales as w / 2^31 after q << pre:
//   FXQ_DEG (Q22) deg -> 0.01 deg:    100 / 2^22 = 51200 / 2^31             pre 0 (exact)
//   FXQ_DEG (Q22) deg -> 0.001 deg:  1000 / 2^22 = 64000 / 2^31 after << 3  (exact)
//   FXQ_RAD (Q28) rad -> 0.01 deg: (18000/pi) / 2^28 = 45836.6 / 2^31       pre 0 (rel. error 1e-5)
//   FXQ_RAD (Q28) rad -> 1e-4:      10000 / 2^28 = 40000 / 2^31 after << 1  (exact)
//   FXQ_OUT (Q16)     -> 1e-4:      10000 / 2^16 = 40000 / 2^31 after << 13 (exact)
const uint16_t TEL_DEG_CENTI = 51200u, TEL_DEG_MILLI = 64000u, TEL_RAD_CENTIDEG = 45837u, TEL_E4 = 40000u;
// The start-up gyro bias (MPU6050 LSB at 131 LSB/(deg/s)) in FXQ_DEG: round(2^22 / 131)
const int32_t GYRO_LSB_TO_DEG_Q = 32018;

// The critic tunes the consequents only while its output steers the bike: armed, in BALANCE or TRACK.
// Disarmed (e.g. the bike held before release), in MANUAL or MOTOR_OFF it would learn from a loop that
// is not closed. The status bit ADAPTING says exactly this.
bool adapting() {
    return adaptation_param && safety.armed && (mode == PROTO_MODE_BALANCE || mode == PROTO_MODE_TRACK);
}

uint8_t status_bits() {
    uint8_t s = 0;
    if (safety.armed) s |= PROTO_STATUS_ARMED;
    if (safety.blocked()) s |= PROTO_STATUS_FAULT_LATCHED;
    if (BIKE_HIL) s |= PROTO_STATUS_HIL;
    if (imu_ok) s |= PROTO_STATUS_IMU_OK;
    if (calibrated) s |= PROTO_STATUS_CALIBRATED;
    if (params.source != PROTO_PARAM_SOURCE_EEPROM) s |= PROTO_STATUS_PARAMS_DEFAULTS;
    if (adapting()) s |= PROTO_STATUS_ADAPTING;
    return s;
}

// TELEMETRY of the tick just run; sent by telemetry_tick on a tick without an outer step.
ProtoTelemetry tel;
bool tel_ready;

void build_telemetry() {
    ProtoTelemetry& t = tel;
    t.time_ms = tick_ms;  // the tick's time, not the send's: the step before it varies in length
    t.phi_deg = scaled(ctl.kalman.angle, TEL_DEG_CENTI);
    t.phi_ref_deg = scaled(ctl.phi_ref, TEL_RAD_CENTIDEG);
    t.gyro_rate_dps = scaled(ctl.kalman.rate, TEL_DEG_CENTI);
    // total bias: the start-up calibration (removed before the core) plus the Kalman's residual estimate
    int32_t bias = fx::add(ctl.kalman.bias, (int32_t)gyro_bias_lsb * GYRO_LSB_TO_DEG_Q);
    t.gyro_bias_dps = scaled(bias, TEL_DEG_MILLI, 3);
    t.delta_deg = scaled(ctl.delta, TEL_RAD_CENTIDEG);
    t.delta_ref_deg = scaled(ctl.delta_ref, TEL_RAD_CENTIDEG);
    t.motor_cmd = scaled(ctl.out, TEL_E4, 13);
    t.critic_r = scaled(ctl.fuzzy.r, TEL_E4, 1);
    t.loop_load_pct = load_max_half_pct;
    load_max_half_pct = 0;
    t.status = status_bits();
    t.mode = mode;
    t.faults = safety.faults;
    t.rx_rejected = rx.rejected();
    t.overruns = overruns;
    tel_ready = true;
}

void send_fault_counts() {
    ProtoFaultCounts f;
    for (uint8_t i = 0; i < SAFETY_FAULT_BITS; i++) f.counts[i] = safety.counts[i];
    f.twi_timeouts = hal::twi_timeouts();
    f.encoder_errors = hal::encoder_errors();
    f.rx_overflows = hal::serial_rx_overflows();
    safety.counts_changed = false;
    send(PROTO_ID_FAULT_COUNTS, &f);
}

// ------------------------------------------------------------------ parameters -> core
int32_t deg_to_rad_q(float deg) {
    int32_t q;
    fx::from_real(deg * 0.017453292519943295, FXQ_RAD, &q);
    return q;
}

// TRACK's tick values from the commanded floats, at the current loop rate (SET_MODE, loop_rate_hz change).
void prepare_reference() {
    float rate = (float)hal::tick_rate();
    ref.phase_inc = (uint32_t)(ref.freq_hz / rate * 4294967296.0f + 0.5f);  // freq <= 50 Hz: < 0.2 turn
    ref.delay_ticks = (uint32_t)(ref.delay_s * rate + 0.5f);
}

void motor_stop() {
    duty_signed = 0;
#if !BIKE_HIL
    hal::motor_off();
#endif
}

// Applies parameter id to the subsystem it configures. FX_OK, or the core setter's error.
int8_t apply(uint8_t id) {
    float v = params.get(id);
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
    case PROTO_PARAM_ADAPTATION: adaptation_param = v != 0.0f; return FX_OK;
    case PROTO_PARAM_LOOP_RATE_HZ:
        if (!hal::tick_init((uint16_t)v)) return FX_ERR_RANGE;
        ctl.set_loop_period(hal::tick_period_us());  // the core's per-dt constants now, not in a step
        last_tick = hal::tick_count();
        prepare_reference();
        // fall through: the stale limit is in ticks
    case PROTO_PARAM_IMU_TIMEOUT_MS: {
        uint32_t t = (uint32_t)params.get_int(PROTO_PARAM_IMU_TIMEOUT_MS) * hal::tick_rate() / 1000u;
        stale_ticks = t < 2 ? 2 : (uint16_t)t;
        return FX_OK;
    }
    case PROTO_PARAM_OUTER_DECIMATION: return ctl.set_decimation((uint8_t)v);
    case PROTO_PARAM_FALL_LIMIT_DEG: fall_limit_q = deg_to_rad_q(v); return FX_OK;
    case PROTO_PARAM_ARM_ROLL_LIMIT_DEG: arm_limit_q = deg_to_rad_q(v); return FX_OK;
    case PROTO_PARAM_IMU_DLPF:
#if !BIKE_HIL
        if (imu_init_ok && hal::twi_write_reg(MPU6050_ADDR, (uint8_t)mpu6050::Reg::CONFIG, (uint8_t)v)) {
            imu_ok = false;
            safety.raise(PROTO_FAULT_IMU_ABSENT);
        }
#endif
        return FX_OK;
    case PROTO_PARAM_KALMAN_Q_ANGLE: case PROTO_PARAM_KALMAN_Q_BIAS: case PROTO_PARAM_KALMAN_R:
        return ctl.kalman.set_params(params.get(PROTO_PARAM_KALMAN_Q_ANGLE), params.get(PROTO_PARAM_KALMAN_Q_BIAS),
                                     params.get(PROTO_PARAM_KALMAN_R));
    case PROTO_PARAM_STEER_COUNTS_PER_REV: return ctl.set_counts_per_rev(v);
    case PROTO_PARAM_SPEED_MPS: return ctl.set_speed(v);
    case PROTO_PARAM_IMU_HEIGHT_M: return ctl.set_imu_height(v);
    case PROTO_PARAM_MOTOR_DUTY_LIMIT: duty_limit = (uint16_t)v; return FX_OK;
    case PROTO_PARAM_MOTOR_SLEW_LIMIT: slew_limit = (uint16_t)v; return FX_OK;
    case PROTO_PARAM_TELEMETRY_DIVIDER: tel_divider = (uint16_t)v; return FX_OK;
    case PROTO_PARAM_MAX_OVERRUNS: max_overruns = (uint16_t)v; return FX_OK;
    case PROTO_PARAM_HIL_TIMEOUT_MS: hil_timeout_ms = (uint16_t)v; return FX_OK;
    default: return FX_OK;
    }
}

void apply_all() {
    for (uint8_t i = 0; i < PROTO_PARAM_COUNT; i++) apply(i);
}

// Checks beyond the schema's: what this firmware can do with the value.
uint8_t firmware_check(uint8_t id, float v) {
    uint16_t rate = hal::tick_rate(), div = tel_divider;
    if (id == PROTO_PARAM_LOOP_RATE_HZ) rate = (uint16_t)v;          // (both integral and in range: the
    else if (id == PROTO_PARAM_TELEMETRY_DIVIDER) div = (uint16_t)v;  // schema's check came first)
    if (div != 0 && rate > 500UL * div) return PROTO_ERROR_OUT_OF_RANGE;  // TELEMETRY above 500 Hz: no room
    if (id == PROTO_PARAM_STEER_COUNTS_PER_REV && v < 16.0f) return PROTO_ERROR_OUT_OF_RANGE;  // core's limit
    return 0;
}

// ------------------------------------------------------------------ commands
__attribute__((noinline)) bool finite(float x) { return x == x && x < 3.4e38f && x > -3.4e38f; }

// round(sum / 256) for the calibration window (CAL_SAMPLES = 256): a shift, no 32-bit division
int16_t mean256(int32_t sum) { return (int16_t)((sum + 128) >> 8); }

void command(const ProtoMsg* m) {
    const ProtoCommand& c = m->u.command;
    uint8_t err = 0, detail = c.command;
    switch (c.command) {
    case PROTO_COMMAND_ARM: {
        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;
        err = safety.try_arm(imu_ok, calibrated, a, arm_limit_q);
        if (!err) ctl.pid.reset();  // no integral or derivative history from the disarmed time
        break;
    }
    case PROTO_COMMAND_DISARM:
        safety.disarm();
        motor_stop();
        break;
    case PROTO_COMMAND_REBOOT:
        if (safety.armed) { err = PROTO_ERROR_BAD_STATE; break; }
        motor_stop();
        reboot_pending = true;  // loop() resets once the ACK is out
        break;
    case PROTO_COMMAND_SET_MODE:
        if (c.mode > PROTO_MODE_MANUAL) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 1; break; }
        if (c.shape > PROTO_REF_SHAPE_SINE) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 2; break; }
        if (!finite(c.ref_deg) || !finite(c.amplitude_deg) || !finite(c.freq_hz) || !finite(c.delay_s)) {
            err = PROTO_ERROR_NOT_FINITE; detail = 3; break;
        }
        if (c.mode == PROTO_MODE_MANUAL) {
            float lim = params.get(PROTO_PARAM_DELTA_MAX) * 57.29578f;
            if (c.ref_deg > lim || c.ref_deg < -lim) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 3; break; }
        } else if (c.mode == PROTO_MODE_TRACK) {
            // the reference must stay within the arming limit: a target beyond it is a deliberate fall
            float peak = fabsf(c.ref_deg) + (c.shape == PROTO_REF_SHAPE_SINE ? fabsf(c.amplitude_deg) : 0.0f);
            if (peak > params.get(PROTO_PARAM_ARM_ROLL_LIMIT_DEG)) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 3; break; }
            if (c.freq_hz < 0.0f || c.freq_hz > 50.0f) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 5; break; }
            if (c.delay_s < 0.0f || c.delay_s > 3600.0f) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 6; break; }
        }
        // Into or out of MANUAL (whose ticks run no outer step): the outer loop restarts its error history,
        // so the first outer tick after it takes de = 0 and judges no action it did not take (consequents kept).
        // An outer tick still in progress (the core spreads it over the steps after it) ends now, so that
        // no slice of it runs, or adapts, in MANUAL.
        if ((mode == PROTO_MODE_MANUAL) != (c.mode == PROTO_MODE_MANUAL)) {
            while (ctl.fuzzy.busy()) ctl.fuzzy.run_slice();
            ctl.fuzzy.ticks = 0;
        }
        mode = c.mode;
        ref.shape = c.shape;
        ref.ref_q = deg_to_rad_q(c.ref_deg);
        ref.amp_q = c.shape == PROTO_REF_SHAPE_SINE ? deg_to_rad_q(c.amplitude_deg) : 0;
        ref.freq_hz = c.freq_hz;
        ref.delay_s = c.delay_s;
        ref.phase = 0;
        ref.ticks = 0;
        prepare_reference();
        if (mode == PROTO_MODE_MOTOR_OFF) motor_stop();
        break;
    case PROTO_COMMAND_RESET_ADAPTATION:
        ctl.fuzzy.reset();
        break;
    case PROTO_COMMAND_CLEAR_FAULTS:
        err = safety.clear();
        if (!err) {
            same_ticks = 0;
            if (!calibrated) { cal_n = 0; cal_ticks = 0; }
            if (BIKE_HIL) imu_ok = imu_init_ok = true;  // the next HIL_SENSOR decides
            else retry_ticks = IMU_RETRY_TICKS;          // re-probe at the next tick
        }
        break;
    default:
        err = PROTO_ERROR_UNKNOWN_COMMAND;
        break;
    }
    if (err) send_error(m, err, detail);
    else send_ack(m);
}

void on_msg(const ProtoMsg* m, void*) {
    switch (m->id) {
    case PROTO_ID_HELLO:
        rx.reset_seq();
        send_version(m->u.hello.nonce);
        break;
    case PROTO_ID_PARAM_GET:
        if (m->u.param_get.param_id == PROTO_PARAM_ALL) dump_param = 0;
        else if (m->u.param_get.param_id < PROTO_PARAM_COUNT) send_param(m->u.param_get.param_id);
        else send_error(m, PROTO_ERROR_UNKNOWN_PARAM, m->u.param_get.param_id);
        break;
    case PROTO_ID_PARAM_SET: {
        uint8_t id = m->u.param_set.param_id;
        float v = m->u.param_set.value;
        uint8_t err = proto_param_check(id, v, safety.armed);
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
        if (err) send_error(m, err, id);
        else send_param(id);
        break;
    }
    case PROTO_ID_PARAM_SAVE:
        if (safety.armed) { send_error(m, PROTO_ERROR_BAD_STATE, 0); break; }
        motor_stop();
        if (params.save_eeprom()) {
            params.source = PROTO_PARAM_SOURCE_EEPROM;
            send_ack(m);
        } else {
            send_error(m, PROTO_ERROR_EEPROM_FAILED, 0);
        }
        last_tick = hal::tick_count();  // the write took many periods: not overruns of the control loop
        break;
    case PROTO_ID_PARAM_LOAD_DEFAULTS:
        if (safety.armed) { send_error(m, PROTO_ERROR_BAD_STATE, 0); break; }
        params.load_defaults();
        apply_all();
        send_ack(m);
        break;
    case PROTO_ID_CONSEQUENTS_GET:
        if (m->u.consequents_get.group == 255) { dump_cons = 0; dump_cons_end = 3; }
        else if (m->u.consequents_get.group < 3) { dump_cons = m->u.consequents_get.group; dump_cons_end = dump_cons + 1; }
        else send_error(m, PROTO_ERROR_BAD_ARGUMENT, 0);
        break;
    case PROTO_ID_COMMAND:
        command(m);
        break;
    case PROTO_ID_FAULT_COUNTS_GET:
        send_fault_counts();
        break;
    case PROTO_ID_HIL_SENSOR:
#if BIKE_HIL
        hil_in = m->u.hil_sensor;
        hil_pending = true;
#else
        send_error(m, PROTO_ERROR_UNSUPPORTED, 0);
#endif
        break;
    default:
        send_error(m, PROTO_ERROR_BAD_FRAME, 0);
        break;
    }
}

// Multi-frame replies go out one frame per loop pass, only when the TX buffer has room, so that they never
// block the control loop.
void service_dumps() {
    if (dump_param != 0xFF && hal::serial_room() >= 14) {
        send_param(dump_param);
        if (++dump_param >= PROTO_PARAM_COUNT) dump_param = 0xFF;
    } else if (dump_cons != 0xFF && hal::serial_room() >= 45) {
        send_consequents(dump_cons);
        if (++dump_cons >= dump_cons_end) dump_cons = 0xFF;
    } else if (safety.counts_changed && hal::serial_room() >= 32) {
        send_fault_counts();  // unasked, after each newly latched fault
    }
}

// ------------------------------------------------------------------ the control step
void calibrate(int16_t gx, int16_t gz) {
    if (cal_n == 0) { cal_sum = 0; cal_sum_z = 0; cal_min = cal_max = gx; }
    cal_sum_z += gz;
    if (gx < cal_min) cal_min = gx;
    if (gx > cal_max) cal_max = gx;
    cal_sum += gx;
    cal_n++;
    cal_ticks++;
    if ((int32_t)cal_max - cal_min > CAL_SPREAD_LSB) cal_n = 0;  // moved: start the window again
    else if (cal_n >= CAL_SAMPLES) {
        gyro_bias_lsb = mean256(cal_sum);
        gyro_z_bias_lsb = mean256(cal_sum_z);
        calibrated = true;
        ctl.reset();   // the filter restarts from the accelerometer with the bias removed (parameters kept)
        return;
    }
    if (cal_ticks >= (uint16_t)CAL_TIMEOUT_S * hal::tick_rate()) {
        safety.raise(PROTO_FAULT_IMU_CAL_FAILED);
        cal_n = 0;
        cal_ticks = 0;
    }
}

// sin(2 pi phase / 2^32) in Q28 (FXQ_RAD's format), within 3e-7: the phase folded to [-pi/2, pi/2], then
// the odd Taylor polynomial to x^11 by Horner in x^2 (coefficients round(c 2^28): 1, -1/3!, ..., -1/11!).
// Seven products on the core's mulq<28> / mulq<32> (instances the core already has: no flash for new
// ones), about 1,000 cycles, on SINE ticks only. A table with linear interpolation (error 3e-4) was not
// enough: the loop turns a 0.001 deg reference difference into a few duty counts against hil_sim's twin.
int32_t sin_q28(uint32_t phase) {
    static const int32_t C[6] = {-7, 740, -53261, 2236962, -44739243, 268435456};
    int32_t p = (int32_t)phase;                      // turns in Q32, [-1/2, 1/2)
    // beyond a quarter turn: sin(pi - x) = sin x (and sin(-pi - x) for p < 0; the same 32-bit difference)
    if (p > 0x40000000L || p < -0x40000000L) p = (int32_t)(0x80000000UL - (uint32_t)p);
    int32_t x = fx::mulq<32>(p, 1686629713L);        // x = p * 2 pi / 2^32 in Q28 = p * (pi/2 2^30) / 2^32
    int32_t x2 = fx::mulq<28>(x, x);
    int32_t t = C[0];
    for (uint8_t i = 1; i < 6; i++) t = C[i] + fx::mulq<28>(x2, t);
    return fx::mulq<28>(x, t);
}

// phi_ref (and MANUAL's steering angle) on the tick: integers only. Sets the core's public state directly
// (its set_phi_ref takes a double: a float conversion every tick).
void set_reference() {
    int32_t phi_ref = 0;
    if (mode == PROTO_MODE_TRACK) {
        // t = (ref.ticks - 1) / rate: the first tick after SET_MODE is t = 0 (phase 0; hil_sim's twin the same)
        if (ref.ticks != 0xFFFFFFFFUL) ref.ticks++;
        if (ref.shape == PROTO_REF_SHAPE_STEP) {
            if (ref.ticks > ref.delay_ticks) phi_ref = ref.ref_q;  // 0 while t < delay_s
        } else {
            phi_ref = ref.ref_q;
            if (ref.shape == PROTO_REF_SHAPE_SINE) {
                phi_ref += fx::mulq<28>(ref.amp_q, sin_q28(ref.phase));
                ref.phase += ref.phase_inc;
            }
        }
    }
    ctl.phi_ref = phi_ref;
    if (mode == PROTO_MODE_MANUAL) {
        // Outer loop bypassed through ControlStep's public state: no outer tick this step (phase != 0),
        // the PID holds the commanded steering angle, the consequents are not touched.
        ctl.phase = 1;
        ctl.delta_ref = ref.ref_q;  // MANUAL: ref_deg is the steering angle
    }
}

// A core value no valid run reaches: a roll estimate beyond +-180 deg or saturated, a negative or
// saturated Kalman variance, a consequent at its fixed-point limit (the critic diverged; with a_max 0
// nothing else bounds it). Fixed point cannot go NaN: this is its "non-finite". The consequents change
// only when an outer tick completes (fuzzy_done): only then are they checked.
bool core_state_invalid(bool fuzzy_done) {
    const int32_t DEG180_Q = 754974720L;  // 180 deg in FXQ_DEG
    const KalmanQ& k = ctl.kalman;
    if (k.angle > DEG180_Q || k.angle < -DEG180_Q) return true;
    if (k.P[0][0] < 0 || k.P[1][1] < 0 || k.P[0][0] == INT32_MAX || k.P[1][1] == INT32_MAX) return true;
    if (!fuzzy_done) return false;
    const int32_t* a = &ctl.fuzzy.a[0][0];
    for (uint8_t i = 0; i < 27; i++) {
        uint16_t hi = (uint16_t)((uint32_t)a[i] >> 16);  // INT32_MAX / INT32_MIN: 0x7FFF.... / 0x8000....
        if ((hi == 0x7FFFu && a[i] == INT32_MAX) || (hi == 0x8000u && a[i] == INT32_MIN)) return true;
    }
    return false;
}

// Motor duty from the PID output (FXQ_OUT, -1..1 of full duty): limit, slew, then the pins or HIL.
void drive(bool run, uint16_t* duty_out, uint8_t* dir_out) {
    int16_t want = 0;
    if (run) {
        int32_t o = ctl.out;
        uint32_t mag = (uint32_t)(o < 0 ? -o : o);
        uint32_t d = (mag * MOTOR_PWM_TOP + 32768UL) >> 16;
        if (d > duty_limit) d = duty_limit;
        want = o < 0 ? -(int16_t)d : (int16_t)d;
        int16_t slew = (int16_t)slew_limit;
        if (slew) {
            int16_t step = want - duty_signed;
            if (step > (int16_t)slew) want = duty_signed + (int16_t)slew;
            else if (step < -(int16_t)slew) want = duty_signed - (int16_t)slew;
        }
    }
    duty_signed = want;
    // DIR = 1 for a positive command (as hil_sim's FirmwareTwin: u >= 0 -> 1)
    *dir_out = run && ctl.out >= 0 ? 1 : 0;
    *duty_out = (uint16_t)(want < 0 ? -want : want);
#if !BIKE_HIL
    hal::motor_write(*duty_out, *dir_out);
#endif
}

// One control tick on sample s (read_ok false: the bus failed): sensors checks, core step, fall and state
// checks, motor. Ends with the motor written: every fault found here has stopped it.
void control(const mpu6050::Sample& s, bool read_ok, int32_t enc, uint16_t dt_us, uint16_t* duty, uint8_t* dir) {
    tick_no++;
    tick_ms = hal::millis_now();
    if (!read_ok) {
        imu_ok = false;
        if (safety.raise(PROTO_FAULT_IMU_ABSENT)) motor_stop();  // off now, not after the core step
    } else if (imu_init_ok) {
        if (memcmp(&s, &last_sample, sizeof s) == 0) {
            // A live MPU6050 never gives two identical 14-byte bursts (noise on every axis and the
            // temperature): identical data for imu_timeout_ms means the chip stopped sampling.
            if (same_ticks < 0xFFFF) same_ticks++;
            if (same_ticks >= stale_ticks) {
                imu_ok = false;
                if (safety.raise(PROTO_FAULT_IMU_STALE)) motor_stop();  // off now, not after the core step
            }
        } else {
            same_ticks = 0;
            imu_ok = !(safety.faults & (PROTO_FAULT_IMU_STALE | PROTO_FAULT_IMU_ABSENT));
        }
        last_sample = s;
    }
    if (imu_ok && !calibrated) calibrate(s.gyro[0], s.gyro[2]);

    int32_t gx = (int32_t)s.gyro[0] - gyro_bias_lsb;
    if (gx > 32767) gx = 32767;
    if (gx < -32768) gx = -32768;
    int32_t gz = (int32_t)s.gyro[2] - gyro_z_bias_lsb;
    if (gz > 32767) gz = 32767;
    if (gz < -32768) gz = -32768;
    set_reference();
    bool fuzzy_was_busy = ctl.fuzzy.busy();
    ctl.fuzzy.set_critic_enabled(adapting());
    MARK_OPEN(REGION_CORE);
    ctl.step(s.accel[1], s.accel[2], (int16_t)gx, (int16_t)gz, enc, dt_us);
    MARK_CLOSE(REGION_CORE);
    bool fuzzy_done = (fuzzy_was_busy || ctl.outer_tick) && !ctl.fuzzy.busy();  // an outer tick completed

    if (safety.armed) {
        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;
        if (a > fall_limit_q) safety.raise(PROTO_FAULT_FALL);
    }
    if (core_state_invalid(fuzzy_done)) safety.raise(PROTO_FAULT_NOT_FINITE);
    // Every blocking fault above has disarmed: run is false and the motor is written off in this tick.
    bool run = safety.armed && imu_ok && mode != PROTO_MODE_MOTOR_OFF;
    drive(run, duty, dir);
}

// Load and overruns of the tick that began at `start` (tick_stamp()) and had to end by late_stamp.
// Repeated overruns while armed latch OVERRUNS and stop the motor at once.
void finish_tick(uint32_t start, uint32_t late_stamp, uint16_t* duty, uint8_t* dir) {
    uint32_t end = hal::tick_stamp();
    // 0.5 % units: counts * 200 / 250 = counts * 4 / 5, as (counts * 819 + 512) >> 10 (0.02 % low): no
    // 32-bit division (600 cycles) on every tick. Saturates at 255 long before the product overflows.
    uint32_t used = end - start;
    uint32_t l = used > 1000u ? 255u : (used * 819u + 512u) >> 10;
    uint8_t load = l > 255 ? 255 : (uint8_t)l;
    if (load > load_max_half_pct) load_max_half_pct = load;
    bool late = (int32_t)(end - late_stamp) >= 0;
    if (late) overruns++;
    if (late && safety.armed) {
        safety.tick_overrun(true, max_overruns);
        if (!safety.armed) drive(false, duty, dir);
    } else {
        safety.tick_overrun(false, 0);
    }
}

// TELEMETRY every telemetry_divider ticks, built from the tick it is due on; the frame goes out on the
// first tick that runs no outer step (the due one or the next), so the outer tick, the longest, never
// carries it. With outer_decimation 1 every tick is an outer one: sent at once.
void telemetry_tick() {
    uint16_t div = tel_divider;
    bool hold = ctl.outer_tick && ctl.decimation > 1;
    if (div && ++telem_phase >= div) {
        telem_phase = 0;
        if (tel_ready) send(PROTO_ID_TELEMETRY, &tel);  // (divider 1: the one held over the outer tick)
        MARK_OPEN(REGION_TELEMETRY);
        build_telemetry();
        MARK_CLOSE(REGION_TELEMETRY);
    }
    if (tel_ready && !hold) {
        MARK_OPEN(REGION_TELEMETRY_SEND);
        send(PROTO_ID_TELEMETRY, &tel);
        MARK_CLOSE(REGION_TELEMETRY_SEND);
        tel_ready = false;
    }
}

#if !BIKE_HIL
void bike_tick() {
    uint32_t t = hal::tick_count();
    if (t == last_tick) return;
    uint32_t missed = t - last_tick - 1;
    last_tick = t;
    MARK_OPEN(REGION_STEP);
    uint32_t start = hal::tick_stamp();
    uint32_t late_stamp = (t + 1) * hal::tick_counts_per_period();
    if (!imu_init_ok && !safety.armed && ++retry_ticks >= IMU_RETRY_TICKS) {
        retry_ticks = 0;
        imu_init_ok = imu.begin((uint8_t)params.get_int(PROTO_PARAM_IMU_DLPF)) == mpu6050::OK;
        imu_ok = imu_init_ok && !(safety.faults & (PROTO_FAULT_IMU_STALE | PROTO_FAULT_IMU_ABSENT));
    }
    mpu6050::Sample s = last_sample;  // nothing read: the last sample is held, the motor stays off
    bool ok = true;                     // false only when a read was tried and failed
    if (imu_init_ok) {
        MARK_OPEN(REGION_I2C);
        ok = imu.read(&s) == mpu6050::OK;
        MARK_CLOSE(REGION_I2C);
        if (!ok) {
            imu_init_ok = false;  // re-probed while disarmed
            s = last_sample;
        }
    }
    if (!imu_init_ok) imu_ok = false;
    // Ticks missed while a step overran were counted as one overrun by that step; the filter gets the
    // true time since the last step.
    uint32_t dt = (uint32_t)hal::tick_period_us() * (missed + 1);
    uint16_t duty;
    uint8_t dir;
    control(s, ok, hal::encoder_count(), dt > 65535 ? 65535 : (uint16_t)dt, &duty, &dir);
    telemetry_tick();
    finish_tick(start, late_stamp, &duty, &dir);  // the whole tick, telemetry included
    MARK_CLOSE(REGION_STEP);
}
#else
void hil_tick() {
    hil_pending = false;
    hil_seen = true;
    hil_last_ms = hal::millis_now();
    MARK_OPEN(REGION_STEP);
    uint32_t start = hal::tick_stamp();
    mpu6050::Sample s;
    bool ok = !(hil_in.fault_inject & PROTO_HIL_FAULT_IMU_NACK);
    if (hil_in.fault_inject & PROTO_HIL_FAULT_IMU_FROZEN) {
        s = last_sample;
    } else {
        for (uint8_t i = 0; i < 3; i++) { s.accel[i] = hil_in.accel[i]; s.gyro[i] = hil_in.gyro[i]; }
        s.temp = hil_in.temp;
    }
    if (!ok) s = last_sample;
    uint16_t duty;
    uint8_t dir;
    control(s, ok, hil_in.encoder, hal::tick_period_us(), &duty, &dir);
    // before the reply: the actuator frame carries an OVERRUNS disarm of this very tick
    finish_tick(start, start + hal::tick_counts_per_period(), &duty, &dir);
    ProtoHilActuator a = {hil_in.tick, duty, dir, status_bits()};
    send(PROTO_ID_HIL_ACTUATOR, &a);
    telemetry_tick();
    MARK_CLOSE(REGION_STEP);
}
#endif

}  // namespace

void setup() {
    hal::motor_init();  // first: the H-bridge input is driven low before anything else can fail
    hal::encoder_init();
    hal::serial_begin(PROTO_BAUD);
    bool from_eeprom = params.load_eeprom();
    if (!from_eeprom && params.source != PROTO_PARAM_SOURCE_DEFAULTS_BLANK) safety.raise(PROTO_FAULT_EEPROM_FALLBACK);
    uint8_t cause = hal::reset_cause();
    // a REBOOT's watchdog reset was asked for: shown in VERSION.reset_cause, not a fault
    if ((cause & PROTO_RESET_CAUSE_WATCHDOG) && !(cause & PROTO_RESET_CAUSE_REQUESTED))
        safety.raise(PROTO_FAULT_WATCHDOG_RESET);
    if (cause & PROTO_RESET_CAUSE_BROWN_OUT) safety.raise(PROTO_FAULT_BROWNOUT_RESET);
    ctl.pid.set_limits(-1.0, 1.0);  // PID output = fraction of full duty, as hil_sim's FirmwareTwin
    // The bench's initial table (hil_sim/control/fuzzy.py BENCH_CONSEQUENTS, docs/controllers.md "Bench
    // cases"): kp 2, kd +0.08 s on every rule, i.e. a1 = -2.0, a2 = -8.0 in FXQ_A. RESET_ADAPTATION returns here.
    for (uint8_t j = 0; j < 9; ++j) {
        ctl.fuzzy.a_init[j][0] = 0;
        ctl.fuzzy.a_init[j][1] = -8388608L;
        ctl.fuzzy.a_init[j][2] = -33554432L;
    }
    ctl.fuzzy.reset();
    if (!hal::tick_init((uint16_t)params.get_int(PROTO_PARAM_LOOP_RATE_HZ))) hal::tick_init(500);
    apply_all();
#if BIKE_HIL
    imu_init_ok = imu_ok = true;  // the simulator's frames decide
#else
    hal::twi_init(400000UL);
    imu_init_ok = imu.begin((uint8_t)params.get_int(PROTO_PARAM_IMU_DLPF)) == mpu6050::OK;
    imu_ok = imu_init_ok;
    if (!imu_init_ok) safety.raise(PROTO_FAULT_IMU_ABSENT);
#endif
    last_tick = hal::tick_count();
    send_version(0);
    hal::watchdog_on();
}

void loop() {
    hal::watchdog_feed();
    for (uint8_t n = 0; n < 128; n++) {  // at most one RX ring per pass
        int16_t c = hal::serial_read();
        if (c < 0) break;
        rx.feed((uint8_t)c);
#if BIKE_HIL
        if (hil_pending) hil_tick();  // one step per HIL_SENSOR, in arrival order
#endif
    }
    service_dumps();
    if (reboot_pending && hal::serial_room() == 127) hal::reboot();  // the ACK has left the TX ring
#if BIKE_HIL
    if (safety.armed && hil_seen && hal::millis_now() - hil_last_ms > hil_timeout_ms) {
        safety.raise(PROTO_FAULT_HIL_TIMEOUT);
        motor_stop();
    }
#else
    bike_tick();
#endif
}

}  // namespace app
