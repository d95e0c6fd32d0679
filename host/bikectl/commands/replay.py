"""`bikectl replay LOG`: plot a log as if live, with the monitor's plotting code."""
from __future__ import annotations

import sys
import time

HELP = "plot a recorded log as if live (the monitor's plot), at --speed times the recorded pace"


def register(sub):
    p = sub.add_parser("replay", help=HELP, description=HELP)
    p.add_argument("log", help="a log recorded by `bikectl monitor --record`")
    p.add_argument("--speed", type=float, default=1.0, help="times the recorded pace (default 1; 0 = as fast as possible)")
    p.add_argument("--channels", help="TELEMETRY channels, comma separated (default: "
                   "phi_deg,phi_ref_deg,delta_deg,delta_ref_deg,motor_cmd,critic_r)")
    p.add_argument("--window", type=float, default=10.0, metavar="S", help="seconds shown (default 10)")
    p.add_argument("--headless", action="store_true", help="no window: draw on the Agg backend (with --png)")
    p.add_argument("--png", metavar="FILE", help="save the last picture as PNG")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    from ..liveplot import LivePlot, TelemetryBuffer, parse_channels
    from ..logs import LogReader
    from ..monitor import replay
    channels = parse_channels(args.channels)
    LogReader(args.log)    # a bad log is reported before a window opens
    buf = TelemetryBuffer(channels, window_s=args.window)
    plot = LivePlot(buf, interactive=not args.headless, title=f"bikectl replay {args.log}")
    r = replay(args.log, channels, speed=args.speed, plot=plot)
    if args.png:
        plot.save(args.png)
    c = r["counters"]
    print(f"replayed {r['telemetry_frames']} TELEMETRY frames in {r['wall_s']:.1f} s; log: frames {c['frames_ok']}, "
          f"lost {c['seq_gaps']}, CRC errors {c['crc_errors']}" + (f"; figure: {args.png}" if args.png else ""))
    if not args.headless:
        print("end of the log: close the window (or q, Ctrl-C) to quit", file=sys.stderr)
        while not plot.closed:       # keep the last picture up; a Python loop, so Ctrl-C works at once
            plot.canvas.flush_events()
            time.sleep(0.05)
    return 0
