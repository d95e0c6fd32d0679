"""`bikectl monitor`: live TELEMETRY plots, status, link health, recording and control (bikectl.monitor)."""
from __future__ import annotations

import os
import sys

from ..errors import BikectlError

HELP = "live telemetry plots, status and faults by name, frame loss / CRC counts, recording, arm/mode/reference"


def register(sub):
    from ..monitor import KEYS
    from ..protocol.codec import SCHEMA
    from ..vbike_control import KEYS as VBIKE_KEYS
    p = sub.add_parser("monitor", help=HELP, description=HELP,
                       epilog="keys in the window: " + ", ".join(f"{k} {v}" for k, v in KEYS.items())
                       + "; on a virtual bike (bikectl vbike) also: " + ", ".join(f"{k} {v}" for k, v in VBIKE_KEYS.items()))
    p.add_argument("--port", help="serial port or pyserial URL (default: the single likely UNO, see bikectl ports)")
    p.add_argument("--baud", type=int, default=SCHEMA.baud, help=f"baud rate (default {SCHEMA.baud})")
    p.add_argument("--reset", action="store_true",
                   help="reset the board first (by default opening the port leaves it running)")
    p.add_argument("--channels", help="TELEMETRY channels to plot, comma separated (default: "
                   "phi_deg,phi_ref_deg,delta_deg,delta_ref_deg,motor_cmd,critic_r)")
    p.add_argument("--record", metavar="FILE", help="record every frame to FILE (a new file; docs/host.md)")
    p.add_argument("--headless", action="store_true",
                   help="no window: record and print the status every second (Agg; --png saves the plot)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: Ctrl-C / close)")
    p.add_argument("--window", type=float, default=10.0, metavar="S", help="seconds shown (default 10)")
    p.add_argument("--png", metavar="FILE", help="save the plot as PNG at the end")
    g = p.add_argument_group("control (sent once, after the handshake, in this order)")
    g.add_argument("--clear-faults", action="store_true", help="CLEAR_FAULTS")
    g.add_argument("--disarm", action="store_true", help="DISARM")
    g.add_argument("--mode", choices=list(SCHEMA.enums["mode"]), help="SET_MODE")
    g.add_argument("--ref", type=float, metavar="DEG",
                   help="reference: roll in TRACK (the default mode with --ref), steering angle in MANUAL")
    g.add_argument("--sine", metavar="AMP:FREQ",
                   help="TRACK a sine roll reference: amplitude deg, frequency Hz, around --ref (e.g. 5:0.5)")
    g.add_argument("--reset-adaptation", action="store_true", help="RESET_ADAPTATION (consequents back to the table)")
    g.add_argument("--arm", action="store_true", help="ARM, once IMU_OK and CALIBRATED (waits up to --ready-timeout)")
    g.add_argument("--ready-timeout", type=float, default=10.0, metavar="S", help="for --arm (default 10)")
    p.set_defaults(func=run)
    return p


def open_link(port, baud, reset=False):
    from ..connection import connect
    return connect(port, baud=baud, handshake=False, reset=reset)


def control_plan(args) -> list:
    """The COMMANDs the flags ask for, as (command, fields), in the order they are sent."""
    if args.arm and args.disarm:
        raise BikectlError("--arm and --disarm together: choose one")
    if args.ref is not None and args.mode not in (None, "TRACK", "MANUAL"):
        raise BikectlError(f"--ref is the TRACK roll reference or the MANUAL steering angle, not for mode {args.mode}")
    sine = parse_sine(args.sine) if args.sine else None
    if sine and args.mode not in (None, "TRACK"):
        raise BikectlError(f"--sine is a TRACK reference, not for mode {args.mode}")
    plan = []
    if args.clear_faults:
        plan.append(("CLEAR_FAULTS", {}))
    if args.disarm:
        plan.append(("DISARM", {}))
    if sine:
        plan.append(("SET_MODE", dict(mode="TRACK", shape="SINE", ref_deg=args.ref or 0.0, amplitude_deg=sine[0],
                                      freq_hz=sine[1])))
    elif args.mode is not None or args.ref is not None:
        mode = args.mode or "TRACK"
        plan.append(("SET_MODE", dict(mode=mode, shape="CONSTANT", ref_deg=args.ref or 0.0)))
    if args.reset_adaptation:
        plan.append(("RESET_ADAPTATION", {}))
    if args.arm:
        plan.append(("ARM", {}))
    return plan


def parse_sine(text: str) -> tuple:
    try:
        amp, freq = (float(v) for v in text.split(":"))
    except ValueError:
        raise BikectlError(f"--sine takes AMPLITUDE_DEG:FREQ_HZ, e.g. 5:0.5; got {text!r}") from None
    if not (freq > 0 and amp >= 0):
        raise BikectlError(f"--sine {text}: the frequency must be > 0 Hz and the amplitude >= 0 deg")
    return amp, freq


def run(args) -> int:
    from ..liveplot import LivePlot, TelemetryBuffer, parse_channels
    from ..monitor import KEYS, Monitor
    from ..vbike_control import KEYS as VBIKE_KEYS, find_vbike
    channels = parse_channels(args.channels)
    plan = control_plan(args)
    if args.duration is not None and not args.duration > 0:
        raise BikectlError(f"--duration must be > 0 s, got {args.duration}")
    if args.record and os.path.exists(args.record):
        raise BikectlError(f"{args.record} exists: give another file name (a log is never overwritten)")
    plot = None
    if not args.headless or args.png:
        plot = LivePlot(TelemetryBuffer(channels, window_s=args.window), interactive=not args.headless,
                        title="bikectl monitor", control_keys=list(KEYS) + list(VBIKE_KEYS))
    link = open_link(args.port, args.baud, args.reset)
    port_name = getattr(link.port, "name", None) or args.port or ""
    try:
        vbike = find_vbike(str(port_name))
        with Monitor(link, channels, record=args.record, port_name=str(port_name), window_s=args.window,
                     buffer=plot.buffer if plot is not None else None, vbike=vbike) as mon:
            v = mon.handshake()
            if vbike is not None:
                print(f"{port_name}: a virtual bike (keys " + ", ".join(f"{k} {w}" for k, w in VBIKE_KEYS.items())
                      + ")", file=sys.stderr)
            print(f"{port_name}: firmware {v.fw_major}.{v.fw_minor}.{v.fw_patch} "
                  f"({mon_enum('variant', v.variant)}), {v.loop_rate_hz} Hz loop, parameters from "
                  f"{mon_enum('param_source', v.param_source)}" + (f"; recording {args.record}" if args.record else ""),
                  file=sys.stderr)
            for command, fields in plan:
                if command == "ARM":
                    mon.wait_ready(args.ready_timeout)
                mon.command(command, **fields)
                args_text = "".join(f" {k}={v}" for k, v in fields.items())
                print(f"{command}{args_text}: ok", file=sys.stderr)
            mon.run(args.duration, plot=plot, draw_hz=30.0 if not args.headless else 2.0)
            if plot is not None and args.png:
                plot.draw(mon.status(), force_status=True)
                plot.save(args.png)
            c = link.counters
            print(f"frames {c['frames_ok']}, lost {c['seq_gaps']}, CRC errors {c['crc_errors']}, rejected "
                  f"{c['cobs_errors'] + c['bad_length'] + c['unknown_id'] + c['oversized']}, sent {c['frames_sent']}"
                  + (f"; log {args.record} ({mon.log.records} records)" if args.record else "")
                  + (f"; plot: {plot.frames_drawn} frames drawn" if plot is not None else "")
                  + (f"; figure {args.png}" if args.png else ""))
    finally:
        link.close()
    return 0


def mon_enum(enum, value):
    from ..protocol.codec import SCHEMA
    return SCHEMA.enum_name(enum, value)
