// Cycle benchmark of our low-speed extension of the controller (fuzzy_q.h FX_FORM_LOWSPEED) on the
// ATmega328P (simavr): whole control steps with the extension's schedule in force (5 km/h), worst of a
// 400-step run at 1 kHz (decimation 10, the loop period prepared, the first step not counted), on the same
// synthetic sensor words as bench.cpp. Its own program: bench.cpp with its float twin fills the flash.
// Prints "cycles <stage> <fixed> 0" (no float twin has the extension), "phase_lowspeed_all_rules <k>
// <cycles>" (the worst step at each step k of the outer period with all 9 rules firing), "done".
#include "avr_io.h"
#include "bench_inputs.h"
#include "../core/control_step.h"

enum { LS_STEP, LS_ALL, LS_COMP, LS_N };
static const char* const NAMES[LS_N] = {"control_step_lowspeed", "control_step_lowspeed_all_rules",
                                        "control_step_lowspeed_compensated"};
static uint16_t worst[LS_N], phase_worst[10], overhead;

// LS_STEP: the default memberships, the plain accelerometer roll (the schedule's speed only); LS_ALL: the
// memberships so wide that all 9 rules fire (the fuzzy tick's worst case, as bench.cpp's
// control_step_all_rules); LS_COMP: the speed set for the compensated accelerometer roll too, as a bike
// runs it (with the IMU 0.4 m high)
static __attribute__((noinline)) void run(uint8_t which) {
    ControlStep c;
    c.fuzzy.set_form(FX_FORM_LOWSPEED);
    if (which == LS_COMP) {
        c.set_speed(1.389);
        c.set_imu_height(0.4);
    } else {
        c.fuzzy.set_speed(1.389);
    }
    if (which == LS_ALL) {
        c.fuzzy.set_membership(FX_INPUT_E, 0.5, 0.2, 4.0);
        c.fuzzy.set_membership(FX_INPUT_DE, 0.5, 0.35, 4.0);
    }
    c.set_loop_period(1000);
    uint32_t lcg = 12345;
    Inputs in;
    for (uint16_t i = 0; i < 400; ++i) {
        make_inputs(i, &lcg, &in);
        int16_t gz = (int16_t)(in.noise / 4);
        T_START();
        c.step(in.ay, in.az, in.gx, gz, in.enc, 1000);
        uint16_t t = (uint16_t)(T_READ() - overhead);
        if (i == 0) continue;  // the first step seeds the filter (bench.cpp's control_step_first)
        if (t > worst[which]) worst[which] = t;
        if (which == LS_ALL && t > phase_worst[i % 10]) phase_worst[i % 10] = t;
    }
}

int main() {
    io_init();
    timer_init();
    T_START();
    overhead = T_READ();
    for (uint8_t k = 0; k < LS_N; ++k) run(k);
    for (uint8_t k = 0; k < 10; ++k) {
        io_puts("phase_lowspeed_all_rules ");
        io_putl(k);
        io_putc(' ');
        io_putl(phase_worst[k]);
        io_putc('\n');
    }
    for (uint8_t k = 0; k < LS_N; ++k) {
        io_puts("cycles ");
        io_puts(NAMES[k]);
        io_putc(' ');
        io_putl(worst[k]);
        io_puts(" 0\n");
    }
    io_puts("done\n");
    io_end();
    return 0;
}
