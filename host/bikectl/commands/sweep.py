"""`bikectl sweep`: a batch of scenarios over a grid or at random, on all cores or a Dask cluster, the reference
loop or the firmware in the loop, with a success map and results kept row by row (docs/sweep.md)."""
from __future__ import annotations

import csv
import json
import sys

from ..errors import BikectlError

HELP = ("run a batch of scenarios (grid or random) on all cores or a Dask cluster, the reference loop or the "
        "firmware in the loop (--hil), and draw a success map per controller")


def register(sub):
    from hil_sim.sweep import DEFAULT_EXECUTOR, EXECUTORS, FAULTS, SWEEP_FIELDS
    p = sub.add_parser("sweep", help=HELP, description=HELP)
    p.add_argument("--base", default="case1", help="scenario the points vary (built-in name or .toml; default case1)")
    p.add_argument("--grid", action="append", default=[], metavar="FIELD=LO:HI:N",
                   help=f"grid axis, repeatable: {', '.join(SWEEP_FIELDS)} (e.g. --grid speed_kmh=3:15:7 "
                        f"--grid phi0_deg=-25:-5:5; fault takes names: {', '.join(FAULTS)})")
    p.add_argument("--random", type=int, metavar="N", help="N random points (speed, mass scale, initial roll)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random points")
    p.add_argument("--controllers", default="critic,fis,lqr", help="comma-separated (default critic,fis,lqr)")
    p.add_argument("--hil", action="store_true",
                   help="every run with the firmware in the loop (uno_hil on a virtual UNO per worker)")
    p.add_argument("--peripherals", action="store_true", help="with --hil: the bike build (uno) at register level")
    p.add_argument("--compare-reference", action="store_true",
                   help="with --hil: also run each point in the reference loop (motor mode), to map where they differ")
    p.add_argument("--firmware", metavar="ELF", help="with --hil: this ELF instead of building uno_hil / uno")
    p.add_argument("--scheduler", metavar="tcp://HOST:8786", help="send the runs to this Dask scheduler")
    p.add_argument("--engine", choices=EXECUTORS, default=None,
                   help=f"where the runs go without --scheduler: a process pool, a local Dask cluster, or this "
                        f"process (default {DEFAULT_EXECUTOR}, the faster here: docs/sweep.md)")
    p.add_argument("--workers", "--jobs", dest="workers", type=int, default=0,
                   help="worker processes (default: all cores)")
    p.add_argument("--out", metavar="FILE", help="write one row per run as it comes: FILE.csv or FILE.parquet")
    p.add_argument("--resume", action="store_true", help="with --out: skip the runs already in FILE")
    p.add_argument("--plot", metavar="FILE", help="write the success map (PNG)")
    p.add_argument("--csv", metavar="FILE", help="write one row per run at the end (CSV)")
    p.add_argument("--json", action="store_true", help="print the summary and every run as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _points(args, sweep):
    if args.random is not None and args.grid:
        raise BikectlError("give either --grid axes or --random N, not both")
    try:
        axes = [sweep.parse_axis(a) for a in args.grid]
    except ValueError as exc:
        raise BikectlError(str(exc)) from None
    if args.random is not None:
        if args.random < 1:
            raise BikectlError("--random N needs N >= 1")
        return sweep.random_points(args.random, args.seed), None
    if not axes:
        axes = [sweep.parse_axis("speed_kmh=3:15:5"), sweep.parse_axis("phi0_deg=-25:-5:5")]
    return sweep.grid_points(axes), axes


def run(args) -> int:
    from pathlib import Path

    from hil_sim import sweep
    from hil_sim.hil import HilError
    from hil_sim.vuno import VunoError

    from .sim import load
    base = load(args.base)
    controllers = [c.strip() for c in args.controllers.split(",") if c.strip()]
    bad = [c for c in controllers if c not in ("critic", "fis", "lqr")]
    if bad or not controllers:
        raise BikectlError(f"--controllers: unknown {', '.join(bad) or '(none given)'}; use critic, fis, lqr")
    if (args.peripherals or args.compare_reference or args.firmware) and not args.hil:
        raise BikectlError("--peripherals, --compare-reference and --firmware go with --hil")
    if args.resume and not args.out:
        raise BikectlError("--resume continues the sweep in --out FILE: give --out")
    if args.firmware and not Path(args.firmware).is_file():
        raise BikectlError(f"no firmware at {args.firmware}")
    if args.workers < 0:
        raise BikectlError("--workers needs N >= 0 (0: all cores)")
    points, axes = _points(args, sweep)
    hil = ("peripherals" if args.peripherals else "frames") if args.hil else None
    firmware = None
    if args.firmware:
        firmware = {"hil_peripherals" if args.peripherals else "hil": args.firmware}
    try:
        rows = sweep.run_sweep(base, points, controllers, jobs=args.workers, hil=hil,
                               compare_reference=args.compare_reference, executor=args.engine,
                               scheduler=args.scheduler, out=args.out, resume=args.resume, firmware=firmware,
                               progress=not args.quiet and sys.stderr.isatty())
    except (sweep.ResultsError, HilError, VunoError, ValueError) as exc:
        raise BikectlError(str(exc)) from None
    except OSError as exc:      # a Dask scheduler that does not answer, an unwritable --out
        hint = " (is a Dask scheduler running there? docs/sweep.md)" if args.scheduler else ""
        raise BikectlError(f"{exc}{hint}") from None
    summ = sweep.summary(rows)
    if args.plot:
        sweep.success_map(rows, args.plot, axes)
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(sweep.COLUMNS))
            w.writeheader()
            w.writerows({c: r.get(c) for c in sweep.COLUMNS} for r in rows)
    if args.json:
        print(json.dumps({"summary": summ, "runs": rows}))
    else:
        print_summary(summ, sweep.disagreements(rows))
        if args.plot:
            print(f"success map: {args.plot}")
        if args.out:
            print(f"results: {args.out} ({len(rows)} runs)")
    return 0


def print_summary(summ: dict, diff: list) -> None:
    for name, s in summ.items():
        med = s["median_settling_time_s"]
        na = f", {s['not_applicable']} not applicable" if s["not_applicable"] else ""
        err = f", {s['errors']} errors" if s["errors"] else ""
        print(f"{name:24s} {s['succeeded']:5d}/{s['runs'] - s['not_applicable']:<5d} balanced and settled{na}{err}"
              f"  median settling {'-' if med is None else f'{med:.2f} s'}")
    if diff:
        print(f"firmware and reference differ on {len(diff)} runs")
