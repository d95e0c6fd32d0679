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


def _fuzz(args):
    from pathlib import Path

    from bikectl.bench_fuzz import format_result, run
    from bikectl.errors import BikectlError
    if args.firmware and not Path(args.firmware).is_file():
        raise BikectlError(f"no firmware at {args.firmware}: build it with `python -m bikectl.build uno`")

    def progress(chunks, fz):
        if not args.json:
            print(f"  {chunks:,} chunks, {sum(fz.sent.values()) + fz.bad:,} frames", flush=True)
    res = run(args.firmware, seconds=args.seconds, seed=args.seed, progress=progress)
    print(json.dumps(res, indent=2) if args.json else format_result(res))
    return 0


def _fuzz_args(p):
    p.add_argument("--seconds", type=float, default=60.0, help="wall seconds of fuzz traffic (default 60)")
    p.add_argument("--seed", type=int, default=1, help="random seed of the frames (default 1)")
    p.add_argument("--firmware", metavar="ELF", help="the uno build to fuzz (default: build it from this checkout)")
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


def _sweep(args):
    from bikectl.bench_sweep import bench_sweep, format_table
    from hil_sim.hil import HilError
    from hil_sim.vuno import VunoError

    from ..errors import BikectlError
    engines = [e.strip() for e in args.engine.split(",") if e.strip()]
    if not engines or any(e not in ("pool", "dask") for e in engines):
        raise BikectlError("--engine: pool, dask or pool,dask")
    if args.workers < 0 or args.points < 0:
        raise BikectlError("--workers and --points need N >= 0 (0: the default)")
    try:
        res = bench_sweep(hil=args.hil, workers=args.workers, points=args.points, engines=engines,
                          duration_s=args.duration)
    except (HilError, VunoError, ValueError) as exc:
        raise BikectlError(f"bench sweep: {exc}") from None
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 0


def _size_args(p):
    p.add_argument("--env", choices=("uno", "uno_hil"), default="uno", help="firmware build (default uno)")
    p.add_argument("--json", action="store_true", help="print JSON")


def _sweep_args(p):
    p.add_argument("--hil", action="store_true", help="the firmware in the loop (uno_hil) instead of the reference")
    p.add_argument("--workers", type=int, default=0, help="N of the second measurement (default: all cores)")
    p.add_argument("--points", type=int, default=0, help="random points in the batch (default 4 x workers)")
    p.add_argument("--engine", default="pool", help="pool, dask or pool,dask (default pool)")
    p.add_argument("--duration", type=float, default=4.0, help="seconds per run (case 1 shortened; default 4)")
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
    "sweep": ("runs per hour and simulated seconds per wall second of a sweep on 1 and N workers "
              "(--hil: firmware in the loop; --engine pool,dask)", _sweep_args, _sweep),
    "monitor": ("frames per second drawn by the live plot (Agg, blitting) with 500 Hz telemetry on 8 channels",
                _monitor_args, _monitor),
    "fuzz": ("structure-aware fuzz of the bike firmware on the virtual UNO: frames, bytes and outcomes",
             _fuzz_args, _fuzz),
}


def register(subparsers):
    p = subparsers.add_parser("bench", help="benchmarks that print figures: AVR cycles of the control core, simulator speed")
    sub = p.add_subparsers(dest="bench", metavar="BENCH")
    sub.required = True
    for name, (helptext, add_args, run) in SUBBENCHES.items():
        sp = sub.add_parser(name, help=helptext)
        add_args(sp)
        sp.set_defaults(func=run)
