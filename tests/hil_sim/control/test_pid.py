"""PID step by step against its formulas and the Arduino PID library's behaviours."""
import numpy as np
import pytest

from hil_sim.control import PID, ParameterError


def reference(kp, ki, kd, lo, hi, sp, meas, dt):
    """The specification's formulas, written out independently of the class."""
    integral, seen, out = 0.0, [], []
    for s, m, h in zip(sp, meas, dt):
        err = s - m
        integral = min(max(integral + ki * err * h, lo), hi)
        w = 2 if h <= 0.001 else 1  # the derivative's window: two periods when two fit in 2 ms
        back = seen[-w] if len(seen) >= w else (seen[0] if seen else m)  # before the first: the first
        d = -(m - back) / (w * h)
        out.append(min(max(kp * err + integral + kd * d, lo), hi))
        seen.append(m)
    return out


def test_matches_the_formulas_step_by_step():
    rng = np.random.default_rng(6)
    n = 500
    sp = np.repeat(rng.uniform(-0.5, 0.5, n // 50), 50)
    meas = np.cumsum(rng.normal(0, 0.02, n))
    dt = rng.uniform(0.0005, 0.02, n)
    pid = PID(40.0, 1.0, 0.01, -2.5, 2.5)
    got = [pid.update(s, m, h) for s, m, h in zip(sp, meas, dt)]
    np.testing.assert_allclose(got, reference(40.0, 1.0, 0.01, -2.5, 2.5, sp, meas, dt), rtol=1e-13, atol=1e-15)
    assert min(got) == -2.5 and max(got) == 2.5  # the limits were reached


def test_first_update_has_no_derivative_then_derivative_on_measurement():
    pid = PID(0.0, 0.0, 2.0, -100, 100)
    assert pid.update(0.0, 5.0, 0.01) == 0.0
    assert pid.update(0.0, 5.1, 0.01) == pytest.approx(-2.0 * 0.1 / 0.01)


@pytest.mark.parametrize("dt, window", [(0.004, 1), (0.002, 1), (0.0015, 1), (0.001, 2), (0.0005, 2)])
def test_derivative_spans_the_periods_that_fit_in_2_ms(dt, window):
    pid = PID(0.0, 0.0, 1.0, -100, 100)
    meas = [0.0, 0.01, 0.03, 0.06]  # a count-like staircase
    got = [pid.update(0.0, m, dt) for m in meas]
    # the history starts filled with the first measurement, then reaches back `window` updates
    want = [-(m - meas[max(0, k - window)]) / (window * dt) for k, m in enumerate(meas)]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # one step of the measurement gives the same kick at 1 kHz as at 500 Hz
    if window == 2:
        assert got[1] == pytest.approx(-0.01 / (2 * dt))


def test_no_derivative_kick_after_set_auto_at_1_khz():
    pid = PID(0.0, 0.0, 1.0, -100, 100)
    pid.set_manual(0.5)
    for m in (0.1, 0.2):
        pid.update(0.0, m, 0.001)
    pid.set_auto()
    assert pid.update(0.0, 0.3, 0.001) == pytest.approx(0.5)  # the integral holds the manual output
    assert pid.update(0.0, 0.31, 0.001) == pytest.approx(0.5 - 0.01 / 0.002)


def test_no_derivative_kick_on_setpoint_step():
    pid = PID(3.0, 0.0, 50.0, -100, 100)
    pid.update(0.0, 0.0, 0.01)
    out = pid.update(1.0, 0.0, 0.01)  # setpoint jumps by 1: only the P term reacts
    assert out == pytest.approx(3.0)


def test_integral_accumulates_ki_err_dt():
    pid = PID(0.0, 2.0, 0.0, -10, 10)
    outs = [pid.update(1.0, 0.25, 0.1) for _ in range(3)]
    np.testing.assert_allclose(outs, [0.15, 0.30, 0.45])
    assert pid.integral == pytest.approx(0.45)


def test_anti_windup_integral_clamped_to_output_limits():
    pid = PID(1.0, 10.0, 0.0, -1.0, 1.0)
    for _ in range(1000):  # a long saturation: an unclamped integral would reach 1000
        pid.update(1.0, 0.0, 0.1)
    assert pid.integral == 1.0
    # Error reverses: the output leaves the limit at once instead of after a long unwind.
    out = pid.update(0.0, 0.5, 0.1)
    assert out == pytest.approx(1.0 - 0.5 - 0.5)


def test_bumpless_manual_to_auto():
    pid = PID(2.0, 5.0, 1.0, -3.0, 3.0)
    pid.update(0.0, 0.4, 0.01)
    pid.set_manual(1.7)
    for m in (0.5, 0.9, 1.3):
        assert pid.update(0.0, m, 0.01) == 1.7  # manual output held
    pid.set_auto()
    # Setpoint = measurement: no P, no integral change, no derivative kick: output stays 1.7.
    assert pid.update(1.3, 1.3, 0.01) == pytest.approx(1.7)
    pid.set_manual(9.0)  # manual outputs are clamped too
    assert pid.update(0.0, 0.0, 0.01) == 3.0
    pid.set_auto()
    assert pid.integral == 3.0


def test_reset():
    pid = PID(1.0, 1.0, 1.0, -5, 5)
    pid.update(1.0, 0.0, 0.1)
    pid.update(1.0, 0.2, 0.1)
    pid.reset()
    assert pid.integral == 0.0 and pid.past_meas is None
    assert pid.update(1.0, 0.0, 0.1) == pytest.approx(1.0 + 0.1)


def test_limits_not_containing_zero():
    pid = PID(1.0, 0.0, 0.0, 0.5, 2.0)
    assert pid.integral == 0.5
    assert pid.update(0.0, 0.0, 0.01) == 0.5


@pytest.mark.parametrize("args, name", [
    ((float("nan"), 0, 0, -1, 1), "kp"), ((1, float("inf"), 0, -1, 1), "ki"), ((1, 0, -2, -1, 1), "kd"),
    ((1, 0, 0, 1, 1), "out_min"), ((1, 0, 0, 2, 1), "out_min"), ((1, 0, 0, -1, float("nan")), "out_max"),
])
def test_bad_construction(args, name):
    with pytest.raises(ParameterError, match=name):
        PID(*args)


@pytest.mark.parametrize("args, name", [
    ((0.0, 0.0, 0.0), "dt_s"), ((0.0, 0.0, -0.01), "dt_s"), ((0.0, 0.0, float("nan")), "dt_s"),
    ((float("nan"), 0.0, 0.01), "setpoint"), ((0.0, float("inf"), 0.01), "measurement"),
])
def test_bad_update(args, name):
    pid = PID(1, 1, 1, -1, 1)
    pid.update(0.1, 0.0, 0.01)
    state = (pid.integral, pid.past_meas, pid.output)
    with pytest.raises(ValueError, match=name):
        pid.update(*args)
    assert (pid.integral, pid.past_meas, pid.output) == state


def test_set_gains_validates():
    pid = PID(1, 1, 1, -1, 1)
    with pytest.raises(ParameterError, match="ki"):
        pid.set_gains(1, float("nan"), 1)
    assert (pid.kp, pid.ki, pid.kd) == (1, 1, 1)
