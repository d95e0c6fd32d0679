#include "tick.h"
#include "app.h"
#include "calibration.h"
#include "hal.h"
#include "link_tx.h"
#include "motor.h"
#include "pins.h"
#include "reference.h"
#include "sensor.h"
#include "settings.h"
#include "telemetry.h"

namespace tick {
namespace {
#if !BIKE_HIL
uint32_t last_tick;   // Timer2's tick count at the last step (HIL: frames pace the steps, not Timer2)
#endif
uint32_t tick_ms;     // millis() at the start of the current control step
uint16_t overrun_count;
int32_t steer_count;  // the last step's encoder count, after encoder_reverse (a motor test's start and end)

#if BIKE_HIL
bool frame_pending;
ProtoHilSensor hil_in;
uint32_t hil_last_ms;
bool hil_seen;
#endif

// A core value no valid run reaches: a roll estimate beyond +-180 deg or saturated, a negative or
// saturated Kalman variance, a consequent at its fixed-point limit (the critic diverged; with a_max 0
// nothing else bounds it). Fixed point cannot go NaN: this is its "non-finite". The consequents change
// only when an outer tick completes (fuzzy_done): only then are they checked.
bool core_state_invalid(bool fuzzy_done) {
    const ControlStep& ctl = app::ctl;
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

// One control tick on sample s (read_ok false: the bus failed): sensors checks, core step, fall and state
// checks, motor. Ends with the motor written: every fault found here has stopped it. enc: the encoder as
// counted (encoder_reverse applies here).
void control(const mpu6050::Sample& s, bool read_ok, int32_t enc, uint16_t dt_us, uint16_t* duty, uint8_t* dir) {
    ControlStep& ctl = app::ctl;
    if (settings::values().encoder_reverse) enc = -enc;
    steer_count = enc;
    Safety& safety = app::safety;
    tick_ms = hal::millis_now();
    sensor::check(s, read_ok);
    if (sensor::ok() && !calibration::done()) {
        calibration::Result r = calibration::feed(s.gyro[0], s.gyro[2], hal::tick_rate());
        // the filter restarts from the accelerometer with the bias removed (parameters kept)
        if (r == calibration::DONE) ctl.reset();
        else if (r == calibration::TIMED_OUT) safety.raise(PROTO_FAULT_IMU_CAL_FAILED);
    }

    int32_t gx = (int32_t)s.gyro[0] - calibration::bias_x_lsb();
    if (gx > 32767) gx = 32767;
    if (gx < -32768) gx = -32768;
    int32_t gz = (int32_t)s.gyro[2] - calibration::bias_z_lsb();
    if (gz > 32767) gz = 32767;
    if (gz < -32768) gz = -32768;
    reference::tick();
    bool fuzzy_was_busy = ctl.fuzzy.busy();
    ctl.fuzzy.set_critic_enabled(app::adapting());
    MARK_OPEN(REGION_CORE);
    ctl.step(s.accel[1], s.accel[2], (int16_t)gx, (int16_t)gz, enc, dt_us);
    MARK_CLOSE(REGION_CORE);
    bool fuzzy_done = (fuzzy_was_busy || ctl.outer_tick) && !ctl.fuzzy.busy();  // an outer tick completed

    if (safety.armed) {
        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;
        if (a > settings::values().fall_limit_q) safety.raise(PROTO_FAULT_FALL);
    }
    if (core_state_invalid(fuzzy_done)) safety.raise(PROTO_FAULT_NOT_FINITE);
    // Every blocking fault above has disarmed: run is false and the motor is written off in this tick.
    bool run = safety.armed && sensor::ok() && reference::mode() != PROTO_MODE_MOTOR_OFF;
    motor::drive(run, enc, duty, dir);
}

// Load and overruns of the tick that began at `start` (tick_stamp()) and had to end by late_stamp.
// Repeated overruns while armed latch OVERRUNS and stop the motor at once.
void finish(uint16_t start, uint16_t late_stamp, uint16_t* duty, uint8_t* dir) {
    Safety& safety = app::safety;
    uint16_t end = hal::tick_stamp();
    // 0.5 % units: counts * 200 / 250 = counts * 4 / 5, as (counts * 819 + 512) >> 10 (0.02 % low): no
    // 32-bit division (600 cycles) on every tick. Saturates at 255 long before the product overflows.
    uint16_t used = (uint16_t)(end - start);
    uint32_t l = used > 1000u ? 255u : ((uint32_t)used * 819u + 512u) >> 10;
    telemetry::note_load(l > 255 ? 255 : (uint8_t)l);
    bool late = (int16_t)(end - late_stamp) >= 0;
    if (late) overrun_count++;
    if (late && safety.armed) {
        safety.tick_overrun(true, settings::values().max_overruns);
        if (!safety.armed) {  // off now (drive(false) does the same; one call site keeps drive inline)
            motor::stop();
            *duty = 0;
            *dir = 0;
        }
    } else {
        safety.tick_overrun(false, 0);
    }
}
}  // namespace

uint32_t time_ms() { return tick_ms; }
int32_t encoder_raw() { return settings::values().encoder_reverse ? -steer_count : steer_count; }
int32_t encoder() { return steer_count; }
uint16_t overruns() { return overrun_count; }
void resync() {
#if !BIKE_HIL
    last_tick = hal::tick_count();
#endif
}

#if !BIKE_HIL
// The low bytes suffice: the loop checks far more often than every 256 ticks (the watchdog bites after 128 ms).
bool due() { return hal::tick_count_low8() != static_cast<uint8_t>(last_tick); }

void run_bike() {
    uint32_t t = hal::tick_count();
    if (t == last_tick) return;
    uint32_t missed = t - last_tick - 1;
    last_tick = t;
    MARK_OPEN(REGION_STEP);
    uint16_t start = hal::tick_stamp();
    uint16_t late_stamp = (uint16_t)((uint16_t)(t + 1) * hal::tick_counts_per_period());
    // The burst runs on TWI_vect (6.2k cycles of bus at 400 kHz). At 250 and 500 Hz the tick starts it here
    // and waits for it: the step uses this tick's sample. At 1 kHz the wait does not fit the period (burst
    // plus the longest step > 16k cycles): the step uses the burst started at the last tick's top, one
    // period old, and this tick's starts once it has been taken (docs/firmware.md "IMU").
    mpu6050::Sample s;
    bool fresh = hal::tick_rate() <= 500;
    if (fresh) sensor::start();
    bool ok = sensor::read(&s, fresh);
    if (!fresh) sensor::start();
    // Ticks missed while a step overran were counted as one overrun by that step; the filter gets the
    // true time since the last step.
    uint32_t dt = (uint32_t)hal::tick_period_us() * (missed + 1);
    uint16_t duty;
    uint8_t dir;
    control(s, ok, hal::encoder_count(), dt > 65535 ? 65535 : (uint16_t)dt, &duty, &dir);
    telemetry::tick();
    finish(start, late_stamp, &duty, &dir);  // the whole tick, telemetry included
    MARK_CLOSE(REGION_STEP);
}
#else
void hil_frame(const ProtoHilSensor& in) {
    hil_in = in;
    frame_pending = true;
}

bool hil_pending() { return frame_pending; }
bool due() { return frame_pending; }

// Each HIL_SENSOR runs exactly one control step, with dt = the configured period.
void run_hil() {
    frame_pending = false;
    hil_seen = true;
    hil_last_ms = hal::millis_now();
    MARK_OPEN(REGION_STEP);
    uint16_t start = hal::tick_stamp();
    mpu6050::Sample s;
    bool ok = sensor::from_hil(hil_in, &s);
    uint16_t duty;
    uint8_t dir;
    control(s, ok, hil_in.encoder, hal::tick_period_us(), &duty, &dir);
    // before the reply: the actuator frame carries an OVERRUNS disarm of this very tick
    finish(start, (uint16_t)(start + hal::tick_counts_per_period()), &duty, &dir);
    ProtoHilActuator a = {hil_in.tick, duty, dir, app::status_bits()};
    link_tx::send(PROTO_ID_HIL_ACTUATOR, &a);
    telemetry::tick();
    MARK_CLOSE(REGION_STEP);
}

void check_hil_timeout() {
    if (app::safety.armed && hil_seen && hal::millis_now() - hil_last_ms > settings::values().hil_timeout_ms) {
        app::safety.raise(PROTO_FAULT_HIL_TIMEOUT);
        motor::stop();
    }
}
#endif

}  // namespace tick
