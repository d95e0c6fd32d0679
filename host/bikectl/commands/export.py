"""`bikectl export LOG`: one message of a log as CSV (bikectl.logs.export_csv)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import BikectlError

HELP = "write one message of a recorded log as CSV (one column per field, units in the header)"


def register(sub):
    p = sub.add_parser("export", help=HELP, description=HELP)
    p.add_argument("log", help="a log recorded by `bikectl monitor --record`")
    p.add_argument("--csv", metavar="FILE", help="output file, '-' for stdout (default: LOG with .csv, or "
                   ".MESSAGE.csv for other messages)")
    p.add_argument("--message", default="TELEMETRY", help="message to export (default TELEMETRY)")
    p.add_argument("--names", action="store_true", help="enum fields by name (bit sets as A|B) instead of numbers")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..logs import export_csv
    log = Path(args.log)
    dest = args.csv or str(log.with_suffix(".csv" if args.message == "TELEMETRY" else f".{args.message}.csv"))
    if dest == "-":
        rows = export_csv(log, sys.stdout, args.message, names=args.names)
        print(f"{rows} {args.message} rows", file=sys.stderr)
        return 0
    if Path(dest).resolve() == log.resolve():
        raise BikectlError(f"--csv {dest} is the log itself: give another file")
    try:
        f = open(dest, "w", newline="")
    except OSError as e:
        raise BikectlError(f"cannot write {dest}: {e.strerror}") from None
    with f:
        rows = export_csv(log, f, args.message, names=args.names)
    print(f"{rows} {args.message} rows -> {dest}")
    return 0
