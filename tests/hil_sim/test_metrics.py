"""Metrics on signals whose answers are known by hand."""
import math

import numpy as np
import pytest

from hil_sim.metrics import compute_metrics, rise_time, settling_time


def test_first_order_decay_has_no_overshoot_and_known_settling():
    tau = 0.5
    t = np.arange(0, 5, 1e-4)
    phi = -15.0 * np.exp(-t / tau)
    m = compute_metrics(t, phi, np.zeros_like(t))
    assert m.overshoot_deg == 0.0
    # |e| = 15 exp(-t/tau) <= 0.3  <=>  t >= tau ln 50
    assert m.settling_time_s == pytest.approx(tau * math.log(50), abs=2e-4)
    assert m.settling_band_deg == pytest.approx(0.3)
    # 90 % -> 10 %: tau ln 9
    assert m.rise_time_s == pytest.approx(tau * math.log(9), abs=2e-4)
    assert m.rms_error_deg == pytest.approx(math.sqrt(np.mean(phi ** 2)))
    assert m.balanced


def test_overshoot_is_the_excursion_past_the_reference_opposite_the_initial_error():
    t = np.linspace(0, 1, 11)
    phi = np.array([-15, -8, -2, 1.5, 3.0, 1.0, 0.2, 0.0, 0.0, 0.0, 0.0])
    m = compute_metrics(t, phi, np.zeros_like(t))
    assert m.overshoot_deg == pytest.approx(3.0)
    assert m.settling_time_s == pytest.approx(0.6)  # last sample outside 0.3 deg is t = 0.5
    # mirrored: initial error negative
    m2 = compute_metrics(t, -phi, np.zeros_like(t))
    assert m2.overshoot_deg == pytest.approx(3.0)


def test_not_settled_is_none_and_band_from_scenario():
    t = np.linspace(0, 1, 101)
    phi = np.sin(10 * t)
    ref = np.zeros_like(t)
    m = compute_metrics(t, phi, ref, band_deg=0.5)
    assert m.settling_time_s is None
    assert m.as_dict()["settling_time_s"] is None
    assert settling_time(t, np.zeros_like(t), 0.1) == 0.0


def test_effort_peak_torque_and_fall():
    t = np.linspace(0, 1, 1001)
    tau = np.full_like(t, 2.0)
    phi = np.linspace(-10, 60, t.size)
    m = compute_metrics(t, phi, np.zeros_like(t), tau)
    assert m.peak_torque_Nm == 2.0
    assert m.control_effort_Nm2s == pytest.approx(4.0 * 1.001, rel=1e-9)
    assert not m.balanced and m.max_abs_roll_deg == 60


def test_zero_initial_error_needs_a_band():
    t = np.linspace(0, 1, 5)
    with pytest.raises(ValueError, match="settling band"):
        compute_metrics(t, np.zeros(5), np.zeros(5))
    assert rise_time(t, np.zeros(5), 0.0) is None


def test_bad_shapes_are_rejected():
    with pytest.raises(ValueError):
        compute_metrics([0.0], [1.0], [0.0])
    with pytest.raises(ValueError):
        compute_metrics([0, 1, 2], [1, 2], [0, 0, 0])


def test_tracking_rms_over_the_last_period():
    """A decaying transient on top of a steady tracking error: only the last period's error counts."""
    t = np.arange(0, 12.0 + 1e-9, 0.01)
    period = 6.0
    ref = 5 * np.sin(2 * np.pi * t / period)
    err = 0.5 * np.sin(2 * np.pi * t / period + 1.0) + 10 * np.exp(-5 * t)
    m = compute_metrics(t, ref - err, ref, band_deg=0.5, period_s=period)
    assert m.tracking_rms_deg == pytest.approx(0.5 / np.sqrt(2), rel=2e-3)
    assert m.rms_error_deg > 1.0
    assert compute_metrics(t, ref - err, ref, band_deg=0.5).tracking_rms_deg is None
    # a run shorter than the window (it fell) has no tracking figure
    short = t < 5.0
    assert compute_metrics(t[short], (ref - err)[short], ref[short], band_deg=0.5, period_s=period,
                           duration_s=12.0).tracking_rms_deg is None
    m2 = compute_metrics(t, ref - err, ref, band_deg=0.5, period_s=period / 2, tracking_periods=2)
    assert m2.tracking_rms_deg == pytest.approx(m.tracking_rms_deg, rel=1e-9)


# --- balanced: the bike ENDS upright (hil_sim.metrics docstring; docs/envelope.md "balanced")
def _end(t, phi, ref=None):
    return compute_metrics(t, phi, np.zeros_like(t) if ref is None else ref, band_deg=0.5)


def test_a_run_that_ends_at_32_deg_and_falling_is_not_balanced():
    # the case that motivated the criterion: a 6 km/h firmware run at 32 deg and falling at 6 s
    t = np.arange(0, 6.0 + 1e-9, 0.002)
    phi = -5.0 * np.cos(4 * t) * np.exp(0.2 * t) - 32.0 * np.clip(t - 5.0, 0, None) ** 2
    m = _end(t, phi)
    assert m.max_abs_roll_deg < 45.0                     # never past the fall limit ...
    assert not m.balanced and m.end_abs_error_deg > 10.0  # ... but not upright at the end


def test_a_fall_under_way_inside_the_band_is_not_balanced():
    t = np.arange(0, 6.0 + 1e-9, 0.002)
    phi = -5.0 * np.exp(3.0 * (t - 6.0))                 # escaping at 3 1/s, at -5 deg when the run ends
    m = _end(t, phi)
    assert m.end_abs_error_deg == pytest.approx(5.0) and not m.balanced
    slow = -5.0 * np.exp(0.5 * (t - 6.0))                # 0.5 1/s: 4.5x from one 3 s window to the next
    assert not _end(t, slow).balanced


def test_a_slowly_growing_oscillation_is_not_balanced_a_decaying_one_is():
    # the bench at 6 km/h from 0.8 deg: an oscillation growing from 1 to 4.5 deg in 8 s, which falls at 9.7 s
    t = np.arange(0, 8.0 + 1e-9, 0.002)
    growing = -0.8 * np.exp(0.22 * t) * np.cos(2 * np.pi * t / 2.5)
    assert np.max(np.abs(growing[t > 7])) < 10.0 and not _end(t, growing).balanced
    # 7 km/h from -17.6 deg: a slow oscillation (4.7 s) decaying from 6.5 to 5 deg over the run
    decaying = -17.6 * np.exp(-0.08 * t) * np.cos(2 * np.pi * t / 4.7) * np.where(t < 0.5, 1.0, 0.35)
    assert _end(t, decaying).balanced
    # a steady limit cycle of 4 deg is up, and stays "balanced" however long it runs
    assert _end(t, 4.0 * np.sin(2 * np.pi * t / 4.7)).balanced


def test_tracking_a_sine_with_a_large_error_is_balanced():
    # the fixed FIS on bench 2: errors up to about 6 deg over the last second, the bike up all the time
    t = np.arange(0, 12.0 + 1e-9, 0.002)
    ref = 5.0 * np.sin(np.pi / 3 * t)
    for lag in np.linspace(0, 2 * np.pi, 13):
        phi = ref - 6.5 * np.sin(np.pi / 3 * t + lag)
        m = _end(t, phi, ref)
        assert m.balanced, lag
    # an error past the band over the last second is not
    assert not _end(t, ref - 11.0 * np.cos(np.pi / 3 * t), ref).balanced
    # a slow reference (24 s period): the growth test's window is half its period, so it is judged on whole
    # swings of the error (with 3 s windows the error's own rise would look like a divergence)
    t2 = np.arange(0, 48.0 + 1e-9, 0.002)
    ref2 = 5.0 * np.sin(2 * np.pi / 24 * t2)
    err2 = 6.0 * np.sin(2 * np.pi / 24 * (t2 - 43.5))    # through zero at 43.5 s, rising to 5.5 deg at the end
    assert compute_metrics(t2, ref2 - err2, ref2, band_deg=0.5, period_s=24.0).balanced
    assert not compute_metrics(t2, ref2 - err2, ref2, band_deg=0.5).balanced


def test_a_settled_run_with_noise_is_balanced_and_a_short_run_uses_what_it_has():
    rng = np.random.default_rng(1)
    t = np.arange(0, 4.0 + 1e-9, 0.002)
    phi = -15.0 * np.exp(-t / 0.3) + 0.05 * rng.standard_normal(t.size)
    phi[-100:] *= 5.0                                    # noise that grows 5x, still below 1 deg: no fall
    m = _end(t, phi)
    assert m.balanced and m.end_abs_error_deg < 1.0
    # a run shorter than the window is judged on all of it: 0.4 s from -15 deg is not "upright at the end"
    short = np.arange(0, 0.4, 0.002)
    assert not _end(short, -15.0 * np.exp(-short / 0.1)).balanced
    assert _end(short, -2.0 * np.exp(-short / 0.1)).balanced
