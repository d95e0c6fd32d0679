"""Benchmark of the live plot: frames drawn per second while 500 Hz TELEMETRY streams in.

Synthetic TELEMETRY frames (a decaying roll oscillation with noise) arrive on the wall clock at `rate_hz`;
each loop decodes what has arrived through the real host codec and FrameTap (logging into a real file),
appends it to the TelemetryBuffer and draws the real LivePlot (blitting) on the Agg backend, as fast as
it can. Printed: frames drawn per second (required >= 30 with 500 Hz data and 8 channels), telemetry
frames decoded, full redraws. Run: `bikectl bench monitor [--seconds S] [--channels N] [--json]`."""
from __future__ import annotations

import math
import os
import random
import tempfile
import time

from .liveplot import PLOTTABLE, LivePlot, TelemetryBuffer
from .logs import FrameTap, LogWriter
from .monitor import status_line
from .protocol.codec import FrameDecoder, encode

REQUIRED_FPS = 30.0


class _BytesPort:
    """What FrameTap reads: the bytes that have 'arrived' so far (a serial port's in_waiting/read)."""

    def __init__(self):
        self.pending = bytearray()
        self.timeout = 0
        self.name = "synthetic"

    @property
    def in_waiting(self):
        return len(self.pending)

    def read(self, n):
        out = bytes(self.pending[:n])
        del self.pending[:n]
        return out


class _Source:
    """A link-shaped object: the port above and a host FrameDecoder (FrameTap needs .port and .decoder)."""

    def __init__(self):
        self.port = _BytesPort()
        self.decoder = FrameDecoder()

    @property
    def counters(self):
        return self.decoder.counters.as_dict()


def synthetic_frame(k: int, rate_hz: float, rng: random.Random) -> bytes:
    t = k / rate_hz
    phi = -18.0 * math.exp(-t / 3.0) * math.cos(2.0 * t) + rng.gauss(0, 0.05)
    delta = 12.0 * math.exp(-t / 3.0) * math.sin(2.0 * t) + rng.gauss(0, 0.1)
    return encode("TELEMETRY", seq=k & 0xFF, time_ms=int(round(1000 * t)), phi_deg=phi, phi_ref_deg=0.0,
                  gyro_rate_dps=rng.gauss(0, 5), gyro_bias_dps=-0.4, delta_deg=delta,
                  delta_ref_deg=delta * 1.1, motor_cmd=max(-1.0, min(1.0, delta / 30.0)),
                  critic_r=max(-3.0, min(3.0, -phi * 0.007)), loop_load_pct=70.0 + rng.random(),
                  status=1 | 8 | 16 | 64, mode="BALANCE", faults=0, rx_rejected=0, overruns=k // 1000)


def bench_monitor(seconds: float = 5.0, n_channels: int = 8, rate_hz: float = 500.0,
                  window_s: float = 10.0, gui: bool = False) -> dict:
    """gui: draw in a real window (TkAgg: Agg rendering plus the blit to the screen; needs a display)."""
    channels = PLOTTABLE[:n_channels]
    rng = random.Random(1)
    # pre-encode so the encoder's cost is not charged to the plot (the firmware encodes on the bike)
    n_frames = int(rate_hz * (seconds + window_s + 1))
    frames = [synthetic_frame(k, rate_hz, rng) for k in range(n_frames)]
    src = _Source()
    buf = TelemetryBuffer(channels, window_s=window_s, rate_hz=rate_hz)
    plot = LivePlot(buf, interactive=gui, title="bikectl bench monitor")
    if gui:
        import matplotlib.pyplot as plt
        plt.show(block=False)
        plot.canvas.flush_events()
    fd, log_path = tempfile.mkstemp(suffix=".bikelog")
    os.close(fd)
    os.unlink(log_path)
    try:
        with LogWriter(log_path, port="synthetic") as log:
            tap = FrameTap(src, log)
            # fill the window first: the benchmark draws full windows of 8 x 5000 samples
            k = int(rate_hz * window_s)
            src.port.pending += b"".join(frames[:k])
            for r in tap.read():
                buf.append(r.message)
            plot.draw(status_line(buf.last, src.counters))
            drawn0, full0 = plot.frames_drawn, plot.full_redraws
            t0 = time.perf_counter()
            k0 = k
            while True:
                now = time.perf_counter() - t0
                if now >= seconds:
                    break
                due = min(k0 + int(now * rate_hz), n_frames)
                if due > k:
                    src.port.pending += b"".join(frames[k:due])
                    k = due
                for r in tap.read():
                    if r.message is not None:
                        buf.append(r.message)
                plot.draw(status_line(buf.last, src.counters, f"bench"))
            wall = time.perf_counter() - t0
            log_bytes = os.path.getsize(log_path)
            # what a full redraw costs (a channel leaving its y range, a resize): axes, ticks, labels
            t1 = time.perf_counter()
            for _ in range(5):
                plot._invalidate()
                plot.draw(status_line(buf.last, src.counters, "bench"))
            full_ms = (time.perf_counter() - t1) / 5 * 1000
    finally:
        if os.path.exists(log_path):
            os.unlink(log_path)
    drawn = plot.frames_drawn - drawn0
    c = src.counters
    if c["frames_ok"] != k or c["seq_gaps"] or sum(v for n, v in c.items() if n not in ("frames_ok", "bytes_in")):
        raise RuntimeError(f"benchmark stream decoded wrong: {k} sent, counters {c}")
    return {"fps": drawn / wall, "frames_drawn": drawn, "wall_s": wall, "channels": channels,
            "telemetry_rate_hz": rate_hz, "telemetry_frames": k - k0, "window_s": window_s,
            "samples_per_line": len(buf.window()[0]), "pixel_columns": int(plot.axes[0].bbox.width), "full_redraws": plot.full_redraws - full0 - 5,
            "full_redraw_ms": full_ms,
            "log_bytes_per_s": log_bytes / (wall + window_s), "required_fps": REQUIRED_FPS,
            "backend": "TkAgg window" if gui else "Agg"}


def format_result(r: dict) -> str:
    ok = "met" if r["fps"] >= r["required_fps"] else "NOT met"
    return (f"live plot: {r['fps']:.1f} frames drawn/s with {r['telemetry_rate_hz']:.0f} Hz TELEMETRY, "
            f"{len(r['channels'])} channels ({', '.join(r['channels'])}), {r['window_s']:g} s window "
            f"({r['samples_per_line']} samples per line, drawn as min/max over {r['pixel_columns']} pixel columns), "
            f"{r['backend']}, blitting; {r['telemetry_frames']} frames decoded "
            f"and logged in {r['wall_s']:.1f} s, {r['full_redraws']} full redraws (one costs "
            f"{r['full_redraw_ms']:.0f} ms); required "
            f">= {r['required_fps']:.0f} fps: {ok}")


def bench_record(n_frames: int = 20000, chunk: int = 4096, repeats: int = 3) -> dict:
    """Frames per second through the monitor's receive path (FrameTap: split, decode, log to a real file,
    flushed per read) and back through LogReader (decode from the file), best of `repeats`."""
    rng = random.Random(2)
    data = b"".join(synthetic_frame(k, 500.0, rng) for k in range(n_frames))
    best_rec = best_read = 0.0
    with tempfile.TemporaryDirectory() as d:
        for i in range(repeats):
            path = os.path.join(d, f"bench{i}.bikelog")
            src = _Source()
            with LogWriter(path, port="synthetic") as log:
                tap = FrameTap(src, log)
                t0 = time.perf_counter()
                got = 0
                for j in range(0, len(data), chunk):
                    got += len(tap.feed(data[j:j + chunk]))
                dt = time.perf_counter() - t0
            t0 = time.perf_counter()
            from .logs import LogReader
            back = sum(1 for r in LogReader(path) if r.message is not None)
            dt_read = time.perf_counter() - t0
            if got != n_frames or back != n_frames:
                raise RuntimeError(f"recording benchmark lost frames: {got} logged, {back} read of {n_frames}")
            best_rec = max(best_rec, n_frames / dt)
            best_read = max(best_read, n_frames / dt_read)
    return {"record_frames_per_s": best_rec, "log_read_frames_per_s": best_read}
