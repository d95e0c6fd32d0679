"""Batches of scenarios over a grid or at random, on all cores, and the success map.

A point is a dict of scenario fields to override (`speed_kmh`, `mass_scale`, `phi0_deg`, `sensor_noise_scale`,
`seed`); each point runs once per controller. A run "succeeds" when the bike stays up (|roll| below the fall
limit) and settles into the band before the end.
"""
from __future__ import annotations

import itertools
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import numpy as np

from .scenario import Scenario

SWEEP_FIELDS = ("speed_kmh", "mass_scale", "phi0_deg", "sensor_noise_scale")
DEFAULT_RANGES = {"speed_kmh": (3.0, 20.0), "mass_scale": (0.8, 1.5), "phi0_deg": (-25.0, -2.0)}


def parse_axis(text: str):
    """'name=lo:hi:n' (n points, inclusive) or 'name=a,b,c' -> (name, values)."""
    if "=" not in text:
        raise ValueError(f"grid axis {text!r}: expected name=lo:hi:n or name=a,b,c")
    name, spec = text.split("=", 1)
    name = name.strip()
    if name not in SWEEP_FIELDS:
        raise ValueError(f"grid axis {name!r}: must be one of {', '.join(SWEEP_FIELDS)}")
    try:
        if ":" in spec:
            lo, hi, n = spec.split(":")
            n = int(n)
            if n < 1:
                raise ValueError
            values = list(np.linspace(float(lo), float(hi), n))
        else:
            values = [float(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"grid axis {text!r}: expected name=lo:hi:n (n >= 1) or name=a,b,c") from None
    if not values:
        raise ValueError(f"grid axis {text!r}: no values")
    return name, values


def grid_points(axes: list) -> list:
    names = [n for n, _ in axes]
    return [dict(zip(names, combo)) for combo in itertools.product(*[v for _, v in axes])]


def random_points(n: int, seed: int = 0, ranges: dict = None) -> list:
    rng = np.random.default_rng(seed)
    ranges = ranges or DEFAULT_RANGES
    return [{**{k: float(rng.uniform(lo, hi)) for k, (lo, hi) in ranges.items()}, "seed": int(i)}
            for i in range(n)]


def run_point(job) -> dict:
    """One run (top level so worker processes can pickle it)."""
    from .loop import run_scenario
    base, point, controller = job
    sc = replace(base, name=f"{base.name}-sweep", controller=controller, paper={},
                 **{k: (int(v) if k == "seed" else float(v)) for k, v in point.items()})
    try:
        res = run_scenario(sc)
        m = res.metrics
        ok = m.balanced and m.settling_time_s is not None
        return {"controller": controller, **point, "success": ok, "balanced": m.balanced,
                "settling_time_s": m.settling_time_s, "overshoot_deg": m.overshoot_deg,
                "rms_error_deg": m.rms_error_deg, "max_abs_roll_deg": m.max_abs_roll_deg}
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        return {"controller": controller, **point, "success": False, "balanced": False, "error": str(exc),
                "settling_time_s": None, "overshoot_deg": None, "rms_error_deg": None, "max_abs_roll_deg": None}


def run_sweep(base: Scenario, points: list, controllers, jobs: int = 0, progress: bool = True) -> list:
    """Run every point with every controller on `jobs` processes (0: all cores). Results keep the input order."""
    work = [(base, p, c) for c in controllers for p in points]
    jobs = jobs or os.cpu_count() or 1
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(work), unit="run", desc="sweep")
    results = []
    if jobs == 1:
        for job in work:
            results.append(run_point(job))
            bar and bar.update()
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for r in pool.map(run_point, work, chunksize=max(1, len(work) // (jobs * 8))):
                results.append(r)
                bar and bar.update()
    if bar:
        bar.close()
    return results


def summary(results: list) -> dict:
    out = {}
    for c in dict.fromkeys(r["controller"] for r in results):
        rs = [r for r in results if r["controller"] == c]
        ok = [r for r in rs if r["success"]]
        st = [r["settling_time_s"] for r in ok]
        out[c] = {"runs": len(rs), "succeeded": len(ok), "success_rate": len(ok) / len(rs) if rs else 0.0,
                  "median_settling_time_s": float(np.median(st)) if st else None}
    return out


def success_map(results: list, path, axes=None) -> None:
    """One panel per controller: x/y = the first two swept fields, colour = settling time, x = failed."""
    from .figures import pyplot
    plt = pyplot()
    controllers = list(dict.fromkeys(r["controller"] for r in results))
    keys = [k for k in SWEEP_FIELDS if any(k in r for r in results)]
    if axes:
        keys = [n for n, _ in axes] + [k for k in keys if k not in [n for n, _ in axes]]
    xk = keys[0] if keys else None
    yk = keys[1] if len(keys) > 1 else None
    fig, axs = plt.subplots(1, len(controllers), figsize=(4.2 * len(controllers), 3.8), squeeze=False,
                            constrained_layout=True)
    vmax = max([r["settling_time_s"] for r in results if r["success"]] or [1.0])
    sc_handle = None
    for ax, c in zip(axs[0], controllers):
        rs = [r for r in results if r["controller"] == c]
        xs = np.array([r.get(xk, 0.0) for r in rs])
        ys = np.array([r.get(yk, 0.0) for r in rs]) if yk else np.zeros(len(rs))
        ok = np.array([r["success"] for r in rs])
        st = np.array([r["settling_time_s"] if r["success"] else np.nan for r in rs], dtype=float)
        if ok.any():
            sc_handle = ax.scatter(xs[ok], ys[ok], c=st[ok], cmap="viridis_r", vmin=0, vmax=vmax, s=40)
        if (~ok).any():
            ax.scatter(xs[~ok], ys[~ok], marker="x", color="tab:red", s=40, label="failed")
            ax.legend(loc="best", fontsize=8)
        ax.set_title(f"{c}: {int(ok.sum())}/{len(rs)} balanced and settled")
        ax.set_xlabel(xk or "")
        ax.set_ylabel(yk or "")
        ax.grid(True, alpha=0.3)
    if sc_handle is not None:
        fig.colorbar(sc_handle, ax=axs[0].tolist(), label="settling time (s)")
    fig.savefig(path, dpi=110)
