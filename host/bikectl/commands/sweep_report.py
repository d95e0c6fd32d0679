"""`bikectl sweep-report FILE`: a sweep's results file (`bikectl sweep --out`) summarized and its success maps
redrawn, without running anything."""
from __future__ import annotations

import json
from pathlib import Path

from ..errors import BikectlError

HELP = "summarize a sweep's results file (bikectl sweep --out FILE) and redraw its success maps, running nothing"


def register(sub):
    p = sub.add_parser("sweep-report", help=HELP, description=HELP)
    p.add_argument("file", help="the results: FILE.csv or FILE.parquet (a killed sweep's journal is read too)")
    p.add_argument("--plot", metavar="PNG", help="write the success maps (one panel per controller and engine)")
    p.add_argument("--json", action="store_true", help="print the summary, and the runs where firmware and "
                                                       "reference differ, as JSON")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from hil_sim import sweep

    from .sweep import print_summary
    path = Path(args.file)
    journal = path.with_name(path.name + ".journal.jsonl")
    if not path.is_file() and not journal.is_file():
        raise BikectlError(f"no results at {path}: write them with `bikectl sweep --out {path}`")
    try:
        rows = sweep.read_rows(path)
    except sweep.ResultsError as exc:
        raise BikectlError(str(exc)) from None
    if not rows:
        raise BikectlError(f"{path} holds no runs")
    summ, diff = sweep.summary(rows), sweep.disagreements(rows)
    if args.plot:
        sweep.success_map(rows, args.plot)
    if args.json:
        print(json.dumps({"summary": summ, "differ": diff, "runs": len(rows)}))
    else:
        print(f"{path}: {len(rows)} runs, firmware {', '.join(sorted({r['firmware_sha256'][:12] for r in rows if r.get('firmware_sha256')})) or '-'}")
        print_summary(summ, diff)
        if args.plot:
            print(f"success map: {args.plot}")
    return 0
