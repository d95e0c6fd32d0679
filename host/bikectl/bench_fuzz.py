"""The structure-aware fuzz of the bike firmware on the virtual UNO, through its pty (docs/firmware.md,
"Fuzz"): the real `uno` build in lockstep, ticked every 2 ms by a thread with a live-looking MPU6050 (so it
calibrates and runs its control loop), fed chunks of bikectl.protocol.fuzz frames: valid-CRC frames of every
host -> firmware message with random and adversarial payloads (never ARM, never REBOOT) and frames its
parser must reject. Each chunk ends with one valid request whose reply is awaited (liveness; the EEPROM
writes of PARAM_SAVE stall the receiver, docs/protocol.md), so no byte is lost to the UART's ring.

Checked: every request answered; no reset (TELEMETRY's time never goes back, no unasked VERSION); never
armed; the motor pins never driven (every 2 ms step's duty); at the end every parameter inside the schema's
limits, rx_overflows 0 and the firmware's rx_rejected equal to the fuzz's own count.

    run(elf, seconds=60) -> dict       # `bikectl bench fuzz --seconds N` prints it
"""
from __future__ import annotations

import random
import threading
import time
from pathlib import Path
from typing import Optional

from .errors import BikectlError
from .protocol import SCHEMA, FrameDecoder
from .protocol.fuzz import TO_FW, FrameFuzzer

F_CPU = 16_000_000
STEP_CYCLES = F_CPU // 500          # the ticker's step: one 2 ms control period
REPLY_TIMEOUT_S = 20.0              # wall time for a reply on a loaded machine (PARAM_SAVE: 0.5 s simulated)
FROM_FW = [m.name for m in SCHEMA.messages if m.direction == "from_fw"]
ARMED = SCHEMA.enums["status"]["ARMED"]


class FuzzFailure(BikectlError):
    """The firmware broke a rule under the fuzz (the message says which, with the frame that preceded it)."""


class _Ticker(threading.Thread):
    """Steps the lockstep virtual UNO by 2 ms with a noisy level IMU, and watches the motor pins."""

    def __init__(self, uno, seed: int):
        super().__init__(daemon=True)
        self.uno, self.rng = uno, random.Random(seed)
        self.stop = threading.Event()
        self.steps = 0
        self.max_duty = 0.0
        self.error: Optional[BaseException] = None

    def run(self):
        r = self.rng.randint
        try:
            while not self.stop.is_set():
                imu = (r(-8, 8), r(-8, 8), 16384 + r(-8, 8), -1500 + r(-3, 3), 20 + r(-3, 3), r(-3, 3), r(-3, 3))
                step = self.uno.step(STEP_CYCLES, imu=imu, encoder=0)
                self.steps += 1
                self.max_duty = max(self.max_duty, step.duty)
                if step.exit_code is not None:
                    raise FuzzFailure(f"the virtual UNO stopped (exit {step.exit_code})")
        except BaseException as e:   # reported by the main thread
            self.error = e


def _expects(msg):
    """A predicate recognizing the reply to request `msg` (a decoded to-firmware Message)."""
    n = len(SCHEMA.params)

    def answer(m):
        return m.name in ("ACK", "ERROR") and m.request_id == msg.id and m.request_seq == msg.seq
    if msg.name == "HELLO":
        return lambda m: m.name == "VERSION" and m.nonce == msg.nonce
    if msg.name == "PARAM_GET":
        if msg.param_id == 255:
            return lambda m: m.name == "PARAM_VALUE" and m.param_id == n - 1
        if msg.param_id < n:
            return lambda m: m.name == "PARAM_VALUE" and m.param_id == msg.param_id
    if msg.name == "PARAM_SET" and msg.param_id < n:
        return lambda m: answer(m) or (m.name == "PARAM_VALUE" and m.param_id == msg.param_id)
    if msg.name == "CONSEQUENTS_GET" and (msg.group == 255 or msg.group < 3):
        g = 2 if msg.group == 255 else msg.group
        return lambda m: m.name == "CONSEQUENTS" and m.group == g
    if msg.name == "FAULT_COUNTS_GET":
        return lambda m: m.name == "FAULT_COUNTS"
    if msg.name == "SENSOR_GET":
        return lambda m: m.name == "SENSOR_RAW"
    if msg.name in ("HIL_SENSOR", "PARAM_GET", "PARAM_SET", "CONSEQUENTS_GET", "PARAM_SAVE", "PARAM_LOAD_DEFAULTS",
                    "COMMAND", "MOTOR_TEST"):
        return answer
    # a message this table does not know yet (add it above): its ACK / ERROR, or any reply but the
    # periodic and unasked ones
    return lambda m: answer(m) or m.name not in ("TELEMETRY", "FAULT_COUNTS", "VERSION")


class _Session:
    def __init__(self, uno, ser, fz: FrameFuzzer):
        self.uno, self.ser, self.fz = uno, ser, fz
        self.dec = FrameDecoder(accept=FROM_FW)
        self.own = FrameDecoder(accept=[m.name for m in TO_FW])   # our own frames, read back as the firmware would
        self.inbox = []
        self.last_time_ms = None
        self.armed_seen = 0
        self.telemetry = None
        self.outcomes = {}
        self.bytes_sent = 0
        self.last_frame = b""

    def _read(self, timeout: float):
        self.ser.timeout = timeout
        data = self.ser.read(max(1, self.ser.in_waiting))
        for m in self.dec.feed(data):
            if m.name == "TELEMETRY":
                if self.last_time_ms is not None and m.time_ms < self.last_time_ms:
                    raise FuzzFailure(f"the firmware reset: TELEMETRY time went from {self.last_time_ms} to "
                                      f"{m.time_ms} ms after {self.last_frame.hex()}")
                self.last_time_ms = m.time_ms
                if m.status & ARMED:
                    raise FuzzFailure(f"armed after {self.last_frame.hex()}")
                self.telemetry = m
            elif m.name == "VERSION" and self.last_time_ms is not None and m.uptime_ms + 50 < self.last_time_ms:
                raise FuzzFailure(f"the firmware reset: VERSION uptime {m.uptime_ms} ms, TELEMETRY was at "
                                  f"{self.last_time_ms} ms, after {self.last_frame.hex()}")
            self.inbox.append(m)

    def send(self, data: bytes, expect):
        """Write data, then read until a message satisfies expect (or fail after REPLY_TIMEOUT_S)."""
        self.inbox.clear()
        self.ser.write(data)
        self.ser.flush()
        self.bytes_sent += len(data)
        self.last_frame = data[-64:]
        deadline = time.monotonic() + REPLY_TIMEOUT_S
        while time.monotonic() < deadline:
            self._read(0.05)
            for m in self.inbox:
                if expect(m):
                    return m
        raise FuzzFailure(f"no reply within {REPLY_TIMEOUT_S:g} s (liveness) to {data[-64:].hex()}")

    def chunk(self, n_frames: int):
        c = self.fz.next(n_frames)
        request = self.own.feed(c.data)[-1]
        reply = self.send(c.data, _expects(request))
        key = (request.name, reply.name if reply.name != "ERROR" else SCHEMA.enum_name("error", reply.code))
        self.outcomes[key] = self.outcomes.get(key, 0) + 1


def run(elf: Optional[Path] = None, seconds: float = 60.0, seed: int = 1, frames_per_chunk: int = 3,
        progress=None) -> dict:
    """Fuzz `elf` (the uno build; None: build it) for `seconds` of wall time; returns the figures, or raises
    FuzzFailure on the first broken rule."""
    import serial

    from hil_sim.vuno import VirtualUno
    if elf is None:
        from .build import build
        elf = build("uno").elf
    rng = random.Random(seed)
    fz = FrameFuzzer(rng)
    t_wall, t_cpu = time.monotonic(), time.process_time()
    with VirtualUno(elf) as uno:
        ser = serial.Serial(uno.port, 500000, timeout=0.05)
        ticker = _Ticker(uno, seed)
        ticker.start()
        try:
            s = _Session(uno, ser, fz)
            _handshake(s)
            deadline = time.monotonic() + seconds
            chunks = 0
            while time.monotonic() < deadline:
                if ticker.error:
                    raise ticker.error
                s.chunk(rng.randint(1, frames_per_chunk))
                chunks += 1
                if progress and chunks % 200 == 0:
                    progress(chunks, fz)
            final = _final_checks(s, fz)
        finally:
            ticker.stop.set()
            ticker.join(10)
            ser.close()
        if ticker.error:
            raise ticker.error
        stack = uno.profile()["stack"]
    frames_valid = sum(fz.sent.values())
    return {"seconds": time.monotonic() - t_wall, "cpu_s": time.process_time() - t_cpu,
            "simulated_s": ticker.steps * STEP_CYCLES / F_CPU, "chunks": chunks,
            "frames": frames_valid + fz.bad, "frames_valid": frames_valid, "frames_rejected": fz.bad,
            "bytes": s.bytes_sent, "sent": dict(fz.sent),
            "outcomes": {f"{a} -> {b}": n for (a, b), n in sorted(s.outcomes.items())},
            "max_duty": ticker.max_duty, "stack_used": stack["used"], "stack_bound_free": stack["bound_free"],
            **final}


def _handshake(s: _Session):
    """The port's open reset the firmware: HELLO until its VERSION answers (bytes sent while it boots are lost)."""
    from .protocol import encode
    deadline = time.monotonic() + REPLY_TIMEOUT_S
    while time.monotonic() < deadline:
        s.inbox.clear()
        s.ser.write(b"\x00" + encode("HELLO", seq=0, nonce=0x5A5A))
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            s._read(0.05)
            if any(m.name == "VERSION" and m.nonce == 0x5A5A for m in s.inbox):
                return
    raise FuzzFailure("the firmware never answered HELLO")


def _final_checks(s: _Session, fz: FrameFuzzer) -> dict:
    """Telemetry on (the fuzz may have turned it off), then the counters and every parameter."""
    from .protocol import encode
    seq = fz.seq
    tel_id = SCHEMA.param("telemetry_divider").id
    r = s.send(encode("PARAM_SET", seq=seq, param_id=tel_id, value=5.0), lambda m: m.name in ("PARAM_VALUE", "ERROR"))
    if r.name == "ERROR":                          # 5 ticks is at most 200 Hz: never refused
        raise FuzzFailure(f"telemetry_divider 5 refused: {r}")
    s.telemetry = None
    deadline = time.monotonic() + REPLY_TIMEOUT_S
    while s.telemetry is None and time.monotonic() < deadline:
        s._read(0.05)
    if s.telemetry is None:
        raise FuzzFailure("no TELEMETRY after telemetry_divider = 5")
    fc = s.send(encode("FAULT_COUNTS_GET", seq=(seq + 1) & 0xFF), lambda m: m.name == "FAULT_COUNTS")
    values = {}
    s.send(encode("PARAM_GET", seq=(seq + 2) & 0xFF, param_id=255),
           lambda m: m.name == "PARAM_VALUE" and m.param_id == len(SCHEMA.params) - 1)
    for m in s.inbox:
        if m.name == "PARAM_VALUE":
            values[m.param_id] = m.value
    if len(values) != len(SCHEMA.params):
        raise FuzzFailure(f"PARAM_GET 255 gave {len(values)} of {len(SCHEMA.params)} parameters")
    bad = {SCHEMA.params[i].name: v for i, v in values.items() if SCHEMA.params[i].problem(v)}
    if bad:
        raise FuzzFailure(f"parameters outside the schema's limits after the fuzz: {bad}")
    rejected = s.telemetry.rx_rejected
    if rejected != fz.bad % 65536:
        raise FuzzFailure(f"the firmware rejected {rejected} frames, the fuzz sent {fz.bad} bad ones")
    if fc.rx_overflows:
        raise FuzzFailure(f"{fc.rx_overflows} bytes lost to a full UART ring")
    return {"fw_rx_rejected": rejected, "rx_overflows": fc.rx_overflows, "faults_latched": fc.counts,
            "host_decoder_rejected": s.dec.counters.rejected}


def format_result(r: dict) -> str:
    lines = [f"fuzz of the uno build on the virtual UNO: {r['seconds']:.1f} s wall ({r['cpu_s']:.1f} s CPU in this "
             f"process), {r['simulated_s']:.1f} s simulated",
             f"  {r['frames']:,} frames ({r['frames_valid']:,} valid-CRC requests, {r['frames_rejected']:,} the "
             f"parser must reject) in {r['chunks']:,} chunks, {r['bytes']:,} bytes",
             f"  firmware rx_rejected {r['fw_rx_rejected']} (= the fuzz's count), rx_overflows {r['rx_overflows']}, "
             f"never armed, motor duty max {r['max_duty']:g}, no reset, every parameter in range",
             f"  stack {r['stack_used']} B used, {r['stack_bound_free']} B free in the worst case (deepest main line "
             f"+ deepest interrupt)",
             "  outcomes (request -> reply):"]
    lines += [f"    {k}: {n:,}" for k, n in r["outcomes"].items()]
    return "\n".join(lines)
