// The motor output stage: the PID output (ControlStep::out) to a duty, limited by motor_duty_limit and
// motor_slew_limit, written to the pins (bike) or returned for HIL_ACTUATOR (HIL: pins never driven).
#ifndef BIKE_MOTOR_H
#define BIKE_MOTOR_H
#include <stdint.h>

namespace motor {
// run false: duty 0. Writes the pins (bike build) and returns what was written.
void drive(bool run, uint16_t* duty_out, uint8_t* dir_out);
void stop();  // off now, outside the tick (commands, faults found before the core step)
}

#endif
