"""Structure-aware fuzz frames for the firmware's receive side, from the schema alone: valid-CRC frames of
every host -> firmware message with random and adversarial payloads (NaN, infinities, FLT_MAX, denormals,
huge finite values, every parameter's bounds and their float32 neighbours, enum values out of range), and
frames the firmware's parser must reject, each counted once by it (TELEMETRY.rx_rejected).

    fz = FrameFuzzer(random.Random(1))
    chunk = fz.next()     # Chunk(data, rejected, requests): bytes to send, how many frames the parser
                          # must reject in it, the valid requests in it (names)

Commands in `exclude` (ARM and REBOOT by default: a fuzz must not arm the bike nor reset it) are never sent
valid: a generated or random payload that would decode as one is changed. Fields in `pinned` keep one value
(by default MOTOR_TEST's duty is 0: the bring-up's motor test drives the motor by design, so the fuzz sends it
only in a form the firmware refuses, as it never sends ARM). Used by the host-built
firmware's sanitized fuzz (tests/firmware/test_link_fuzz.py) and the virtual UNO's
(bikectl.bench_fuzz, `bikectl bench fuzz`)."""
from __future__ import annotations

import math
import random
import struct
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

from .codec import SCHEMA
from .crc import crc16, crc_accumulate
from .framing import cobs_encode
from .schema import TYPES, MessageDef

FLT_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
ADVERSARIAL_F32 = (math.nan, math.inf, -math.inf, FLT_MAX, -FLT_MAX, 3.4e38, -3.4e38, 1e35, -1e35, 5.8e31,
                   1e30, 1.4e-45, -1.4e-45, 1.2e-38, 0.0, -0.0, 1.0, -1.0, 16777217.0, 2147483648.0,
                   4294967296.0, -2147483649.0)
TO_FW: List[MessageDef] = [m for m in SCHEMA.messages if m.direction == "to_fw"]
TO_FW_IDS = {m.id for m in TO_FW}


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0] if math.isfinite(x) and abs(x) <= FLT_MAX else x


def _next32(x: float, up: bool) -> float:
    """The float32 next to x (x a float32) toward +inf (up) or -inf."""
    if x == 0.0:
        return 1.4e-45 if up else -1.4e-45
    u = struct.unpack("<I", struct.pack("<f", x))[0]
    u += 1 if (x > 0) == up else -1
    return struct.unpack("<f", struct.pack("<I", u))[0]


def param_edges(p) -> list:
    """A parameter's bounds, their float32 neighbours, its default and allowed values."""
    out = []
    for b in (p.min, p.max):
        b = f32(b)
        out += [b, _next32(b, True), _next32(b, False)]
    return out + [p.default] + [a + d for a in p.allowed for d in (-1, 0, 1)]


def frame_bytes(md: MessageDef, seq: int, payload: bytes) -> bytes:
    """A whole frame on the wire (COBS + 0x00) with a correct CRC for `md`, around any payload bytes."""
    body = bytes([md.id, seq & 0xFF]) + payload
    crc = crc_accumulate(md.crc_extra, crc16(body))
    return cobs_encode(body + struct.pack("<H", crc)) + b"\x00"


@dataclass
class Chunk:
    data: bytes
    rejected: int                                   # frames in data the firmware's parser must reject
    requests: List[str] = field(default_factory=list)   # names of the valid frames in data, in order


class FrameFuzzer:
    """Chunks of fuzz traffic; each chunk ends with a 0x00, so chunks can be sent in any grouping."""

    def __init__(self, rng: random.Random, exclude: Sequence[str] = ("ARM", "REBOOT"), p_bad: float = 0.3,
                 pinned: Optional[Dict[str, Dict[str, int]]] = None):
        self.rng = rng
        self.p_bad = p_bad
        self.excluded = {SCHEMA.enums["command"][c] for c in exclude}
        if pinned is None:
            pinned = {"MOTOR_TEST": {"duty": 0}} if "MOTOR_TEST" in SCHEMA.by_name else {}
        self.pinned = pinned
        self.seq = 0
        self.sent = {m.name: 0 for m in TO_FW}
        self.bad = 0

    # -- valid frames
    def _value(self, f, md: MessageDef):
        r = self.rng
        if f.type == "f32":
            if md.name == "PARAM_SET" or r.random() < 0.5:
                return r.choice(ADVERSARIAL_F32)
            if f.min is not None and r.random() < 0.5:
                return r.choice([f.min, f.max, _next32(f32(f.max), True), _next32(f32(f.min), False)])
            return f32(r.uniform(-1e4, 1e4) if r.random() < 0.5 else r.uniform(-100, 100))
        lo, hi = f.raw_range
        if f.enum and r.random() < 0.8:
            return r.choice(list(SCHEMA.enums[f.enum].values()) + [0])
        return r.choice([lo, hi, 0, 1, 255, r.randint(lo, hi)]) if r.random() < 0.3 else r.randint(lo, hi)

    def _payload(self, md: MessageDef) -> bytes:
        raw = self._raw_payload(md)
        for name, v in self.pinned.get(md.name, {}).items():
            off, f = 0, None
            for f in md.fields:
                if f.name == name:
                    break
                off += f.size
            raw = raw[:off] + struct.pack("<" + TYPES[f.type][0], v) + raw[off + f.size:]
        return raw

    def _raw_payload(self, md: MessageDef) -> bytes:
        r = self.rng
        if r.random() < 0.2:                              # random bytes of the right length
            return bytes(r.randrange(256) for _ in range(md.payload_size))
        vals = []
        for f in md.fields:
            vs = [self._value(f, md) for _ in range(f.count)]
            vals += vs
        if md.name == "PARAM_SET":
            pid = r.choice([r.randrange(len(SCHEMA.params))] * 4 + [r.randrange(256)])
            vals[0] = pid
            if pid < len(SCHEMA.params) and r.random() < 0.7:
                vals[1] = r.choice(param_edges(SCHEMA.params[pid]))
        return md.struct.pack(*[v if not isinstance(v, float) else f32(v) for v in vals])

    def valid(self, md: MessageDef = None) -> bytes:
        md = md or self.rng.choice(TO_FW)
        payload = self._payload(md)
        if md.name == "COMMAND" and payload[0] in self.excluded:
            payload = bytes([self.rng.choice([c for c in range(256) if c not in self.excluded])]) + payload[1:]
        self.sent[md.name] += 1
        out = frame_bytes(md, self.seq, payload)
        self.seq = (self.seq + 1) & 0xFF
        return out

    # -- frames the parser rejects, each exactly once
    def invalid(self) -> bytes:
        r = self.rng
        md = r.choice(TO_FW)
        good = bytearray(frame_bytes(md, r.randrange(256), self._payload(md)))
        from .framing import cobs_decode
        body = bytearray(cobs_decode(bytes(good[:-1])))
        kind = r.randrange(6)
        if kind == 0:            # one byte changed after the id: CRC-16 catches every single-byte error
            i = r.randrange(1, len(body))
            body[i] ^= r.randrange(1, 256)
        elif kind == 1:          # an id the firmware does not receive
            body[0] = r.choice([i for i in range(256) if i not in TO_FW_IDS])
        elif kind == 2:          # truncated, or too long for its id (the longest accepted frame at most)
            longest = max(m.frame_size for m in TO_FW)
            body = body[:r.randrange(0, len(body))] if r.random() < 0.5 else \
                body + bytes(r.randrange(1, 256) for _ in range(r.randint(1, longest - len(body) + 1)))
            if len(body) == 0:
                body = bytearray(b"\x01")
        elif kind == 3:          # a run of non-zero bytes longer than any frame: oversized (short enough
            self.bad += 1        # never to fill the firmware's 128-byte UART ring within one tick)
            return bytes(r.randrange(1, 256) for _ in range(r.randint(40, 120))) + b"\x00"
        elif kind == 4:          # a COBS block running past the delimiter
            enc = bytearray(good[:-1])
            enc[0] = min(255, len(enc) + r.randint(1, 20))
            self.bad += 1
            return bytes(enc) + b"\x00"
        else:                    # the CRC bytes themselves
            body[-1] ^= r.randrange(1, 256)
        self.bad += 1
        return cobs_encode(bytes(body)) + b"\x00"

    def next(self, n_frames: int = 1) -> Chunk:
        """n_frames frames, each valid or (with probability p_bad) one the parser rejects; the valid
        ones last, so that a reply to the last frame means the whole chunk was taken."""
        data, bad, req = b"", 0, []
        for _ in range(n_frames):
            if self.rng.random() < self.p_bad:
                data += self.invalid()
                bad += 1
        md = self.rng.choice(TO_FW)
        data += self.valid(md)
        req.append(md.name)
        return Chunk(data, bad, req)
