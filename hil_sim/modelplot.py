"""Eigenvalues against speed for `bikectl model`: speed parsing, the report, a table, the classic plot."""
from __future__ import annotations

import math

import numpy as np

from .bikes import DEFAULT_SPEEDS, BikeParams  # noqa: F401  (DEFAULT_SPEEDS re-exported)
from .plant import capsize_speed, eigenvalues, weave_speed

MAX_SPEEDS = 100_000


def parse_speeds(text: str) -> list[float]:
    """"0,2.5,5" (a list) or "0:10:0.1" (start:stop:step, stop included when on the grid), in m/s."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("speeds are empty: give a list like 0,2.5,5 or a range like 0:10:0.1 (m/s)")
    text = text.strip()
    if ":" in text:
        parts = text.split(":")
        if len(parts) != 3:
            raise ValueError(f"speed range {text!r} must be start:stop:step, e.g. 0:10:0.1")
        try:
            start, stop, step = (float(p) for p in parts)
        except ValueError:
            raise ValueError(f"speed range {text!r} has a part that is not a number") from None
        if not all(math.isfinite(x) for x in (start, stop, step)):
            raise ValueError(f"speed range {text!r} must be finite")
        if step <= 0:
            raise ValueError(f"speed range {text!r}: step must be > 0")
        if stop < start:
            raise ValueError(f"speed range {text!r}: stop is below start")
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        if n > MAX_SPEEDS:
            raise ValueError(f"speed range {text!r} has {n} points; at most {MAX_SPEEDS}")
        speeds = [start + i * step for i in range(n)]
    else:
        speeds = []
        for item in text.split(","):
            try:
                speeds.append(float(item))
            except ValueError:
                raise ValueError(f"speed {item.strip()!r} in {text!r} is not a number") from None
        if len(speeds) > MAX_SPEEDS:
            raise ValueError(f"{len(speeds)} speeds given; at most {MAX_SPEEDS}")
    for v in speeds:
        if not math.isfinite(v) or v < 0:
            raise ValueError(f"speed {v!r} m/s is not allowed: speeds must be finite and >= 0")
    return [round(v, 12) for v in speeds]


def model_report(bike: BikeParams, speeds) -> dict:
    """The JSON-ready report: weave and capsize speeds (None when absent), eigenvalues per speed."""
    return {
        "bike": bike.name,
        "weave_speed_mps": weave_speed(bike),
        "capsize_speed_mps": capsize_speed(bike),
        "eigenvalues": [
            {"speed_mps": float(v), "eigenvalues": [[float(e.real), float(e.imag)] for e in eigenvalues(bike, v)]}
            for v in speeds
        ],
    }


def format_table(report: dict) -> str:
    def crit(x):
        return "none below 30 m/s" if x is None else f"{x:.6f} m/s ({x * 3.6:.3f} km/h)"
    lines = [f"bike: {report['bike']}",
             f"weave speed:   {crit(report['weave_speed_mps'])}",
             f"capsize speed: {crit(report['capsize_speed_mps'])}",
             "",
             f"{'v [m/s]':>8}  {'eigenvalues [1/s]':<70} stable"]
    for row in report["eigenvalues"]:
        evs = "  ".join(f"{re:+9.4f}{im:+8.4f}i" if im else f"{re:+9.4f}        " for re, im in row["eigenvalues"])
        stable = "yes" if max(re for re, _ in row["eigenvalues"]) < 0 else "no"
        lines.append(f"{row['speed_mps']:8.3f}  {evs:<70} {stable}")
    return "\n".join(lines)


def plot_eigenvalues(bike: BikeParams, speeds, path: str, report: dict | None = None) -> None:
    """The classic figure: real parts (solid) and imaginary parts (dashed) of the eigenvalues against speed,
    with the self-stable band shaded. Writes through the Agg canvas, so it needs no display."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    speeds = np.asarray(list(speeds), dtype=float)
    if speeds.size < 2:
        # one speed makes no curve: plot over a range around it instead
        hi = max(10.0, float(speeds.max()) if speeds.size else 10.0)
        speeds = np.linspace(0.0, hi, 201)
    ev = np.array([eigenvalues(bike, v) for v in speeds])
    ms = 2.5 if speeds.size > 60 else 5.0
    report = report or model_report(bike, [])
    fig = Figure(figsize=(7.5, 4.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for k in range(ev.shape[1]):
        ax.plot(speeds, ev[:, k].real, "k.", ms=ms, label="real part" if k == 0 else None)
    im = np.abs(ev.imag)
    im[im < 1e-9] = np.nan
    ax.plot(speeds, im[:, 0], ".", color="tab:blue", ms=ms, label="|imaginary part|")
    for k in range(1, ev.shape[1]):
        ax.plot(speeds, im[:, k], ".", color="tab:blue", ms=ms)
    vw, vc = report.get("weave_speed_mps"), report.get("capsize_speed_mps")
    if vw is not None:
        ax.axvline(vw, color="tab:green", lw=0.8)
        ax.annotate(f"weave {vw:.3f}", (vw, 0), textcoords="offset points", xytext=(3, 5), fontsize=8)
    if vc is not None:
        ax.axvline(vc, color="tab:red", lw=0.8)
        ax.annotate(f"capsize {vc:.3f}", (vc, 0), textcoords="offset points", xytext=(3, -12), fontsize=8)
    if vw is not None and vc is not None and vc > vw:
        ax.axvspan(vw, vc, color="0.9", zorder=0, label="self-stable")
    ax.axhline(0.0, color="0.4", lw=0.6)
    lo = max(float(np.min(ev.real)), -15.0)   # castering runs far negative: keep the crossings readable
    finite_im = im[np.isfinite(im)]
    ax.set_ylim(lo - 1, max(10.0, float(finite_im.max()) if finite_im.size else 10.0) + 1)
    ax.set_xlim(float(speeds.min()), float(speeds.max()))
    ax.set_xlabel("speed v [m/s]")
    ax.set_ylabel("eigenvalue [1/s]")
    ax.set_title(f"eigenvalues against speed: {bike.name}")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
