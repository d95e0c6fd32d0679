// Parameters into the subsystems they configure: the core's setters, the loop rate, and the integer forms
// of the parameters the tick reads (converted once when set, not a float conversion per tick). The
// values themselves (float, as the schema has them) and their EEPROM image are params.h's.
#ifndef BIKE_SETTINGS_H
#define BIKE_SETTINGS_H
#include <stdint.h>

namespace settings {
struct TickValues {
    int32_t fall_limit_q, arm_limit_q;  // FXQ_RAD
    uint16_t duty_limit, slew_limit;    // duty counts, counts per tick (0: no slew limit)
    uint16_t telemetry_divider, max_overruns, hil_timeout_ms;
    uint16_t test_duty, test_max_counts;     // motor_test_duty, motor_test_max_counts
    uint8_t encoder_reverse, motor_reverse;  // 0 or 1
};
const TickValues& values();
bool adaptation();  // the `adaptation` parameter; the critic learns only when app::adapting() too

// PARAM_SET: the schema's check, this firmware's own, then the subsystem's; a refusal restores the old
// value. 0 or the PROTO_ERROR_* to answer.
uint8_t set(uint8_t id, float v);
void apply_all();       // every parameter (after load from EEPROM or defaults)
// CONSEQUENTS_SET: one rule of the initial (and current) table, disarmed only; its 3 FXQ_A words (the message
// carries them) checked before any is stored. 0 or the PROTO_ERROR_* to answer (detail: the bad value's index).
uint8_t set_consequents(uint8_t rule, const int32_t a[3], uint8_t* detail);
void load_defaults();   // PARAM_LOAD_DEFAULTS

int32_t deg_to_rad_q(float deg);  // degrees (a parameter or command) to FXQ_RAD
}

#endif
