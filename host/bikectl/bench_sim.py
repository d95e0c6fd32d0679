"""Simulator speed benchmarks (figures, not timed tests): simulated seconds per wall second."""
from __future__ import annotations

import os
import time


def bench_sim(n_batch: int = 1000, jobs: int = 0) -> dict:
    from hil_sim.loop import run_scenario
    from hil_sim.scenario import BUILTIN
    from hil_sim.sweep import random_points, run_sweep

    out = {}
    for name in ("case1", "bench1"):
        sc = BUILTIN[name]
        run_scenario(sc, "critic")  # warm-up: imports and the first discretization are not the simulator's speed
        t0 = time.perf_counter()
        run_scenario(sc, "critic")
        wall = time.perf_counter() - t0
        out[name] = {"simulated_s": sc.duration_s, "wall_s": wall, "sim_s_per_wall_s": sc.duration_s / wall}
    points = random_points(n_batch, seed=1)
    base = BUILTIN["case1"]
    jobs = jobs or os.cpu_count() or 1
    t0 = time.perf_counter()
    run_sweep(base, points, ["critic"], jobs=jobs, progress=False)
    wall = time.perf_counter() - t0
    sim = n_batch * base.duration_s
    out[f"batch_{n_batch}_random"] = {"runs": n_batch, "jobs": jobs, "simulated_s": sim, "wall_s": wall,
                                      "sim_s_per_wall_s": sim / wall}
    return out


def format_table(res: dict) -> str:
    lines = [f"{'run':24s} {'simulated s':>12s} {'wall s':>8s} {'sim s / wall s':>15s}"]
    for name, r in res.items():
        lines.append(f"{name:24s} {r['simulated_s']:12.1f} {r['wall_s']:8.2f} {r['sim_s_per_wall_s']:15.1f}")
    return "\n".join(lines)
