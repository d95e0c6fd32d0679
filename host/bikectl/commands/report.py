"""`bikectl report LOG`: figures and the metrics table of a log (bikectl.report)."""
from __future__ import annotations

import json

HELP = "figures (roll, steer, motor, critic) and the metrics table (as bikectl sim) of a recorded log"


def register(sub):
    p = sub.add_parser("report", help=HELP, description=HELP)
    p.add_argument("log", help="a log recorded by `bikectl monitor --record`")
    p.add_argument("--out", metavar="DIR", help="directory for the figures (default: LOG_report beside the log)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--band", type=float, metavar="DEG", help="settling band (default 2 %% of the initial error)")
    p.add_argument("--fall-limit", type=float, metavar="DEG",
                   help="roll beyond which a run counts as fallen (default: the firmware's fall_limit_deg default)")
    p.add_argument("--period", type=float, metavar="S",
                   help="period of a sine reference set outside this log (default: from the log's SET_MODE)")
    p.add_argument("--no-figures", action="store_true", help="metrics only")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..report import format_report, make_report
    r = make_report(args.log, args.out, band_deg=args.band, fall_limit_deg=args.fall_limit,
                    with_figures=not args.no_figures, period_s=args.period)
    print(json.dumps(r) if args.json else format_report(r))
    return 0
