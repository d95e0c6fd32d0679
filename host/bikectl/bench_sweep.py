"""Sweep throughput benchmark (`bikectl bench sweep`): runs per hour and simulated seconds per wall second of
one batch of random points, on 1 worker and on N, per executor (process pool, local Dask cluster). Figures,
not timed tests (docs/sweep.md, "Scaling").

Simulated seconds are the scenarios' own (duration_s after release, per run; a firmware-in-the-loop run also
lives through boot and its 1 s held start, which are not counted). Wall time is from the first task submitted
to the last row received, with the executor's start (pool processes, Dask cluster) inside it: what a user of
`bikectl sweep` waits.
"""
from __future__ import annotations

import os
import time
from dataclasses import replace


def bench_sweep(hil: bool = False, workers: int = 0, points: int = 0, engines=("pool",), duration_s: float = 4.0,
                seed: int = 1) -> dict:
    from hil_sim import sweep
    from hil_sim.scenario import get_scenario
    workers = workers or os.cpu_count() or 1
    points = points or 4 * workers
    base = replace(get_scenario("case1"), duration_s=duration_s)
    pts = sweep.random_points(points, seed=seed)
    mode = "frames" if hil else None
    sweep.firmware_blobs(sweep.engines_for(mode, False))      # build the firmware outside the timed part
    out = {"hil": hil, "points": points, "duration_s": duration_s, "controller": "critic",
           "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None, "rows": []}
    reference = None
    for engine in engines:
        for n in sorted({1, workers}):
            t0 = time.perf_counter()
            rows = sweep.run_sweep(base, pts, ["critic"], jobs=n, progress=False, hil=mode, executor=engine)
            wall = time.perf_counter() - t0
            sim = sum(r["duration_s"] for r in rows)
            if reference is None:
                reference = rows
            out["rows"].append({"engine": engine, "workers": n, "runs": len(rows), "wall_s": wall,
                                "runs_per_hour": len(rows) / wall * 3600, "sim_s_per_wall_s": sim / wall,
                                "same_results": rows == reference})
    one = {r["engine"]: r for r in out["rows"] if r["workers"] == 1}
    for r in out["rows"]:
        r["speedup"] = one[r["engine"]]["wall_s"] / r["wall_s"]
    return out


def format_table(res: dict) -> str:
    lines = [f"sweep of {res['points']} random points, case 1 ({res['duration_s']:g} s), critic, "
             f"{'firmware in the loop (uno_hil, lockstep)' if res['hil'] else 'reference loop'}; load average "
             f"{', '.join(f'{x:.1f}' for x in res['load_average'] or [])}",
             f"{'engine':8s} {'workers':>7s} {'runs':>5s} {'wall s':>8s} {'runs/hour':>10s} {'sim s/wall s':>13s} "
             f"{'speed-up':>9s} {'same rows':>9s}"]
    for r in res["rows"]:
        lines.append(f"{r['engine']:8s} {r['workers']:7d} {r['runs']:5d} {r['wall_s']:8.1f} {r['runs_per_hour']:10.0f} "
                     f"{r['sim_s_per_wall_s']:13.2f} {r['speedup']:9.2f} {'yes' if r['same_results'] else 'NO':>9s}")
    return "\n".join(lines)
