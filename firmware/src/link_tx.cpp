#include "link_tx.h"
#include "app.h"
#include "hal.h"

namespace link_tx {
namespace {
ProtoSender tx;
uint8_t txbuf[PROTO_TX_MAX_ENCODED + 1];
}

// Encoded straight into the TX ring when it has the room in one run (nearly always: it restarts at 0
// whenever empty), else into txbuf and copied (serial_write waits if the ring is full).
void send(uint8_t id, const void* msg) {
    uint8_t* ring = hal::serial_space(sizeof txbuf);
    uint8_t n = tx.encode(id, msg, ring ? ring : txbuf, sizeof txbuf);
    if (!n) return;
    if (ring) hal::serial_commit(n);
    else hal::serial_write(txbuf, n);
}

void ack(const ProtoMsg* m) {
    ProtoAck a = {m->id, m->seq};
    send(PROTO_ID_ACK, &a);
}

void error(const ProtoMsg* m, uint8_t code, uint8_t detail) {
    ProtoError e = {m->id, m->seq, code, detail};
    send(PROTO_ID_ERROR, &e);
}

void param_value(uint8_t id) {
    ProtoParamValue v = {id, PROTO_PARAM_COUNT, app::params.get(id)};
    send(PROTO_ID_PARAM_VALUE, &v);
}

void version(uint16_t nonce) {
    ProtoVersion v;
    v.nonce = nonce;
    v.protocol_version = PROTO_VERSION;
    v.schema_hash = PROTO_SCHEMA_HASH;
    v.fw_major = FW_VERSION_MAJOR;
    v.fw_minor = FW_VERSION_MINOR;
    v.fw_patch = FW_VERSION_PATCH;
    v.variant = BIKE_HIL ? PROTO_VARIANT_HIL : PROTO_VARIANT_BIKE;
    v.loop_rate_hz = hal::tick_rate();
    v.reset_cause = hal::reset_cause();
    v.param_source = app::params.source;
    v.uptime_ms = hal::millis_now();
    v.param_count = PROTO_PARAM_COUNT;
    send(PROTO_ID_VERSION, &v);
}

void consequents(uint8_t group) {
    ProtoConsequents c;
    c.group = group;
    for (uint8_t k = 0; k < 9; k++) {
        uint8_t j = (uint8_t)(3 * group + k / 3);
        c.a[k] = fx::q_to_f32(app::ctl.fuzzy.a[j][k % 3], FXQ_A);  // (float)a / 2^22, in integers
    }
    send(PROTO_ID_CONSEQUENTS, &c);
}

void fault_counts() {
    ProtoFaultCounts f;
    for (uint8_t i = 0; i < SAFETY_FAULT_BITS; i++) f.counts[i] = app::safety.counts[i];
    f.twi_timeouts = hal::twi_timeouts();
    f.encoder_errors = hal::encoder_errors();
    f.rx_overflows = hal::serial_rx_overflows();
    app::safety.counts_changed = false;
    send(PROTO_ID_FAULT_COUNTS, &f);
}

}  // namespace link_tx
