#include "reference.h"
#include <string.h>
#include "app.h"
#include "hal.h"
#include "proto/link.h"
#include "settings.h"

namespace reference {
namespace {
uint8_t current_mode = PROTO_MODE_BALANCE;
// The roll reference of TRACK, in integers on the tick: SET_MODE converts its floats once (prepare()).
struct Reference {
    uint8_t shape;
    float freq_hz, delay_s;         // as commanded (kept to re-derive the tick values at another loop rate)
    int32_t ref_q, amp_q;           // FXQ_RAD (MANUAL: ref_q is the steering angle)
    uint32_t phase, phase_inc;      // sine phase, 2^32 = one turn; per tick
    uint32_t delay_ticks, ticks;    // STEP: ticks from the command until ref_q applies; ticks since the command
} ref;

// 0, or the ERROR code of a float field outside its schema range [lo, hi] (schema.toml's min / max):
// NOT_FINITE for NaN and the infinities, BAD_ARGUMENT for the rest.
__attribute__((noinline)) uint8_t field_error(float x, float lo, float hi) {
    if (!proto_finite(x)) return PROTO_ERROR_NOT_FINITE;
    return fx::f32_le(lo, x) && fx::f32_le(x, hi) ? 0 : PROTO_ERROR_BAD_ARGUMENT;  // (float32 order: fixed.h)
}

// sin(2 pi phase / 2^32) in Q28 (FXQ_RAD's format), within 3e-7: the phase folded to [-pi/2, pi/2], then
// the odd Taylor polynomial to x^11 by Horner in x^2 (coefficients round(c 2^28): 1, -1/3!, ..., -1/11!).
// Seven products on the core's mulq<28> / mulq<32> (instances the core already has: no flash for new
// ones), about 1,000 cycles, on SINE ticks only. A table with linear interpolation (error 3e-4) was not
// enough: the loop turns a 0.001 deg reference difference into a few duty counts against hil_sim's twin.
int32_t sin_q28(uint32_t phase) {
    static const int32_t C[6] FX_PROGMEM = {-7, 740, -53261, 2236962, -44739243, 268435456};  // flash: 24 B of RAM
    int32_t p = (int32_t)phase;                      // turns in Q32, [-1/2, 1/2)
    // beyond a quarter turn: sin(pi - x) = sin x (and sin(-pi - x) for p < 0; the same 32-bit difference)
    if (p > 0x40000000L || p < -0x40000000L) p = (int32_t)(0x80000000UL - (uint32_t)p);
    int32_t x = fx::mulq<32>(p, 1686629713L);        // x = p * 2 pi / 2^32 in Q28 = p * (pi/2 2^30) / 2^32
    int32_t x2 = fx::mulq<28>(x, x);
    int32_t t = FX_READ_I32(&C[0]);
    for (uint8_t i = 1; i < 6; i++) t = FX_READ_I32(&C[i]) + fx::mulq<28>(x2, t);
    return fx::mulq<28>(x, t);
}
}  // namespace

uint8_t mode() { return current_mode; }

uint8_t set_mode(const ProtoCommand& c, uint8_t* detail) {
    ControlStep& ctl = app::ctl;
    if (c.mode > PROTO_MODE_MANUAL) { *detail = 1; return PROTO_ERROR_BAD_ARGUMENT; }
    if (c.shape > PROTO_REF_SHAPE_SINE) { *detail = 2; return PROTO_ERROR_BAD_ARGUMENT; }
    // Every float within its documented range, in every mode (the first one outside is reported, detail =
    // its field index): the tick values derived from them below (Q28 angles, the 32-bit phase step, ticks)
    // are then always representable, whatever the mode uses.
    // fields 3..6: ref_deg, amplitude_deg, freq_hz, delay_s, one after the other in ProtoCommand
    static const float RANGE[4][2] FX_PROGMEM = {
        {PROTO_MIN_COMMAND_REF_DEG, PROTO_MAX_COMMAND_REF_DEG}, {PROTO_MIN_COMMAND_AMPLITUDE_DEG, PROTO_MAX_COMMAND_AMPLITUDE_DEG},
        {PROTO_MIN_COMMAND_FREQ_HZ, PROTO_MAX_COMMAND_FREQ_HZ}, {PROTO_MIN_COMMAND_DELAY_S, PROTO_MAX_COMMAND_DELAY_S}};
    static_assert(__builtin_offsetof(ProtoCommand, delay_s) - __builtin_offsetof(ProtoCommand, ref_deg) == 12,
                  "SET_MODE's float fields one after the other");
    float field[4];
    memcpy(field, (const uint8_t*)&c + __builtin_offsetof(ProtoCommand, ref_deg), sizeof field);
    for (uint8_t i = 0; i < 4; i++) {
        float lim[2];
        PROTO_READ_TABLE(lim, RANGE[i], sizeof lim);
        uint8_t err = field_error(field[i], lim[0], lim[1]);
        if (err) { *detail = (uint8_t)(3 + i); return err; }
    }
    // The limits in FXQ_RAD, the core's and the arming limit's own format (integers: no float arithmetic)
    int32_t ref_q = settings::deg_to_rad_q(c.ref_deg);
    int32_t amp_q = c.shape == PROTO_REF_SHAPE_SINE ? settings::deg_to_rad_q(c.amplitude_deg) : 0;
    int32_t ref_mag = ref_q < 0 ? -ref_q : ref_q;   // |.| < 2^30 (the fields' ranges)
    if (c.mode == PROTO_MODE_MANUAL) {
        // the steering angle within the outer loop's own limit
        if (ref_mag > ctl.fuzzy.delta_max) { *detail = 3; return PROTO_ERROR_BAD_ARGUMENT; }
    } else if (c.mode == PROTO_MODE_TRACK) {
        // the reference must stay within the arming limit: a target beyond it is a deliberate fall
        int32_t peak = ref_mag + (amp_q < 0 ? -amp_q : amp_q);   // |.| < 2^30 each
        if (peak > settings::values().arm_limit_q) { *detail = 3; return PROTO_ERROR_BAD_ARGUMENT; }
    }
    // Into or out of MANUAL (whose ticks run no outer step): the outer loop restarts its error history,
    // so the first outer tick after it takes de = 0 and judges no action it did not take (consequents kept).
    // An outer tick still in progress (the core spreads it over the steps after it) ends now, so that
    // no slice of it runs, or adapts, in MANUAL.
    if ((current_mode == PROTO_MODE_MANUAL) != (c.mode == PROTO_MODE_MANUAL)) {
        while (ctl.fuzzy.busy()) ctl.fuzzy.run_slice();
        ctl.fuzzy.ticks = 0;
    }
    current_mode = c.mode;
    ref.shape = c.shape;
    ref.ref_q = ref_q;
    ref.amp_q = amp_q;
    ref.freq_hz = c.freq_hz;
    ref.delay_s = c.delay_s;
    ref.phase = 0;
    ref.ticks = 0;
    prepare();
    return 0;
}

// TRACK's tick values from the commanded floats, at the current loop rate.
void prepare() {
    uint16_t rate = hal::tick_rate();
    // freq_hz and delay_s are within the schema's ranges (set_mode): rounded exactly, in integers (fixed.h)
    ref.phase_inc = fx::f32_per(ref.freq_hz, 32, rate);  // round(freq 2^32 / rate); freq <= 50 Hz: < 0.2 turn
    int32_t d = 0;
    fx::f32_mul(ref.delay_s, rate, 0, &d);               // round(delay rate), <= 3600 s * 1000 Hz
    ref.delay_ticks = (uint32_t)d;
}

// Integers only. Sets the core's public state directly (its set_phi_ref takes a double: a float
// conversion every tick).
void tick() {
    ControlStep& ctl = app::ctl;
    int32_t phi_ref = 0;
    if (current_mode == PROTO_MODE_TRACK) {
        // t = (ref.ticks - 1) / rate: the first tick after SET_MODE is t = 0 (phase 0; hil_sim's twin the same)
        if (ref.ticks != 0xFFFFFFFFUL) ref.ticks++;
        if (ref.shape == PROTO_REF_SHAPE_STEP) {
            if (ref.ticks > ref.delay_ticks) phi_ref = ref.ref_q;  // 0 while t < delay_s
        } else {
            phi_ref = ref.ref_q;
            if (ref.shape == PROTO_REF_SHAPE_SINE) {
                phi_ref += fx::mulq<28>(ref.amp_q, sin_q28(ref.phase));
                ref.phase += ref.phase_inc;
            }
        }
    }
    ctl.phi_ref = phi_ref;
    if (current_mode == PROTO_MODE_MANUAL) {
        // Outer loop bypassed through ControlStep's public state: no outer tick this step (phase != 0),
        // the PID holds the commanded steering angle, the consequents are not touched.
        ctl.phase = 1;
        ctl.delta_ref = ref.ref_q;  // MANUAL: ref_deg is the steering angle
    }
}

}  // namespace reference
