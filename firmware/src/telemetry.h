// TELEMETRY every telemetry_divider ticks, built from the tick it is due on (integer scaling of the core's
// fixed-point state); the frame goes out on the next tick, so no tick carries both the build and the send.
#ifndef BIKE_TELEMETRY_H
#define BIKE_TELEMETRY_H
#include <stdint.h>

namespace telemetry {
void tick();                       // after the control step: send the frame built last tick, build when due
void note_load(uint8_t half_pct);  // this tick's length (0.5 % of the period): the frame carries the longest
}

#endif
