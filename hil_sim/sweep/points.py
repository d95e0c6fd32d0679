"""The points of a sweep: the axes a point may set, grids and random draws, and the scenario a point makes.

A point is a dict of axis values. Scenario fields: `speed_kmh`, `mass_scale`, `phi0_deg`, `sensor_noise_scale`,
`seed`. Axes that add to the scenario (issue 14):
- `push_Nm`: a lateral push, a roll torque of push_Nm for PUSH_DURATION_S from PUSH_START_S after release
  (the scenario's [[disturbance]], so the reference loop and the firmware in the loop both get it);
- `supply_V`: the motor supply (ControllerConfig.supply_V): the DC motor's torque per duty scales with it, so
  this is the motor-strength axis (stall torque at full duty = 2.5 N m x supply_V / 24 V);
- `fault`: `none` or a firmware-side fault of hil_sim.events (FAULT_KINDS but the physical push and
  speed_change), from FAULT_START_S with the parameters of FAULT_DEFAULTS; only the firmware in the loop runs
  these (the reference row is then not applicable).
"""
from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np

from ..events import FAULT_KINDS, PHYSICAL_KINDS, Fault
from ..scenario import Disturbance, Scenario

NUMERIC_AXES = ("speed_kmh", "mass_scale", "phi0_deg", "sensor_noise_scale", "push_Nm", "supply_V")
SWEEP_FIELDS = NUMERIC_AXES + ("seed", "fault")
DEFAULT_RANGES = {"speed_kmh": (3.0, 20.0), "mass_scale": (0.8, 1.5), "phi0_deg": (-25.0, -2.0)}

PUSH_START_S = 2.0        # after release: the usual starts have settled (case 1: 0.6 s), 4 s are left to recover
PUSH_DURATION_S = 0.2
FAULT_START_S = 2.0
FAULTS = ("none",) + tuple(k for k in FAULT_KINDS if k not in PHYSICAL_KINDS)
# what each fault kind of the `fault` axis is (hil_sim/fault_scenarios/ uses the same figures)
FAULT_DEFAULTS = {"encoder_glitch": {"counts": -40}, "link_loss": {"duration_s": 0.204},
                  "corrupt_frames": {"duration_s": 0.204}}


def parse_axis(text: str):
    """'name=lo:hi:n' (n points, inclusive) or 'name=a,b,c' -> (name, values); `fault` takes names."""
    if "=" not in text:
        raise ValueError(f"grid axis {text!r}: expected name=lo:hi:n or name=a,b,c")
    name, spec = text.split("=", 1)
    name = name.strip()
    if name not in SWEEP_FIELDS:
        raise ValueError(f"grid axis {name!r}: must be one of {', '.join(SWEEP_FIELDS)}")
    if name == "fault":
        values = [v.strip() for v in spec.split(",") if v.strip()]
        bad = [v for v in values if v not in FAULTS]
        if bad or not values:
            raise ValueError(f"grid axis fault: {', '.join(bad) or '(none given)'} not a fault; use {', '.join(FAULTS)}")
        return name, values
    try:
        if ":" in spec:
            lo, hi, n = spec.split(":")
            n = int(n)
            if n < 1:
                raise ValueError
            values = list(np.linspace(float(lo), float(hi), n))
        else:
            values = [float(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"grid axis {text!r}: expected name=lo:hi:n (n >= 1) or name=a,b,c") from None
    if not values:
        raise ValueError(f"grid axis {text!r}: no values")
    if name == "seed":
        if any(v != int(v) or v < 0 for v in values):
            raise ValueError(f"grid axis seed: seeds are integers >= 0, got {spec!r}")
        values = [int(v) for v in values]
    if name == "supply_V" and any(v <= 0 for v in values):
        raise ValueError(f"grid axis supply_V: a supply is > 0 V, got {spec!r}")
    if name in ("mass_scale", "sensor_noise_scale") and any(v < 0 for v in values):
        raise ValueError(f"grid axis {name}: must be >= 0, got {spec!r}")
    return name, [float(v) if name != "seed" else v for v in values]


def grid_points(axes: list) -> list:
    names = [n for n, _ in axes]
    return [dict(zip(names, combo)) for combo in itertools.product(*[v for _, v in axes])]


def random_points(n: int, seed: int = 0, ranges: dict = None) -> list:
    rng = np.random.default_rng(seed)
    ranges = ranges or DEFAULT_RANGES
    return [{**{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}, "seed": int(i)}
            for i in range(n)]


def point_scenario(base: Scenario, point: dict, controller: str) -> Scenario:
    """The scenario one point of a sweep runs (its name says it came from a sweep)."""
    fields = {k: (int(v) if k == "seed" else float(v)) for k, v in point.items()
              if k in ("speed_kmh", "mass_scale", "phi0_deg", "sensor_noise_scale", "seed")}
    sc = replace(base, name=f"{base.name}-sweep", controller=controller, paper={}, **fields)
    push = float(point.get("push_Nm", 0.0))
    if push:
        sc = replace(sc, disturbance=sc.disturbance + (Disturbance(PUSH_START_S, PUSH_DURATION_S, push),))
    if "supply_V" in point:
        sc = replace(sc, controller_params={**sc.controller_params, "supply_V": float(point["supply_V"])})
    fault = point.get("fault", "none")
    if fault != "none":
        sc = replace(sc, faults=sc.faults + (Fault(kind=fault, start_s=FAULT_START_S, **FAULT_DEFAULTS.get(fault, {})),))
    return sc


def scenario_fields(sc: Scenario, point: dict) -> dict:
    """The row's scenario columns: every axis's value in this run (the base's where the point leaves it)."""
    return {"base": sc.name[:-len("-sweep")] if sc.name.endswith("-sweep") else sc.name, "bike": sc.bike,
            "actuator": sc.actuator, "sensors": sc.sensors, "duration_s": sc.duration_s,
            "speed_kmh": sc.speed_kmh, "mass_scale": sc.mass_scale, "phi0_deg": sc.phi0_deg,
            "sensor_noise_scale": sc.sensor_noise_scale, "seed": sc.seed,
            "push_Nm": float(point.get("push_Nm", 0.0)),
            "supply_V": float(sc.controller_params.get("supply_V", 24.0)),
            "fault": point.get("fault", "none")}
