"""`bikectl sim SCENARIO`: run a scenario in the double-precision reference simulator."""
from __future__ import annotations

import json

from ..errors import BikectlError

HELP = "run a scenario in the reference simulator (built-in: case1, case2, case3, case3_sine, bench1, bench2, or a .toml file)"


def register(sub):
    p = sub.add_parser("sim", help=HELP, description=HELP)
    p.add_argument("scenario", help="built-in scenario name or a scenario .toml file")
    p.add_argument("--controller", choices=("critic", "fis", "lqr"), default=None,
                   help="controller to run (default: the scenario's, normally critic)")
    p.add_argument("--csv", metavar="FILE", help="write the trajectory as CSV")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--plot", metavar="FILE", help="write the paper-style figure (critic against the fixed FIS)")
    p.set_defaults(func=run)
    return p


def load(name):
    from hil_sim.scenario import ScenarioError, get_scenario
    try:
        return get_scenario(name)
    except ScenarioError as exc:
        raise BikectlError(str(exc)) from None


def run_checked(sc, controller=None):
    from hil_sim.loop import run_scenario
    try:
        return run_scenario(sc, controller)
    except ValueError as exc:
        raise BikectlError(f"scenario {sc.name}: {exc}") from None


def metrics_json(res) -> dict:
    out = {"scenario": res.scenario.name, "controller": res.scenario.controller}
    out.update(res.metrics.as_dict())
    paper = res.scenario.paper.get(res.scenario.controller)
    if paper:
        out["paper"] = paper
    return out


def print_metrics(res) -> None:
    m = res.metrics
    fmt = lambda v, unit: "did not settle" if v is None else f"{v:.3f} {unit}"
    print(f"{res.scenario.name} / {res.scenario.controller}: {res.scenario.description}")
    print(f"  overshoot      {m.overshoot_deg:8.3f} deg")
    print(f"  settling time  {fmt(m.settling_time_s, 's'):>12}  (band {m.settling_band_deg:.3f} deg)")
    print(f"  rise time      {fmt(m.rise_time_s, 's'):>12}")
    print(f"  RMS error      {m.rms_error_deg:8.3f} deg")
    print(f"  peak torque    {m.peak_torque_Nm:8.3f} N m, effort {m.control_effort_Nm2s:.3f} N^2 m^2 s")
    print(f"  balanced       {m.balanced} (max |roll| {m.max_abs_roll_deg:.2f} deg)")
    paper = res.scenario.paper.get(res.scenario.controller)
    if paper:
        print("  paper          " + ", ".join(f"{k} {v}" for k, v in paper.items()))


def comparison(sc, primary):
    """The runs drawn in the paper-style figure: critic and FIS, plus the primary run if it is another one."""
    runs = {primary.scenario.controller: primary}
    for name in ("critic", "fis"):
        if name not in runs:
            runs[name] = run_checked(sc, name)
    return {k: runs[k] for k in ("critic", "fis", "lqr") if k in runs}


def run(args) -> int:
    sc = load(args.scenario)
    res = run_checked(sc, args.controller)
    if args.csv:
        write_csv(res, args.csv)
    if args.plot:
        from hil_sim.figures import comparison_figure
        save_figure(comparison_figure(comparison(sc, res), sc.description or sc.name), args.plot)
    if args.json:
        print(json.dumps(metrics_json(res)))
    else:
        print_metrics(res)
        print_outputs(args)
    return 0


# --- shared with `bikectl hil` (same --csv / --plot / output lines)
def write_csv(res, path) -> None:
    try:
        res.trajectory.write_csv(path)
    except OSError as exc:
        raise BikectlError(f"cannot write {path}: {exc.strerror}") from None


def save_figure(fig, path) -> None:
    try:
        fig.savefig(path, dpi=120)
    except OSError as exc:
        raise BikectlError(f"cannot write {path}: {exc.strerror}") from None


def print_outputs(args) -> None:
    if args.csv:
        print(f"trajectory: {args.csv}")
    if args.plot:
        print(f"figure: {args.plot}")
