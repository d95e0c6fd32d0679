"""The controllers' measured limits on the envelope's axes: per speed and mass, the largest |phi0| from which a
controller balances (hil_sim.metrics `balanced`: the bike ends upright), on the bench path.

Two ways, both in motor mode (DC motor, MPU6050 + Kalman, held start; the base scenario is `bench1` unless
another is given, with its speed, mass and phi0 replaced):
- the reference loop (`hil_sim.hil.reference_run`, FirmwareTwin): bisection on |phi0| between 0 and the arming
  limit (`arm_roll_limit_deg`, 25 deg: the firmware refuses ARM beyond it, so no bench run starts further
  over) to REFERENCE_TOL_DEG. A run is a fraction of a second of CPU, so bisection is cheap.
- the firmware in the loop (`hil_sim.hil.run_hil` on the virtual UNO, uno_hil): pass/fail at given fractions
  of the envelope's optimal |phi0| (default 80 % and 90 %), each capped at the arming limit; a run takes 20-40 s
  of wall time here, too slow to bisect a grid.

The start is to the left (phi0 < 0), as in the paper's cases (-15, -18 deg). Bisection assumes that a
controller that balances from some roll balances from every smaller one; the runs it made are kept in the
result (`runs`), so a reader can see what was tried.
"""
from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Optional

import numpy as np

from .scenario import BUILTIN, Scenario

DEFAULT_BASE = "bench1"
DEFAULT_FRACTIONS = (0.8, 0.9)
REFERENCE_TOL_DEG = 0.25
TARGET_FRACTION = 0.8      # issue 12: the controller must balance from >= 80 % of the envelope (capped)


def limit_scenario(base: Scenario, speed_kmh: float, mass_scale: float, phi0_deg: float,
                   controller: str) -> Scenario:
    """The base scenario at this speed, mass and start, in motor mode with the MPU6050 (the bench path)."""
    return replace(base, name=f"{base.name}@{speed_kmh:g}kmh-x{mass_scale:g}-{phi0_deg:.2f}deg",
                   speed_kmh=float(speed_kmh), mass_scale=float(mass_scale), phi0_deg=-abs(float(phi0_deg)),
                   actuator="motor", sensors="mpu6050", controller=controller, paper={})


def _outcome(res) -> dict:
    t = res.trajectory["t_s"]
    # the steer the run actually used: delta_max clamps the reference, the PID may overshoot it (the envelope
    # bounds the fork itself, so a run past delta_max can beat the envelope computed at delta_max)
    return {"balanced": bool(res.metrics.balanced), "end_s": float(t[-1]),
            "end_abs_error_deg": res.metrics.end_abs_error_deg, "max_abs_roll_deg": res.metrics.max_abs_roll_deg,
            "max_abs_steer_deg": float(np.max(np.abs(res.trajectory["delta_deg"])))}


def reference_outcome(base: Scenario, controller: str, speed_kmh: float, mass_scale: float,
                      phi0_deg: float) -> dict:
    from .hil import reference_run
    sc = limit_scenario(base, speed_kmh, mass_scale, phi0_deg, controller)
    return {"phi0_deg": -abs(phi0_deg), **_outcome(reference_run(sc, controller))}


def reference_limit(base: Scenario, controller: str, speed_kmh: float, mass_scale: float, cap_deg: float,
                    tol_deg: float = REFERENCE_TOL_DEG) -> dict:
    """{"max_phi0_deg", "capped", "smallest_fall_deg", "runs"}: bisection on |phi0| in (0, cap_deg] in the
    reference loop. max_phi0_deg is the largest start that balanced (0.0 when none did, down to
    smallest_fall_deg, the smallest start that fell); capped: it balanced from the cap itself."""
    runs = [reference_outcome(base, controller, speed_kmh, mass_scale, cap_deg)]
    if runs[0]["balanced"]:
        return {"max_phi0_deg": float(cap_deg), "capped": True, "smallest_fall_deg": None, "runs": runs}
    lo, hi = 0.0, float(cap_deg)
    while hi - lo > tol_deg:
        mid = 0.5 * (lo + hi)
        r = reference_outcome(base, controller, speed_kmh, mass_scale, mid)
        runs.append(r)
        if r["balanced"]:
            lo = mid
        else:
            hi = mid
    return {"max_phi0_deg": lo, "capped": False, "smallest_fall_deg": hi, "runs": runs}


def firmware_outcome(base: Scenario, controller: str, speed_kmh: float, mass_scale: float, phi0_deg: float,
                     elf=None) -> dict:
    """One run with the uno_hil firmware on the virtual UNO (a fresh one per run)."""
    from .hil import HilError, open_firmware, run_hil
    sc = limit_scenario(base, speed_kmh, mass_scale, phi0_deg, controller)
    out = {"phi0_deg": -abs(phi0_deg)}
    fw = open_firmware(elf=elf)
    try:
        res = run_hil(sc, fw, controller)
        out.update(_outcome(res))
        out["faults"] = res.safety.get("faults", [])
    except HilError as exc:
        out.update({"balanced": False, "error": str(exc)})
    finally:
        fw.close()
    return out


def _job(job):
    kind, args = job[0], job[1:]
    if kind == "reference":
        return reference_limit(*args)
    return firmware_outcome(*args)


def controller_limits(env: dict, controllers, base: Optional[Scenario] = None, hil: bool = False,
                      fractions=DEFAULT_FRACTIONS, arm_limit_deg: Optional[float] = None, jobs: int = 1,
                      elf=None, progress=None, tol_deg: float = REFERENCE_TOL_DEG) -> dict:
    """Add to every row of the envelope `env` (hil_sim.envelope.envelope) a "controllers" entry:
    {name: {"reference": reference_limit(...), "firmware": [firmware_outcome at each fraction]}} and the
    target "target_phi0_deg" = min(TARGET_FRACTION x optimal, arming limit). Returns env (changed in place)."""
    from .envelope import firmware_arm_limit_deg
    base = base or BUILTIN[DEFAULT_BASE]
    arm = firmware_arm_limit_deg() if arm_limit_deg is None else arm_limit_deg
    if hil and elf is None:
        from .hil import firmware_elf
        elf = firmware_elf("uno_hil")          # built once, before any worker needs it
    work, where = [], []
    for i, row in enumerate(env["rows"]):
        row["target_phi0_deg"] = min(TARGET_FRACTION * row["max_phi0_deg_optimal"], arm)
        row["controllers"] = {c: {"reference": None, "firmware": []} for c in controllers}
        for c in controllers:
            work.append(("reference", base, c, row["speed_kmh"], row["mass_scale"], arm, tol_deg))
            where.append((i, c, None))
            if hil:
                for f in fractions:
                    start = min(f * row["max_phi0_deg_optimal"], arm)
                    work.append(("firmware", base, c, row["speed_kmh"], row["mass_scale"], start, elf))
                    where.append((i, c, f))
    jobs = max(1, int(jobs or os.cpu_count() or 1))
    if jobs == 1:
        results = []
        for job in work:
            results.append(_job(job))
            if progress:
                progress()
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = []
            for r in pool.map(_job, work):
                results.append(r)
                if progress:
                    progress()
    for (i, c, f), r in zip(where, results):
        entry = env["rows"][i]["controllers"][c]
        if f is None:
            entry["reference"] = r
        else:
            entry["firmware"].append({"fraction": f, **r})
    env["controllers"] = list(controllers)
    env["base_scenario"] = base.name
    env["arm_limit_deg"] = arm
    return env


def format_limits(env: dict) -> str:
    """The table beside the envelope: per point the optimum, the target and each controller's limit."""
    ctrls = env.get("controllers", [])
    head = "speed_kmh  mass  optimal_deg  target_deg" + "".join(f"  {c + '_ref_deg':>14}" for c in ctrls)
    fracs = []
    for r in env["rows"]:
        for c in ctrls:
            for fw in r["controllers"][c]["firmware"]:
                if fw["fraction"] not in fracs:
                    fracs.append(fw["fraction"])
    for c in ctrls:
        for f in fracs:
            head += f"  {c}_fw_{int(round(f * 100))}%"
    lines = [f"controllers' limits (base scenario {env.get('base_scenario')}, motor mode, MPU6050 + Kalman, held "
             f"start; phi0 < 0; capped at the arming limit {env.get('arm_limit_deg'):g} deg)", head]
    for r in env["rows"]:
        line = f"{r['speed_kmh']:9.2f}  {r['mass_scale']:4.2f}  {r['max_phi0_deg_optimal']:11.2f}  {r['target_phi0_deg']:10.2f}"
        for c in ctrls:
            ref = r["controllers"][c]["reference"]
            cell = f"{ref['max_phi0_deg']:.2f}" if ref["max_phi0_deg"] > 0 else f"fell {ref['smallest_fall_deg']:.2f}"
            line += f"  {cell:>14}"
        for c in ctrls:
            by_f = {fw["fraction"]: fw for fw in r["controllers"][c]["firmware"]}
            for f in fracs:
                fw = by_f.get(f)
                cell = "-" if fw is None else ((("ok " if fw["balanced"] else "fell ") if "error" not in fw
                                                 else "error ") + f"{-fw['phi0_deg']:.1f}")
                line += f"  {cell:>{len(c) + 8}}"
        lines.append(line)
    return "\n".join(lines)
