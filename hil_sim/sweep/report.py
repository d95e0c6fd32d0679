"""What a sweep's rows say: the summary per engine and controller, and the success maps (from a running
sweep or from its results file: `bikectl sweep-report FILE --plot`)."""
from __future__ import annotations

import numpy as np

from .points import SWEEP_FIELDS


def groups(rows: list) -> dict:
    """(engine, controller) -> rows, in first-seen order."""
    out = {}
    for r in rows:
        out.setdefault((r["engine"], r["controller"]), []).append(r)
    return out


def group_name(engine: str, controller: str, engines: set) -> str:
    return controller if len(engines) == 1 else f"{controller} ({engine})"


def summary(rows: list) -> dict:
    """Per controller (per "controller (engine)" when the rows have several engines): runs, how many
    succeeded (balanced and settled), were not applicable, errors, the success rate over the runs that
    applied, the median settling time of the successes."""
    g = groups(rows)
    engines = {e for e, _ in g}
    out = {}
    for (e, c), rs in g.items():
        ok = [r for r in rs if r["outcome"] == "success"]
        na = [r for r in rs if r["outcome"] == "not_applicable"]
        err = [r for r in rs if r["outcome"] == "error"]
        applied = len(rs) - len(na)
        st = [r["settling_time_s"] for r in ok]
        out[group_name(e, c, engines)] = {
            "engine": e, "controller": c, "runs": len(rs), "succeeded": len(ok), "not_applicable": len(na),
            "errors": len(err), "success_rate": len(ok) / applied if applied else None,
            "median_settling_time_s": float(np.median(st)) if st else None}
    return out


def disagreements(rows: list) -> list:
    """Points where the firmware and the reference beside it (`--compare-reference`) differ in success:
    (scenario columns, controller, firmware outcome, reference outcome)."""
    by = {}
    for r in rows:
        if r["outcome"] == "not_applicable":
            continue
        k = (r["controller"],) + tuple(r.get(f) for f in SWEEP_FIELDS)
        by.setdefault(k, {})[r["engine"]] = r
    out = []
    for k, d in by.items():
        fw = d.get("hil") or d.get("hil_peripherals")
        ref = d.get("reference_motor")
        if fw is not None and ref is not None and fw["success"] != ref["success"]:
            out.append({"controller": k[0], **dict(zip(SWEEP_FIELDS, k[1:])), "firmware": fw["outcome"],
                        "reference": ref["outcome"]})
    return out


def swept_keys(rows: list, axes=None) -> list:
    """The scenario columns that vary over the rows (the axes given first)."""
    varying = [k for k in SWEEP_FIELDS if len({r.get(k) for r in rows}) > 1]
    if axes:
        first = [n for n, _ in axes]
        varying = first + [k for k in varying if k not in first]
    return varying


def success_map(rows: list, path, axes=None) -> None:
    """One panel per controller and engine: x/y = the first two swept fields, colour = settling time,
    x = failed, grey o = not applicable; with firmware and reference rows, a last panel marks the points
    where they differ."""
    from ..figures import pyplot
    plt = pyplot()
    g = groups(rows)
    engines = {e for e, _ in g}
    keys = swept_keys(rows, axes)
    xk = keys[0] if keys else None
    yk = keys[1] if len(keys) > 1 else None
    diff = disagreements(rows)
    n = len(g) + (1 if ("reference_motor" in engines and len(engines) > 1) else 0)
    fig, axs = plt.subplots(1, n, figsize=(4.2 * n, 3.8), squeeze=False, constrained_layout=True)
    ok_times = [r["settling_time_s"] for r in rows if r["outcome"] == "success"]
    vmax = max(ok_times or [1.0])
    handle = None

    def xy(rs):
        def val(r, k):
            v = r.get(k) if k else 0.0
            return FAULT_INDEX.get(v, 0) if isinstance(v, str) else (0.0 if v is None else v)
        return (np.array([val(r, xk) for r in rs], dtype=float), np.array([val(r, yk) for r in rs], dtype=float))
    for ax, ((e, c), rs) in zip(axs[0], g.items()):
        xs, ys = xy(rs)
        out = np.array([r["outcome"] for r in rs])
        st = np.array([r["settling_time_s"] if r["outcome"] == "success" else np.nan for r in rs], dtype=float)
        ok, bad, na = out == "success", (out == "failed") | (out == "error"), out == "not_applicable"
        if ok.any():
            handle = ax.scatter(xs[ok], ys[ok], c=st[ok], cmap="viridis_r", vmin=0, vmax=vmax, s=40)
        if bad.any():
            ax.scatter(xs[bad], ys[bad], marker="x", color="tab:red", s=40, label="failed")
        if na.any():
            ax.scatter(xs[na], ys[na], marker="o", facecolors="none", edgecolors="0.6", s=40, label="not applicable")
        if bad.any() or na.any():
            ax.legend(loc="best", fontsize=8)
        applied = int((~na).sum())
        title = f"{group_name(e, c, engines)}: {int(ok.sum())}/{applied} balanced and settled"
        ax.set_title(title if not na.all() else f"{group_name(e, c, engines)}: not applicable", fontsize=9)
        ax.set_xlabel(xk or "")
        ax.set_ylabel(yk or "")
        ax.grid(True, alpha=0.3)
    if n > len(g):
        ax = axs[0][-1]
        if diff:
            ax.scatter([FAULT_INDEX.get(d.get(xk), d.get(xk)) if xk else 0.0 for d in diff],
                       [FAULT_INDEX.get(d.get(yk), d.get(yk)) if yk else 0.0 for d in diff],
                       marker="D", color="tab:orange", s=40)
        ax.set_title(f"firmware and reference differ: {len(diff)} runs", fontsize=9)
        ax.set_xlabel(xk or "")
        ax.set_ylabel(yk or "")
        ax.grid(True, alpha=0.3)
    if handle is not None:
        fig.colorbar(handle, ax=axs[0].tolist(), label="settling time (s)")
    fig.savefig(path, dpi=110)


def _fault_index() -> dict:
    from .points import FAULTS
    return {f: i for i, f in enumerate(FAULTS)}


FAULT_INDEX = _fault_index()
