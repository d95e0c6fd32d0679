"""Benchmark: frames per second through the host decoder (COBS + CRC + unpack + scaling).

Run: python -m bikectl.protocol.bench [--frames N]. The requirement is at least 20x the highest
telemetry rate (500 Hz), i.e. 10,000 frames/s, so the codec is never the bottleneck of a live plot."""
from __future__ import annotations

import argparse
import time

from .codec import FrameDecoder, encode

REQUIRED_FPS = 20 * 500


def telemetry_stream(n: int) -> bytes:
    frames = []
    for k in range(n):
        frames.append(encode("TELEMETRY", seq=k & 0xFF, time_ms=2 * k, phi_deg=-18.0 + 0.001 * k,
                             phi_ref_deg=0.0, gyro_rate_dps=12.5, gyro_bias_dps=-0.4, delta_deg=3.2,
                             delta_ref_deg=4.1, motor_cmd=-0.25, critic_r=0.05, loop_load_pct=37.5,
                             status=1 | 8 | 16, mode="BALANCE", faults=0, rx_rejected=0, overruns=0))
    return b"".join(frames)


def bench_decode(n_frames: int = 50000, chunk: int = 4096, repeats: int = 3) -> float:
    """Best-of-`repeats` decoded frames per second, fed in `chunk`-byte reads like a serial port."""
    data = telemetry_stream(n_frames)
    best = 0.0
    for _ in range(repeats):
        dec = FrameDecoder()
        t0 = time.perf_counter()
        got = 0
        for i in range(0, len(data), chunk):
            got += len(dec.feed(data[i:i + chunk]))
        dt = time.perf_counter() - t0
        if got != n_frames or dec.counters.rejected:
            raise RuntimeError(f"benchmark stream decoded wrong: {got} of {n_frames}, {dec.counters}")
        best = max(best, got / dt)
    return best


def bench_encode(n_frames: int = 20000) -> float:
    t0 = time.perf_counter()
    telemetry_stream(n_frames)
    return n_frames / (time.perf_counter() - t0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=50000)
    a = ap.parse_args(argv)
    fps = bench_decode(a.frames)
    print(f"host codec decode: {fps:,.0f} TELEMETRY frames/s (35-byte frames, fed in 4 KiB reads) = "
          f"{fps / 500:.0f}x the 500 Hz telemetry rate (required: 20x = {REQUIRED_FPS:,}/s)")
    print(f"host codec encode: {bench_encode():,.0f} TELEMETRY frames/s")
    return 0 if fps >= REQUIRED_FPS else 1


if __name__ == "__main__":
    raise SystemExit(main())
