#!/usr/bin/env python3
"""The figures of docs/controllers.md section 9 (our low-speed extension): how far each controller recovers, at
rest how quiet its motor is, and what each part of the extension buys (ablations), in the reference loop (motor
mode: DC motor, MPU6050 + Kalman, held start, FirmwareTwin) or with the firmware in the loop (the virtual UNO).

    .venv/bin/python scripts/lowspeed_figures.py reach [--speeds 3:12:1] [--masses 1.0,1.2] [--controllers critic,fis]
                                                       [--form lowspeed|paper] [--loop-rate 500|1000] [--json]
    .venv/bin/python scripts/lowspeed_figures.py ablations [--speeds 3,5,8]
    .venv/bin/python scripts/lowspeed_figures.py firmware [--fractions 0.8,0.9] [--speeds 3:12:1] [--masses 1.0,1.2]

"Recovers from phi0" here is stricter than `balanced` (hil_sim.metrics): the run must end within 2 deg over its
last second (6 s runs) and the steer must stay within delta_max + 1 deg (the envelope allows no more steer than
delta_max; the PID's overshoot past the clamped reference is what the 1 deg absorbs). The largest such |phi0| is
found by bisection to 0.5 deg from 26 deg (a start the firmware would not arm beyond 25 deg). The envelope
(docs/envelope.md) is the `bikectl envelope` table; its LP optimum, capped at the arming limit, is the yardstick.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import replace

import numpy as np

import hil_sim.control.fuzzy as F
from hil_sim.loop import run_scenario
from hil_sim.scenario import BUILTIN

# `bikectl envelope --mass-scale 1.0,1.2` (docs/envelope.md): the LP optimum, deg
ENVELOPE = {1.0: dict(zip(range(3, 13), (7.13, 10.29, 13.81, 17.71, 22.00, 26.70, 31.83, 34.14, 34.30, 34.42))),
            1.2: dict(zip(range(3, 13), (6.63, 9.56, 12.83, 16.45, 20.42, 24.77, 29.52, 33.45, 33.72, 33.93)))}
ARM_LIMIT_DEG = 25.0
END_BAND_DEG, STEER_TOL_DEG = 2.0, 1.0
BASE = replace(BUILTIN["bench1"], name="lowspeed", duration_s=6.0, settling_band_deg=1.0)


def envelope_deg(kmh: float, mass: float) -> float:
    """The table's optimum, linear between whole km/h."""
    lo = int(math.floor(kmh))
    f = kmh - lo
    return ENVELOPE[mass][lo] if f == 0 else (1 - f) * ENVELOPE[mass][lo] + f * ENVELOPE[mass][lo + 1]


def target_deg(kmh: float, mass: float, fraction: float = 0.8) -> float:
    return min(fraction * envelope_deg(kmh, mass), ARM_LIMIT_DEG)


def recovers(res, delta_max_deg: float = 34.38) -> bool:
    t, phi = res.trajectory["t_s"], res.trajectory["phi_deg"]
    if not res.metrics.balanced or t[-1] < BASE.duration_s - 1e-6:
        return False
    end = float(np.max(np.abs(phi[t >= t[-1] - 1.0])))
    return end < END_BAND_DEG and float(np.max(np.abs(res.trajectory["delta_deg"]))) <= delta_max_deg + STEER_TOL_DEG


def run(kmh, mass, phi0, controller, outer_factory=None, seed=1, **params):
    sc = replace(BASE, speed_kmh=float(kmh), mass_scale=float(mass), phi0_deg=float(phi0), controller=controller,
                 seed=seed, controller_params=params)
    return run_scenario(sc, outer_factory=outer_factory)


def reach(kmh, mass, controller, hi=26.0, tol=0.5, **kw) -> float:
    """The largest |phi0| (bisection, from hi) the controller recovers from; 0 if not even from 1 deg."""
    ok = lambda p: recovers(run(kmh, mass, -p, controller, **kw))
    hi = min(hi, 1.05 * envelope_deg(kmh, mass))
    if ok(hi):
        return hi
    lo = 1.0
    if not ok(lo):
        return 0.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def quiet(kmh, mass, controller, **kw) -> tuple:
    """The motor at rest: RMS duty and the share of saturated ticks over the last 2 s of a run from 3 deg."""
    d = run(kmh, mass, -3.0, controller, **kw).trajectory["duty"][-1000:]
    return float(np.sqrt(np.mean(d ** 2))), float(np.mean(np.abs(d) > 0.99))


def _axis(text, cast=float):
    if ":" in text:
        lo, hi, step = (float(x) for x in text.split(":"))
        return [cast(round(lo + i * step, 6)) for i in range(int(round((hi - lo) / step)) + 1)]
    return [cast(x) for x in text.split(",")]


# ---------------------------------------------------------------- ablations: the extension with one part off
class _PaperDe:
    """de from the difference of two filtered rolls (the paper's), the rest of the extension as it is."""

    def _errors(self, phi_ref_rad, phi_rad, roll_rate_rad_s):
        active, self._active = self._active, False
        try:
            return super()._errors(phi_ref_rad, phi_rad, roll_rate_rad_s)
        finally:
            self._active = active


class _TunedA0:
    """The critic also tunes a0 (eq 22) in the extension."""

    def _adapt(self, e, de):
        active, self._active = self._active, False
        try:
            super()._adapt(e, de)
        finally:
            self._active = active


def _variant_factory(mixin):
    def factory(cfg):
        base = F.CriticNeuroFuzzy if _CONTROLLER[0] == "critic" else F.FixedFIS
        cls = type(f"{mixin.__name__}{base.__name__}", (mixin, base), {})
        kw = dict(k1=cfg.k1, k2=cfg.k2, eta=cfg.eta) if base is F.CriticNeuroFuzzy else {}
        return cls(consequents=np.array(cfg.consequents), delta_max_rad=cfg.delta_max_rad, form="lowspeed",
                   speed_mps=cfg.speed_mps if cfg.speed_mps is not None else _SPEED[0],
                   outer_period_s=cfg.outer_period_s, **kw)
    return factory


_CONTROLLER, _SPEED = ["critic"], [1.0]


def _with_knots(knots, fn):
    saved = F.LOWSPEED_SCHEDULE
    F.LOWSPEED_SCHEDULE = knots
    try:
        return fn()
    finally:
        F.LOWSPEED_SCHEDULE = saved


def ablation_rows(speeds, masses, controllers):
    K = F.ScheduleKnot
    sched = F.LOWSPEED_SCHEDULE
    no_feedback = tuple(K(k.speed_kmh, 0.0, k.e_gain, k.de_gain) for k in sched)
    unit_feedback = tuple(K(k.speed_kmh, min(k.steer_feedback, 1.0), k.e_gain, k.de_gain) for k in sched)
    five = sched[2]  # the 5 km/h knot's gains at every speed below the last knot
    unscheduled = tuple(K(k.speed_kmh, five.steer_feedback, five.e_gain, five.de_gain) for k in sched[:-1]) + (sched[-1],)
    variants = [
        ("the extension", {}, None, None),
        ("the paper's controller", {"controller_form": "paper"}, None, None),
        ("no steering feedback (k_delta 0)", {}, None, no_feedback),
        ("k_delta at most 1", {}, None, unit_feedback),
        ("de from the filtered roll", {}, _PaperDe, None),
        ("a0 tuned too (critic)", {}, _TunedA0, None),
        ("no speed schedule (the 5 km/h gains)", {}, None, unscheduled),
    ]
    for name, params, mixin, knots in variants:
        for mass in masses:
            for kmh in speeds:
                for c in controllers:
                    if mixin is _TunedA0 and c != "critic":
                        continue
                    _CONTROLLER[0], _SPEED[0] = c, kmh / 3.6
                    kw = dict(params, outer_factory=_variant_factory(mixin) if mixin else None)
                    measure = lambda: (reach(kmh, mass, c, **kw), quiet(kmh, mass, c, **kw))
                    r, q = _with_knots(knots, measure) if knots else measure()
                    yield dict(variant=name, speed_kmh=kmh, mass_scale=mass, controller=c, reach_deg=r,
                               envelope_pct=100 * r / envelope_deg(kmh, mass), rest_duty_rms=q[0], rest_saturated=q[1])


# ---------------------------------------------------------------- firmware in the loop
def firmware_rows(fractions, speeds, masses, controllers):
    from hil_sim.hil import firmware_elf, open_firmware, run_hil
    elf = firmware_elf("uno_hil")
    for mass in masses:
        for kmh in speeds:
            for f in fractions:
                phi0 = target_deg(kmh, mass, f)
                for c in controllers:
                    sc = replace(BASE, speed_kmh=float(kmh), mass_scale=mass, phi0_deg=-phi0)
                    fw = open_firmware(None, False, elf)
                    try:
                        r = run_hil(sc, fw, c)
                    finally:
                        fw.close()
                    t, phi = r.trajectory["t_s"], r.trajectory["phi_deg"]
                    yield dict(speed_kmh=kmh, mass_scale=mass, fraction=f, phi0_deg=round(phi0, 2), controller=c,
                               recovers=recovers(r), balanced=r.metrics.balanced,
                               end_deg=float(np.max(np.abs(phi[t >= t[-1] - 1.0]))),
                               max_steer_deg=float(np.max(np.abs(r.trajectory["delta_deg"]))),
                               rms_error_deg=r.metrics.rms_error_deg)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("what", choices=("reach", "ablations", "firmware"))
    ap.add_argument("--speeds", default=None)
    ap.add_argument("--masses", default="1.0,1.2")
    ap.add_argument("--controllers", default="critic,fis")
    ap.add_argument("--form", default="lowspeed", choices=F.CONTROLLER_FORMS)
    ap.add_argument("--loop-rate", type=int, default=500, choices=(500, 1000))
    ap.add_argument("--fractions", default="0.8,0.9")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    masses, controllers = _axis(a.masses), a.controllers.split(",")
    if a.what == "reach":
        speeds = _axis(a.speeds or "3:12:1")
        params = {"controller_form": a.form, "loop_period_s": 1.0 / a.loop_rate}
        for mass in masses:
            for kmh in speeds:
                row = dict(speed_kmh=kmh, mass_scale=mass, envelope_deg=envelope_deg(kmh, mass),
                           target_deg=target_deg(kmh, mass))
                for c in controllers:
                    row[f"{c}_reach_deg"] = reach(kmh, mass, c, **params)
                    row[f"{c}_rest_duty_rms"], row[f"{c}_rest_saturated"] = quiet(kmh, mass, c, **params)
                if a.json:
                    print(json.dumps(row), flush=True)
                else:
                    cells = " | ".join(f"{row[f'{c}_reach_deg']:.1f} ({100 * row[f'{c}_reach_deg'] / row['envelope_deg']:.0f} %)"
                                       f"{'' if row[f'{c}_reach_deg'] >= row['target_deg'] else ' below target'}"
                                       f", rest {row[f'{c}_rest_duty_rms']:.2f} / {100 * row[f'{c}_rest_saturated']:.0f} %"
                                       for c in controllers)
                    print(f"| {kmh:g} | {mass:g} | {row['envelope_deg']:.2f} | {row['target_deg']:.1f} | {cells} |", flush=True)
    elif a.what == "ablations":
        for row in ablation_rows(_axis(a.speeds or "3,5,8"), masses, controllers):
            print(json.dumps(row) if a.json else
                  f"| {row['variant']} | {row['speed_kmh']:g} | {row['mass_scale']:g} | {row['controller']} | "
                  f"{row['reach_deg']:.1f} ({row['envelope_pct']:.0f} %) | {row['rest_duty_rms']:.2f} / "
                  f"{100 * row['rest_saturated']:.0f} % |", flush=True)
    else:
        for row in firmware_rows(_axis(a.fractions), _axis(a.speeds or "3:12:1", int), masses, controllers):
            print(json.dumps(row) if a.json else
                  f"| {row['speed_kmh']} | {row['mass_scale']:g} | {row['fraction']:g} | {row['phi0_deg']:.2f} | "
                  f"{row['controller']} | {'yes' if row['recovers'] else 'NO'} | {row['end_deg']:.2f} | "
                  f"{row['max_steer_deg']:.1f} | {row['rms_error_deg']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
