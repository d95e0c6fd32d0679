// The operating mode and its reference: BALANCE (roll reference 0), TRACK (a roll reference: constant,
// step or sine), MANUAL (a steering angle, the outer loop bypassed), MOTOR_OFF. SET_MODE converts the
// command's floats once; the tick then adds integers only (no float, no sinf on the tick).
#ifndef BIKE_REFERENCE_H
#define BIKE_REFERENCE_H
#include <stdint.h>
#include "proto/protocol_gen.h"

namespace reference {
uint8_t mode();  // PROTO_MODE_*
// SET_MODE: checks the command's arguments (0, or the PROTO_ERROR_* with the field index in *detail),
// then switches mode and reference.
uint8_t set_mode(const ProtoCommand& c, uint8_t* detail);
// The reference's per-tick values at the current loop rate (after SET_MODE and a loop_rate_hz change).
void prepare();
// This tick's reference into the core: phi_ref; in MANUAL the steering angle, with no outer step.
void tick();
}

#endif
