"""A/B of the HIL lockstep speed (`bikectl bench hil`'s measure_run): configurations run in turn, interleaved,
pinned to one CPU, so that each sees the same machine load; the best figures of each (docs/hil.md, "Speed").

    .venv/bin/python scripts/bench_hil_ab.py --rounds 3 \\
        --config "main:/tmp/vuno-main:/tmp/main-uno_hil.elf:/tmp/main-uno.elf" \\
        --config "branch:build/vuno/vuno:.pio/build/uno_hil/firmware.elf:.pio/build/uno/firmware.elf"

A configuration is NAME:VUNO_BINARY:UNO_HIL_ELF:UNO_ELF (a vuno binary and the two firmware builds, e.g. of
another checkout: `git worktree add`, `scripts/build_native.sh`, `python -m bikectl.build uno_hil`).
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", action="append", required=True, metavar="NAME:VUNO:UNO_HIL_ELF:UNO_ELF")
    ap.add_argument("--rounds", type=int, default=2, help="rounds over all configurations (default 2)")
    ap.add_argument("--scenario", default="case1")
    args = ap.parse_args(argv)
    configs = []
    for c in args.config:
        parts = c.split(":")
        if len(parts) != 4:
            ap.error(f"--config {c!r}: give NAME:VUNO:UNO_HIL_ELF:UNO_ELF")
        for p in parts[1:]:
            if not Path(p).is_file():
                ap.error(f"--config {parts[0]}: no file {p}")
        configs.append(parts)
    from bikectl.bench_hil import measure_run
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    res: dict = {}
    for _ in range(max(1, args.rounds)):
        for name, vuno, hil_elf, uno_elf in configs:
            os.environ["VUNO_BIN"] = vuno      # hil_sim.vuno.binary_path() reads it at each start
            for mode, elf in (("frames", hil_elf), ("peripherals", uno_elf)):
                m = measure_run(mode, args.scenario, elf=elf)
                res.setdefault((name, mode), []).append(m)
                print(f"{name:24s} {mode:12s} sim/wall {m['sim_s_per_wall_s']:5.2f} sim/cpu {m['sim_s_per_cpu_s']:5.2f} "
                      f"python {m['python_us_per_tick']:4.0f} vuno {m['vuno_us_per_tick']:4.0f} us/tick, "
                      f"load {os.getloadavg()[0]:.1f}", flush=True)
    print("best of each:")
    for (name, mode), ms in res.items():
        print(f"{name:24s} {mode:12s} sim/wall {max(m['sim_s_per_wall_s'] for m in ms):5.2f} "
              f"sim/cpu {max(m['sim_s_per_cpu_s'] for m in ms):5.2f} python {min(m['python_us_per_tick'] for m in ms):4.0f} "
              f"vuno {min(m['vuno_us_per_tick'] for m in ms):4.0f} us/tick")
    return 0


if __name__ == "__main__":
    sys.exit(main())
