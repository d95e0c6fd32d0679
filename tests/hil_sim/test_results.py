"""Closed-loop regression: the figures the README's results table claims, for every built-in case.

Each figure is asserted with a stated tolerance (the runs are deterministic; the tolerances only absorb
floating-point and BLAS differences between machines, plus one outer tick for times). Where our loop
cannot reach a paper figure the test pins down what happens instead (see docs/controllers.md,
"Tuning in closed loop"), so a change in behaviour shows up here rather than silently in the README.
"""
from __future__ import annotations

import pytest

from hil_sim.loop import run_scenario
from hil_sim.scenario import BUILTIN

TICK_S = 0.01          # outer period: settling times are multiples of it
DEG_TOL = 0.05         # deg, on overshoot and RMS
_cache: dict = {}


def metrics(case: str, ctrl: str):
    key = (case, ctrl)
    if key not in _cache:
        _cache[key] = run_scenario(BUILTIN[case], ctrl).metrics
    return _cache[key]


# Ideal-actuator cases: (case, controller) -> (overshoot_deg, settling_time_s, rms_error_deg).
IDEAL = {
    ("case1", "critic"): (0.73, 0.45, 0.854),
    ("case1", "fis"): (0.71, 0.46, 0.854),
    ("case1", "lqr"): (0.00, 0.44, 2.183),
    ("case2", "critic"): (0.00, 11.14, 0.432),
    ("case2", "fis"): (0.00, 11.41, 0.459),
    ("case2", "lqr"): (0.00, None, 0.654),
    ("case3", "critic"): (0.19, 0.38, 0.987),
    ("case3", "fis"): (0.00, 0.50, 0.993),
    ("case3", "lqr"): (0.84, 1.11, 1.904),
    ("case3_sine", "lqr"): (0.00, 11.11, 0.611),
}


@pytest.mark.parametrize("case, ctrl", sorted(IDEAL))
def test_ideal_case_figures(case, ctrl):
    os_deg, ts_s, rms_deg = IDEAL[(case, ctrl)]
    m = metrics(case, ctrl)
    assert m.balanced
    assert m.overshoot_deg == pytest.approx(os_deg, abs=DEG_TOL)
    assert m.rms_error_deg == pytest.approx(rms_deg, abs=DEG_TOL)
    if ts_s is None:
        assert m.settling_time_s is None
    else:
        assert m.settling_time_s == pytest.approx(ts_s, abs=TICK_S + 1e-9)


def test_case1_critic_meets_the_paper():
    m = metrics("case1", "critic")
    paper = BUILTIN["case1"].paper["critic"]
    assert m.overshoot_deg <= paper["overshoot_deg"]          # 1.1 deg
    assert m.settling_time_s <= paper["settling_time_s"]      # 1.0 s into +-2 % of 15 deg


@pytest.mark.parametrize("case", ["case1", "case3"])
def test_critic_settles_faster_than_the_fis(case):
    assert metrics(case, "critic").settling_time_s < metrics(case, "fis").settling_time_s


@pytest.mark.parametrize("case", ["case1", "case2", "case3"])
def test_critic_tracks_at_least_as_well_as_the_fis(case):
    assert metrics(case, "critic").rms_error_deg <= metrics(case, "fis").rms_error_deg + 1e-6


@pytest.mark.parametrize("case", ["case1", "case3"])
def test_critic_overshoot_is_not_below_the_fis(case):
    # Honest record of a paper claim we do NOT reproduce: the critic's online tuning acts like integral
    # action on the error (a0 += -eta k1 e wn each tick), which adds overshoot against a well-tuned
    # fixed table. If this starts failing, the critic now beats the FIS here: update the README.
    assert metrics(case, "critic").overshoot_deg > metrics(case, "fis").overshoot_deg


@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_case3_sine_is_out_of_reach_with_the_steer_limit(ctrl):
    # Holding 5 deg of lean at 5 km/h with +20 % mass needs delta = -K00/K01 * 5 deg = 43 deg of steer,
    # above the 34 deg (0.6 rad) clamp, and an e-only table settles at phi = kp phi_ref / (kp - 8.55).
    assert not metrics("case3_sine", ctrl).balanced


@pytest.mark.parametrize("case", ["bench1", "bench2"])
@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_bench_cases_fall_with_the_uncompensated_accelerometer(case, ctrl):
    # Known failure, explained in docs/controllers.md: the accelerometer roll that the paper's Kalman
    # filter trusts (R = 0.03 deg^2) includes v psi_dot + h phi_ddot, which is tens of degrees while the
    # bike recovers; the estimate runs 15 deg ahead of the true roll and the bike falls. When the
    # firmware twin compensates it, replace this test with the bench figures.
    assert not metrics(case, ctrl).balanced
