// The control tick: sensor -> checks -> calibration -> reference -> ControlStep::step -> fall and core-state
// checks -> motor -> TELEMETRY -> load and overruns. The bike runs one per Timer2 period (run_bike, from
// loop()); the HIL build one per HIL_SENSOR frame, answered by HIL_ACTUATOR (run_hil).
#ifndef BIKE_TICK_H
#define BIKE_TICK_H
#include <stdint.h>
#include "proto/protocol_gen.h"

namespace tick {
void run_bike();          // a step if Timer2 has ticked since the last one (dt: the true time since it)
bool due();               // a step is waiting: Timer2 ticked since the last step (HIL: a frame is pending)
void resync();            // the tick clock restarts now: the time before (an EEPROM write, a new rate) is no overrun
uint32_t time_ms();       // millis() at the start of the current step (TELEMETRY.time_ms)
uint16_t overruns();      // ticks that ended after the next one began, since boot (wraps)
int32_t encoder_raw();    // the last step's encoder count before encoder_reverse (SENSOR_RAW)
int32_t encoder();        // and after it
// HIL: a frame to step on (handled from the receive loop), its step, and the link's silence check.
void hil_frame(const ProtoHilSensor& in);
bool hil_pending();
void run_hil();
void check_hil_timeout(); // armed and no HIL_SENSOR for hil_timeout_ms: HIL_TIMEOUT, motor off
}

#endif
