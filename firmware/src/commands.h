// COMMAND: ARM, DISARM, SET_MODE, RESET_ADAPTATION, CLEAR_FAULTS, REBOOT. Each is answered with ACK or
// ERROR (the command as detail, or the offending field's index for a bad SET_MODE argument).
#ifndef BIKE_COMMANDS_H
#define BIKE_COMMANDS_H
#include "proto/link.h"

namespace commands {
void handle(const ProtoMsg* m);
bool reboot_pending();  // REBOOT acknowledged: loop() resets once the ACK has left the TX ring
}

#endif
