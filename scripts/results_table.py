#!/usr/bin/env python3
"""Run every built-in scenario with every controller it supports and print the results as a Markdown table.

Ideal-actuator cases (the paper's simulations) run with critic, fis and lqr; bench cases (DC motor,
MPU6050 + Kalman, the firmware twin) with critic and fis only, because the loop has no motor-mode LQR.
Our figures come from hil_sim.metrics.compute_metrics (the one definition); the paper's from Scenario.paper.

    .venv/bin/python scripts/results_table.py [--cases case1,case3]
    .venv/bin/python scripts/results_table.py --pin    # re-measure and rewrite tests/hil_sim/results_pinned.json

--pin writes every figure at full precision (and the critic-versus-FIS margin of each) to the file that
tests/hil_sim/test_results.py holds the runs to, within 1e-6: after a deliberate change of a controller, the
plant or the metrics, re-pin and commit the file with the change (its diff shows what moved and by how much).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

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


PINNED = Path(__file__).resolve().parents[1] / "tests" / "hil_sim" / "results_pinned.json"
PINNED_FIGURES = ("overshoot_deg", "settling_time_s", "rms_error_deg", "tracking_rms_deg", "peak_torque_Nm")


def pin(result_rows) -> dict:
    """Every figure of every (case, controller) at full precision, and per case the critic's margin over
    the FIS on each figure (critic - fis: negative = the critic lower)."""
    runs = {f"{r['case']}/{r['controller']}": {"balanced": r["balanced"], **{k: r[k] for k in PINNED_FIGURES}}
            for r in result_rows}
    margins = {}
    for key, c in runs.items():
        case, ctrl = key.split("/")
        f = runs.get(f"{case}/fis")
        if ctrl == "critic" and f is not None and c["balanced"] and f["balanced"]:
            margins[case] = {k: (None if c[k] is None or f[k] is None else c[k] - f[k]) for k in PINNED_FIGURES}
    return {"note": "written by scripts/results_table.py --pin; held to 1e-6 by tests/hil_sim/test_results.py",
            "runs": runs, "critic_minus_fis": margins}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default=",".join(BUILTIN), help="comma-separated built-in scenario names")
    ap.add_argument("--pin", action="store_true", help=f"rewrite {PINNED.relative_to(PINNED.parents[2])} "
                                                       "from a fresh measurement of every case")
    args = ap.parse_args(argv)
    if args.pin:
        PINNED.write_text(json.dumps(pin(rows(list(BUILTIN))), indent=1, sort_keys=True) + "\n")
        print(f"wrote {PINNED}")
        return 0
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
