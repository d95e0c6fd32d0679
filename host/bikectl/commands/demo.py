"""`bikectl demo`: the main job. Runs the paper's case 1 with the critic controller and the fixed FIS, prints the
metrics beside the paper's, and shows the figure (a window where there is a display, a PNG otherwise)."""
from __future__ import annotations

from pathlib import Path

HELP = "run the paper's case 1 (critic vs fixed FIS), print the metrics and show the figure"


def register(sub):
    p = sub.add_parser("demo", help=HELP, description=HELP)
    p.add_argument("--out", default="out/demo", help="folder for the figure and CSV files (default: out/demo)")
    p.add_argument("--no-show", action="store_true", help="never open a window, only write the PNG")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from hil_sim.figures import can_show, comparison_figure, pyplot
    from hil_sim.scenario import BUILTIN

    from .sim import comparison, print_metrics, run_checked

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sc = BUILTIN["case1"]
    print("== reference simulator: paper case 1 (10 km/h, phi0 = -15 deg) ==")
    runs = comparison(sc, run_checked(sc, "critic"))
    for name, res in runs.items():
        print_metrics(res)
        csv = out / f"case1_{name}.csv"
        res.trajectory.write_csv(csv)
    show = can_show() and not args.no_show
    fig = comparison_figure(runs, sc.description, interactive=show)
    png = out / "case1.png"
    fig.savefig(png, dpi=120)
    print(f"figure: {png}   trajectories: {out}/case1_<controller>.csv")
    if show:
        pyplot(True).show()
    return 0
