#!/usr/bin/env python3
"""The README's screenshot: `bikectl monitor` live on a virtual bike, on a private X server (Xvfb).

    .venv/bin/python scripts/vbike_screenshot.py [--out docs/vbike_monitor.png] [--ride 8] [--push 10]

Starts Xvfb (its framebuffer kept as an XWD file: -fbdir), `bikectl vbike` (10 km/h from -10 deg), and
`bikectl monitor --arm` in a window on that display; pushes the bike once (the side channel, as
`bikectl vbike --pty P --push NM` does) while it rides; after --ride seconds of bike time reads the
framebuffer, crops it to the monitor's window and writes the PNG. Everything it started is stopped on the way
out. Needs what scripts/setup.sh installs (xvfb, python3-tk); no other tool.
"""
from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO / "host"), str(REPO)]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "host"), str(REPO)]))
ENV.pop("MPLBACKEND", None)
SCENARIO = """name = "screenshot"
description = "10 km/h from -10 deg"
speed_kmh = 10.0
phi0_deg = -10.0
duration_s = 60.0
"""


def read_xwd(path: Path):
    """An XWD file (Xvfb -fbdir writes its screen as one) as an RGB numpy array. ZPixmap, 24/32 bits only."""
    import numpy as np
    data = path.read_bytes()
    header_size, version, fmt, depth, width, height = struct.unpack(">6I", data[:24])
    fields = struct.unpack(">25I", data[:100])
    byte_order, bits_per_pixel, bytes_per_line = fields[7], fields[11], fields[12]
    ncolors = fields[19]
    if version != 7 or fmt != 2 or bits_per_pixel != 32:
        raise SystemExit(f"{path}: an XWD this script does not read (version {version}, format {fmt}, "
                         f"{bits_per_pixel} bits per pixel)")
    start = header_size + 12 * ncolors
    raw = np.frombuffer(data, dtype=np.uint8, count=height * bytes_per_line, offset=start)
    px = raw.reshape(height, bytes_per_line)[:, :width * 4].reshape(height, width, 4)
    return px[:, :, [2, 1, 0]] if byte_order == 0 else px[:, :, [1, 2, 3]]   # LSBFirst: B G R X


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(REPO / "docs" / "vbike_monitor.png"))
    ap.add_argument("--ride", type=float, default=8.0, help="seconds of bike time before the screenshot")
    ap.add_argument("--push", type=float, default=10.0, help="N m, 0.2 s, halfway through the ride (0: none)")
    args = ap.parse_args()
    from bikectl.vbike_control import find_vbike
    started = []
    tmp = Path(tempfile.mkdtemp(prefix="vbike-shot-"))
    try:
        r, w = os.pipe()
        xvfb = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1024x800x24", "-fbdir", str(tmp), "-nocursor",
                                 "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        started.append(xvfb)
        os.close(w)
        display = ":" + os.read(r, 16).decode().strip()
        env = dict(ENV, DISPLAY=display)
        (tmp / "bike.toml").write_text(SCENARIO)
        pty = tmp / "bike"
        bike = subprocess.Popen([sys.executable, "-m", "bikectl.cli", "vbike", str(tmp / "bike.toml"), "--pty", str(pty)],
                                env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        started.append(bike)
        if bike.stdout.readline().strip() != str(pty):
            raise SystemExit("the virtual bike did not start")
        client = find_vbike(str(pty))
        mon = subprocess.Popen([sys.executable, "-m", "bikectl.cli", "monitor", "--port", str(pty), "--arm",
                                "--channels", "phi_deg,phi_ref_deg,delta_deg,delta_ref_deg,motor_cmd,critic_r"],
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        started.append(mon)
        pushed = args.push == 0
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            if mon.poll() is not None:
                raise SystemExit(f"the monitor ended: {mon.stderr.read()[-2000:]}")
            st = client.status()
            ride = st["ride_s"] or 0.0
            if not pushed and ride >= args.ride / 2:
                client.push(args.push, 0.2)
                pushed = True
            if ride >= args.ride:
                break
            time.sleep(0.05)
        time.sleep(1.0)       # the status line redraws 4 times a second, the plot 30
        img = read_xwd(tmp / "Xvfb_screen0")
        # the window: the bounding box of what is not the root's black
        import numpy as np
        rows = np.flatnonzero(img.max(axis=(1, 2)) > 0)
        cols = np.flatnonzero(img.max(axis=(0, 2)) > 0)
        if not len(rows):
            raise SystemExit("the screen is black: the monitor's window never appeared")
        crop = img[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
        from PIL import Image
        out = Path(args.out)
        Image.fromarray(np.ascontiguousarray(crop)).save(out, optimize=True)
        print(f"{out}: {crop.shape[1]} x {crop.shape[0]} px, after {ride:.1f} s of ride"
              + (f", pushed {args.push:g} N m" if args.push else ""))
        return 0
    finally:
        for p in reversed(started):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(20)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


if __name__ == "__main__":
    sys.exit(main())
