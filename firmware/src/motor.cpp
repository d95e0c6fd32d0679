#include "motor.h"
#include "app.h"
#include "hal.h"
#include "link_tx.h"
#include "pins.h"
#include "reference.h"
#include "settings.h"
#include "tick.h"

namespace motor {
namespace {
int16_t duty_signed;  // last output, signed duty counts (the slew limit steps from it)

#if !BIKE_HIL
const uint16_t TEST_MAX_MS = 1000;
struct Test {
    bool active;
    uint16_t duty, duration_ms, t0;   // duty: the cap; t0: millis() (low 16 bits) at the start
    int32_t start;                    // encoder count (after encoder_reverse) at the start
} test;

__attribute__((noinline)) void test_end(uint8_t why) {  // its frame off the callers' (the stack)
    if (!test.active) return;
    test.active = false;
    hal::motor_off();
    ProtoMotorTestResult r = {test.start, tick::encoder(), (uint16_t)((uint16_t)tick::time_ms() - test.t0), why};
    link_tx::send(PROTO_ID_MOTOR_TEST_RESULT, &r);
}

// One tick of the test: how far the fork has gone (further than a few degrees: a motor that runs away) and
// how long it ran. True while it goes on.
bool test_tick(int32_t enc) {
    int32_t moved = enc - test.start;
    if (moved < 0) moved = -moved;
    if (moved >= settings::values().test_max_counts) test_end(PROTO_MOTOR_TEST_STOP_MOVED);
    else if ((uint16_t)((uint16_t)tick::time_ms() - test.t0) >= test.duration_ms) test_end(PROTO_MOTOR_TEST_STOP_TIME);
    return test.active;
}
#endif
}  // namespace

void stop() {
#if !BIKE_HIL
    test_end(PROTO_MOTOR_TEST_STOP_FAULT);
    hal::motor_off();
#endif
    // last, not before the pins: no tail call here (with one, avr-gcc 5.4 left a dead `ret` after the jump in
    // the build with line information only, and `bikectl bench size` refused the two programs as different)
    duty_signed = 0;
}

void interrupt() {
#if !BIKE_HIL
    test_end(PROTO_MOTOR_TEST_STOP_INTERRUPTED);
#endif
}

uint8_t test_start(const ProtoMotorTest& t) {
#if BIKE_HIL
    (void)t;
    return PROTO_ERROR_UNSUPPORTED;
#else
    if (app::safety.armed || reference::mode() != PROTO_MODE_MANUAL) return PROTO_ERROR_BAD_STATE;
    if (t.duty == 0 || t.duty > settings::values().test_duty || t.duration_ms == 0 || t.duration_ms > TEST_MAX_MS)
        return PROTO_ERROR_BAD_ARGUMENT;
    test.duty = t.duty;
    test.duration_ms = t.duration_ms;
    test.t0 = (uint16_t)tick::time_ms();
    test.start = tick::encoder();
    app::ctl.pid.reset();  // as ARM: no history from the time the motor was off
    test.active = true;
    return 0;
#endif
}

// Duty from the PID output (FXQ_OUT, -1..1 of full duty): limit, slew, then the pins or HIL. A motor test
// runs the PID disarmed (MANUAL: it holds the commanded steering angle) with its own duty cap.
void drive(bool run, int32_t enc, uint16_t* duty_out, uint8_t* dir_out) {
    const int32_t out = app::ctl.out;
    uint16_t limit = settings::values().duty_limit;
#if !BIKE_HIL
    if (test.active && test_tick(enc)) {
        run = true;
        if (limit > test.duty) limit = test.duty;
    }
#else
    (void)enc;
#endif
    int16_t want = 0;
    if (run) {
        int32_t o = out;
        uint32_t mag = (uint32_t)(o < 0 ? -o : o);
        uint32_t d = (mag * MOTOR_PWM_TOP + 32768UL) >> 16;
        if (d > limit) d = limit;
        want = o < 0 ? -(int16_t)d : (int16_t)d;
        int16_t slew = (int16_t)settings::values().slew_limit;
        if (slew) {
            int16_t step = want - duty_signed;
            if (step > (int16_t)slew) want = duty_signed + (int16_t)slew;
            else if (step < -(int16_t)slew) want = duty_signed - (int16_t)slew;
        }
    }
    duty_signed = want;
    // DIR = 1 for a positive command (as hil_sim's FirmwareTwin: u >= 0 -> 1); motor_reverse: the leads swapped
    *dir_out = (run && out >= 0 ? 1 : 0) ^ (run ? settings::values().motor_reverse : 0);
    *duty_out = (uint16_t)(want < 0 ? -want : want);
#if !BIKE_HIL
    hal::motor_write(*duty_out, *dir_out);
#endif
}

}  // namespace motor
