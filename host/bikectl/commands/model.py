"""`bikectl model`: eigenvalues of a bike against speed, its weave and capsize speeds, the classic plot."""
from __future__ import annotations

import json

from ..errors import BikectlError

HELP = "eigenvalues against speed, weave and capsize speeds, and the eigenvalue plot of a bike model"


def register(sub):
    from hil_sim.bikes import BIKE_NAMES, DEFAULT_SPEEDS  # not modelplot: it imports scipy (0.3 s)

    p = sub.add_parser("model", help=HELP, description=HELP)
    p.add_argument("--bike", default="paper", metavar="NAME",
                   help=f"parameter set: {', '.join(BIKE_NAMES)} (default: paper)")
    p.add_argument("--speeds", default=DEFAULT_SPEEDS, metavar="LIST|RANGE",
                   help=f"speeds in m/s: a list 0,2.5,5 or a range start:stop:step (default {DEFAULT_SPEEDS})")
    p.add_argument("--plot", metavar="FILE", help="write the eigenvalues-against-speed figure (PNG, PDF, SVG)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from hil_sim.bikes import get_bike
    from hil_sim.modelplot import format_table, model_report, parse_speeds, plot_eigenvalues

    try:
        bike = get_bike(args.bike)
    except ValueError as exc:
        raise BikectlError(str(exc)) from None
    try:
        speeds = parse_speeds(args.speeds)
    except ValueError as exc:
        raise BikectlError(f"--speeds: {exc}") from None
    report = model_report(bike, speeds)
    if args.plot:
        try:
            plot_eigenvalues(bike, speeds, args.plot, report)
        except (OSError, ValueError) as exc:
            raise BikectlError(f"--plot {args.plot}: cannot write the figure: {exc}") from None
    if args.json:
        print(json.dumps(report))
    else:
        print(format_table(report))
        if args.plot:
            print(f"figure written to {args.plot}")
    return 0
