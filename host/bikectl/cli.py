"""The `bikectl` command line: a thin layer over the library.

Each subcommand lives in its own module under `bikectl.commands` and exposes
`register(subparsers)` (adds its parser and sets `func`). The list below is the
only place that names them, so `bikectl --help` lists every command.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from . import children
from .errors import BikectlError

# Module name under bikectl.commands for each subcommand, in the order `--help` shows them.
COMMAND_MODULES = [
    "demo", "model", "sim", "envelope", "sweep", "sweep_report", "bench", "vuno", "hil", "learn", "vbike",
    "ports", "flash", "bringup", "monitor", "export", "replay", "report", "params",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bikectl",
        description="Critic neuro-fuzzy bicycle balance controller: simulate, build, flash, monitor, tune.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"bikectl.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"bikectl.commands.{name}":
                continue  # not built yet
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # SIGTERM / SIGHUP unwind like Ctrl-C; the command's children are stopped on the way out
        with children.command_scope():
            rc = args.func(args)
    except BikectlError as exc:
        print(f"bikectl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        why = f"terminated ({exc.args[0]})" if isinstance(exc, children.Terminated) else "interrupted"
        print(f"bikectl {args.command}: {why}", file=sys.stderr)
        return children.exit_code(exc)
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
