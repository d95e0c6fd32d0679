#include "motor.h"
#include "app.h"
#include "hal.h"
#include "pins.h"
#include "settings.h"

namespace motor {
namespace {
int16_t duty_signed;  // last output, signed duty counts (the slew limit steps from it)
}

void stop() {
    duty_signed = 0;
#if !BIKE_HIL
    hal::motor_off();
#endif
}

// Duty from the PID output (FXQ_OUT, -1..1 of full duty): limit, slew, then the pins or HIL.
void drive(bool run, uint16_t* duty_out, uint8_t* dir_out) {
    const int32_t out = app::ctl.out;
    int16_t want = 0;
    if (run) {
        int32_t o = out;
        uint32_t mag = (uint32_t)(o < 0 ? -o : o);
        uint32_t d = (mag * MOTOR_PWM_TOP + 32768UL) >> 16;
        if (d > settings::values().duty_limit) d = settings::values().duty_limit;
        want = o < 0 ? -(int16_t)d : (int16_t)d;
        int16_t slew = (int16_t)settings::values().slew_limit;
        if (slew) {
            int16_t step = want - duty_signed;
            if (step > (int16_t)slew) want = duty_signed + (int16_t)slew;
            else if (step < -(int16_t)slew) want = duty_signed - (int16_t)slew;
        }
    }
    duty_signed = want;
    // DIR = 1 for a positive command (as hil_sim's FirmwareTwin: u >= 0 -> 1)
    *dir_out = run && out >= 0 ? 1 : 0;
    *duty_out = (uint16_t)(want < 0 ? -want : want);
#if !BIKE_HIL
    hal::motor_write(*duty_out, *dir_out);
#endif
}

}  // namespace motor
