"""The firmware-in-the-loop rows of the README's results table: each case on the uno_hil firmware on the
virtual UNO, beside the double-precision loop run the same way (hil_sim.hil.TwinHil) and the reference loop
in motor mode (FirmwareTwin, no held start). Prints a Markdown table.

    .venv/bin/python scripts/hil_results.py            # every row (about a minute)
    .venv/bin/bikectl hil CASE --controller C --json   # one row
"""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "host"), str(ROOT)]

from hil_sim.hil import TwinHil, VunoHil, firmware_elf, reference_run, run_hil, trajectory_distance  # noqa: E402
from hil_sim.scenario import BUILTIN  # noqa: E402


def fmt(m):
    if not m.balanced:
        return "fell", "-", "-"
    s = "not settled" if m.settling_time_s is None else f"{m.settling_time_s:.2f}"
    return "yes", f"{m.overshoot_deg:.2f}", s


def main():
    elf = firmware_elf("uno_hil")
    print("| case | controller | firmware (virtual UNO) | fw overshoot (deg) | fw settling (s) | twin (double) | "
          "max roll gap fw-twin (deg) | reference loop, motor mode | late replies | command |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for case in ("case1", "case2", "case3", "bench1", "bench2"):
        for c in ("critic", "fis"):
            fw = VunoHil(elf)
            try:
                r = run_hil(BUILTIN[case], fw, c)
            finally:
                fw.close()
            tw = run_hil(BUILTIN[case], TwinHil(), c)
            ref = reference_run(BUILTIN[case], c)
            b, o, s = fmt(r.metrics)
            d = trajectory_distance(r.trajectory, tw.trajectory)["max_deg"]
            end = lambda res: "balanced" if res.metrics.balanced else f"fell at {res.trajectory['t_s'][-1]:.2f} s"
            st = r.stats
            print(f"| {case} | {c} | {end(r)} | {o} | {s} | {end(tw)} | {d:.4f} | {end(ref)} | "
                  f"{st['late_ticks']} of {st['ticks']} | `bikectl hil {case} --controller {c} --json` |")


if __name__ == "__main__":
    main()
