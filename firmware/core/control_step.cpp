#include "control_step.h"
#include <string.h>

// deg Q22 -> rad Q28: x * pi/180 * 2^6 = x + x * 0.1170107..., the fraction as round(0.1170107 * 2^18) =
// 30674 (relative error of the whole factor 1.2e-6): one 32x16 product instead of a 32x32 one
static FX_INLINE int32_t deg_to_rad(int32_t x) {
    int32_t f = fx::mulw(x, 30674u);  // x * 30674 / 2^16, then / 4 (rounded) below
    return fx::add(x, (f + 2) >> 2);
}

void ControlStep::reset() {
    kalman.reset();
    fuzzy.reset();
    pid.reset();
    accel.reset();
    // phi_acc, phi, delta, delta_ref, out, declared in this order: one memset (the firmware's ControlStep is
    // static: five 32-bit stores to fixed addresses were 80 B where it is inlined)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Winvalid-offsetof"  // plain data members, no virtuals: offsets are fixed
    static_assert(__builtin_offsetof(ControlStep, out) - __builtin_offsetof(ControlStep, phi_acc) == 4 * sizeof(int32_t),
                  "ControlStep's step state phi_acc .. out one after the other");
#pragma GCC diagnostic pop
    memset(&phi_acc, 0, 5 * sizeof(int32_t));
    phase = 0;
    outer_tick = false;
    seeded = false;
}

int8_t ControlStep::set_decimation(uint8_t n) {
    if (n < 1 || n > 100) return FX_ERR_RANGE;
    decimation = n;
    phase = 0;
    if (dt_us_cached) fuzzy.set_outer_period(dt_us_cached, decimation);
    return FX_OK;
}

int8_t ControlStep::set_phi_ref(double v) {
    int8_t err = FX_OK;
    if (!fx::finite_in(v, -1.5, 1.5, &err)) return err;
    fx::from_real(v, FXQ_RAD, &phi_ref);
    return FX_OK;
}

int8_t ControlStep::set_gyro_scale(double lsb_per_dps) {
    int8_t err = FX_OK;
    if (!fx::finite_in(lsb_per_dps, 1.0, 1000.0, &err)) return err;  // 1 LSB/(deg/s) or finer
    fx::real_recip(lsb_per_dps, 1.0, 1UL << 22, 22, FXQ_DEG + 8, &gyro_k);
    return FX_OK;
}

int8_t ControlStep::set_counts_per_rev(double counts) {
    int8_t err = FX_OK;
    // 2 pi / counts in Q36 fits int32 from 202 counts (2 pi 2^5 = 201.06); fewer would saturate the scale
    if (!fx::finite_in(counts, 202.0, 1e6, &err)) return err;
    fx::real_recip(counts, 6.283185307179586, 843314857UL, 27, FXQ_RAD + 8, &enc_k);  // 2 pi: round(2 pi 2^27)
    return FX_OK;
}

// the speed serves the compensated roll and the low-speed extension's schedule alike
int8_t ControlStep::set_speed(double v) {
    int8_t err = accel.set_speed(v);
    return err ? err : fuzzy.set_speed(v);
}
int8_t ControlStep::set_imu_height(double h) { return accel.set_imu_height(h); }

// dt_us * 2^31 / 1e6 = dt_us * (2^50 / 1e6) / 2^19, once per change of the loop period
void ControlStep::set_dt(uint16_t dt_us) {
    dt_q = fx::mul((int32_t)dt_us, 1125899907L, 19);  // round(2^50 / 1e6): within 1 LSB of the exact ratio
    dt_us_cached = dt_us;
    fuzzy.set_outer_period(dt_us, decimation);  // the low-speed extension's T (its gyro de)
}

int8_t ControlStep::set_loop_period(uint16_t dt_us) {
    if (dt_us == 0) return FX_ERR_RANGE;
    set_dt(dt_us);
    kalman.prepare_dt(dt_q);
    pid.set_dt(dt_q);
    accel.set_dt(dt_us);
    return FX_OK;
}

// The count conversions out of line: one copy in flash (inlined at each of the 4 calls it would cost
// ~400 B of the firmware's flash for ~15 cycles per call)
__attribute__((noinline)) static int32_t scale_counts(uint32_t k, int16_t x) { return fx::mul16_shr8(k, x); }

// The compensated accelerometer roll, out of line (the plain one is a call of atan2_deg), with the
// previous step's filtered roll (phi).
__attribute__((noinline)) int32_t ControlStep::accel_compensated() {
    return accel.update_compensated(in_ay, in_az, scale_counts(gyro_k, in_gx), scale_counts(gyro_k, in_gz), phi, in_dt_us);
}

// step() (inline, control_step.h) parks its inputs in members and calls this with `this` alone:
// the arguments' registers r10..r17 are callee-saved on the AVR, and a function that takes them pays
// a push and a pop for each (gcc saves them even when it only reads them), and more whenever values
// live across the calls.
__attribute__((noinline)) int32_t ControlStep::run_step() {
    // off (speed = height = 0, the default): the paper's plain atan2(ay, az)
    phi_acc = accel.enabled() ? accel_compensated() : fx::atan2_deg(in_ay, in_az);
    if (in_dt_us != dt_us_cached) set_dt(in_dt_us);
    // encoder counts fit 16 bits in practice (x4 decoding, steering within +-90 deg): 8 MULs, else 16
    int32_t enc = in_enc;
    delta = (enc >= -32768L && enc <= 32767L) ? scale_counts(enc_k, (int16_t)enc) : fx::mul(enc, enc_k, 8);
    if (!seeded) {
        kalman.set_angle(phi_acc);
        seeded = true;
    }
    phi = deg_to_rad(kalman.update(phi_acc, scale_counts(gyro_k, in_gx), dt_q));
    // The outer tick's fuzzy controller runs in slices from the outer tick on, so that no step carries
    // all of it (hil_sim/loop.py FirmwareTwin applies its delta_ref on the same step):
    // - decimation >= FX_FUZZY_SLICES: one slice per step, delta_ref from FX_FUZZY_SLICES - 1 steps after
    //   the outer tick (9 ms at 1 kHz);
    // - 2 .. FX_FUZZY_SLICES - 1 steps per outer period (5 at 500 Hz): half the slices on the outer tick,
    //   the rest on the next step, delta_ref from there (one step after the outer tick). Spreading over
    //   all the steps would halve the longest step again, but delays delta_ref by decimation - 1 steps,
    //   which the reference loop pays for (docs/fixed_point.md, "The outer tick in slices");
    // - decimation 1: every step is an outer tick, the whole tick at once.
    outer_tick = (phase == 0);
    if (outer_tick) {
        // the low-speed extension's tick samples the roll rate (the filter's, bias removed) and the steering
        // angle with the roll (the paper's form multiplies the angle by k_delta = 0)
        fuzzy.begin(phi_ref, phi, kalman.rate, delta);
    }
    if (fuzzy.busy()) {
        bool done;
        if (decimation >= FX_FUZZY_SLICES) {
            done = fuzzy.run_slice();
        } else {
            uint8_t n = decimation == 1 ? FX_FUZZY_SLICES : FX_FUZZY_HALF_SLICES;
            do { done = fuzzy.run_slice(); } while (!done && --n);
        }
        if (done) delta_ref = fuzzy.delta_ref;
    }
    if (++phase >= decimation) phase = 0;
    out = pid.update(delta_ref, delta, dt_q);
    return out;
}
