"""`bikectl learn SCENARIO --episodes N`: the critic learning across episodes (hil_sim.learn). Thin: it parses,
runs hil_sim.learn and prints; docs/controllers.md section 10 has what it shows."""
from __future__ import annotations

import json

from ..errors import BikectlError

HELP = ("run a scenario up to N times with the critic, each episode from the consequents the last one learned "
        "(read back, written with CONSEQUENTS_SET, saved to EEPROM) until one does not improve the RMS error by "
        "one percent: the learning curve")


def register(sub):
    p = sub.add_parser("learn", help=HELP, description=HELP + ". Default: the firmware on the virtual UNO.")
    p.add_argument("scenario", help="built-in scenario name or a scenario .toml file (e.g. hil_sim/scenarios/mistuned.toml)")
    p.add_argument("--episodes", type=int, default=8, metavar="N", help="number of episodes (default 8)")
    p.add_argument("--port", help="a real UNO flashed with uno_hil on this serial port (default: the virtual UNO)")
    p.add_argument("--reference", action="store_true",
                   help="also run the episodes in the double-precision reference loop, side by side")
    p.add_argument("--eeprom-file", metavar="FILE",
                   help="virtual UNO: keep its EEPROM (parameters and the learned table) in FILE across runs")
    p.add_argument("--firmware", metavar="ELF", help="firmware ELF to run instead of building uno_hil")
    p.add_argument("--plot", metavar="FILE", help="write the learning curve (RMS, settling, consequents' drift)")
    p.add_argument("--json", action="store_true", help="print every episode as JSON")
    p.set_defaults(func=run)
    return p


def _line(e) -> str:
    ts = "not settled" if e.settling_time_s is None else f"{e.settling_time_s:.2f} s"
    return (f"  episode {e.index:2d}: {'balanced' if e.balanced else 'FELL    '}  RMS {e.rms_error_deg:6.3f} deg  "
            f"settling {ts:>11}  overshoot {e.overshoot_deg:5.2f} deg  drift {e.drift:7.3f}")


def run(args) -> int:
    from hil_sim.hil import HilError
    from hil_sim.learn import fis_beside, learn_firmware, learn_reference, plot_curve
    from hil_sim.scenario import ScenarioError, get_scenario
    from hil_sim.vuno import VunoError
    if args.episodes < 1 or args.episodes > 1000:
        raise BikectlError(f"--episodes must be 1..1000, got {args.episodes}")
    try:
        sc = get_scenario(args.scenario)
    except ScenarioError as exc:
        raise BikectlError(str(exc)) from None
    show = None if args.json else (lambda e: print(_line(e), flush=True))
    curves = []
    try:
        if args.reference:
            if show:
                print(f"{sc.name}, reference loop:")
            curves.append(learn_reference(sc, args.episodes, on_episode=show))
        if show:
            print(f"{sc.name}, firmware ({args.port or 'virtual UNO'}):")
        curves.append(learn_firmware(sc, args.episodes, port=args.port, elf=args.firmware,
                                     eeprom_file=args.eeprom_file, on_episode=show))
        for c in curves:   # the fixed FIS with the same table, beside each curve
            fis_beside(c, sc, port=args.port, elf=args.firmware)
    except (HilError, VunoError, ValueError) as exc:
        raise BikectlError(f"scenario {sc.name}: {exc}") from None
    if args.json:
        print(json.dumps([c.as_dict() for c in curves]))
    else:
        for c in curves:
            best = c.episodes[c.best - 1] if c.best else None
            stop = (f"stopped at episode {c.stopped_at} (no 1 % better): the table of episode {c.best} kept"
                    if c.stopped_at else f"still improving after {len(c.episodes)} episodes: the last table kept")
            print(f"{c.where}: RMS {c.rms[0]:.3f} -> best {best.rms_error_deg:.3f} deg (episode {c.best}), {stop}"
                  if best and best.balanced else f"{c.where}: no episode balanced")
            f = c.fis
            print(f"{c.where}: the fixed FIS with the same table "
                  + (f"balances, RMS {f['rms_error_deg']:.3f} deg" if f["balanced"] else "FALLS"))
    if args.plot:
        plot_curve(curves, args.plot)
    return 0
