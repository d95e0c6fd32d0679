#include "messages.h"
#include "app.h"
#include "commands.h"
#include "hal.h"
#include "link_tx.h"
#include "motor.h"
#include "sensor.h"
#include "settings.h"
#include "tick.h"

namespace messages {
namespace {
void on_msg(const ProtoMsg* m, void* ctx);
ProtoReceiver rx;  // all zero (.bss); begin() gives it its handler

uint8_t dump_param = 0xFF;  // next PARAM_VALUE of a PARAM_GET 255, 0xFF: none
uint8_t dump_cons = 0xFF, dump_cons_end;

void on_msg(const ProtoMsg* m, void*) {
    Params& params = app::params;
    motor::interrupt();  // any frame ends a running motor test (MOTOR_TEST_RESULT goes before the reply)
    switch (m->id) {
    case PROTO_ID_HELLO:
        rx.reset_seq();
        link_tx::version(m->u.hello.nonce);
        break;
    case PROTO_ID_PARAM_GET:
        if (m->u.param_get.param_id == PROTO_PARAM_ALL) dump_param = 0;
        else if (m->u.param_get.param_id < PROTO_PARAM_COUNT) link_tx::param_value(m->u.param_get.param_id);
        else link_tx::error(m, PROTO_ERROR_UNKNOWN_PARAM, m->u.param_get.param_id);
        break;
    case PROTO_ID_PARAM_SET: {
        uint8_t id = m->u.param_set.param_id;
        uint8_t err = settings::set(id, m->u.param_set.value);
        if (err) link_tx::error(m, err, id);
        else link_tx::param_value(id);
        break;
    }
    case PROTO_ID_PARAM_SAVE:
        if (app::safety.armed) { link_tx::error(m, PROTO_ERROR_BAD_STATE, 0); break; }
        motor::stop();
        if (params.save_eeprom(&app::ctl.fuzzy.a_init[0][0])) {
            params.source = PROTO_PARAM_SOURCE_EEPROM;
            link_tx::ack(m);
        } else {
            link_tx::error(m, PROTO_ERROR_EEPROM_FAILED, 0);
        }
        tick::resync();  // the write took many periods: not overruns of the control loop
        break;
    case PROTO_ID_PARAM_LOAD_DEFAULTS:
        if (app::safety.armed) { link_tx::error(m, PROTO_ERROR_BAD_STATE, 0); break; }
        settings::load_defaults();
        link_tx::ack(m);
        break;
    case PROTO_ID_CONSEQUENTS_GET:
        if (m->u.consequents_get.group == 255) { dump_cons = 0; dump_cons_end = 3; }
        else if (m->u.consequents_get.group < 3) { dump_cons = m->u.consequents_get.group; dump_cons_end = dump_cons + 1; }
        else link_tx::error(m, PROTO_ERROR_BAD_ARGUMENT, 0);
        break;
    case PROTO_ID_CONSEQUENTS_SET: {
        uint8_t detail = 0;
        uint8_t err = settings::set_consequents(m->u.consequents_set.rule, m->u.consequents_set.a, &detail);
        if (err) link_tx::error(m, err, detail);
        else link_tx::ack(m);
        break;
    }
    case PROTO_ID_COMMAND:
        commands::handle(m);
        break;
    case PROTO_ID_FAULT_COUNTS_GET:
        link_tx::fault_counts();
        break;
    case PROTO_ID_SENSOR_GET:
        sensor::send_raw(tick::encoder_raw());
        break;
    case PROTO_ID_MOTOR_TEST: {
        uint8_t err = motor::test_start(m->u.motor_test);
        if (err) link_tx::error(m, err, 0);
        else link_tx::ack(m);
        break;
    }
    case PROTO_ID_HIL_SENSOR:
#if BIKE_HIL
        tick::hil_frame(m->u.hil_sensor);
#else
        link_tx::error(m, PROTO_ERROR_UNSUPPORTED, 0);
#endif
        break;
    default:
        link_tx::error(m, PROTO_ERROR_BAD_FRAME, 0);
        break;
    }
}
}  // namespace

void begin() { rx.set_handler(on_msg, 0); }

void receive(uint8_t byte) { rx.feed(byte); }

uint16_t rx_rejected() { return rx.rejected(); }

bool pending() { return dump_param != 0xFF || dump_cons != 0xFF || app::safety.counts_changed; }

void send_pending() {
    if (dump_param != 0xFF && hal::serial_room() >= 14) {
        link_tx::param_value(dump_param);
        if (++dump_param >= PROTO_PARAM_COUNT) dump_param = 0xFF;
    } else if (dump_cons != 0xFF && hal::serial_room() >= 45) {
        link_tx::consequents(dump_cons);
        if (++dump_cons >= dump_cons_end) dump_cons = 0xFF;
    } else if (app::safety.counts_changed && hal::serial_room() >= 32) {
        link_tx::fault_counts();  // unasked, after each newly latched fault
    }
}

}  // namespace messages
