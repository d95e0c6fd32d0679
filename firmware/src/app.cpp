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
const uint16_t CAL_SAMPLES = 256;  // a power of two: the yaw-gyro bias divides by shifting (calibrate)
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
struct Reference {
    uint8_t shape;
    float ref_deg, amp_deg, freq_hz, delay_s;
    uint32_t t0_tick;
} ref;
float manual_delta_rad;

bool imu_init_ok, imu_ok, calibrated;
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
uint8_t load_half_pct;
int16_t duty_signed;        // last motor output, signed duty counts (slew limit)
int32_t fall_limit_q, arm_limit_q;  // FXQ_RAD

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

// round(q * k) saturated to int16: telemetry's scaled fields
int16_t scaled(int32_t q, float k) {
    float x = (float)q * k;
    if (x >= 32767.0f) return 32767;
    if (x <= -32768.0f) return -32768;
    return (int16_t)lroundf(x);
}

const float DEG_Q22_TO_CENTI = 100.0f / 4194304.0f;            // FXQ_DEG -> 0.01 deg
const float RAD_Q28_TO_CENTIDEG = 5729.5779513f / 268435456.0f;  // FXQ_RAD -> 0.01 deg
const float RAD_Q28_TO_E4 = 10000.0f / 268435456.0f;             // FXQ_RAD -> 1e-4 rad
const float OUT_Q16_TO_E4 = 10000.0f / 65536.0f;                 // FXQ_OUT -> 1e-4

uint8_t status_bits() {
    uint8_t s = 0;
    if (safety.armed) s |= PROTO_STATUS_ARMED;
    if (safety.blocked()) s |= PROTO_STATUS_FAULT_LATCHED;
    if (BIKE_HIL) s |= PROTO_STATUS_HIL;
    if (imu_ok) s |= PROTO_STATUS_IMU_OK;
    if (calibrated) s |= PROTO_STATUS_CALIBRATED;
    if (params.source != PROTO_PARAM_SOURCE_EEPROM) s |= PROTO_STATUS_PARAMS_DEFAULTS;
    if (ctl.fuzzy.critic && safety.armed && (mode == PROTO_MODE_BALANCE || mode == PROTO_MODE_TRACK))
        s |= PROTO_STATUS_ADAPTING;
    return s;
}

void send_telemetry() {
    ProtoTelemetry t;
    t.time_ms = tick_ms;  // the tick's time, not the send's: the step before it varies in length
    t.phi_deg = scaled(ctl.kalman.angle, DEG_Q22_TO_CENTI);
    t.phi_ref_deg = scaled(ctl.phi_ref, RAD_Q28_TO_CENTIDEG);
    t.gyro_rate_dps = scaled(ctl.kalman.rate, DEG_Q22_TO_CENTI);
    // total bias: the start-up calibration (removed before the core) plus the Kalman's residual estimate
    float bias = (float)ctl.kalman.bias * (1000.0f / 4194304.0f) + (float)gyro_bias_lsb * (1000.0f / 131.0f);
    t.gyro_bias_dps = bias > 32767.0f ? 32767 : (bias < -32768.0f ? -32768 : (int16_t)lroundf(bias));
    t.delta_deg = scaled(ctl.delta, RAD_Q28_TO_CENTIDEG);
    t.delta_ref_deg = scaled(ctl.delta_ref, RAD_Q28_TO_CENTIDEG);
    t.motor_cmd = scaled(ctl.out, OUT_Q16_TO_E4);
    t.critic_r = scaled(ctl.fuzzy.r, RAD_Q28_TO_E4);
    t.loop_load_pct = load_half_pct;
    t.status = status_bits();
    t.mode = mode;
    t.faults = safety.faults;
    t.rx_rejected = rx.rejected();
    t.overruns = overruns;
    send(PROTO_ID_TELEMETRY, &t);
}

// ------------------------------------------------------------------ parameters -> core
int32_t deg_to_rad_q(float deg) {
    int32_t q;
    fx::from_real(deg * 0.017453292519943295, FXQ_RAD, &q);
    return q;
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
    case PROTO_PARAM_ADAPTATION: ctl.fuzzy.set_critic_enabled(v != 0.0f); return FX_OK;
    case PROTO_PARAM_LOOP_RATE_HZ:
        if (!hal::tick_init((uint16_t)v)) return FX_ERR_RANGE;
        last_tick = hal::tick_count();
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
    default: return FX_OK;  // read where used: telemetry divider, timeouts, overrun count, motor limits
    }
}

void apply_all() {
    for (uint8_t i = 0; i < PROTO_PARAM_COUNT; i++) apply(i);
}

// Checks beyond the schema's: what this firmware can do with the value.
uint8_t firmware_check(uint8_t id, float v) {
    uint16_t rate = (uint16_t)params.get_int(PROTO_PARAM_LOOP_RATE_HZ);
    uint16_t div = (uint16_t)params.get_int(PROTO_PARAM_TELEMETRY_DIVIDER);
    if (id == PROTO_PARAM_TELEMETRY_DIVIDER) div = (uint16_t)v;
    if (id == PROTO_PARAM_LOOP_RATE_HZ) rate = (uint16_t)v;
    if (div != 0 && rate / div > 500) return PROTO_ERROR_OUT_OF_RANGE;  // TELEMETRY above 500 Hz: no room
    if (id == PROTO_PARAM_STEER_COUNTS_PER_REV && v < 16.0f) return PROTO_ERROR_OUT_OF_RANGE;  // core's limit
    return 0;
}

// ------------------------------------------------------------------ commands
bool finite(float x) { return x == x && x < 3.4e38f && x > -3.4e38f; }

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
    case PROTO_COMMAND_SET_MODE:
        if (c.mode > PROTO_MODE_MANUAL) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 1; break; }
        if (c.shape > PROTO_REF_SHAPE_SINE) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 2; break; }
        if (!finite(c.ref_deg) || !finite(c.amplitude_deg) || !finite(c.freq_hz) || !finite(c.delay_s)) {
            err = PROTO_ERROR_NOT_FINITE; detail = 3; break;
        }
        if (c.mode == PROTO_MODE_MANUAL) {
            float lim = params.get(PROTO_PARAM_DELTA_MAX) * 57.29578f;
            if (c.ref_deg > lim || c.ref_deg < -lim) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 3; break; }
            manual_delta_rad = c.ref_deg * 0.017453293f;
        } else if (c.mode == PROTO_MODE_TRACK) {
            // the reference must stay within the arming limit: a target beyond it is a deliberate fall
            float lim = params.get(PROTO_PARAM_ARM_ROLL_LIMIT_DEG);
            float peak = fabsf(c.ref_deg) + (c.shape == PROTO_REF_SHAPE_SINE ? fabsf(c.amplitude_deg) : 0.0f);
            if (peak > lim) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 3; break; }
            if (c.freq_hz < 0.0f || c.freq_hz > 50.0f) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 5; break; }
            if (c.delay_s < 0.0f || c.delay_s > 3600.0f) { err = PROTO_ERROR_BAD_ARGUMENT; detail = 6; break; }
        }
        mode = c.mode;
        ref.shape = c.shape;
        ref.ref_deg = c.ref_deg;
        ref.amp_deg = c.amplitude_deg;
        ref.freq_hz = c.freq_hz;
        ref.delay_s = c.delay_s;
        ref.t0_tick = tick_no;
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
        gyro_bias_lsb = (int16_t)((cal_sum + (cal_sum >= 0 ? CAL_SAMPLES / 2 : -(int32_t)(CAL_SAMPLES / 2))) /
                                  (int32_t)CAL_SAMPLES);
        gyro_z_bias_lsb = (int16_t)((cal_sum_z + CAL_SAMPLES / 2) >> 8);  // floor(mean + 1/2): CAL_SAMPLES = 256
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

void set_reference() {
    if (mode == PROTO_MODE_TRACK) {
        float t = (float)(tick_no - ref.t0_tick) / (float)hal::tick_rate();
        float deg = ref.ref_deg;
        if (ref.shape == PROTO_REF_SHAPE_STEP && t < ref.delay_s) deg = 0.0f;
        else if (ref.shape == PROTO_REF_SHAPE_SINE) deg += ref.amp_deg * sinf(6.2831853f * ref.freq_hz * t);
        ctl.set_phi_ref(deg * 0.017453293f);
    } else {
        ctl.set_phi_ref(0.0);
    }
    if (mode == PROTO_MODE_MANUAL) {
        // Outer loop bypassed through ControlStep's public state: no outer tick this step (phase != 0),
        // the PID holds the commanded steering angle.
        ctl.phase = 1;
        fx::from_real(manual_delta_rad, FXQ_RAD, &ctl.delta_ref);
    }
}

// Motor duty from the PID output (FXQ_OUT, -1..1 of full duty): limit, slew, then the pins or HIL.
void drive(bool run, uint16_t* duty_out, uint8_t* dir_out) {
    int16_t want = 0;
    if (run) {
        int32_t o = ctl.out;
        uint32_t mag = (uint32_t)(o < 0 ? -o : o);
        uint32_t d = (mag * MOTOR_PWM_TOP + 32768UL) >> 16;
        uint16_t lim = (uint16_t)params.get_int(PROTO_PARAM_MOTOR_DUTY_LIMIT);
        if (d > lim) d = lim;
        want = o < 0 ? -(int16_t)d : (int16_t)d;
        uint16_t slew = (uint16_t)params.get_int(PROTO_PARAM_MOTOR_SLEW_LIMIT);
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

// One control tick on sample s (read_ok false: the bus failed). start: tick_stamp() at the tick's start.
void control(const mpu6050::Sample& s, bool read_ok, int32_t enc, uint16_t dt_us, uint32_t start,
             uint32_t late_stamp, uint16_t* duty, uint8_t* dir) {
    tick_no++;
    tick_ms = hal::millis_now();
    if (!read_ok) {
        imu_ok = false;
        if (safety.raise(PROTO_FAULT_IMU_ABSENT)) motor_stop();
    } else if (imu_init_ok) {
        if (memcmp(&s, &last_sample, sizeof s) == 0) {
            // A live MPU6050 never gives two identical 14-byte bursts (noise on every axis and the
            // temperature): identical data for imu_timeout_ms means the chip stopped sampling.
            if (same_ticks < 0xFFFF) same_ticks++;
            if (same_ticks >= stale_ticks) {
                imu_ok = false;
                if (safety.raise(PROTO_FAULT_IMU_STALE)) motor_stop();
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
    MARK_OPEN(REGION_CORE);
    ctl.step(s.accel[1], s.accel[2], (int16_t)gx, (int16_t)gz, enc, dt_us);
    MARK_CLOSE(REGION_CORE);

    if (safety.armed) {
        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;
        if (a > fall_limit_q) safety.raise(PROTO_FAULT_FALL);
    }
    bool run = safety.armed && imu_ok && mode != PROTO_MODE_MOTOR_OFF;
    drive(run, duty, dir);

    uint32_t end = hal::tick_stamp();
    uint32_t used = end - start;                      // timer counts
    uint32_t l = used * 200u / hal::tick_counts_per_period();  // 0.5 % units
    load_half_pct = l > 255 ? 255 : (uint8_t)l;
    bool late = (int32_t)(end - late_stamp) >= 0;
    if (late) overruns++;
    if (late && safety.armed) {
        safety.tick_overrun(true, (uint16_t)params.get_int(PROTO_PARAM_MAX_OVERRUNS));
        if (!safety.armed) drive(false, duty, dir);
    } else {
        safety.tick_overrun(false, 0);
    }
}

void telemetry_tick() {
    uint16_t div = (uint16_t)params.get_int(PROTO_PARAM_TELEMETRY_DIVIDER);
    if (!div) return;
    if (++telem_phase >= div) {
        telem_phase = 0;
        MARK_OPEN(REGION_TELEMETRY);
        send_telemetry();
        MARK_CLOSE(REGION_TELEMETRY);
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
    control(s, ok, hal::encoder_count(), dt > 65535 ? 65535 : (uint16_t)dt, start, late_stamp, &duty, &dir);
    telemetry_tick();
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
    control(s, ok, hil_in.encoder, hal::tick_period_us(), start, start + hal::tick_counts_per_period(), &duty, &dir);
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
    if (cause & PROTO_RESET_CAUSE_WATCHDOG) safety.raise(PROTO_FAULT_WATCHDOG_RESET);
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
    for (uint8_t n = 0; n < 64; n++) {  // at most one RX buffer per pass
        int16_t c = hal::serial_read();
        if (c < 0) break;
        rx.feed((uint8_t)c);
#if BIKE_HIL
        if (hil_pending) hil_tick();  // one step per HIL_SENSOR, in arrival order
#endif
    }
    service_dumps();
#if BIKE_HIL
    if (safety.armed && hil_seen && hal::millis_now() - hil_last_ms > (uint32_t)params.get_int(PROTO_PARAM_HIL_TIMEOUT_MS)) {
        safety.raise(PROTO_FAULT_HIL_TIMEOUT);
        motor_stop();
    }
#else
    bike_tick();
#endif
}

}  // namespace app
