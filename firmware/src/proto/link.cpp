// Portable link code: see link.h. Byte-at-a-time COBS decoding keeps RAM to one frame buffer.
#include "link.h"

#ifdef __AVR__
#include <util/crc16.h>
#endif

uint16_t proto_crc_accumulate(uint8_t byte, uint16_t crc) {
#ifdef __AVR__
    // avr-libc's _crc_ccitt_update is this very CRC (reflected 0x1021, the C form below in its manual)
    // in 12 instructions: a TELEMETRY frame's CRC in about 600 cycles instead of 1,500
    return _crc_ccitt_update(crc, byte);
#else
    // MAVLink's crc_accumulate: the table-free form (no 512-byte table on a 2 KB-RAM chip)
    uint8_t tmp = byte ^ (uint8_t)(crc & 0xFF);
    tmp ^= (uint8_t)(tmp << 4);
    return (uint16_t)((crc >> 8) ^ ((uint16_t)tmp << 8) ^ ((uint16_t)tmp << 3) ^ (tmp >> 4));
#endif
}

uint16_t proto_crc16(const uint8_t* data, uint8_t len, uint16_t crc) {
    for (uint8_t i = 0; i < len; i++) crc = proto_crc_accumulate(data[i], crc);
    return crc;
}

void ProtoReceiver::set_handler(ProtoHandler handler, void* ctx) {
    handler_ = handler;
    ctx_ = ctx;
}

void ProtoReceiver::reset_seq() { have_seq_ = false; }

uint16_t ProtoReceiver::rejected() const {
    return (uint16_t)(c_.cobs_errors + c_.crc_errors + c_.bad_length + c_.unknown_id + c_.oversized);
}

void ProtoReceiver::restart() {
    len_ = 0;
    enc_len_ = 0;
    remaining_ = 0;
    code_ = 0;
    discard_ = false;
}

void ProtoReceiver::feed(const uint8_t* data, uint16_t n) {
    for (uint16_t i = 0; i < n; i++) feed(data[i]);
}

void ProtoReceiver::feed(uint8_t b) {
    if (b == 0) {  // delimiter: the frame so far is complete
        if (discard_) c_.oversized++;
        else if (code_ == 0) { /* empty frame (0x00 0x00): a resync, not an error */ }
        else if (remaining_ != 0) c_.cobs_errors++;
        else finish();
        restart();
        return;
    }
    if (discard_) return;
    // Same limit as the host decoder: encoded length. Decoded length < encoded, so buf_ never overflows.
    if (++enc_len_ > PROTO_RX_MAX_ENCODED) {
        discard_ = true;
        return;
    }
    if (remaining_ == 0) {  // a code byte: a block that was not full (code < 0xFF) implied a zero
        if (code_ != 0 && code_ != 0xFF) buf_[len_++] = 0;
        code_ = b;
        remaining_ = (uint8_t)(b - 1);
    } else {
        buf_[len_++] = b;
        remaining_--;
    }
}

void ProtoReceiver::finish() {
    if (len_ < PROTO_HEADER_SIZE + PROTO_CRC_SIZE) {
        c_.bad_length++;
        return;
    }
    uint8_t plen, extra;
    if (!proto_rx_info(buf_[0], &plen, &extra)) {
        c_.unknown_id++;
        return;
    }
    if (len_ != PROTO_HEADER_SIZE + plen + PROTO_CRC_SIZE) {
        c_.bad_length++;
        return;
    }
    uint16_t crc = proto_crc16(buf_, (uint8_t)(len_ - PROTO_CRC_SIZE), PROTO_CRC_INIT);
    crc = proto_crc_accumulate(extra, crc);
    if (crc != (uint16_t)(buf_[len_ - 2] | ((uint16_t)buf_[len_ - 1] << 8))) {
        c_.crc_errors++;
        return;
    }
    ProtoMsg m;
    m.id = buf_[0];
    m.seq = buf_[1];
    if (!proto_rx_unpack(&m, buf_ + PROTO_HEADER_SIZE)) {  // cannot happen after rx_info; kept as a guard
        c_.unknown_id++;
        return;
    }
    if (have_seq_) c_.seq_gaps = (uint16_t)(c_.seq_gaps + (uint8_t)(m.seq - last_seq_ - 1));
    have_seq_ = true;
    last_seq_ = m.seq;
    c_.frames_ok++;
    if (handler_) handler_(&m, ctx_);
}

namespace {
// One pass of the encoder: the bytes of [src, src + n) copied to dst, one byte after their COBS place, each
// into the CRC, each zero made the code (distance) of the block before it (*code_at: the open code's
// place). flatten: the CRC step (avr-libc's 12-instruction asm on the AVR) inlined into the loop instead of
// a call per byte.
__attribute__((flatten)) uint16_t copy_crc_cobs(uint8_t* dst, const uint8_t* src, uint8_t n, uint8_t** code_at,
                                                uint16_t crc) {
    uint8_t* c = *code_at;
    for (const uint8_t* const end = src + n; src != end; src++, dst++) {
        uint8_t b = *src;
        *dst = b;
        crc = proto_crc_accumulate(b, crc);
        if (b == 0) {  // (already in the CRC)
            *c = (uint8_t)(dst - c);
            c = dst;
        }
    }
    *code_at = c;
    return crc;
}
}  // namespace

uint8_t proto_encode_frame(uint8_t id, uint8_t seq, const void* msg, uint8_t* out, uint8_t cap) {
    uint8_t plen, extra;
    if (!proto_tx_info(id, &plen, &extra)) return 0;
    uint8_t n = (uint8_t)(PROTO_HEADER_SIZE + plen + PROTO_CRC_SIZE);
    // worst-case COBS size of n bytes (n < 254): n + 1, plus the delimiter
    if ((uint16_t)n + 2 > cap) return 0;
    // The raw frame goes straight to out[1..n], one byte after where COBS puts it, and is COBS-encoded in
    // place: below 254 bytes a non-zero byte keeps its place, each zero becomes the code (distance) of the
    // block before it, and out[0] the first block's. No second buffer and one pass for the copy, the CRC
    // and the zeros (3.2k cycles for a TELEMETRY frame with a raw buffer and a COBS copy, now about 1.3k).
    uint8_t head[PROTO_HEADER_SIZE] = {id, seq};
    uint8_t* code_at = out;
    uint16_t crc = copy_crc_cobs(out + 1, head, PROTO_HEADER_SIZE, &code_at, PROTO_CRC_INIT);
    uint8_t* p = out + 1 + PROTO_HEADER_SIZE;
#if PROTO_WIRE_IS_STRUCT
    const uint8_t* payload = (const uint8_t*)msg;  // the struct is the payload: copied by the pass
#else
    proto_tx_pack(id, msg, p);                     // packed in place, then passed over (a copy onto itself)
    const uint8_t* payload = p;
#endif
    crc = copy_crc_cobs(p, payload, plen, &code_at, crc);
    crc = proto_crc_accumulate(extra, crc);
    p += plen;
    uint8_t crc_bytes[PROTO_CRC_SIZE] = {(uint8_t)crc, (uint8_t)(crc >> 8)};
    copy_crc_cobs(p, crc_bytes, PROTO_CRC_SIZE, &code_at, 0);  // (the returned CRC is not needed)
    p += PROTO_CRC_SIZE;
    *code_at = (uint8_t)(p - code_at);  // p = out + n + 1: the delimiter's place
    *p = 0;
    return (uint8_t)(n + 2);
}

uint8_t ProtoSender::encode(uint8_t id, const void* msg, uint8_t* out, uint8_t cap) {
    uint8_t n = proto_encode_frame(id, seq_, msg, out, cap);
    if (n) seq_++;
    return n;
}

bool proto_param_info(uint8_t id, ProtoParamInfo* out) {
    if (id >= PROTO_PARAM_COUNT) return false;
    PROTO_READ_TABLE(out, &proto_param_table[id], sizeof *out);
    return true;
}

float proto_param_default(uint8_t id) {
    ProtoParamInfo p;
    return proto_param_info(id, &p) ? p.def : 0.0f;
}

bool proto_finite(float value) {
    uint32_t u;
    memcpy(&u, &value, 4);
    return (u & 0x7F800000UL) != 0x7F800000UL;  // exponent all ones: an infinity or a NaN
}

namespace {
// The checks below on the float32's bits, no float arithmetic (the firmware links no soft-float
// library): a finite float32 orders as its sign-magnitude integer (+0 and -0 equal), and it is an
// integer when no bit of its significand lies below 2^0.
int32_t f32_order(float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    int32_t mag = (int32_t)(u & 0x7FFFFFFFUL);
    return (u >> 31) ? -mag : mag;
}

bool f32_is_integer(float v) {
    uint32_t u;
    memcpy(&u, &v, 4);
    int16_t e = (int16_t)((u >> 23) & 0xFF) - 150;  // value = significand * 2^e
    if ((u & 0x7FFFFFFFUL) == 0 || e >= 0) return true;
    if (e < -23) return false;                        // 0 < |v| < 1
    return (((u & 0x7FFFFFUL) | 0x800000UL) & ((1UL << -e) - 1)) == 0;
}
}  // namespace

uint8_t proto_param_check(uint8_t id, float value, bool armed) {
    ProtoParamInfo p;
    if (!proto_param_info(id, &p)) return PROTO_ERROR_UNKNOWN_PARAM;
    if (!proto_finite(value)) return PROTO_ERROR_NOT_FINITE;
    int32_t v = f32_order(value);
    if (v < f32_order(p.min) || v > f32_order(p.max)) return PROTO_ERROR_OUT_OF_RANGE;
    if ((p.flags & PROTO_PARAM_FLAG_INT) && !f32_is_integer(value)) return PROTO_ERROR_NOT_INTEGER;
    if (p.flags & PROTO_PARAM_FLAG_ALLOWED) {
        bool found = false;
        for (uint8_t i = 0; i < PROTO_PARAM_ALLOWED_COUNT; i++) {
            ProtoParamAllowed a;
            PROTO_READ_TABLE(&a, &proto_param_allowed[i], sizeof a);
            if (a.id == id && f32_order(a.value) == v) found = true;
        }
        if (!found) return PROTO_ERROR_OUT_OF_RANGE;
    }
    if (armed && !(p.flags & PROTO_PARAM_FLAG_LIVE)) return PROTO_ERROR_BAD_STATE;
    return 0;
}
