"""`bikectl bench`: benchmarks that print figures. Sub-benches register in SUBBENCHES."""
import json


def _cycles(args):
    from bikectl import bench_cycles
    res = bench_cycles.measure_cycles()
    print(json.dumps(res, indent=2) if args.json else bench_cycles.format_table(res))
    return 0


def _sim(args):
    from bikectl.bench_sim import bench_sim, format_table
    res = bench_sim(n_batch=args.runs, jobs=args.jobs)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


def _sim_args(p):
    p.add_argument("--runs", type=int, default=1000, help="randomized scenarios in the batch (default 1000)")
    p.add_argument("--jobs", type=int, default=0, help="worker processes (default: all cores)")
    p.add_argument("--json", action="store_true", help="print JSON")


def _codec(args):
    from bikectl.bench_monitor import bench_record
    from bikectl.protocol.bench import bench_decode, bench_encode
    res = {"decode_frames_per_s": bench_decode(), "encode_frames_per_s": bench_encode(),
           "required_decode_frames_per_s": 20 * 500}
    res.update(bench_record())
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"host codec: decode {res['decode_frames_per_s']:,.0f} TELEMETRY frames/s, "
              f"encode {res['encode_frames_per_s']:,.0f} frames/s (needed: 20 x 500 Hz = 10,000 frames/s)")
        print(f"monitor receive path (split + decode + log to file, bikectl.logs.FrameTap): "
              f"{res['record_frames_per_s']:,.0f} frames/s; log read-back (LogReader): "
              f"{res['log_read_frames_per_s']:,.0f} frames/s")
    return 0


def _monitor(args):
    from bikectl.bench_monitor import bench_monitor, format_result
    res = bench_monitor(seconds=args.seconds, n_channels=args.channels, rate_hz=args.rate, gui=args.gui)
    print(json.dumps(res, indent=2) if args.json else format_result(res))
    return 0


def _monitor_args(p):
    p.add_argument("--seconds", type=float, default=5.0, help="wall seconds to draw (default 5)")
    p.add_argument("--channels", type=int, default=8, choices=range(1, 10), metavar="N",
                   help="TELEMETRY channels plotted (1-9, default 8)")
    p.add_argument("--rate", type=float, default=500.0, help="telemetry rate in Hz (default 500)")
    p.add_argument("--gui", action="store_true", help="draw in a window (TkAgg, needs a display) instead of Agg")
    p.add_argument("--json", action="store_true", help="print JSON")


def _hil(args):
    from bikectl.bench_hil import bench_hil, format_table
    from hil_sim.hil import HilError
    from hil_sim.vuno import VunoError

    from ..errors import BikectlError
    if args.repeat < 1:
        raise BikectlError("--repeat needs N >= 1")
    try:
        res = bench_hil(args.scenario, args.controller, repeat=args.repeat, one_core=not args.any_core)
    except (HilError, VunoError, ValueError) as exc:    # ScenarioError is a ValueError
        raise BikectlError(f"bench hil: {exc}") from None
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


def _hil_args(p):
    p.add_argument("--scenario", default="case1", help="scenario run in both modes (default case1)")
    p.add_argument("--controller", choices=("critic", "fis"), default="critic", help="default critic")
    p.add_argument("--repeat", type=int, default=1, help="runs per mode; the best figures are kept (default 1)")
    p.add_argument("--any-core", action="store_true",
                   help="do not pin the run (this process and its virtual UNO) to one CPU")
    p.add_argument("--json", action="store_true", help="print JSON")


def _size(args):
    from bikectl.bench_size import format_table, measure_size
    res = measure_size(args.env)
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


def _size_args(p):
    p.add_argument("--env", choices=("uno", "uno_hil"), default="uno", help="firmware build (default uno)")
    p.add_argument("--json", action="store_true", help="print JSON")


# name -> (help, add_arguments(parser), run(args))
SUBBENCHES = {
    "cycles": ("cycles per stage of the control step on the simulated ATmega328P, fixed point vs float",
               lambda p: p.add_argument("--json", action="store_true", help="print JSON"), _cycles),
    "sim": ("simulated seconds per wall second of the reference simulator: case 1, bench 1, a random batch on all cores",
            _sim_args, _sim),
    "codec": ("frames per second decoded and encoded by the host protocol codec",
              lambda p: p.add_argument("--json", action="store_true", help="print JSON"), _codec),
    "hil": ("simulated seconds per wall second and per CPU second of a lockstep HIL run: HIL frames (uno_hil) "
            "and --peripherals (uno)", _hil_args, _hil),
    "size": ("flash and static RAM of the firmware per source module (from the line table of a byte-identical "
             "build with line information)", _size_args, _size),
    "monitor": ("frames per second drawn by the live plot (Agg, blitting) with 500 Hz telemetry on 8 channels",
                _monitor_args, _monitor),
}


def register(subparsers):
    p = subparsers.add_parser("bench", help="benchmarks that print figures: AVR cycles of the control core, simulator speed")
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    sub.required = True
    for name, (helptext, add_args, run) in SUBBENCHES.items():
        sp = sub.add_parser(name, help=helptext)
        add_args(sp)
        sp.set_defaults(func=run)
