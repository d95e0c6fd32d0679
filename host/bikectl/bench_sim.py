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
