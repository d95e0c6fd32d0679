"""`bikectl flash`: build the firmware and upload it through the UNO's bootloader (library: bikectl.flash)."""
from __future__ import annotations

import sys

HELP = "build the firmware with PlatformIO and upload it to the UNO (avrdude through optiboot), verified"


def register(sub):
    from ..flash import DEFAULT_ATTEMPTS, ENVS, UPLOAD_BAUD
    p = sub.add_parser("flash", help=HELP, description=HELP + "; then checks that the new firmware answers "
                       "the handshake. Works with the virtual UNO: bikectl vuno --bootloader, then --port /dev/pts/N.")
    p.add_argument("--env", choices=ENVS, default="uno", help="firmware to build: uno (the bike) or uno_hil "
                                                              "(hardware-in-the-loop); default uno")
    p.add_argument("--port", help="serial port (default: the single likely UNO)")
    p.add_argument("--hex", metavar="FILE", help="upload this Intel HEX instead of building")
    p.add_argument("--no-build", action="store_true", help="upload the HEX of the last build of --env")
    p.add_argument("--no-verify", action="store_true", help="skip avrdude's read-back verify")
    p.add_argument("--no-check", action="store_true", help="skip the handshake with the new firmware")
    p.add_argument("--upload-baud", type=int, default=UPLOAD_BAUD,
                   help=f"bootloader baud rate (default {UPLOAD_BAUD}, optiboot; 57600 for old bootloaders)")
    p.add_argument("--attempts", type=int, default=DEFAULT_ATTEMPTS,
                   help=f"avrdude sync attempts, about 6 s each without an answer (default {DEFAULT_ATTEMPTS})")
    p.add_argument("--avrdude", metavar="PATH", help="avrdude executable (default: avrdude on PATH)")
    p.add_argument("-v", "--verbose", action="store_true", help="print avrdude's output")
    p.set_defaults(func=run)
    return p


class _Bar:
    """One line per phase; redrawn in place on a terminal, printed once at the end otherwise."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.phase = None

    def __call__(self, phase, frac):
        if phase != self.phase:
            if self.phase is not None and self.tty:
                self.stream.write("\n")
            self.phase, self.done = phase, False
        if self.done:
            return
        self.done = frac >= 1.0
        if self.tty or self.done:
            n = int(frac * 30)
            start = "\r" if self.tty else ""
            self.stream.write(f"{start}{phase:<10} [{'#' * n}{'.' * (30 - n)}] {frac * 100:3.0f}%")
            if not self.tty:
                self.stream.write("\n")
            self.stream.flush()

    def end(self):
        if self.phase is not None and self.tty:
            self.stream.write("\n")


def run(args):
    from ..errors import BikectlError
    from ..flash import FlashError, build_and_upload
    from ..protocol import SCHEMA
    if args.hex and args.no_build:
        raise BikectlError("--hex and --no-build exclude each other")
    bar = _Bar()
    try:
        res = build_and_upload(args.env, args.port, bar, hex_path=args.hex, build=not args.no_build,
                               check=not args.no_check, avrdude=args.avrdude, baud=args.upload_baud,
                               verify=not args.no_verify, attempts=args.attempts)
    except FlashError as e:
        bar.end()
        if args.verbose and e.output:
            print(e.output, file=sys.stderr)
        raise
    bar.end()
    up = res.upload
    if args.verbose:
        print(up.output, file=sys.stderr)
    if res.build is not None:
        print(res.build.summary())
    verified = f", {up.bytes_verified} verified" if up.bytes_verified else " (not verified)"
    print(f"flashed {up.hex} to {up.port}: {up.bytes_written} bytes written{verified}, {up.seconds:.1f} s")
    v = res.version
    if v is not None:
        print(f"firmware answers: {v.fw_major}.{v.fw_minor}.{v.fw_patch} {SCHEMA.enum_name('variant', v.variant)}, "
              f"protocol {v.protocol_version}, schema {v.schema_hash:08x}, {v.loop_rate_hz} Hz loop")
    return 0
