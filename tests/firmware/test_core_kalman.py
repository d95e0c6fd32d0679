"""KalmanQ and the accelerometer roll against the double reference, step by step."""
import math

import numpy as np
from hypothesis import given, settings, strategies as st

from hil_sim import fixed_core as fc
from hil_sim.control.kalman import KalmanRoll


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
