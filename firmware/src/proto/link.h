// The firmware's side of the serial protocol (docs/protocol.md), portable C++ (gnu++11): no Arduino
// include, no malloc, no clock, so the same code runs on the UNO and in host tests (fuzzed under ASan).
//
// Receive: hand every byte from the UART to ProtoReceiver::feed(). It COBS-decodes into a fixed buffer,
// checks length, id and CRC, and only then calls the handler once with a typed ProtoMsg. Every rejected
// frame lands in exactly one counter; a rejected frame never reaches the handler.
// Send: ProtoSender::encode() packs a message struct into a caller buffer as a whole frame (COBS + 0x00)
// with the next sequence number; write the bytes to the UART.
//
//   static void on_msg(const ProtoMsg* m, void* ctx) {
//       switch (m->id) { case PROTO_ID_PARAM_SET: ... m->u.param_set.value ...; }
//   }
//   ProtoReceiver rx(on_msg, 0);  ProtoSender tx;
//   while (Serial.available()) rx.feed((uint8_t)Serial.read());
//   ProtoTelemetry t = {...}; uint8_t buf[PROTO_TX_MAX_ENCODED + 1];
//   uint8_t n = tx.encode(PROTO_ID_TELEMETRY, &t, buf, sizeof buf); Serial.write(buf, n);
#ifndef PROTO_LINK_H
#define PROTO_LINK_H
#include <stdint.h>
#include "protocol_gen.h"

// Counters wrap at 65536 (the host takes differences modulo 2^16).
struct ProtoCounters {
    uint16_t frames_ok;
    uint16_t cobs_errors;  // block length running past the delimiter
    uint16_t crc_errors;   // known id, right length, CRC (with the id's CRC extra) wrong
    uint16_t bad_length;   // shorter than id+seq+crc, or payload not the schema's size for the id
    uint16_t unknown_id;   // an id this side does not receive
    uint16_t oversized;    // more encoded bytes than this side's longest frame before a delimiter
    uint16_t seq_gaps;     // frames missing according to the sequence numbers of good frames
};

// CRC-16/MCRF4XX (MAVLink X.25): init PROTO_CRC_INIT, no final xor.
#define PROTO_CRC_INIT 0xFFFFu
uint16_t proto_crc_accumulate(uint8_t byte, uint16_t crc);
uint16_t proto_crc16(const uint8_t* data, uint8_t len, uint16_t crc);

typedef void (*ProtoHandler)(const ProtoMsg* msg, void* ctx);

class ProtoReceiver {
public:
    // constexpr: a static receiver is constant-initialized (no constructor code)
    constexpr explicit ProtoReceiver(ProtoHandler handler = 0, void* ctx = 0)
        : handler_(handler), ctx_(ctx), buf_{}, len_(0), enc_len_(0), remaining_(0), code_(0), discard_(false),
          have_seq_(false), last_seq_(0), c_{} {}
    void set_handler(ProtoHandler handler, void* ctx);
    // One byte off the wire. Calls the handler (at most once) when a valid frame ends with this byte.
    void feed(uint8_t byte);
    void feed(const uint8_t* data, uint16_t n);
    void reset_seq();                 // next frame counts no gap (e.g. after the host reconnects)
    const ProtoCounters& counters() const { return c_; }
    uint16_t rejected() const;        // sum of the rejection counters (TELEMETRY.rx_rejected)

private:
    void finish();
    void restart();
    ProtoHandler handler_;
    void* ctx_;
    uint8_t buf_[PROTO_RX_MAX_DECODED];
    uint8_t len_;        // decoded bytes in buf_
    uint8_t enc_len_;    // encoded bytes of this frame so far (saturates)
    uint8_t remaining_;  // data bytes left in the current COBS block
    uint8_t code_;       // current block's code byte; 0 = no byte of this frame yet
    bool discard_;       // frame too long: drop until the delimiter
    bool have_seq_;
    uint8_t last_seq_;
    ProtoCounters c_;
};

// Encode message `id` (a struct of the matching type at `msg`) as a whole frame with sequence `seq` into
// out[0..cap). Returns the frame's length including the 0x00, or 0 if this side does not send `id` or cap is
// too small (PROTO_TX_MAX_ENCODED + 1 always suffices).
uint8_t proto_encode_frame(uint8_t id, uint8_t seq, const void* msg, uint8_t* out, uint8_t cap);

class ProtoSender {
public:
    constexpr ProtoSender() : seq_(0) {}
    // As proto_encode_frame with this sender's next sequence number (advanced only on success).
    uint8_t encode(uint8_t id, const void* msg, uint8_t* out, uint8_t cap);
    uint8_t next_seq() const { return seq_; }

private:
    uint8_t seq_;
};

// Parameters (table in protocol_gen.h). proto_param_check: 0 if `value` may be stored now, else the
// PROTO_ERROR_* code to answer (UNKNOWN_PARAM, NOT_FINITE, NOT_INTEGER, OUT_OF_RANGE, BAD_STATE).
bool proto_param_info(uint8_t id, ProtoParamInfo* out);
// Not NaN and not an infinity: every finite float32 up to FLT_MAX is (the exponent bits, not a compare
// against a constant such as 3.4e38, which lies below FLT_MAX).
bool proto_finite(float value);
uint8_t proto_param_check(uint8_t id, float value, bool armed);
float proto_param_default(uint8_t id);  // 0 for an unknown id

#endif
