// Frames out. Every message the firmware sends goes through send(): encoded (sequence number, CRC,
// COBS) into one buffer and queued on the UART's TX ring. The helpers fill the common replies.
#ifndef BIKE_LINK_TX_H
#define BIKE_LINK_TX_H
#include <stdint.h>
#include "proto/link.h"

namespace link_tx {
void send(uint8_t id, const void* msg);
void ack(const ProtoMsg* m);
void error(const ProtoMsg* m, uint8_t code, uint8_t detail);
void param_value(uint8_t id);      // PARAM_VALUE of parameter id
void version(uint16_t nonce);      // VERSION (nonce 0: the unasked one after every reset)
void consequents(uint8_t group);   // CONSEQUENTS of rules 3 group .. 3 group + 2
void fault_counts();               // FAULT_COUNTS; clears safety.counts_changed
}

#endif
