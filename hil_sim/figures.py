"""Paper-style figures (matplotlib). Headless by default: Agg unless a display is available and asked for."""
from __future__ import annotations

import os


def pyplot(interactive: bool = False):
    """matplotlib.pyplot with a backend that works here: Agg without a display or when not interactive."""
    import matplotlib
    if not interactive or not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def can_show() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


STYLE = {"critic": dict(color="tab:blue", ls="-", label="critic neuro-fuzzy"),
         "fis": dict(color="tab:red", ls="--", label="fixed fuzzy (FIS)"),
         "lqr": dict(color="tab:green", ls=":", label="LQR")}


def comparison_figure(results: dict, title: str, interactive: bool = False):
    """Roll angle (a), control signal (b), and for tracking runs the ground path (c), one line per controller.

    `results` maps controller name -> RunResult (hil_sim.loop) or an object with the same trajectory columns."""
    plt = pyplot(interactive)
    any_res = next(iter(results.values()))
    tracking = any_res.scenario.reference.kind == "sine"
    n = 3 if tracking else 2
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.6 * n + 0.6), constrained_layout=True)
    ax_roll, ax_u = axes[0], axes[1]
    tr0 = any_res.trajectory
    ax_roll.plot(tr0["t_s"], tr0["phi_ref_deg"], color="0.5", lw=1, label="reference")
    for name, res in results.items():
        tr = res.trajectory
        st = STYLE.get(name, dict(label=name))
        ax_roll.plot(tr["t_s"], tr["phi_deg"], **st)
        if name == "lqr":
            ax_u.plot(tr["t_s"], tr["delta_deg"], **{**st, "label": "LQR (steer angle)"})
        else:
            ax_u.plot(tr["t_s"], tr["delta_ref_deg"], **st)
        if tracking:
            axes[2].plot(tr["x_m"], tr["y_m"], **st)
    ax_roll.set_ylabel("roll angle (deg)")
    ax_roll.set_title(f"(a) roll angle - {title}")
    ax_roll.legend(loc="best", fontsize=8)
    ax_u.set_ylabel("steering reference (deg)")
    ax_u.set_xlabel("time (s)")
    ax_u.set_title("(b) control signal")
    for ax in (ax_roll, ax_u):
        ax.grid(True, alpha=0.3)
    if tracking:
        axes[2].set_xlabel("x (m)")
        axes[2].set_ylabel("y (m)")
        axes[2].set_title("(c) path of the rear contact point")
        axes[2].grid(True, alpha=0.3)
        axes[2].axis("equal")
    return fig
