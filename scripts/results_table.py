#!/usr/bin/env python3
"""Run every built-in scenario with every controller it supports and print the results as a Markdown table.

Ideal-actuator cases (the paper's simulations) run with critic, fis and lqr; bench cases (DC motor,
MPU6050 + Kalman, the firmware twin) with critic and fis only, because the loop has no motor-mode LQR.
Our figures come from hil_sim.metrics.compute_metrics (the one definition); the paper's from Scenario.paper.

    .venv/bin/python scripts/results_table.py [--cases case1,case3]
"""
from __future__ import annotations

import argparse
import sys

from hil_sim.loop import run_scenario
from hil_sim.scenario import BUILTIN


def _fmt(x, digits=2, unit=""):
    if x is None:
        return "not settled"
    return f"{x:.{digits}f}{unit}"


def controllers_for(sc) -> tuple:
    return ("critic", "fis", "lqr") if sc.actuator == "ideal" else ("critic", "fis")


def rows(case_names):
    for name in case_names:
        sc = BUILTIN[name]
        for ctrl in controllers_for(sc):
            m = run_scenario(sc, ctrl).metrics
            paper = sc.paper.get(ctrl, {})
            yield {
                "case": name, "controller": ctrl, "balanced": m.balanced,
                "overshoot_deg": m.overshoot_deg, "settling_time_s": m.settling_time_s,
                "band_deg": m.settling_band_deg, "rms_error_deg": m.rms_error_deg,
                "tracking_rms_deg": m.tracking_rms_deg,
                "peak_torque_Nm": m.peak_torque_Nm,
                "paper_overshoot_deg": paper.get("overshoot_deg"),
                "paper_settling_time_s": paper.get("settling_time_s"),
            }


def markdown(result_rows) -> str:
    head = ("| case | controller | balanced | overshoot (deg) | settling (s) [band] | RMS error (deg) "
            "| tracking RMS, last period (deg) | peak torque (N m) | paper overshoot (deg) | paper settling (s) |")
    lines = [head, "|" + "---|" * 10]
    for r in result_rows:
        if not r["balanced"]:
            ours = "fell | - | - | - | - | -"
        else:
            track = "-" if r["tracking_rms_deg"] is None else f"{r['tracking_rms_deg']:.3f}"
            ours = (f"yes | {_fmt(r['overshoot_deg'])} | {_fmt(r['settling_time_s'])} [{r['band_deg']:.2f}] | "
                    f"{_fmt(r['rms_error_deg'], 3)} | {track} | {_fmt(r['peak_torque_Nm'], 1)}")
        pov = "-" if r["paper_overshoot_deg"] is None else f"{r['paper_overshoot_deg']:.1f}"
        pst = "-" if r["paper_settling_time_s"] is None else f"{r['paper_settling_time_s']:.1f}"
        lines.append(f"| {r['case']} | {r['controller']} | {ours} | {pov} | {pst} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(BUILTIN), help="comma-separated built-in scenario names")
    args = ap.parse_args(argv)
    names = [n for n in args.cases.split(",") if n]
    unknown = [n for n in names if n not in BUILTIN]
    if unknown:
        print(f"error: unknown scenario(s) {', '.join(unknown)}; built-in: {', '.join(BUILTIN)}", file=sys.stderr)
        return 2
    print(markdown(rows(names)))
    print("\nPeak torque is the largest mean PID torque over one 10 ms tick; in ideal mode it includes the "
          "derivative-on-error kick (Kd times the reference jump, an impulse of the ideal actuator). "
          "Tracking RMS (sine cases): hil_sim.metrics tracking_rms_deg over the last period (6 s) of the run.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
