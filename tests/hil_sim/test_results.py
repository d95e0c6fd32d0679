"""Closed-loop regression: the figures the README's results table claims, for every built-in case.

Each figure is asserted with a stated tolerance (the runs are deterministic; the tolerances only absorb
floating-point and BLAS differences between machines, plus one outer tick for times). Where our loop
cannot reach a paper figure the test pins down what happens instead (see docs/controllers.md,
"Tuning in closed loop"), so a change in behaviour shows up here rather than silently in the README.
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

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


# (case, controller) -> (overshoot_deg, settling_time_s, rms_error_deg, tracking_rms_deg).
FIGURES = {
    ("case1", "critic"): (0.70, 0.45, 0.854, None),
    ("case1", "fis"): (0.71, 0.46, 0.854, None),
    ("case1", "lqr"): (0.00, 0.44, 2.183, None),
    ("case2", "critic"): (0.00, 11.41, 0.458, 0.458),
    ("case2", "fis"): (0.00, 11.41, 0.459, 0.459),
    ("case2", "lqr"): (0.00, None, 0.654, 0.664),
    ("case3", "critic"): (0.00, 0.50, 0.991, None),
    ("case3", "fis"): (0.00, 0.50, 0.993, None),
    ("case3", "lqr"): (0.84, 1.11, 1.904, None),
    ("case3_sine", "critic"): (0.00, None, 0.669, 0.721),
    ("case3_sine", "lqr"): (0.00, 11.11, 0.611, 0.640),
    # bench: DC motor, MPU6050 + compensated accelerometer roll + Kalman, held start (the firmware twin; its
    # outer tick's delta_ref applies one 2 ms step after the outer tick, as the firmware's at 500 Hz: the FIS
    # overshoot was 0.18 deg while it applied on the outer tick itself)
    ("bench1", "critic"): (0.15, 0.502, 2.732, None),
    ("bench1", "fis"): (0.29, 0.592, 2.815, None),
    ("bench2", "critic"): (0.00, None, 1.928, 2.062),
    ("bench2", "fis"): (0.00, None, 4.315, 4.311),
}
STEP_CASES = ("case1", "case3", "bench1")          # judged on overshoot, settling and RMS
TRACKING_CASES = ("case2", "case3_sine", "bench2")  # judged on tracking_rms_deg (and RMS)


# Every figure at full precision, re-measured by `scripts/results_table.py --pin` (which rewrites the file):
# the runs are deterministic to about 1e-9 on one machine; 1e-6 leaves room for another machine's libm and
# BLAS (expm, summation order), while a one-tick slip of the critic's update moves figures by 1e-4 or more.
# Settling times are times of samples: exact. The rounded FIGURES above are the README's claims.
PINNED = json.loads((Path(__file__).with_name("results_pinned.json")).read_text())
PIN_TOL = 1e-6
PINNED_FIGURES = ("overshoot_deg", "settling_time_s", "rms_error_deg", "tracking_rms_deg", "peak_torque_Nm")


def _close(got, want, tol):
    return (got is None and want is None) or (got is not None and want is not None and abs(got - want) <= tol)


@pytest.mark.parametrize("key", sorted(PINNED["runs"]))
def test_figures_pinned(key):
    case, ctrl = key.split("/")
    want = PINNED["runs"][key]
    m = metrics(case, ctrl)
    assert m.balanced == want["balanced"]
    got = {k: getattr(m, k) for k in PINNED_FIGURES}
    bad = {k: (got[k], want[k]) for k in PINNED_FIGURES
           if not _close(got[k], want[k], 1e-9 if k == "settling_time_s" else PIN_TOL)}
    assert not bad, f"{key} moved (got, pinned): {bad}; if meant, re-pin: scripts/results_table.py --pin"


@pytest.mark.parametrize("case", sorted(PINNED["critic_minus_fis"]))
def test_critic_versus_fis_margin_pinned(case):
    """The critic's lead (or lag) over the FIS, figure by figure: the comparison the README reports, held to
    the same 1e-6 (a change that moves both sides alike keeps it; one that favours either shows here)."""
    c, f = metrics(case, "critic"), metrics(case, "fis")
    for k, want in PINNED["critic_minus_fis"][case].items():
        got = None if getattr(c, k) is None or getattr(f, k) is None else getattr(c, k) - getattr(f, k)
        assert _close(got, want, 2 * PIN_TOL), f"{case} {k}: critic - fis = {got}, pinned {want}"


def test_the_pinned_file_covers_every_case_and_controller():
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "results_table", Path(__file__).resolve().parents[2] / "scripts" / "results_table.py")
    table = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(table)
    assert set(PINNED["runs"]) == {f"{n}/{c}" for n, sc in BUILTIN.items() for c in table.controllers_for(sc)}


@pytest.mark.parametrize("case, ctrl", sorted(FIGURES))
def test_case_figures(case, ctrl):
    os_deg, ts_s, rms_deg, track_deg = FIGURES[(case, ctrl)]
    m = metrics(case, ctrl)
    assert m.balanced
    assert m.overshoot_deg == pytest.approx(os_deg, abs=DEG_TOL)
    assert m.rms_error_deg == pytest.approx(rms_deg, abs=DEG_TOL)
    if ts_s is None:
        assert m.settling_time_s is None
    else:
        assert m.settling_time_s == pytest.approx(ts_s, abs=TICK_S + 1e-9)
    if track_deg is None:
        assert m.tracking_rms_deg is None
    else:
        assert m.tracking_rms_deg == pytest.approx(track_deg, abs=DEG_TOL)


def test_case1_critic_meets_the_paper():
    m = metrics("case1", "critic")
    paper = BUILTIN["case1"].paper["critic"]
    assert m.overshoot_deg <= paper["overshoot_deg"]          # 1.1 deg
    assert m.settling_time_s <= paper["settling_time_s"]      # 1.0 s into +-2 % of 15 deg


@pytest.mark.parametrize("case", STEP_CASES)
def test_critic_is_nowhere_worse_than_the_fis_on_a_step(case):
    # The fair comparison (docs/controllers.md): the FIS is the critic's own initial table with adaptation
    # off. On case 3 both reach 0 overshoot and 0.50 s (a tie; the critic wins on RMS only): any learning
    # rate that settles faster adds overshoot there (the a0 update is integral action on e).
    c, f = metrics(case, "critic"), metrics(case, "fis")
    assert c.overshoot_deg <= f.overshoot_deg + 1e-9
    assert c.settling_time_s <= f.settling_time_s + 1e-9
    assert c.rms_error_deg < f.rms_error_deg


@pytest.mark.parametrize("case", ["case1", "bench1"])
def test_critic_beats_the_fis_on_every_step_figure(case):
    c, f = metrics(case, "critic"), metrics(case, "fis")
    assert c.overshoot_deg < f.overshoot_deg and c.settling_time_s < f.settling_time_s


@pytest.mark.parametrize("case", ["case2", "bench2"])
def test_critic_tracks_better_than_the_fis(case):
    assert metrics(case, "critic").tracking_rms_deg < metrics(case, "fis").tracking_rms_deg


def test_case3_sine_only_the_critic_stays_up():
    # Holding 5 deg of lean at 5 km/h with +20 % mass needs delta = -K00/K01 * 5 deg = 43 deg of steer; the
    # scenario allows 46 deg. An e-only table settles at phi = kp phi_ref / (kp - 8.55) (7x the reference
    # at kp 10): the FIS runs away; the critic learns the steady-turn steer in a0 and tracks.
    assert metrics("case3_sine", "critic").balanced
    assert not metrics("case3_sine", "fis").balanced


@pytest.mark.parametrize("case", ["bench1", "bench2"])
def test_bench_cases_fall_with_the_uncompensated_accelerometer(case):
    # The paper's plain atan2(ay, az) includes v psi_dot + h phi_ddot (tens of degrees while the bike
    # recovers), and the Kalman filter (R = 0.03 deg^2) follows it: the bench falls without the compensation.
    sc = BUILTIN[case]
    m = run_scenario(replace(sc, controller_params={**sc.controller_params, "accel_compensation": "none"}),
                     "critic").metrics
    assert not m.balanced


# Case 3 in motor mode (the way the firmware runs it: DC motor, MPU6050, BENCH_CONSEQUENTS, bench PID, held
# start) falls for both controllers; docs/controllers.md, "Case 3 in motor mode", has the numbers. The cause
# is the bench table's proportional gain at case 3's SPEED: to hold a lean phi the steer must exceed
# -K00/K01 * phi (roll stiffness K1 + v^2 K2), and kp = 2 is above that ratio at 10 km/h (1.16) but far
# below it at 5 km/h (8.55 with +20 % mass, 8.14 without), so the loop has negative roll stiffness there.
def _motor(sc, ctrl, **params):
    """The paper's controller in motor mode (our low-speed extension, the motor-mode default, is below)."""
    from hil_sim.hil import motor_scenario
    params = {"controller_form": "paper", **params}
    return run_scenario(motor_scenario(replace(sc, controller_params={**sc.controller_params, **params})), ctrl)


def _static_steer_per_lean(mass_scale, speed_kmh):
    from hil_sim.bikes import get_bike, scale_mass
    b = scale_mass(get_bike("paper"), mass_scale)
    v = speed_kmh / 3.6
    k = b.K1 + v * v * b.K2
    return -k[0, 0] / k[0, 1]


def test_the_bench_table_gain_is_below_the_static_steer_per_lean_at_5_kmh():
    from hil_sim.control.fuzzy import BENCH_CONSEQUENTS
    kp = -BENCH_CONSEQUENTS[4][1]
    assert kp == pytest.approx(2.0)
    for mass, kmh, ratio in ((1.2, 10.0, 1.16), (1.2, 5.0, 8.55), (1.0, 5.0, 8.14)):
        assert _static_steer_per_lean(mass, kmh) == pytest.approx(ratio, abs=0.01)
    assert _static_steer_per_lean(1.2, 10.0) < kp < _static_steer_per_lean(1.2, 5.0)


@pytest.mark.parametrize("ctrl, fell_at_s", [("critic", 0.80), ("fis", 0.74)])
def test_case3_falls_in_motor_mode(ctrl, fell_at_s):
    r = _motor(BUILTIN["case3"], ctrl)
    assert not r.metrics.balanced
    assert r.trajectory["t_s"][-1] == pytest.approx(fell_at_s, abs=0.02)
    # the steer reference sits at the 0.6 rad limit while the bike goes down
    assert abs(r.trajectory["delta_ref_deg"][-1]) == pytest.approx(34.38, abs=0.01)


def test_case3_in_motor_mode_falls_because_of_the_speed_not_the_mass_or_the_start():
    sc = replace(BUILTIN["case3"], duration_s=4.0)
    # +20 % mass at 10 km/h: the same table balances
    assert _motor(replace(sc, speed_kmh=10.0), "critic").metrics.balanced
    # nominal mass at 5 km/h, or a 5 deg start instead of 15: still falls
    assert not _motor(replace(sc, mass_scale=1.0), "critic").metrics.balanced
    assert not _motor(replace(sc, phi0_deg=-5.0), "critic").metrics.balanced
    # neither a wider steer limit nor a motor of twice the torque saves it
    assert not _motor(sc, "critic", delta_max_rad=1.2).metrics.balanced
    assert not _motor(sc, "critic", supply_V=48.0).metrics.balanced


def test_a_table_with_enough_gain_needs_more_torque_than_the_bench_motor_in_case3():
    # The ideal-mode table (kp 10 / 13.5, above the 8.55 ratio) falls with the 2.5 N m motor at 24 V too;
    # with the motor driven from 36 V (1.5x the torque) it balances case 3. It is no fix for the firmware:
    # the supply is hardware, and that table oscillates in motor mode at 10 km/h (docs/controllers.md).
    from hil_sim.control.fuzzy import DEFAULT_CONSEQUENTS
    sc = replace(BUILTIN["case3"], duration_s=4.0)
    assert not _motor(sc, "fis", consequents=DEFAULT_CONSEQUENTS).metrics.balanced
    assert _motor(sc, "fis", consequents=DEFAULT_CONSEQUENTS, supply_V=36.0).metrics.balanced


# --- Our low-speed extension (hil_sim/control/fuzzy.py form "lowspeed", the motor-mode default) -----------------
# The recoverable envelope's optimum (docs/envelope.md, `bikectl envelope`: 24 V, 0.6 rad, 35 deg fall limit;
# pinned by tests/hil_sim/test_envelope.py) at the points checked here.
ENVELOPE_DEG = {(3, 1.0): 7.13, (5, 1.2): 12.83, (6, 1.0): 17.71, (7, 1.2): 20.42, (9, 1.0): 31.83}
# the steer may pass delta_max by this much: the PID's overshoot when the reference sits at the limit and the motor
# arrives at full duty (measured at the points below: at most 1.21 deg, 3 km/h from 90 %); reported beside every
# figure (docs/controllers.md, section 9)
STEER_TOL_DEG = 1.5


def _ours(sc, ctrl, **params):
    from hil_sim.hil import motor_scenario
    params = {"controller_form": "lowspeed", **params}
    return run_scenario(motor_scenario(replace(sc, controller_params={**sc.controller_params, **params})), ctrl)


def _start(kmh, mass, phi0_deg, duration_s=6.0):
    return replace(BUILTIN["bench1"], name="lowspeed", speed_kmh=float(kmh), mass_scale=mass, phi0_deg=phi0_deg,
                   duration_s=duration_s)


def _upright(r, band_deg=2.0):
    """Balanced, ended within band_deg over the last second, and the steer within delta_max + STEER_TOL_DEG."""
    t, phi = r.trajectory["t_s"], r.trajectory["phi_deg"]
    steer_ok = max(abs(r.trajectory["delta_deg"])) <= 34.38 + STEER_TOL_DEG
    return r.metrics.balanced and max(abs(phi[t >= t[-1] - 1.0])) < band_deg and steer_ok


def test_ours_is_the_paper_controller_at_the_bench_cases():
    # bench 1 and 2 run at 10 km/h, the schedule's last knot: the motor-mode default (ours) is the paper's
    # controller there, the same figures bit for bit (so nothing of the bench cases changes)
    for case in ("bench1", "bench2"):
        for ctrl in ("critic", "fis"):
            a = run_scenario(BUILTIN[case], ctrl)
            b = run_scenario(replace(BUILTIN[case], controller_params={"controller_form": "paper"}), ctrl)
            assert a.config.controller_form == "lowspeed"
            assert (a.trajectory["phi_deg"] == b.trajectory["phi_deg"]).all()


@pytest.mark.parametrize("kmh, mass", sorted(ENVELOPE_DEG))
@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_ours_balances_from_90_percent_of_the_envelope(kmh, mass, ctrl):
    # the target is 80 % (aim 90 %) of the envelope's optimum, capped at the arming limit (25 deg)
    phi0 = min(0.9 * ENVELOPE_DEG[(kmh, mass)], 25.0)
    assert _upright(_ours(_start(kmh, mass, -phi0), ctrl)), (kmh, mass, phi0)


def test_the_paper_controller_falls_where_ours_balances():
    # the symptom: 6 km/h from a 5 deg start; the paper's controller falls, ours balances
    sc = _start(6, 1.0, -5.0)
    assert not _motor(sc, "critic").metrics.balanced
    assert _upright(_ours(sc, "critic"))


@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_case3_balances_from_the_envelope_we_reach_at_0_6_rad(ctrl):
    # case 3's speed and mass (5 km/h, x1.2): the envelope allows 12.83 deg at 0.6 rad; ours balances from 12
    r = _ours(replace(BUILTIN["case3"], phi0_deg=-12.0), ctrl)
    assert _upright(r)


@pytest.mark.parametrize("ctrl", ["critic", "fis"])
def test_case3_from_15_deg_with_the_steer_limit_the_envelope_needs(ctrl):
    # -15 deg needs delta_max 0.761 rad (hil_sim.envelope.required_delta_max); ours balances with it as its
    # delta_max, but its steer passes that limit by 5.2 deg (48.8 deg = 0.852 rad: the PID's overshoot at full
    # duty; docs/controllers.md, section 9): the optimal input needs less steer than this controller uses
    r = _ours(BUILTIN["case3"], ctrl, delta_max_rad=0.761)
    t, phi = r.trajectory["t_s"], r.trajectory["phi_deg"]
    assert r.metrics.balanced and max(abs(phi[t >= t[-1] - 1.0])) < 1.0
    assert max(abs(r.trajectory["delta_deg"])) < 43.6 + 5.5


def test_ours_is_quiet_at_rest():
    # the motor's duty over the last 2 s of a 5 km/h run from 3 deg: small and rarely saturated (the same law with
    # de from the difference of two filtered rolls chattered at full duty: docs/controllers.md, section 9)
    import numpy as np
    d = _ours(_start(5, 1.0, -3.0), "critic").trajectory["duty"][-1000:]
    # measured: RMS duty 0.26, at full duty 6.2 % of the last 2 s
    assert np.sqrt(np.mean(d ** 2)) < 0.4 and np.mean(abs(d) > 0.99) < 0.1
