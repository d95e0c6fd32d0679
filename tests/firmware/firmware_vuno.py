"""Helpers of the bike-firmware tests on the virtual UNO: build the repository's firmware (a private copy
of the tree, so parallel builds by others never race), and drive it in lockstep with a pyserial link on
the vuno's pty, one control tick per round trip, with a live-looking MPU6050 (noise on every word)."""
from __future__ import annotations

import math
import random
import shutil
import time
from pathlib import Path

import serial

from bikectl.build import build
from bikectl.protocol import SCHEMA, FrameDecoder, encode
from hil_sim.vuno import VirtualUno

REPO = Path(__file__).resolve().parents[2]
F_CPU = 16_000_000
TICK_CYCLES = F_CPU // 500      # the tests' 500 Hz loop (set at boot: the bike build's default is 1 kHz)
LSB_G = 16384


def build_firmware(env: str, dest: Path):
    """Build `env` from a copy of platformio.ini + firmware/ under dest; returns the BuildResult."""
    proj = dest / env
    if proj.exists():
        shutil.rmtree(proj)
    proj.mkdir(parents=True)
    shutil.copy(REPO / "platformio.ini", proj / "platformio.ini")
    shutil.copytree(REPO / "firmware", proj / "firmware", ignore=shutil.ignore_patterns(".pio", "bench"))
    return build(env, proj)


def imu_counts(phi_deg: float, rng: random.Random, gx_bias: int = 20, frozen=None):
    """Raw MPU6050 words of a bike leaning phi_deg, at rest (as hil_sim.sensors)."""
    phi = math.radians(phi_deg)
    ay = int(round(LSB_G * math.sin(phi))) + rng.randint(-8, 8)   # hil_sim.sensors: ay = +g sin(phi)
    az = int(round(LSB_G * math.cos(phi))) + rng.randint(-8, 8)
    return (rng.randint(-8, 8), ay, az, -1500 + rng.randint(-3, 3),
            gx_bias + rng.randint(-3, 3), rng.randint(-3, 3), rng.randint(-3, 3))


class Bike:
    """The bike firmware on a virtual UNO, in lockstep, with the serial link open."""

    def __init__(self, elf, eeprom_file=None, who_am_i=0x68, seed=1, bootloader=False, loop_rate_hz=500):
        """loop_rate_hz: the rate boot() sets (with the outer decimation and TELEMETRY divider that keep
        the outer loop and TELEMETRY at 100 Hz), and the lockstep period: one IMU sample per control tick.
        None: the firmware's own default, stepped at 500 Hz."""
        self.uno = VirtualUno(elf, eeprom_file=eeprom_file, who_am_i=who_am_i, bootloader=bootloader)
        self.rate = loop_rate_hz
        self.tick_cycles = F_CPU // (loop_rate_hz or 500)
        self.ser = serial.Serial(self.uno.port, 500000, timeout=0)
        self.dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "from_fw"])
        self.rng = random.Random(seed)
        self.msgs = []
        self.seq = 0
        self.phi_deg = 0.0
        self.encoder = 0
        self.imu_frozen = None
        self.last_step = None

    def close(self):
        try:
            self.ser.close()
        finally:
            self.uno.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- time
    def ticks(self, n: int, cycles: int = None):
        """n control periods, a fresh IMU sample and the encoder target before each."""
        cycles = cycles or self.tick_cycles
        for _ in range(n):
            imu = self.imu_frozen or imu_counts(self.phi_deg, self.rng)
            self.last_step = self.uno.step(cycles, imu=imu, encoder=self.encoder)
            self._read()
        return self.last_step

    def seconds(self, s: float):
        return self.ticks(int(round(s * F_CPU / self.tick_cycles)))

    def _read(self):
        n = self.ser.in_waiting
        if n:
            self.msgs += self.dec.feed(self.ser.read(n))

    def drain(self, settle_s=0.02):
        time.sleep(settle_s)
        self._read()

    # -- link
    def send(self, name, **fields):
        self.ser.write(encode(name, seq=self.seq, **fields))
        self.ser.flush()
        self.seq = (self.seq + 1) & 0xFF

    def take(self, name=None):
        """Messages received so far (of one name), removed from the inbox."""
        got = [m for m in self.msgs if name is None or m.name == name]
        self.msgs = [m for m in self.msgs if not (name is None or m.name == name)]
        return got

    def request(self, name, reply=("ACK", "ERROR", "PARAM_VALUE"), max_ticks=50, **fields):
        """Send a request and run ticks until its reply comes; returns the reply message."""
        self.take_replies()
        self.send(name, **fields)
        deadline = time.monotonic() + 3.0   # the pty delivers on wall time: a loaded host is late
        n = 0
        while n < max_ticks or time.monotonic() < deadline:
            self.ticks(1)
            n += 1
            for m in self.msgs:
                if m.name in reply:
                    self.msgs.remove(m)
                    return m
        raise AssertionError(f"no reply to {name} within {max_ticks} ticks; inbox {self.msgs[-5:]}")

    def wait_for(self, name, max_ticks=20, cycles=None):
        """Run ticks until a message `name` arrives (the pty delivers on wall time); returns the last one."""
        for _ in range(max_ticks):
            self.ticks(1, cycles=cycles)
            got = self.take(name)
            if got:
                return got[-1]
        raise AssertionError(f"no {name} within {max_ticks} ticks")

    def wait_for_reset(self, max_ticks=300):
        """Run ticks until a VERSION (the first frame after every reset) arrives; returns it, and drops what
        came before it: the old run's frames (a TELEMETRY leaves one tick after its due tick, and the pty
        delivers on wall time, so some may arrive after the command that reset the board)."""
        for _ in range(max_ticks):
            self.ticks(1)
            at = [i for i, m in enumerate(self.msgs) if m.name == "VERSION"]
            if at:
                v = self.msgs[at[-1]]
                self.msgs = self.msgs[at[-1] + 1:]
                return v
        raise AssertionError(f"no VERSION within {max_ticks} ticks")

    def until(self, pred, max_ticks=500):
        """Run ticks until the newest TELEMETRY satisfies pred (telemetry reaches the host on wall time, so
        the newest one may lag the simulation by a few frames); returns it, or the last one seen."""
        t = None
        for _ in range(max_ticks):
            self.ticks(1)
            tel = [m for m in self.msgs if m.name == "TELEMETRY"]
            if tel:
                t = tel[-1]
                if pred(t):
                    return t
        return t

    def take_replies(self):
        self.msgs = [m for m in self.msgs if m.name not in ("ACK", "ERROR", "PARAM_VALUE")]

    def telemetry(self):
        return self.take("TELEMETRY")

    def last_telemetry(self):
        t = [m for m in self.msgs if m.name == "TELEMETRY"]
        assert t, "no TELEMETRY received"
        return t[-1]

    def boot(self, settle_ticks=10):
        """Run until the firmware has booted on the open port (the open resets it) and sent VERSION."""
        deadline = time.monotonic() + 5.0   # the pty delivers on wall time: a loaded host is late
        n = 0
        while n < 200 or time.monotonic() < deadline:
            self.ticks(1)
            n += 1
            if any(m.name == "VERSION" for m in self.msgs):
                self.ticks(settle_ticks)
                v = [m for m in self.msgs if m.name == "VERSION"][0]
                if self.rate and v.loop_rate_hz != self.rate:
                    self.set_loop_rate(self.rate)
                return v
        raise AssertionError(f"no VERSION after boot; stderr: {self.uno.stderr[-400:]}")

    def calibrate(self):
        """Boot, then hold still until CALIBRATED (256 samples at 500 Hz)."""
        v = self.boot()
        for _ in range(60):
            self.ticks(10)
            t = [m for m in self.msgs if m.name == "TELEMETRY"]
            if t and t[-1].status & 16:
                return v
        raise AssertionError(f"never calibrated: {self.msgs[-3:]}")

    def param_id(self, name):
        return SCHEMA.param(name).id

    def set_params(self, **values):
        for name, v in values.items():
            r = self.request("PARAM_SET", param_id=self.param_id(name), value=float(v))
            assert r.name == "PARAM_VALUE", (name, v, r)

    def set_loop_rate(self, rate_hz: int, telemetry_hz: int = 100):
        """loop_rate_hz with the outer loop at 100 Hz (10 ms) and TELEMETRY at telemetry_hz (disarmed only).
        The divider first when it goes down, so that TELEMETRY never exceeds 500 Hz on the way."""
        div = rate_hz // telemetry_hz
        self.set_params(telemetry_divider=max(div, 2 if rate_hz > 500 else 1))
        self.set_params(loop_rate_hz=rate_hz, outer_decimation=rate_hz // 100, telemetry_divider=div)
        self.tick_cycles = F_CPU // rate_hz


# The 1 kHz loop's targets (issue 13 item 3): armed, TELEMETRY at 500 Hz, compensated accelerometer roll,
# the critic adapting, over 60 simulated seconds.
TARGET_CPU_LOAD = 0.60          # cycles inside the control tick (region 1) / cycles of the armed stretch
TARGET_LONGEST_TICK = 0.80      # of the period
TARGET_OVERRUNS = 0


class SerialBike:
    """The bike firmware on a virtual UNO with the simulated-time serial channel (docs/vuno.md): frames enter
    the UART at the cycle they are sent, at the line rate, and every reply carries the cycle of its
    delimiter, so a run is deterministic to the cycle. A noisy IMU sample before every 2 ms of time."""

    def __init__(self, elf, eeprom_file=None, seed=1):
        self.uno = VirtualUno(elf, eeprom_file=eeprom_file)
        self.uno.serial_on()
        self.dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "from_fw"])
        self.rng = random.Random(seed)
        self.msgs = []      # (delimiter cycle, Message), in order
        self.seq = 0
        self._pending = b""

    def close(self):
        self.uno.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _collect(self):
        out = self.uno.serial_recv()
        self._pending += out.data                # a frame may be cut between two collections
        for cyc in out.delimiter_cycles:         # one frame (or empty run) per delimiter
            end = self._pending.index(b"\x00") + 1
            for m in self.dec.feed(self._pending[:end]):
                self.msgs.append((cyc, m))
            self._pending = self._pending[end:]

    def run(self, cycles: int):
        """Run `cycles` in 2 ms steps, a fresh IMU sample before each."""
        while cycles > 0:
            n = min(cycles, TICK_CYCLES)
            self.uno.step(n, imu=imu_counts(0.0, self.rng), encoder=0)
            cycles -= n
        self._collect()

    def frame(self, name, **fields) -> bytes:
        f = encode(name, seq=self.seq, **fields)
        self.seq = (self.seq + 1) & 0xFF
        return f

    def send(self, data: bytes) -> int:
        """Queue bytes (frames) for the UART from now, at the line rate; returns the cycle."""
        at = None
        for i in range(0, len(data), 2000):
            c = self.uno.serial_send(data[i:i + 2000])
            at = c if at is None else at
        return at

    def wait_for(self, pred, max_cycles: int = 16_000_000 * 2):
        """Run until a received message satisfies pred; returns (cycle of its delimiter, message)."""
        done = 0
        while done < max_cycles:
            for cm in self.msgs:
                if pred(cm[1]):
                    self.msgs.remove(cm)
                    return cm
            self.run(TICK_CYCLES)
            done += TICK_CYCLES
        raise AssertionError(f"no such reply within {max_cycles} cycles; last: {self.msgs[-3:]}")

    def request(self, name, **fields):
        """Send one request and wait for its reply (ACK/ERROR pairing by seq; PARAM_VALUE, VERSION...)."""
        f = self.frame(name, **fields)
        seq = (self.seq - 1) & 0xFF
        self.send(f)
        req_id = SCHEMA.message(name).id

        def mine(m):
            if m.name in ("ACK", "ERROR"):
                return m.request_id == req_id and m.request_seq == seq
            return {"PARAM_GET": "PARAM_VALUE", "PARAM_SET": "PARAM_VALUE", "HELLO": "VERSION",
                    "FAULT_COUNTS_GET": "FAULT_COUNTS"}.get(name) == m.name
        return self.wait_for(mine)[1]

    def reset(self):
        """Reset the AVR (as its reset pin): a frame it was sending is cut, so what is pending is dropped."""
        self._collect()
        self._pending = b""
        self.dec.feed(b"\x00")
        self.uno.reset()

    def boot(self):
        """Run until the VERSION sent after a reset; returns it."""
        return self.wait_for(lambda m: m.name == "VERSION" and m.nonce == 0)[1]

    def value(self, name) -> float:
        r = self.request("PARAM_GET", param_id=SCHEMA.param(name).id)
        assert r.name == "PARAM_VALUE", r
        return r.value


def armed_profile(elf, seconds: float = 2.0, loop_rate_hz: int = 500, telemetry_hz: int = 100,
                  compensated: bool = False, wobble_deg: float = 0.0, sine: bool = False) -> dict:
    """The firmware armed in BALANCE at loop_rate_hz for `seconds` (the outer loop at 100 Hz; TELEMETRY at
    telemetry_hz; compensated: speed_mps and imu_height_m set, the compensated accelerometer roll; wobble:
    the bike's roll swinging +-wobble_deg at 0.5 Hz so that the critic adapts on several rules; sine: TRACK
    SINE 1 + 5 sin(2 pi 2 t) deg instead of BALANCE).

    Two views of the same armed stretch: the vuno's region profile (docs/architecture.md's GPIOR0 markers;
    `profile reset` once armed, so count, min, mean and max are the stretch's own) and the firmware's own
    overrun counter and TELEMETRY loop_load_pct (its Timer2 stamps: the longest tick of each frame's
    interval, 0.5 % of the period). Plus the CPU load and the painted stack."""
    with Bike(elf, loop_rate_hz=None) as b:
        b.boot()
        b.set_loop_rate(loop_rate_hz, telemetry_hz)
        if compensated:
            b.set_params(speed_mps=2.778, imu_height_m=0.4)   # 10 km/h, the bench's IMU height
        b.calibrate()
        assert b.request("COMMAND", command="ARM").name == "ACK"
        if sine:
            assert b.request("COMMAND", command="SET_MODE", mode="TRACK", shape="SINE", ref_deg=1.0,
                             amplitude_deg=5.0, freq_hz=2.0).name == "ACK"
        b.encoder = 40
        t0 = b.until(lambda t: t.status & 1)
        b.take()
        b.uno.profile_reset()
        c0 = b.uno.command("cycles")
        chunk = loop_rate_hz // 100          # 10 ms
        for k in range(int(round(seconds * 100))):
            if wobble_deg:
                b.phi_deg = wobble_deg * math.sin(2 * math.pi * 0.5 * k / 100)
            b.ticks(chunk)
        p = b.uno.profile()
        b.drain(0.2)
        tel = b.telemetry()
    period = F_CPU // loop_rate_hz
    window = p["cycles"] - int(c0)
    regions = {int(k): {"count": r["count"], "min": r["min"], "max": r["max"], "mean": r["mean"],
                        "total": r["total"]} for k, r in sorted(p["regions"].items(), key=lambda kv: int(kv[0]))}
    # the frames of the stretch (the last ones may still be on their way: the pty delivers on wall time); the
    # first one's interval began before the reset (its longest tick may be one the profile no longer has)
    loads = [t.loop_load_pct for t in tel[1:]]
    return {"regions": regions, "overruns": tel[-1].overruns - t0.overruns, "armed": all(t.status & 1 for t in tel),
            "adapting": all(t.status & 64 for t in tel),
            "load_pct": loads, "cpu_load": regions[1]["total"] / window, "period": period,
            "loop_rate_hz": loop_rate_hz, "telemetry_hz": telemetry_hz, "telemetry_frames": len(tel),
            "seconds": seconds, "window_cycles": window, "compensated": compensated, "wobble_deg": wobble_deg,
            # the vuno's view: a whole tick (region 1) as long as the period cannot have ended in time
            "longest_tick": regions[1]["max"] / period,
            "profile_overruns_possible": regions[1]["max"] >= period,
            # the firmware's view of the same: its longest tick (loop_load_pct, 0.5 % steps)
            "firmware_longest_tick": max(loads) / 100.0,
            "stack": p["stack"]}


def meets_targets(prof) -> dict:
    """Each 1 kHz target (TARGET_*) against a profile of armed_profile: {name: (value, limit, met)}."""
    return {"cpu_load": (prof["cpu_load"], TARGET_CPU_LOAD, prof["cpu_load"] <= TARGET_CPU_LOAD),
            "longest_tick": (prof["longest_tick"], TARGET_LONGEST_TICK, prof["longest_tick"] <= TARGET_LONGEST_TICK),
            "overruns": (prof["overruns"], TARGET_OVERRUNS, prof["overruns"] <= TARGET_OVERRUNS)}


REGION_NAMES = {1: "whole tick", 2: "MPU6050 burst on the bus", 3: "ControlStep::step", 4: "TELEMETRY build",
                5: "TELEMETRY encode + queue", 6: "waiting for the burst"}


def print_profile(prof) -> None:
    rate, period = prof["loop_rate_hz"], prof["period"]
    print(f"armed {prof['seconds']:g} s at {rate} Hz ({period:,} cycles per period), TELEMETRY at "
          f"{prof['telemetry_hz']} Hz ({prof['telemetry_frames']} frames), "
          f"{'compensated' if prof['compensated'] else 'plain'} accelerometer roll, wobble {prof['wobble_deg']:g} deg")
    print("| region | count | min | mean | max (cycles) |")
    print("|---|---|---|---|---|")
    for k, r in prof["regions"].items():
        print(f"| {k} {REGION_NAMES.get(k, '')} | {r['count']} | {r['min']:,} | {r['mean']:,.0f} | {r['max']:,} |")
    loads = prof["load_pct"]
    print(f"CPU load {100 * prof['cpu_load']:.1f} %, longest tick {100 * prof['longest_tick']:.1f} % of the period "
          f"(vuno profile of the armed stretch; the firmware's own loop_load_pct: "
          f"{100 * prof['firmware_longest_tick']:.1f} %, per frame {min(loads):g}..{max(loads):g} %), "
          f"overruns {prof['overruns']} (firmware counter; the profile "
          f"{'allows some' if prof['profile_overruns_possible'] else 'allows none'}), "
          f"armed {prof['armed']}, adapting {prof['adapting']}, "
          f"stack used {prof['stack']['used']} B, free {prof['stack']['free']} B")
    met = meets_targets(prof)
    print("targets (1 kHz, TELEMETRY 500 Hz, compensated, critic adapting): " + ", ".join(
        f"{k} {v:.3g} <= {lim:g} {'met' if ok else 'NOT MET'}" for k, (v, lim, ok) in met.items()))


def main(argv=None):
    """python tests/firmware/firmware_vuno.py [--seconds S] [--rate HZ] [--telemetry-hz HZ] [--compensated]
    [--wobble DEG] [--sine]: build `uno`, run it armed, print the loop profile."""
    import argparse
    import tempfile
    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--rate", type=int, default=1000, choices=(250, 500, 1000), help="loop_rate_hz")
    ap.add_argument("--telemetry-hz", type=int, default=100)
    ap.add_argument("--compensated", action="store_true", help="speed_mps and imu_height_m set")
    ap.add_argument("--wobble", type=float, default=0.0, help="roll swing, deg at 0.5 Hz")
    ap.add_argument("--sine", action="store_true", help="TRACK SINE 1 + 5 sin(2 pi 2 t) deg instead of BALANCE")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        r = build_firmware("uno", Path(d))
        print(r.summary())
        prof = armed_profile(r.elf, a.seconds, a.rate, a.telemetry_hz, a.compensated, a.wobble, a.sine)
    print_profile(prof)


if __name__ == "__main__":
    main()
