#include "commands.h"
#include "app.h"
#include "calibration.h"
#include "link_tx.h"
#include "motor.h"
#include "reference.h"
#include "sensor.h"
#include "settings.h"

namespace commands {
namespace {
bool reboot_requested;
}

bool reboot_pending() { return reboot_requested; }

void handle(const ProtoMsg* m) {
    ControlStep& ctl = app::ctl;
    Safety& safety = app::safety;
    const ProtoCommand& c = m->u.command;
    uint8_t err = 0, detail = c.command;
    switch (c.command) {
    case PROTO_COMMAND_ARM: {
        int32_t a = ctl.phi < 0 ? -ctl.phi : ctl.phi;
        err = safety.try_arm(sensor::ok(), calibration::done(), a, settings::values().arm_limit_q);
        if (!err) ctl.pid.reset();  // no integral or derivative history from the disarmed time
        break;
    }
    case PROTO_COMMAND_DISARM:
        safety.disarm();
        motor::stop();
        break;
    case PROTO_COMMAND_REBOOT:
        if (safety.armed) { err = PROTO_ERROR_BAD_STATE; break; }
        motor::stop();
        reboot_requested = true;  // loop() resets once the ACK is out
        break;
    case PROTO_COMMAND_SET_MODE:
        err = reference::set_mode(c, &detail);
        if (!err && reference::mode() == PROTO_MODE_MOTOR_OFF) motor::stop();
        break;
    case PROTO_COMMAND_RESET_ADAPTATION:
        ctl.fuzzy.reset();
        break;
    case PROTO_COMMAND_CLEAR_FAULTS:
        err = safety.clear();
        if (!err) {
            sensor::clear_faults();
            calibration::retry();
        }
        break;
    default:
        err = PROTO_ERROR_UNKNOWN_COMMAND;
        break;
    }
    if (err) link_tx::error(m, err, detail);
    else link_tx::ack(m);
}

}  // namespace commands
