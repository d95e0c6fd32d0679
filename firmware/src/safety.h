// Arming and fault latching, portable (no hardware, no clock): the application feeds it events and asks
// it whether the motor may run. Fault bits are the protocol's (PROTO_FAULT_*); a latched "blocking" fault
// disarms at once and keeps the bike disarmed until CLEAR_FAULTS; informational bits (EEPROM fallback,
// watchdog / brown-out reset) are shown but do not stop arming.
#ifndef BIKE_SAFETY_H
#define BIKE_SAFETY_H
#include <stdint.h>
#include "proto/protocol_gen.h"

#define SAFETY_BLOCKING_FAULTS                                                                              \
    (PROTO_FAULT_FALL | PROTO_FAULT_IMU_ABSENT | PROTO_FAULT_IMU_STALE | PROTO_FAULT_IMU_CAL_FAILED |     \
     PROTO_FAULT_HIL_TIMEOUT | PROTO_FAULT_OVERRUNS | PROTO_FAULT_NOT_FINITE)

#define SAFETY_FAULT_BITS 10  // FALL (bit 0) .. NOT_FINITE (bit 9): the schema's enum.fault

class Safety {
public:
    // No constructor: the one instance is static, so zero-initialized (disarmed, nothing latched) before
    // any code runs, without constructor code in flash.
    // Latch fault bits; a blocking one disarms. Returns true if this newly disarmed the bike.
    bool raise(uint16_t bits);
    // 0 if armed now, else the PROTO_ERROR_* to answer (BAD_STATE: fault latched, IMU not ready, roll).
    uint8_t try_arm(bool imu_ok, bool calibrated, int32_t abs_phi, int32_t arm_limit);
    void disarm() { armed = false; }
    // CLEAR_FAULTS: only disarmed (else BAD_STATE). Returns 0 or the error code.
    uint8_t clear();
    // One control tick: late = the step overran its period. Raises OVERRUNS after max consecutive ones.
    void tick_overrun(bool late, uint16_t max_consecutive);
    bool blocked() const { return (faults & SAFETY_BLOCKING_FAULTS) != 0; }

    uint16_t faults;
    bool armed;
    uint16_t consecutive_overruns;
    uint16_t fault_events;   // every raise of a bit not already latched (wraps)
    // Latches per fault bit (bit i of PROTO_FAULT_*): a fault counts once when it latches, not once per tick
    // it persists; counted again after CLEAR_FAULTS. FAULT_COUNTS carries them (wrap at 65536).
    uint16_t counts[SAFETY_FAULT_BITS];
    bool counts_changed;     // a count moved since the application last reported them
};

#endif
