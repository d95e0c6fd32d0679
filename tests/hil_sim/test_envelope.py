"""The recoverable envelope (hil_sim.envelope): the LP on the plant's own step, its replay through the plant, the
outside figures, the closed-form check where only the supply binds, the saturated LQR beside it.

Coarse settings (10 ms steps, 2-3 s horizon) keep CI short; at them the envelope is within 0.02 deg of the
default 2 ms / 3 s (docs/envelope.md has both)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from hil_sim.envelope import (EnvelopeError, Limits, envelope_row, lqr_recovery, motor_state_space,
                              motor_step_matrices, null_controllable_roll, optimal_recovery, paper_bike,
                              parse_speeds_kmh, replay, required_delta_max)
from hil_sim.plant import Bicycle, zoh

DT = 0.01
KMH = 1 / 3.6
_cache: dict = {}


def recovery(kmh, mass=1.0, limits=None, horizon=2.0, dt=DT):
    key = (kmh, mass, limits, horizon, dt)
    if key not in _cache:
        _cache[key] = optimal_recovery(paper_bike(mass), kmh * KMH, limits or Limits.bench(), horizon, dt)
    return _cache[key]


def test_the_lp_runs_on_the_plants_own_step():
    bike, lim = paper_bike(1.2), Limits.bench()
    Ad, Bd = motor_step_matrices(bike, 5 * KMH, lim.motor, 0.002)
    A, b = motor_state_space(bike, 5 * KMH, lim.motor)
    Az, Bz = zoh(A, b, 0.002)
    assert np.max(np.abs(Ad - Az)) < 1e-12 and np.max(np.abs(Bd - Bz[:, 0])) < 1e-12
    # and linear: a state and a voltage together step as the sum of the parts
    p = Bicycle(bike, 5 * KMH, 0.1, -0.05, 0.3, 1.0)
    p.step_motor(0.002, 7.0, lim.motor)
    assert np.allclose(p.state, Ad @ [0.1, -0.05, 0.3, 1.0] + 7.0 * Bd, atol=1e-14, rtol=0)


@pytest.mark.parametrize("kmh, mass, outside_deg", [(5, 1.0, 13.8), (6, 1.0, 17.7), (5, 1.2, 12.8)])
def test_envelope_agrees_with_the_outside_computation(kmh, mass, outside_deg):
    # 24 V, 0.6 rad, the project's motor and plant: about 13.8 / 17.7 deg (nominal) and 12.8 (+20 % mass)
    assert recovery(kmh, mass).phi0_deg == pytest.approx(outside_deg, abs=0.05)


def test_the_optimal_input_replayed_in_the_plant_gives_the_same_trajectory():
    bike, lim = paper_bike(1.2), Limits.bench()
    rec = recovery(5, 1.2)
    rep = replay(bike, 5 * KMH, lim.motor, rec.phi0_rad, rec.voltages_V, DT)
    assert np.max(np.abs(rep.states - rec.states)) < 1e-9
    # admissible all the way, upright at rest at the end, and held there with zero input
    assert np.max(np.abs(rec.voltages_V)) <= lim.motor.supply_V + 1e-9
    assert np.max(np.abs(rep.states[:, 1])) <= lim.delta_max_rad + 1e-9
    assert np.max(np.abs(rep.states[:, 0])) <= math.radians(lim.fall_limit_deg)
    assert np.max(np.abs(rep.states[-1])) < 1e-9
    p = Bicycle(bike, 5 * KMH, *rep.states[-1])
    for _ in range(100):                                    # 1 s more at V = 0
        p.step_motor(DT, 0.0, lim.motor)
    assert np.max(np.abs(p.state)) < 1e-7
    # the limit is a real one: the steer limit and the supply are both used to the full
    assert np.max(np.abs(rep.states[:, 1])) == pytest.approx(lim.delta_max_rad, abs=1e-9)
    assert np.max(np.abs(rec.voltages_V)) == pytest.approx(lim.motor.supply_V)
    # a slightly larger start cannot be recovered: the LP at phi0 + 0.05 deg is infeasible, which is what
    # "largest" means (checked by maximizing, and here by the bound moving with the limits)
    assert recovery(5, 1.2, Limits.bench(24.0, 0.65)).phi0_rad > rec.phi0_rad
    assert recovery(5, 1.2, Limits.bench(30.0, 0.6)).phi0_rad > rec.phi0_rad


def test_envelope_grows_with_speed_and_falls_with_mass():
    a, b, c = recovery(5, 1.0).phi0_deg, recovery(6, 1.0).phi0_deg, recovery(5, 1.2).phi0_deg
    assert b > a > c


def test_horizon_and_step_have_converged():
    coarse = recovery(5, 1.2).phi0_deg
    longer = recovery(5, 1.2, horizon=3.0).phi0_deg
    finer = recovery(5, 1.2, horizon=2.0, dt=0.005).phi0_deg
    assert longer >= coarse - 1e-9                          # a longer horizon only adds freedom
    assert abs(longer - coarse) < 0.03 and abs(finer - coarse) < 0.03


def test_supply_only_envelope_matches_the_closed_form():
    # second method: with no steer or fall limit, the largest start is the support-function bound of the
    # unstable part's null-controllable region (continuous-time switching); the LP on 10 ms held voltages
    # approaches it from below.
    bike, lim = paper_bike(1.2), Limits.bench()
    free = Limits(lim.motor, delta_max_rad=1e3, fall_limit_deg=1e4)
    closed = math.degrees(null_controllable_roll(bike, 5 * KMH, lim.motor))
    lp = recovery(5, 1.2, free, horizon=4.0).phi0_deg
    assert closed == pytest.approx(26.150, abs=0.01)
    assert lp <= closed + 1e-6 and closed - lp < 0.02


def test_saturated_lqr_is_a_lower_bound():
    bike, lim = paper_bike(1.2), Limits.bench()
    opt = recovery(5, 1.2).phi0_deg
    lqr = lqr_recovery(bike, 5 * KMH, lim, dt_s=DT).phi0_deg
    assert 0.8 * opt < lqr < opt
    assert lqr == pytest.approx(11.08, abs=0.05)


def test_case3_from_15_deg_needs_a_wider_steer_limit():
    # case 3 (5 km/h, +20 % mass) from -15 deg is out of reach at 0.6 rad; about 0.76 rad does it
    # (required_delta_max bisects on these LPs: 0.761 rad at the default 2 ms / 3 s, docs/envelope.md)
    assert recovery(5, 1.2, Limits.bench(24.0, 0.75), horizon=2.5).phi0_deg < 15.0
    assert recovery(5, 1.2, Limits.bench(24.0, 0.77), horizon=2.5).phi0_deg > 15.0
    assert required_delta_max(-15, 5, 1.2, dt_s=0.02, horizon_s=2.5, tol_rad=0.02) == pytest.approx(0.76, abs=0.02)


def test_envelope_row_keys():
    row = envelope_row(5, 1.2, dt_s=DT, horizon_s=2.0, lqr=False)
    for key in ("speed_kmh", "mass_scale", "max_phi0_deg_optimal", "max_phi0_deg_lqr", "peak_voltage_V",
                "peak_torque_Nm"):
        assert key in row
    assert row["max_phi0_deg_lqr"] is None and row["peak_voltage_V"] == pytest.approx(24.0)
    assert row["replay_error"] < 1e-9
    # T = k_v V - b delta': braking a fork that turns against the voltage takes more than the stall torque
    assert 2.5 < row["peak_torque_Nm"] < 2.5 + 0.19 * 13.7


def test_bad_input_is_an_error_that_names_it():
    with pytest.raises(EnvelopeError, match="delta_max_rad"):
        Limits.bench(24.0, -1.0)
    with pytest.raises(EnvelopeError, match="supply"):
        Limits.bench(0.0)
    with pytest.raises(EnvelopeError, match="horizon"):
        optimal_recovery(paper_bike(), 1.0, Limits.bench(), horizon_s=0.001, dt_s=0.01)
    with pytest.raises(EnvelopeError, match="km/h"):
        parse_speeds_kmh("0:3:1")
    with pytest.raises(EnvelopeError, match="unknown bike"):
        paper_bike(1.0, "unicycle")
