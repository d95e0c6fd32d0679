"""`bikectl bringup`: the guided first power-on of a real bike on a stand (bikectl.bringup, docs/bringup.md)."""
from __future__ import annotations

import datetime
import sys

from ..errors import BikectlError

HELP = ("the first hour with a real bike on a stand: the IMU (address, WHO_AM_I, axes, noise), the encoder, "
        "the steer limit, the motor's direction, the loop's load; each step pass/fail with what to change")


def register(sub):
    p = sub.add_parser("bringup", help=HELP, description=HELP + ". See docs/bringup.md.")
    p.add_argument("--port", help="serial port (default: the single likely UNO); a virtual bike's port works too: "
                   "its hand then does what a person would")
    p.add_argument("--save", action="store_true", help="write the parameters found to EEPROM (PARAM_SAVE)")
    p.add_argument("--report", metavar="FILE", help="write the report as JSON to FILE "
                   "(default: bringup-YYYYmmdd-HHMMSS.json here)")
    p.add_argument("--turn-deg", type=float, default=45.0, metavar="DEG",
                   help="how far you turn the handlebars for the encoder check (default 45 deg)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..bringup import Bringup, PersonHands, VbikeHands, write_report
    from ..connection import connect
    from ..vbike_control import find_vbike
    path = args.report or datetime.datetime.now().strftime("bringup-%Y%m%d-%H%M%S.json")
    with connect(args.port) as link:
        port = str(getattr(link.port, "name", args.port))
        vbike = find_vbike(port)
        if vbike is not None:
            hands = VbikeHands(vbike)
            print(f"{port}: a virtual bike: its hand does the steps", file=sys.stderr)
        else:
            if not sys.stdin.isatty():
                raise BikectlError("bring-up needs a person at the bike to tilt it and turn the fork: run it in a "
                                   "terminal (or against a virtual bike: `bikectl vbike --pty PATH`)")
            hands = PersonHands()
        b = Bringup(link, hands, turn_deg=args.turn_deg, port_name=port)
        report = b.run(save=args.save)
    write_report(report, path)
    if report.params:
        print("parameters set: " + ", ".join(f"{k} = {v:g}" for k, v in report.params.items())
              + ("; saved to EEPROM" if report.saved else
                 "; NOT saved (the board forgets them at its next reset): run again with --save, or "
                 "`bikectl params set NAME VALUE --save`"))
    failed = [s.name for s in report.steps if s.result == "fail"]
    print(("all steps pass" if not failed else f"{len(failed)} step(s) to fix: {', '.join(failed)}")
          + f"; report {path}")
    return 0 if report.ok else 1
