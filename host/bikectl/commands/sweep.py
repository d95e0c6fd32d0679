"""`bikectl sweep`: a batch of scenarios over a grid or at random, on all cores, with a success map."""
from __future__ import annotations

import csv
import json
import sys

from ..errors import BikectlError

HELP = "run a batch of scenarios (grid or random) on all cores and draw a success map per controller"


def register(sub):
    p = sub.add_parser("sweep", help=HELP, description=HELP)
    p.add_argument("--base", default="case1", help="scenario the points vary (built-in name or .toml; default case1)")
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=LO:HI:N",
                   help="grid axis, repeatable: speed_kmh, mass_scale, phi0_deg, sensor_noise_scale "
                        "(e.g. --grid speed_kmh=3:15:7 --grid phi0_deg=-25:-5:5)")
    p.add_argument("--random", type=int, metavar="N", help="N random points (speed, mass scale, initial roll)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random points")
    p.add_argument("--controllers", default="critic,fis,lqr", help="comma-separated (default critic,fis,lqr)")
    p.add_argument("--jobs", type=int, default=0, help="worker processes (default: all cores)")
    p.add_argument("--plot", metavar="FILE", help="write the success map (PNG)")
    p.add_argument("--csv", metavar="FILE", help="write one row per run")
    p.add_argument("--json", action="store_true", help="print the summary and every run as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from hil_sim import sweep

    from .sim import load
    base = load(args.base)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in ("critic", "fis", "lqr")]
    if bad or not controllers:
        raise BikectlError(f"--controllers: unknown {', '.join(bad) or '(none given)'}; use critic, fis, lqr")
    if args.random is not None and args.grid:
        raise BikectlError("give either --grid axes or --random N, not both")
    try:
        axes = [sweep.parse_axis(a) for a in args.grid]
    except ValueError as exc:
        raise BikectlError(str(exc)) from None
    if args.random is not None:
        if args.random < 1:
            raise BikectlError("--random N needs N >= 1")
        points = sweep.random_points(args.random, args.seed)
    elif axes:
        points = sweep.grid_points(axes)
    else:
        axes = [sweep.parse_axis("speed_kmh=3:15:5"), sweep.parse_axis("phi0_deg=-25:-5:5")]
        points = sweep.grid_points(axes)
    results = sweep.run_sweep(base, points, controllers, jobs=args.jobs,
                              progress=not args.quiet and sys.stderr.isatty())
    summ = sweep.summary(results)
    if args.plot:
        sweep.success_map(results, args.plot, axes or None)
    if args.csv:
        keys = list(dict.fromkeys(k for r in results for k in r))
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(results)
    if args.json:
        print(json.dumps({"summary": summ, "runs": results}))
    else:
        for c, s in summ.items():
            med = s["median_settling_time_s"]
            print(f"{c:7s} {s['succeeded']:5d}/{s['runs']:<5d} balanced and settled"
                  f"  median settling {'-' if med is None else f'{med:.2f} s'}")
        if args.plot:
            print(f"success map: {args.plot}")
    return 0
