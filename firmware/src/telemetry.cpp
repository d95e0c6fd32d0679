#include "telemetry.h"
#include "app.h"
#include "calibration.h"
#include "link_tx.h"
#include "messages.h"
#include "pins.h"
#include "reference.h"
#include "settings.h"
#include "tick.h"

namespace telemetry {
namespace {
ProtoTelemetry tel;         // the frame of the tick it was due on, until sent
bool tel_ready;
uint16_t telem_phase;       // ticks since the last frame was due
uint8_t load_max_half_pct;  // the longest whole tick since the last TELEMETRY, 0.5 % of the period

// round(q * w / 2^31) saturated to int16: the scaled TELEMETRY fields from the core's fixed-point values,
// w in [2^15, 2^16) (a field whose scale needs more takes q << pre, fx::lshift_sat, at the call: a shift
// by a constant, no shift loop here). One 32x16 hardware product, no float (the float form, (float)q * k
// and lroundf, took about 1,300 cycles a field).
int16_t scaled(int32_t q, uint16_t w) {
    uint32_t m = q < 0 ? (uint32_t)0 - (uint32_t)q : (uint32_t)q;
    if (m > 0x7FFFFFFFUL) return (int16_t)-32768;       // INT32_MIN (a saturated shift): far beyond the field
    m = fx::umul32x16_hi(m, w, 0);                      // m w / 2^16: the core's 8-MUL product
    m = ((m + 0x4000UL) << 1) >> 16;                    // round(m / 2^15): a 1-bit shift and a word move
    if (q < 0) return m >= 32768UL ? (int16_t)-32768 : -(int16_t)m;
    return m >= 32767UL ? (int16_t)32767 : (int16_t)m;
}

// Scales as w / 2^31 after q << pre:
//   FXQ_DEG (Q22) deg -> 0.01 deg:    100 / 2^22 = 51200 / 2^31             pre 0 (exact)
//   FXQ_DEG (Q22) deg -> 0.001 deg:  1000 / 2^22 = 64000 / 2^31 after << 3  (exact)
//   FXQ_RAD (Q28) rad -> 0.01 deg: (18000/pi) / 2^28 = 45836.6 / 2^31       pre 0 (rel. error 1e-5)
//   FXQ_RAD (Q28) rad -> 1e-4:      10000 / 2^28 = 40000 / 2^31 after << 1  (exact)
//   FXQ_OUT (Q16)     -> 1e-4:      10000 / 2^16 = 40000 / 2^31 after << 13 (exact)
const uint16_t TEL_DEG_CENTI = 51200u, TEL_DEG_MILLI = 64000u, TEL_RAD_CENTIDEG = 45837u, TEL_E4 = 40000u;
// The start-up gyro bias (MPU6050 LSB at 131 LSB/(deg/s)) in FXQ_DEG: round(2^22 / 131)
const int32_t GYRO_LSB_TO_DEG_Q = 32018;

void build() {
    const ControlStep& ctl = app::ctl;
    ProtoTelemetry& t = tel;
    t.time_ms = tick::time_ms();  // the tick's time, not the send's: the step before it varies in length
    t.phi_deg = scaled(ctl.kalman.angle, TEL_DEG_CENTI);
    t.phi_ref_deg = scaled(ctl.phi_ref, TEL_RAD_CENTIDEG);
    t.gyro_rate_dps = scaled(ctl.kalman.rate, TEL_DEG_CENTI);
    // total bias: the start-up calibration (removed before the core) plus the Kalman's residual estimate
    int32_t bias = fx::add(ctl.kalman.bias, (int32_t)calibration::bias_x_lsb() * GYRO_LSB_TO_DEG_Q);
    t.gyro_bias_dps = scaled(fx::lshift_sat(bias, 3), TEL_DEG_MILLI);
    t.delta_deg = scaled(ctl.delta, TEL_RAD_CENTIDEG);
    t.delta_ref_deg = scaled(ctl.delta_ref, TEL_RAD_CENTIDEG);
    t.motor_cmd = scaled(fx::lshift_sat(ctl.out, 13), TEL_E4);
    t.critic_r = scaled(fx::lshift_sat(ctl.fuzzy.r, 1), TEL_E4);
    t.loop_load_pct = load_max_half_pct;
    load_max_half_pct = 0;
    t.status = app::status_bits();
    t.mode = reference::mode();
    t.faults = app::safety.faults;
    t.rx_rejected = messages::rx_rejected();
    t.overruns = tick::overruns();
    tel_ready = true;
}
}  // namespace

void note_load(uint8_t half_pct) {
    if (half_pct > load_max_half_pct) load_max_half_pct = half_pct;
}

// The frame built on the tick it is due goes out on the next tick, whatever the divider: a tick carries
// the build or the send, not both (the two together were 4.8k cycles on one tick; at telemetry_divider 1
// every tick sends the previous frame and builds the next).
void tick() {
    if (tel_ready) {
        MARK_OPEN(REGION_TELEMETRY_SEND);
        link_tx::send(PROTO_ID_TELEMETRY, &tel);
        MARK_CLOSE(REGION_TELEMETRY_SEND);
        tel_ready = false;
    }
    uint16_t div = settings::values().telemetry_divider;
    if (div && ++telem_phase >= div) {
        telem_phase = 0;
        MARK_OPEN(REGION_TELEMETRY);
        build();
        MARK_CLOSE(REGION_TELEMETRY);
    }
}

}  // namespace telemetry
