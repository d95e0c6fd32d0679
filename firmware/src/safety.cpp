#include "safety.h"

bool Safety::raise(uint16_t bits) {
    uint16_t fresh = (uint16_t)(bits & ~faults);
    if (fresh) {
        fault_events++;
        counts_changed = true;
        for (uint8_t i = 0; i < SAFETY_FAULT_BITS; i++)
            if (fresh & (1u << i)) counts[i]++;
    }
    faults |= bits;
    if ((bits & SAFETY_BLOCKING_FAULTS) && armed) {
        armed = false;
        return true;
    }
    return false;
}

uint8_t Safety::try_arm(bool imu_ok, bool calibrated, int32_t abs_phi, int32_t arm_limit) {
    if (armed) return 0;
    if (blocked() || !imu_ok || !calibrated || abs_phi > arm_limit) return PROTO_ERROR_BAD_STATE;
    armed = true;
    consecutive_overruns = 0;
    return 0;
}

uint8_t Safety::clear() {
    if (armed) return PROTO_ERROR_BAD_STATE;
    faults = 0;
    consecutive_overruns = 0;
    return 0;
}

void Safety::tick_overrun(bool late, uint16_t max_consecutive) {
    if (!late) {
        consecutive_overruns = 0;
        return;
    }
    if (consecutive_overruns < 0xFFFF) consecutive_overruns++;
    if (consecutive_overruns >= max_consecutive) raise(PROTO_FAULT_OVERRUNS);
}
