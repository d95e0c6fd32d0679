#include "app.h"
#include "calibration.h"
#include "commands.h"
#include "hal.h"
#include "link_tx.h"
#include "messages.h"
#include "reference.h"
#include "sensor.h"
#include "settings.h"
#include "tick.h"

namespace app {

// The controller is zero-initialized (.bss), not constant-initialized by ControlStep's constexpr constructor:
// a constant-initialized object keeps its whole image in flash for the start-up copy to .data (569 B, 419 of
// them zeros). Its non-zero defaults come from the boot instead: setup() sets every parameter through its
// setter (settings::apply_all) and the few defaults no parameter carries (core_defaults below). The state
// after setup() is the constructor's plus the boot's, byte for byte (tests/firmware/test_firmware_boot_state.py
// compares it with a build that keeps the image: -DBIKE_CTL_IMAGE=1). A union whose constexpr constructor
// zeroes its byte array: C++11 has no other constant initializer that leaves a class with a user constructor
// all zero (the core's constructors stay the host's and the benchmark's defaults).
#if BIKE_CTL_IMAGE
ControlStep ctl;
#else
namespace {
union ZeroedControlStep {
    constexpr ZeroedControlStep() : bytes{} {}
    uint8_t bytes[sizeof(ControlStep)];
    ControlStep ctl;
};
ZeroedControlStep zeroed_ctl;
}  // namespace
ControlStep& ctl = zeroed_ctl.ctl;  // a constant reference: the compiler addresses the object directly
#endif
Params params;
Safety safety;

// The critic tunes the consequents only while its output steers the bike: armed, in BALANCE or TRACK.
// Disarmed (e.g. the bike held before release), in MANUAL or MOTOR_OFF it would learn from a loop that
// is not closed. The status bit ADAPTING says exactly this.
bool adapting() {
    uint8_t mode = reference::mode();
    return settings::adaptation() && safety.armed && (mode == PROTO_MODE_BALANCE || mode == PROTO_MODE_TRACK);
}

uint8_t status_bits() {
    uint8_t s = 0;
    if (safety.armed) s |= PROTO_STATUS_ARMED;
    if (safety.blocked()) s |= PROTO_STATUS_FAULT_LATCHED;
    if (BIKE_HIL) s |= PROTO_STATUS_HIL;
    if (sensor::ok()) s |= PROTO_STATUS_IMU_OK;
    if (calibration::done()) s |= PROTO_STATUS_CALIBRATED;
    if (params.source != PROTO_PARAM_SOURCE_EEPROM) s |= PROTO_STATUS_PARAMS_DEFAULTS;
    if (adapting()) s |= PROTO_STATUS_ADAPTING;
    return s;
}

// ControlStep's constructor defaults that no parameter sets (the others follow from settings::apply_all): the
// plant-gradient sign, the critic on and the MPU6050's 131 LSB/(deg/s).
static void core_defaults() {
#if !BIKE_CTL_IMAGE
    ctl.fuzzy.s = -1;
    ctl.fuzzy.set_critic_enabled(true);
    ctl.set_gyro_scale(131.0);
#endif
}

void setup() {
    hal::motor_init();  // first: the H-bridge input is driven low before anything else can fail
    hal::encoder_init();
    hal::serial_begin(PROTO_BAUD);
    messages::begin();
    core_defaults();
    ctl.pid.set_limits(-1.0, 1.0);  // PID output = fraction of full duty, as hil_sim's FirmwareTwin
    // The bench's initial table (hil_sim/control/fuzzy.py BENCH_CONSEQUENTS, docs/controllers.md "Bench
    // cases"): kp 2, kd +0.08 s on every rule, i.e. a1 = -2.0, a2 = -8.0 in FXQ_A, for both controller forms
    // (the low-speed extension's schedule scales its inputs); a table saved with the parameters (CONSEQUENTS_SET,
    // PARAM_SAVE: a learned one) replaces it. RESET_ADAPTATION returns here.
    if (!params.load_eeprom(&ctl.fuzzy.a_init[0][0])) {
        for (uint8_t j = 0; j < 9; ++j) {
            ctl.fuzzy.a_init[j][0] = 0;
            ctl.fuzzy.a_init[j][1] = -8388608L;
            ctl.fuzzy.a_init[j][2] = -33554432L;
        }
        if (params.source != PROTO_PARAM_SOURCE_DEFAULTS_BLANK) safety.raise(PROTO_FAULT_EEPROM_FALLBACK);
    }
    uint8_t cause = hal::reset_cause();
    // a REBOOT's watchdog reset was asked for: shown in VERSION.reset_cause, not a fault
    if ((cause & PROTO_RESET_CAUSE_WATCHDOG) && !(cause & PROTO_RESET_CAUSE_REQUESTED))
        safety.raise(PROTO_FAULT_WATCHDOG_RESET);
    if (cause & PROTO_RESET_CAUSE_BROWN_OUT) safety.raise(PROTO_FAULT_BROWNOUT_RESET);
    ctl.fuzzy.reset();
    if (!hal::tick_init((uint16_t)params.get_int(PROTO_PARAM_LOOP_RATE_HZ))) hal::tick_init(1000);
    settings::apply_all();
    sensor::begin();
    tick::resync();
    link_tx::version(0);
    hal::watchdog_on();
}

// Work loop() has now, checked with interrupts off before it sleeps: a received byte, a step due, a
// multi-frame reply going out one frame per pass, a REBOOT waiting for its ACK to leave. Everything else
// begins with an interrupt (Timer2's tick, a byte in or out, the TWI, an encoder edge), which ends the sleep.
static bool work_waiting() {
    return hal::serial_available() || tick::due() || messages::pending() || commands::reboot_pending();
}

void loop() {
    hal::watchdog_feed();
    for (uint8_t n = 0; n < 128; n++) {  // at most one RX ring per pass
        int16_t c = hal::serial_read();
        if (c < 0) break;
        messages::receive((uint8_t)c);
#if BIKE_HIL
        if (tick::hil_pending()) tick::run_hil();  // one step per HIL_SENSOR, in arrival order
#endif
    }
    messages::send_pending();
    if (commands::reboot_pending() && hal::serial_tx_idle()) hal::reboot();  // the ACK has left the TX ring
#if BIKE_HIL
    tick::check_hil_timeout();
#else
    tick::run_bike();
    sensor::probe();
#endif
    hal::idle(work_waiting);  // nothing to do: sleep (the simulator skips what the chip sleeps through)
}

}  // namespace app
