"""Figures about a firmware-in-the-loop run: the replies' latency and late ticks (the links' stats), the
distance between two trajectories, and the open-loop comparison of the firmware with its double twin."""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..scenario import Scenario
from .interface import MOTOR_TOP, HilError


class TickTiming:
    """Every reply's latency (sensor frame in -> actuator frame out) and how many came after the period:
    a link's `latency_ms_mean`, `latency_ms_max`, `late_ticks` and `ticks`."""

    def __init__(self, units_per_s: float):
        self.units_per_s = units_per_s    # F_CPU for latencies in AVR cycles, 1.0 for wall seconds
        self.latencies = []
        self.late_ticks = 0

    def reply(self, latency) -> None:
        self.latencies.append(latency)

    def late(self) -> None:
        self.late_ticks += 1

    def stats(self) -> dict:
        lat = np.array(self.latencies, dtype=float) / self.units_per_s * 1e3 if self.latencies else np.zeros(1)
        return {"latency_ms_mean": float(lat.mean()), "latency_ms_max": float(lat.max()),
                "late_ticks": self.late_ticks, "ticks": len(self.latencies)}


def trajectory_distance(a, b, until_s: Optional[float] = None) -> dict:
    """Largest and RMS |phi_a - phi_b| (deg) over the common time span of two trajectories sampled at the
    same ticks (both at the loop period), or its first `until_s` seconds, and the span compared."""
    n = min(len(a["t_s"]), len(b["t_s"]))
    if until_s is not None:
        n = min(n, int(np.searchsorted(a["t_s"], until_s, side="right")))
    d = np.abs(a["phi_deg"][:n] - b["phi_deg"][:n])
    return {"max_deg": float(d.max()), "rms_deg": float(np.sqrt(np.mean(d * d))), "span_s": float(a["t_s"][n - 1])}


class _Recorder:
    """Wraps a firmware link and records every tick's inputs and signed duty (open_loop_compare)."""

    def __init__(self, fw, inputs=None):
        self.fw, self.inputs, self.duties = fw, inputs, []
        self.recorded = []

    def __getattr__(self, name):
        return getattr(self.fw, name)

    def __setattr__(self, name, value):
        if name in ("fw", "inputs", "duties", "recorded"):
            object.__setattr__(self, name, value)
        else:
            setattr(self.fw, name, value)

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False):
        if self.inputs is not None and len(self.recorded) < len(self.inputs):
            # beyond the recording (the replayed run's own plant went on longer) its own inputs go in
            counts, encoder, fault_bits, corrupt = self.inputs[len(self.recorded)]
        self.recorded.append((tuple(counts), encoder, fault_bits, corrupt))
        rep = self.fw.tick(k, counts, encoder, fault_bits, corrupt)
        if isinstance(rep, list):
            raise HilError("open-loop comparison runs in lockstep")
        self.duties.append(None if rep is None else (rep.duty if rep.direction else -rep.duty))
        return rep


def open_loop_compare(sc: Scenario, fw, controller: str, twin=None) -> dict:
    """The firmware against the double-precision twin with the closed loop's amplification taken out: the
    twin runs the scenario in the loop, and the firmware is fed the very sensor words the twin got, tick for
    tick (the same boot, parameters, hold, commands). Returns both signed duty sequences (fractions of full
    duty) and their largest difference in Timer1 counts."""
    # imported here: the runner drives the links, which keep their figures in TickTiming above
    from .runner import run_hil
    from .twin import TwinHil
    rec = _Recorder(twin or TwinHil())
    twin_run = run_hil(sc, rec, controller)
    rep = _Recorder(fw, inputs=rec.recorded)
    run_hil(sc, rep, controller, cfg=None)
    n = min(len(rec.duties), len(rep.duties))
    a = np.array([np.nan if d is None else d for d in rec.duties[:n]])
    b = np.array([np.nan if d is None else d for d in rep.duties[:n]])
    ok = ~(np.isnan(a) | np.isnan(b))
    diff = np.abs(a[ok] - b[ok]) * MOTOR_TOP
    return {"twin": a, "firmware": b, "ticks": int(ok.sum()), "max_counts": float(diff.max()) if len(diff) else 0.0,
            "p99_counts": float(np.percentile(diff, 99)) if len(diff) else 0.0,
            "mean_counts": float(diff.mean()) if len(diff) else 0.0, "twin_run": twin_run}
