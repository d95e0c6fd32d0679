"""`bikectl envelope`: the recoverable envelope of the bench hardware (hil_sim.envelope), as a table, JSON or a plot."""
from __future__ import annotations

import json
import math

from ..errors import BikectlError

HELP = ("the largest initial roll the bench hardware can recover from, per speed: optimal control (LP) "
        "and a saturated LQR")


def register(sub):
    from hil_sim.bikes import BIKE_NAMES

    p = sub.add_parser("envelope", help=HELP, description=HELP + ". docs/envelope.md has the method.")
    p.add_argument("--bike", default="paper", metavar="NAME",
                   help=f"parameter set: {', '.join(BIKE_NAMES)} (default: paper)")
    p.add_argument("--mass-scale", default="1.0", metavar="S[,S...]",
                   help="mass factor (case 3: 1.2); a comma list runs each (default 1.0)")
    p.add_argument("--speeds", default="3:12:1", metavar="LO:HI:STEP",
                   help="speeds in km/h: a range LO:HI:STEP (HI included) or a list a,b,c (default 3:12:1)")
    p.add_argument("--delta-max", type=float, default=0.6, metavar="RAD",
                   help="steer limit in rad (default 0.6, the controllers' delta_max)")
    p.add_argument("--supply-V", type=float, default=24.0, metavar="V",
                   help="motor supply voltage (default 24: the paper's 2.5 N m, 130 rpm motor)")
    p.add_argument("--horizon", type=float, default=3.0, metavar="S",
                   help="LP horizon in s (default 3, converged to 1e-4 deg)")
    p.add_argument("--dt", type=float, default=0.002, metavar="S",
                   help="voltage hold and constraint sampling period in s (default 0.002, the 500 Hz loop)")
    p.add_argument("--controllers", metavar="C[,C...]",
                   help="also measure these controllers' limits (critic, fis) in the reference loop in motor mode "
                        "(bisection on |phi0|, capped at the arming limit)")
    p.add_argument("--hil", action="store_true",
                   help="with --controllers: also run the firmware in the loop (virtual UNO) at --fractions of the "
                        "envelope")
    p.add_argument("--fractions", default="0.8,0.9", metavar="F[,F...]",
                   help="with --hil: starts as fractions of the optimal |phi0| (default 0.8,0.9)")
    p.add_argument("--base", default="bench1", metavar="SCENARIO",
                   help="with --controllers: the scenario whose speed, mass and phi0 are replaced (default bench1: "
                        "8 s, DC motor, MPU6050, held start); a .toml file may set [controller_params]")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="with --controllers: runs in parallel on N processes (default 1; 0: all cores)")
    p.add_argument("--json", action="store_true", help="print one JSON object (settings and one row per point)")
    p.add_argument("--plot", metavar="FILE", help="write the envelope figure (PNG, PDF, SVG)")
    p.set_defaults(func=run)
    return p


def _mass_scales(text: str) -> list:
    out = []
    for item in str(text).split(","):
        try:
            m = float(item)
        except ValueError:
            raise BikectlError(f"--mass-scale: {item.strip()!r} is not a number (e.g. 1.2 or 1.0,1.2)") from None
        if not (math.isfinite(m) and 0.1 <= m <= 10):
            raise BikectlError(f"--mass-scale: {m!r} is outside 0.1..10")
        out.append(m)
    return out


def _positive(name: str, value: float, hi: float) -> float:
    if not (math.isfinite(value) and 0 < value <= hi):
        raise BikectlError(f"{name}: {value!r} must be > 0 and at most {hi:g}")
    return value


def _controllers(text):
    from hil_sim.scenario import CONTROLLERS
    names = [c.strip() for c in text.split(",") if c.strip()]
    if not names:
        raise BikectlError("--controllers: give one or more of critic, fis (comma separated)")
    for c in names:
        if c == "lqr":
            raise BikectlError("--controllers: the loop's LQR runs with the ideal actuator only; the envelope's own "
                               "max_phi0_deg_lqr column is the saturated LQR on the motor")
        if c not in CONTROLLERS:
            raise BikectlError(f"--controllers: unknown controller {c!r}; known: "
                               f"{', '.join(x for x in CONTROLLERS if x != 'lqr')}")
    return names


def _fractions(text):
    out = []
    for item in text.split(","):
        try:
            f = float(item)
        except ValueError:
            raise BikectlError(f"--fractions: {item.strip()!r} is not a number (e.g. 0.8,0.9)") from None
        if not (0 < f <= 1.5):
            raise BikectlError(f"--fractions: {f!r} is outside (0, 1.5]")
        out.append(f)
    return out


def run(args) -> int:
    from hil_sim.envelope import (EnvelopeError, Limits, envelope, firmware_arm_limit_deg, format_table,
                                  parse_speeds_kmh, plot_envelope)

    controllers = _controllers(args.controllers) if args.controllers else None
    if (args.hil or args.base != "bench1") and not controllers:
        raise BikectlError("--hil and --base go with --controllers (e.g. --controllers critic,fis)")
    fractions = _fractions(args.fractions)
    if args.jobs < 0:
        raise BikectlError(f"--jobs: {args.jobs} must be >= 0")
    base = None
    if controllers:
        from .sim import load
        base = load(args.base)
    masses = _mass_scales(args.mass_scale)
    delta_max = _positive("--delta-max", args.delta_max, 3.0)
    supply = _positive("--supply-V", args.supply_V, 1000.0)
    horizon = _positive("--horizon", args.horizon, 20.0)
    dt = _positive("--dt", args.dt, 0.1)
    try:
        speeds = parse_speeds_kmh(args.speeds)
        limits = Limits.bench(supply, delta_max)
        bar = _progress(len(speeds) * len(masses))
        env = envelope(speeds, masses, limits, args.bike, horizon, dt, progress=bar and (lambda row: bar.update()))
        if bar:
            bar.close()
    except EnvelopeError as exc:
        raise BikectlError(str(exc)) from None
    if controllers:
        _measure(env, controllers, base, args, fractions)
    if args.plot:
        try:
            plot_envelope(env, args.plot, arm_limit_deg=firmware_arm_limit_deg())
        except (OSError, ValueError) as exc:
            raise BikectlError(f"--plot {args.plot}: cannot write the figure: {exc}") from None
    if args.json:
        print(json.dumps(env))
    else:
        print(format_table(env))
        if controllers:
            from hil_sim.controller_limits import format_limits
            print()
            print(format_limits(env))
        if args.plot:
            print(f"figure: {args.plot}")
    return 0


def _measure(env, controllers, base, args, fractions) -> None:
    from hil_sim.controller_limits import controller_limits
    from hil_sim.hil import HilError
    runs = len(env["rows"]) * len(controllers) * (1 + (len(fractions) if args.hil else 0))
    bar = _progress(runs, "limits")
    try:
        controller_limits(env, controllers, base, hil=args.hil, fractions=fractions, jobs=args.jobs,
                          progress=bar and bar.update)
    except (HilError, ValueError) as exc:
        raise BikectlError(f"controllers' limits: {exc}") from None
    finally:
        if bar:
            bar.close()


def _progress(total: int, desc: str = "envelope"):
    """A progress bar on stderr for runs of more than a few points (about 3 s of CPU per point)."""
    import sys
    if total < 3 or not sys.stderr.isatty():
        return None
    from tqdm import tqdm
    return tqdm(total=total, unit="point", desc=desc, file=sys.stderr)
