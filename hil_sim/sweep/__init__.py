"""Batches of scenarios over a grid or at random, on all cores or on a Dask cluster, with the firmware in the
loop or the reference loop, results kept one row per run (docs/sweep.md).

A point is a dict of axis values (hil_sim.sweep.points); each point runs once per controller and engine
(hil_sim.sweep.task: `reference`, `reference_motor`, `hil`, `hil_peripherals`). A run succeeds when it is
balanced (hil_sim.metrics: the bike ends upright) and settles into the band before the end; a controller that
an engine cannot run is `not_applicable`, not failed.

- `points`: axes, grids, random points, the scenario of a point;
- `task`: one run as a worker gets it (the firmware shipped as bytes with its sha256), its row;
- `engines`: where the runs go (this process, a process pool, Dask), rows yielded as they finish;
- `results`: the rows on disk (CSV or Parquet by suffix), resume;
- `report`: summary, success maps, where firmware and reference differ.
"""
from __future__ import annotations

import time
from typing import Optional

from ..scenario import Scenario
from .engines import DEFAULT_EXECUTOR, EXECUTORS, execute
from .points import (DEFAULT_RANGES, FAULTS, NUMERIC_AXES, SWEEP_FIELDS, grid_points, parse_axis, point_scenario,
                     random_points)
from .report import disagreements, success_map, summary
from .results import COLUMNS, ResultsError, ResultsWriter, read_rows
from .task import ENGINES, FIRMWARE_ENV, HIL_ENGINES, FirmwareBlob, Task, not_applicable, run_task

__all__ = ["DEFAULT_EXECUTOR", "EXECUTORS", "DEFAULT_RANGES", "FAULTS", "NUMERIC_AXES", "SWEEP_FIELDS", "COLUMNS",
           "ENGINES", "HIL_ENGINES", "FirmwareBlob", "Task", "ResultsError", "ResultsWriter", "grid_points",
           "parse_axis", "point_scenario", "random_points", "disagreements", "success_map", "summary", "read_rows",
           "not_applicable", "run_task", "engines_for", "firmware_blobs", "make_tasks", "run_sweep"]


def engines_for(hil: Optional[str], compare_reference: bool) -> list:
    """hil None: the reference loop; "frames" / "peripherals": the firmware in the loop, with the reference
    loop in motor mode beside it when compare_reference."""
    if hil is None:
        if compare_reference:
            raise ValueError("--compare-reference puts the reference beside the firmware: it needs --hil")
        return ["reference"]
    if hil not in ("frames", "peripherals"):
        raise ValueError(f"hil must be frames or peripherals, got {hil!r}")
    return ["hil" if hil == "frames" else "hil_peripherals"] + (["reference_motor"] if compare_reference else [])


def firmware_blobs(engines: list, firmware: Optional[dict] = None) -> dict:
    """The firmware each HIL engine needs, built once here (or the ELF given per engine), as FirmwareBlobs."""
    from ..hil import firmware_elf
    out = {}
    for e in engines:
        if e in HIL_ENGINES:
            path = (firmware or {}).get(e) or firmware_elf(FIRMWARE_ENV[e])
            out[e] = FirmwareBlob.from_file(FIRMWARE_ENV[e], path)
    return out


def make_tasks(base: Scenario, points: list, controllers, engines: list, blobs: dict) -> list:
    return [Task(base, p, c, e, blobs[e].sha256 if e in blobs else None)
            for e in engines for c in controllers for p in points]


def run_sweep(base: Scenario, points: list, controllers, jobs: int = 0, progress: bool = True,
              hil: Optional[str] = None, compare_reference: bool = False, executor: Optional[str] = None,
              scheduler: Optional[str] = None, out=None, resume: bool = False, firmware: Optional[dict] = None,
              on_row=None) -> list:
    """Run every point with every controller on every engine and return the rows in task order (engine,
    controller, point). out: write each row to this file as it comes (CSV or Parquet by suffix); resume:
    skip the runs already in it (by run_key) and return theirs with the new ones. executor: pool (default),
    dask or serial; scheduler: a Dask scheduler address (means dask); jobs: workers (0: all cores)."""
    engines = engines_for(hil, compare_reference)
    writer = ResultsWriter(out, resume=resume) if out is not None else None     # a bad --out fails first
    try:
        blobs = firmware_blobs(engines, firmware)
    except BaseException:
        writer is not None and writer.abandon()
        raise
    tasks = make_tasks(base, points, controllers, engines, blobs)
    done = {}
    if writer is not None and writer.done:
        done = {r["run_key"]: r for r in read_rows(out) if r["run_key"] in {t.key for t in tasks}}
    todo = [t for t in tasks if t.key not in done]
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), unit=" runs", desc="sweep", smoothing=0.1)
    rows = dict(done)
    t0 = time.perf_counter()
    try:
        for row in execute(todo, {b.sha256: b for b in blobs.values()}, executor or DEFAULT_EXECUTOR, jobs,
                           scheduler):
            rows[row["run_key"]] = row
            if writer is not None:
                writer.write(row)
            if on_row is not None:
                on_row(row)
            if bar is not None:
                bar.update()
    finally:
        if writer is not None:
            writer.close()
        if bar is not None:
            bar.close()
    run_sweep.last_wall_s = time.perf_counter() - t0
    return [rows[t.key] for t in tasks if t.key in rows]


run_sweep.last_wall_s = None
