"""`bikectl ports`: the serial ports, likely UNOs marked (library: bikectl.ports)."""
from __future__ import annotations

import json

HELP = "list serial ports and mark the likely UNOs (by USB VID:PID)"


def register(sub):
    p = sub.add_parser("ports", help=HELP, description=HELP + ". Commands with --port pick the single likely "
                       "UNO when it is omitted. The virtual UNO's pty is not USB: pass --port /dev/pts/N as "
                       "`bikectl vuno` prints it.")
    p.add_argument("--json", action="store_true", help="print a JSON list of {device, description, vid, pid, "
                                                       "usb_id, likely_uno, why}")
    p.set_defaults(func=run)
    return p


def run(args):
    from ..ports import list_ports
    ports = list_ports()
    if args.json:
        print(json.dumps([p.as_dict() for p in ports], indent=1))
        return 0
    if not ports:
        print("no serial ports found (is the board plugged in? for the virtual UNO: bikectl vuno)")
        return 0
    width = max(len(p.device) for p in ports)
    print(f"{'device':<{width}}  {'usb id':<9}  {'UNO?':<4}  description / why")
    for p in ports:
        desc = f"{p.description}; {p.why}" if p.description else p.why
        print(f"{p.device:<{width}}  {p.usb_id:<9}  {'yes' if p.likely_uno else 'no':<4}  {desc}")
    return 0
