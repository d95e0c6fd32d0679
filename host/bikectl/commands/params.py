"""`bikectl params get|set|save|load|diff|defaults`: firmware parameters by name (library: bikectl.params)."""
from __future__ import annotations

import datetime
import json

from ..connection import connect
from ..errors import BikectlError

HELP = "read and write firmware parameters by name, from and to TOML files"


def register(sub):
    p = sub.add_parser("params", help=HELP, description=HELP + ". Names, types and ranges come from the "
                       "protocol schema and are checked before anything is sent (docs/host.md).")
    ps = p.add_subparsers(dest="params_command", metavar="SUBCOMMAND")
    ps.required = True

    def common(q):
        q.add_argument("--port", help="serial port (default: the single likely UNO; the virtual UNO's "
                                      "/dev/pts/N as `bikectl vuno` prints it)")
        q.add_argument("--reset", action="store_true", help="reset the board first (by default opening the "
                       "port leaves it running, so values set without --save stay until a reset)")
        return q

    g = common(ps.add_parser("get", help="print parameters (all when no NAME), or write them to a TOML file"))
    g.add_argument("names", nargs="*", metavar="NAME")
    g.add_argument("--toml", metavar="FILE", help="write the values to FILE (a file `params load` reads)")
    g.add_argument("--json", action="store_true", help="print {name: value} as JSON")
    g.set_defaults(func=run_get)

    s = common(ps.add_parser("set", help="set parameters: NAME VALUE, or NAME=VALUE ..."))
    s.add_argument("assignments", nargs="+", metavar="NAME=VALUE")
    s.add_argument("--save", action="store_true", help="then write the parameters to EEPROM (without it "
                   "they last until the board resets: --reset, power, or a program that resets on open)")
    s.set_defaults(func=run_set)

    sv = common(ps.add_parser("save", help="the firmware writes its current parameters to EEPROM (PARAM_SAVE)"))
    sv.set_defaults(func=run_save)

    ld = common(ps.add_parser("load", help="set the parameters a TOML file lists (only those that differ)"))
    ld.add_argument("file")
    ld.add_argument("--save", action="store_true", help="then write them to EEPROM")
    ld.set_defaults(func=run_load)

    d = common(ps.add_parser("diff", help="board against FILE, or against the defaults; exit 1 when they differ"))
    d.add_argument("file", nargs="?", help="TOML parameter file (default: compare with the schema defaults)")
    d.add_argument("--json", action="store_true", help="print [{name, board, other}] as JSON")
    d.set_defaults(func=run_diff)

    df = common(ps.add_parser("defaults", help="every parameter back to its default (RAM; `save` to persist)"))
    df.set_defaults(func=run_defaults)
    return p


def _split(assignments):
    if len(assignments) == 2 and "=" not in assignments[0] and "=" not in assignments[1]:
        return {assignments[0]: assignments[1]}
    out = {}
    for a in assignments:
        name, eq, value = a.partition("=")
        if not eq or not name or not value:
            raise BikectlError(f"expected NAME=VALUE (or one NAME VALUE pair), got {a!r}")
        out[name.strip()] = value
    return out


def _table(values):
    from ..protocol import SCHEMA
    from ..params import format_value
    rows = []
    for name, v in values.items():
        pd = SCHEMA.param(name)
        mark = "" if format_value(pd, v) == format_value(pd, pd.default) else "  (default %s)" % format_value(pd, pd.default)
        rows.append(f"{name:<22} {format_value(pd, v)!s:>12} {pd.unit}{mark}")
    return "\n".join(rows)


def run_get(args):
    from .. import params
    for n in args.names:
        params.lookup(n)
    with connect(args.port, reset=args.reset) as link:
        if args.names:
            values = {n: params.get(link, n) for n in args.names}
        else:
            values = params.get_all(link)
        port = link.port.name
    if args.toml:
        stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
        params.write_toml(args.toml, values, header=[f"read from {port} at {stamp}"])
        print(f"wrote {len(values)} parameters to {args.toml}")
    elif args.json:
        from ..protocol import SCHEMA
        print(json.dumps({n: params.format_value(SCHEMA.param(n), v) for n, v in values.items()}))
    else:
        print(_table(values))
    return 0


def run_set(args):
    from .. import params
    from ..protocol import SCHEMA
    wanted = params.check_all(_split(args.assignments))
    with connect(args.port, reset=args.reset) as link:
        for name, v in wanted.items():
            stored = params.set_param(link, name, v)
            print(f"{name} = {params.format_value(SCHEMA.param(name), stored)}")
        if args.save:
            params.save(link)
            print("saved to EEPROM")
    return 0


def run_save(args):
    from .. import params
    with connect(args.port, reset=args.reset) as link:
        params.save(link)
    print("saved the parameters to the board's EEPROM")
    return 0


def run_defaults(args):
    from .. import params
    with connect(args.port, reset=args.reset) as link:
        params.load_defaults(link)
    print("every parameter is back to its default (RAM only: `bikectl params save` to keep them)")
    return 0


def run_load(args):
    from .. import params
    from ..protocol import SCHEMA
    values = params.read_toml(args.file)
    with connect(args.port, reset=args.reset) as link:
        changes, same = params.apply(link, values)
        for c in changes:
            pd = SCHEMA.param(c.name)
            print(f"{c.name}: {params.format_value(pd, c.old)} -> {params.format_value(pd, c.new)}")
        print(f"{len(changes)} changed, {len(same)} already as in {args.file}")
        if args.save:
            params.save(link)
            print("saved to EEPROM")
    return 0


def run_diff(args):
    from .. import params
    from ..protocol import SCHEMA
    other = params.read_toml(args.file) if args.file else params.defaults()
    label = args.file or "defaults"
    with connect(args.port, reset=args.reset) as link:
        board = params.get_all(link)
    if args.file:  # only the names the file lists
        board = {k: v for k, v in board.items() if k in other}
    rows = params.diff(board, other)
    if args.json:
        print(json.dumps([{"name": n, "board": params.format_value(SCHEMA.param(n), a),
                           "other": params.format_value(SCHEMA.param(n), b)} for n, a, b in rows]))
    elif not rows:
        print(f"the board matches {label} ({len(other)} parameters)")
    else:
        print(f"{'parameter':<22} {'board':>12} {label:>12}")
        for n, a, b in rows:
            pd = SCHEMA.param(n)
            print(f"{n:<22} {params.format_value(pd, a)!s:>12} {params.format_value(pd, b)!s:>12}")
    return 1 if rows else 0
