"""KalmanQ and the accelerometer roll against the double reference, step by step."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil_sim import fixed_core as fc
from hil_sim.control.kalman import KalmanRoll

from avr_and_host import CORE, run_on_avr_and_host



def test_roll_within_0p01_deg_over_60s_noisy_run(fxlib):
    rng = np.random.default_rng(3)
    dt = 0.001
    ref, fx = KalmanRoll(), fc.FixedKalman(fxlib)
    worst = 0.0
    for k in range(60000):
        t = k * dt
        true = -15.0 * math.exp(-t / 2.0) + 5.0 * math.sin(math.pi / 3 * t)
        rate = -(-15.0 / 2.0) * math.exp(-t / 2.0) * -1 + 5.0 * math.pi / 3 * math.cos(math.pi / 3 * t)
        acc = true + rng.normal(0, 1.0)
        gyro = rate + 0.7 + rng.normal(0, 0.3)  # constant bias the filter must learn
        a = ref.step(acc, gyro, dt)
        b = fx.step(acc, gyro, dt)
        worst = max(worst, abs(a - b))
    assert worst < 0.01, worst
    assert abs(ref.bias_dps - fx.bias_dps) < 0.01


def test_covariance_matches_the_equations(fxlib):
    # the TKJ form with dt*P11 and -P10 and saved copies, as numpy written here
    fx = fc.FixedKalman(fxlib)
    P = np.zeros((2, 2))
    qa, qb, r, dt = 0.001, 0.003, 0.03, 0.004
    for _ in range(500):
        F = np.array([[1, -dt], [0, 1]])
        P = F @ P @ F.T + np.diag([qa, qb]) * dt
        K = P[:, 0] / (P[0, 0] + r)
        P = (np.eye(2) - np.outer(K, [1, 0])) @ P
        fx.step(0.0, 0.0, dt)
    np.testing.assert_allclose(np.array(fx.P), P, atol=5e-8)


def test_setter_rejects_bad_values_and_keeps_old(fxlib):
    fx = fc.FixedKalman(fxlib)
    before = fx.state_q()
    for bad in [(math.nan, 0.003, 0.03), (0.001, math.inf, 0.03), (0.001, 0.003, -1.0), (2.0, 0.003, 0.03)]:
        try:
            fx.set_params(*bad)
        except fc.FixedCoreError:
            pass
        else:
            raise AssertionError(f"accepted {bad}")
    assert fx.state_q() == before
    fx.step(1.0, 0.0, 0.001)
    ref = KalmanRoll()
    assert abs(ref.step(1.0, 0.0, 0.001) - fx.angle_deg) < 1e-5


@settings(max_examples=300, deadline=None)
@given(st.integers(-32768, 32767), st.integers(-32768, 32767))
def test_atan2_error_bound(fxlib, y, x):
    got = fxlib.fxc_atan2_deg(y, x) / 2.0 ** 22
    want = math.degrees(math.atan2(y, x)) if (x or y) else 0.0
    d = abs(got - want)
    d = min(d, abs(d - 360.0))
    assert d < 2e-3, (y, x, got, want)  # stated: 1.5e-5 rad table + 2^-16 ratio rounding < 0.002 deg


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4), st.floats(1e-4, 0.06))
def test_saturates_never_wraps(fxlib, angle, rate, dt):
    # inputs beyond the Q9.22 range (+-512 deg) saturate; the state stays on the correct side
    fx = fc.FixedKalman(fxlib)
    for _ in range(5):
        out = fx.step(angle, rate, dt)
        assert -512.0 <= out <= 512.0
        if angle > 600 and rate > 600:
            assert out > 0
        if angle < -600 and rate < -600:
            assert out < 0


@pytest.mark.parametrize("sign", [1, -1])
def test_the_angle_saturates_at_the_q_limit_and_stays_there(fxlib, sign):
    """The state is driven past the Q9.22 limit (+-512 deg): measured at the limit, rate at the limit, the
    longest period; the prediction overflows every step. It must sit at INT32_MAX / INT32_MIN, never wrap to
    the other sign (a wrapping add gives about -508 deg at the first overflow)."""
    fx = fc.FixedKalman(fxlib)
    limit = (2 ** 31 - 1) / 2 ** 22
    at_limit = 0
    for _ in range(200):
        out = fx.step(sign * 600.0, sign * 600.0, 0.06)      # inputs saturate to +-512 on the way in
        assert sign * out > 0, out
        at_limit += abs(fx.state_q()[0]) >= 2 ** 31 - 2
    assert at_limit > 100 and abs(fx.angle_deg) >= limit - 1e-6


@settings(max_examples=400, deadline=None)
@given(st.integers(-2 ** 31, 2 ** 31 - 1), st.integers(-2 ** 31, 2 ** 31 - 1))
def test_add_saturates(fxlib, a, b):
    """fx::add, the core's every accumulation: the exact sum clamped to int32, never wrapped."""
    assert fxlib.fxc_add(a, b) == max(-2 ** 31, min(2 ** 31 - 1, a + b))
    assert fxlib.fxc_add(2 ** 31 - 1, 1) == 2 ** 31 - 1 and fxlib.fxc_add(-2 ** 31, -1) == -2 ** 31


def test_steady_covariance_shortcut_is_bit_exact(fxlib):
    # Once P reaches its fixed point (~2,600 steps of 1 ms with the defaults) KalmanQ skips the covariance
    # and the gains. A twin that re-applies the same parameters every step (which forces the full update)
    # must agree to the bit, state and P, before and long after that point.
    rng = np.random.default_rng(11)
    fast, full = fc.FixedKalman(fxlib), fc.FixedKalman(fxlib)
    for k in range(4000):
        acc, gyro = -5.0 + rng.normal(0, 1.0), 0.7 + rng.normal(0, 0.3)
        full.set_params(0.001, 0.003, 0.03)
        fast.step(acc, gyro, 0.001)
        full.step(acc, gyro, 0.001)
        assert fast.state_q() == full.state_q(), k
    assert fast.state_q()[3:] != [0, 0, 0, 0]


# The AVR runs KalmanQ::update as one asm block, the host the portable C: the same bits in every case,
# the cold ones included (dt >= 2^-8 s and dt 0 with the Q31 dt, |K1| >= 1, saturated inputs, parameter
# and dt changes, the steady-state shortcut; the AVR's gains refined from the last ones, with the full
# division where they jumped, and K0 near its cap). Each segment prints a hash of every step's state.
KALMAN_VECTORS = r"""
// KalmanQ on the AVR (asm) and on the host (portable C): every step's state folded into a hash
#include "avr_io.h"
#include "kalman_q.h"

static uint32_t rng = 0x9E3779B9UL;
static uint32_t next() { rng ^= rng << 13; rng ^= rng >> 17; rng ^= rng << 5; return rng; }
static uint32_t h = 2166136261UL;
static void fold(uint32_t v) { for (uint8_t i = 0; i < 4; ++i) { h ^= (uint8_t)v; h *= 16777619UL; v >>= 8; } }
static KalmanQ k;
static uint16_t big_k1, k0_max;

static void run(uint16_t n, int32_t dt, uint8_t extreme_every) {
    for (uint16_t i = 0; i < n; ++i) {
        uint32_t r1 = next(), r2 = next();
        int32_t ang = (int32_t)(r1 % 167772160UL) - 83886080L;   // +-20 deg
        int32_t rate = (int32_t)(r2 % 419430400UL) - 209715200L;  // +-50 deg/s
        if (extreme_every && i % extreme_every == (uint16_t)(extreme_every - 1)) {
            ang = (r1 & 1) ? 2147483647L : -2147483647L - 1;
            rate = (r2 & 1) ? 2147483647L : -2147483647L - 1;
        }
        int32_t out = k.update(ang, rate, dt);
        fold((uint32_t)out); fold((uint32_t)k.bias); fold((uint32_t)k.rate);
        fold((uint32_t)k.P[0][0]); fold((uint32_t)k.P[0][1]); fold((uint32_t)k.P[1][0]); fold((uint32_t)k.P[1][1]);
        fold(k.K0); fold((uint32_t)k.K1);
        if (k.K1 >= 65536L || k.K1 <= -65536L) ++big_k1;
        if (k.K0 > k0_max) k0_max = k.K0;
    }
    io_puts("seg "); io_putl((int32_t)h); io_putc(' '); io_putl(k.angle); io_putc(' '); io_putl(k.P[1][1]);
    io_putc(' '); io_putl(big_k1); io_putc('\n');
}

int main() {
    io_init();
    run(3000, 2147484L, 97);             // 1 ms: the transient, the steady shortcut, saturation
    run(300, 10737418L, 0);               // 5 ms: the Q31 dt
    k.reset(); k.set_angle(-62914560L);
    run(300, 0, 0);                       // dt 0
    k.set_params(0.001, 1.0, 2e-6);       // r tiny, q_bias large: |K1| >= 1
    k.reset();
    run(400, 2147484L, 0);
    run(200, 8589935L, 31);               // 4 ms: just above the Q24 range
    k.set_params(1.0, 1e-6, 1.0);
    for (uint8_t j = 0; j < 6; ++j) run(60, (j & 1) ? 4294967L : 2147484L, 13);  // dt changing
    k.set_params(0.001, 0.003, 0.03);
    run(1000, 2147484L, 0);
    k.set_params(1.0, 1.0, 2e-6);         // P00 >> r: K0 near its 0xFFFF cap
    run(300, 8589935L, 0);
    io_puts("k0max "); io_putl(k0_max); io_putc('\n');
    io_puts("done\n");
    io_end();
    return 0;
}
"""


@pytest.mark.vuno
def test_avr_update_matches_the_portable_form_bit_for_bit(tmp_path):
    src = tmp_path / "kalman_vectors.cpp"
    src.write_text(KALMAN_VECTORS)
    avr, host = run_on_avr_and_host(tmp_path, src, sorted(CORE.glob("*.cpp")), ("seg", "k0max", "done"))
    assert len(host) == 15 and host[-1] == "done"
    assert int(host[3].split()[4]) > 0  # the |K1| >= 1 case was reached
    assert int(host[-2].split()[1]) > 65000  # K0 near its cap (the AVR refines the last K0: no overflow)
    assert avr == host
