// The link's receive side: every byte from the UART into the frame decoder, each valid frame to its
// handler (parameters, consequents, fault counts, HIL_SENSOR here; COMMAND in commands.h), and the
// multi-frame replies (PARAM_GET 255, CONSEQUENTS_GET 255, FAULT_COUNTS after a new fault), which go out
// one frame per loop pass when the TX ring has room, so that they never block the control loop.
#ifndef BIKE_MESSAGES_H
#define BIKE_MESSAGES_H
#include <stdint.h>

namespace messages {
void begin();                 // setup(): the frame handler
void receive(uint8_t byte);   // one byte off the wire; a frame it completes is handled at once
void send_pending();          // the next frame of a multi-frame reply, if the TX ring has room
bool pending();               // a multi-frame reply (or FAULT_COUNTS) has frames still to go
uint16_t rx_rejected();       // frames rejected by the decoder since boot (TELEMETRY.rx_rejected)
}

#endif
