"""The firmware-in-the-loop rows of the README's results table: each case on the uno_hil firmware on the
virtual UNO, beside its double-precision twin (hil_sim.hil.TwinHil, started from the table the firmware boots)
and the reference loop in motor mode (`bikectl sim` with actuator = "motor"). Prints a Markdown table.

    .venv/bin/python scripts/hil_results.py [--firmware ELF]   # every row (a few minutes)
    .venv/bin/bikectl hil CASE --controller C --json           # one row
"""
import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "host"), str(ROOT)]

import numpy as np  # noqa: E402

from hil_sim.hil import (TwinHil, VunoHil, firmware_elf, open_loop_compare, reference_run, run_hil,  # noqa: E402
                         trajectory_distance)
from hil_sim.scenario import BUILTIN  # noqa: E402


def summary(res):
    m = res.metrics
    if not m.balanced:
        return f"fell at {res.trajectory['t_s'][-1]:.2f} s"
    s = "not settled" if m.settling_time_s is None else f"{m.settling_time_s:.2f} s"
    return f"{m.overshoot_deg:.2f} deg / {s} / {m.rms_error_deg:.2f} deg"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--firmware", help="uno_hil ELF (default: build it from this checkout)")
    args = ap.parse_args()
    elf = args.firmware or firmware_elf("uno_hil")
    print("| case | controller | firmware in the loop | double twin | reference loop, motor mode | "
          "open loop: ticks within 2 counts | closed loop: gap in 0.1 s (deg) | late replies | command |")
    print("|---|---|---|---|---|---|---|---|---|")
    for case in ("case1", "case2", "case3", "bench1", "bench2"):
        for c in ("critic", "fis"):
            fw = VunoHil(elf)
            try:
                r = run_hil(BUILTIN[case], fw, c)
            finally:
                fw.close()
            tw = run_hil(BUILTIN[case], TwinHil(consequents=r.config.consequents), c)
            fw = VunoHil(elf)
            try:
                ol = open_loop_compare(BUILTIN[case], fw, c, TwinHil(consequents=r.config.consequents))
            finally:
                fw.close()
            d = np.abs(ol["twin"] - ol["firmware"]) * 799
            within = np.mean(d[~np.isnan(d)] <= 2) * 100
            gap = trajectory_distance(r.trajectory, tw.trajectory, until_s=0.1)["max_deg"]
            ref = reference_run(BUILTIN[case], c)
            st = r.stats
            print(f"| {case} | {c} | {summary(r)} | {summary(tw)} | {summary(ref)} | {within:.1f} % | {gap:.3f} | "
                  f"{st['late_ticks']} of {st['ticks']} | `bikectl hil {case} --controller {c} --json` |")
    print("\nmetrics: overshoot / settling time / RMS error")


if __name__ == "__main__":
    main()
