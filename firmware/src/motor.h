// The motor output stage: the PID output (ControlStep::out) to a duty, limited by motor_duty_limit and
// motor_slew_limit, written to the pins (bike) or returned for HIL_ACTUATOR (HIL: pins never driven).
#ifndef BIKE_MOTOR_H
#define BIKE_MOTOR_H
#include <stdint.h>
#include "proto/protocol_gen.h"

namespace motor {
// run false: duty 0. Writes the pins (bike build) and returns what was written. A motor test, while one
// runs, drives instead (enc: this tick's steering count, after encoder_reverse).
void drive(bool run, int32_t enc, uint16_t* duty_out, uint8_t* dir_out);
void stop();  // off now, outside the tick (commands, faults found before the core step); ends a test

// Bring-up's MOTOR_TEST (bike build): the steering PID holds MANUAL's angle with the bike disarmed, its duty
// capped by the test's (at most motor_test_duty), for at most 1 s; it ends early when the encoder has moved
// motor_test_max_counts from the start (a motor that runs away: reversed leads), when any frame arrives
// (interrupt()) or when stop() is called. 0 (ACK; MOTOR_TEST_RESULT follows) or PROTO_ERROR_*.
uint8_t test_start(const ProtoMotorTest& t);
void interrupt();  // a frame arrived: an active test ends now
}

#endif
