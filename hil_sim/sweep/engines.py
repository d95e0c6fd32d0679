"""Where a sweep's tasks run: this process, a local process pool, or Dask (a local cluster or an existing
scheduler). Every executor yields each row as its run finishes, so the caller writes it at once: a worker
that dies loses no finished result (Dask runs its unfinished tasks again elsewhere).

The firmware travels once per worker, not once per task: the pool hands it to each worker process at start
(initializer), Dask scatters it to every worker and each task names it (its hash); a task carries the
scenario, the point, the controller and the engine, nothing machine-specific. Worker processes keep their
virtual UNOs between tasks (hil_sim.sweep.task).
"""
from __future__ import annotations

import os
from typing import Iterable, Iterator, Optional

from .task import FirmwareBlob, Task, close_worker_unos, run_task

EXECUTORS = ("pool", "dask", "serial")
# The default executor without --scheduler: measured on this machine (docs/sweep.md, `bikectl bench sweep
# --engine pool|dask`).
DEFAULT_EXECUTOR = "pool"

_blobs: dict = {}        # worker process: sha256 -> FirmwareBlob (pool initializer)


def _pool_init(blobs):
    # The worker's virtual UNOs live as long as it does: when it ends, their command pipes close and each
    # vuno ends at the end of its input (docs/vuno.md), so nothing is left behind.
    _blobs.update({b.sha256: b for b in blobs})


def _pool_run(task: Task) -> dict:
    return run_task(task, _blobs.get(task.firmware_sha256))


def _dask_run(task: Task, blob: Optional[FirmwareBlob]) -> dict:
    return run_task(task, blob)


def run_serial(tasks: Iterable[Task], blobs: dict) -> Iterator[dict]:
    try:
        for t in tasks:
            yield run_task(t, blobs.get(t.firmware_sha256))
    finally:
        close_worker_unos()


def run_pool(tasks: list, blobs: dict, workers: int) -> Iterator[dict]:
    from concurrent.futures import ProcessPoolExecutor, as_completed
    with ProcessPoolExecutor(max_workers=workers, initializer=_pool_init, initargs=(list(blobs.values()),)) as pool:
        futures = [pool.submit(_pool_run, t) for t in tasks]
        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            for f in futures:
                f.cancel()


def run_dask(tasks: list, blobs: dict, workers: int, scheduler: Optional[str] = None) -> Iterator[dict]:
    """On the Dask cluster at `scheduler` (tcp://HOST:8786), or on a local one of `workers` processes with
    one thread each."""
    import logging

    from distributed import Client, LocalCluster, as_completed
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout=30)
    try:
        shipped = {sha: client.scatter(b, broadcast=True, hash=False) for sha, b in blobs.items()}
        futures = [client.submit(_dask_run, t, shipped.get(t.firmware_sha256), pure=False) for t in tasks]
        try:
            for f in as_completed(futures):
                yield f.result()
        finally:
            client.cancel(futures)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def execute(tasks: list, blobs: dict, executor: str = DEFAULT_EXECUTOR, workers: int = 0,
            scheduler: Optional[str] = None) -> Iterator[dict]:
    """Rows of `tasks` as they finish. workers 0: all cores. A scheduler address means Dask."""
    if scheduler is not None:
        executor = "dask"
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    workers = workers or os.cpu_count() or 1
    if not tasks:
        return iter(())
    if executor == "serial" or (executor == "pool" and workers == 1):
        return run_serial(tasks, blobs)
    if executor == "pool":
        return run_pool(tasks, blobs, workers)
    return run_dask(tasks, blobs, workers, scheduler)
