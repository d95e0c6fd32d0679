"""`bikectl bench`: benchmarks that print figures. Sub-benches register in SUBBENCHES."""
import json


def _cycles(args):
    from bikectl import bench_cycles
    res = bench_cycles.measure_cycles()
    print(json.dumps(res, indent=2) if args.json else bench_cycles.format_table(res))
    return 0


# name -> (help, add_arguments(parser), run(args)); add `sim` etc. here
SUBBENCHES = {
    "cycles": ("cycles per stage of the control step on the simulated ATmega328P, fixed point vs float",
               lambda p: p.add_argument("--json", action="store_true", help="print JSON"), _cycles),
}


def register(subparsers):
    p = subparsers.add_parser("bench", help="benchmarks: AVR cycle counts of the control core, ...")
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    sub.required = True
    for name, (helptext, add_args, run) in SUBBENCHES.items():
        sp = sub.add_parser(name, help=helptext)
        add_args(sp)
        sp.set_defaults(func=run)
