"""The controllers' measured limits on the envelope's axes (hil_sim.controller_limits), in the reference loop in
motor mode (the bench path: DC motor, MPU6050 + Kalman, held start). A few points; the whole grid is
`bikectl envelope --mass-scale 1.0,1.2 --controllers critic,fis --hil` (docs/envelope.md)."""
from __future__ import annotations

import pytest

from hil_sim.controller_limits import controller_limits, format_limits, limit_scenario, reference_limit
from hil_sim.envelope import envelope, plot_envelope
from dataclasses import replace

from hil_sim.scenario import BUILTIN

# "Today's controllers" of issue 12 are the paper's form (the only one when these limits were first measured);
# the motor-mode default is now our low-speed extension (docs/controllers.md, section 9), pinned separately
BASE = replace(BUILTIN["bench1"], controller_params={"controller_form": "paper"})
LOWSPEED = replace(BUILTIN["bench1"], controller_params={"controller_form": "lowspeed"})


def test_the_limit_scenario_is_the_bench_path_at_that_point():
    sc = limit_scenario(BASE, 6.0, 1.2, 7.5, "fis")
    assert (sc.speed_kmh, sc.mass_scale, sc.phi0_deg, sc.controller) == (6.0, 1.2, -7.5, "fis")
    assert sc.actuator == "motor" and sc.sensors == "mpu6050" and sc.hold_s == BASE.hold_s


@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_todays_controllers_fall_at_5_kmh_even_from_small_starts(ctrl):
    # issue 12: at 6 km/h and below both fall even from 5 deg, where the envelope is 13.8 deg (5 km/h)
    lim = reference_limit(BASE, ctrl, 5.0, 1.0, cap_deg=25.0, tol_deg=2.0)
    assert lim["max_phi0_deg"] == 0.0 and lim["smallest_fall_deg"] < 2.0
    assert all(not r["balanced"] for r in lim["runs"])
    assert [r["phi0_deg"] for r in lim["runs"]][:3] == [-25.0, -12.5, -6.25]


def test_at_10_kmh_the_critic_balances_from_the_arming_limit():
    lim = reference_limit(BASE, "critic", 10.0, 1.0, cap_deg=25.0)
    assert lim["capped"] and lim["max_phi0_deg"] == 25.0 and len(lim["runs"]) == 1


def test_an_interior_limit_is_bracketed_by_a_balanced_and_a_fallen_run():
    lim = reference_limit(BASE, "critic", 7.0, 1.0, cap_deg=25.0, tol_deg=1.0)
    ok = [-r["phi0_deg"] for r in lim["runs"] if r["balanced"]]
    fell = [-r["phi0_deg"] for r in lim["runs"] if not r["balanced"]]
    assert ok and fell and max(ok) == lim["max_phi0_deg"] < min(fell) == lim["smallest_fall_deg"]
    assert lim["smallest_fall_deg"] - lim["max_phi0_deg"] <= 1.0


def test_controller_limits_table_and_figure(tmp_path):
    env = envelope([5.0, 10.0], [1.0], horizon_s=2.0, dt_s=0.01, lqr=False)
    controller_limits(env, ["fis"], BASE, tol_deg=3.0)
    rows = env["rows"]
    assert rows[0]["target_phi0_deg"] == pytest.approx(0.8 * rows[0]["max_phi0_deg_optimal"])
    assert rows[1]["target_phi0_deg"] == 25.0                 # 80 % of 34 deg, capped at the arming limit
    assert rows[0]["controllers"]["fis"]["reference"]["max_phi0_deg"] == 0.0
    assert rows[1]["controllers"]["fis"]["reference"]["max_phi0_deg"] == 25.0
    text = format_limits(env)
    assert "fis_ref_deg" in text and "fell" in text
    png = tmp_path / "limits.png"
    plot_envelope(env, png, arm_limit_deg=25.0)
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_the_lowspeed_form_balances_at_5_kmh_beyond_the_target(ctrl):
    # where the paper's form falls from every start: ours balances from 80 % of the 13.81 deg envelope and more
    # (the bisection stops at 2 deg resolution; measured at 0.25 deg: 14.06 deg, by the steer it takes past
    # delta_max, docs/controllers.md, section 9)
    lim = reference_limit(LOWSPEED, ctrl, 5.0, 1.0, cap_deg=25.0, tol_deg=2.0)
    assert lim["max_phi0_deg"] >= 0.8 * 13.81
