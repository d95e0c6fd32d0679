"""Host codec: schema-driven encode of whole frames and a streaming decoder with error counters.

Frame on the wire: COBS([msg_id u8][seq u8][payload][crc16 u16 LE]) 0x00. The CRC (CRC-16/MCRF4XX) runs
over id, seq and payload, then over the message's CRC extra byte (schema.crc_extra). Payload sizes are
fixed per id. Scaled integer fields are converted at this edge: the wire carries round(value / scale),
messages carry value = raw * scale in the field's unit (names like phi_deg say which).
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass, fields as dc_fields
from typing import Dict, List, Optional

from ..errors import BikectlError
from .crc import crc16
from .framing import cobs_encode
from .schema import CRC_SIZE, HEADER_SIZE, MessageDef, Schema, load_schema

SCHEMA: Schema = load_schema()


class ProtocolError(BikectlError):
    """A message that cannot be encoded, or a peer that does not speak this protocol."""


class Message:
    """A decoded (or to-be-sent) message: name, id, seq and the schema's fields (attributes or items)."""
    __slots__ = ("name", "id", "seq", "fields")

    def __init__(self, name: str, id: int, seq: int, fields: Dict[str, object]):
        self.name = name
        self.id = id
        self.seq = seq
        self.fields = fields

    def __getattr__(self, key):
        try:
            return self.fields[key]
        except KeyError:
            raise AttributeError(f"{self.name} has no field {key!r}") from None

    def __getitem__(self, key):
        return self.fields[key]

    def __eq__(self, other):
        return (isinstance(other, Message) and (self.name, self.seq, self.fields) ==
                (other.name, other.seq, other.fields))

    def __repr__(self):
        body = ", ".join(f"{k}={v!r}" for k, v in self.fields.items())
        return f"{self.name}(seq={self.seq}, {body})"


# ------------------------------------------------------------------ encode
class _Encoder:
    """Per-message packing plan, built once from the schema."""

    def __init__(self, md: MessageDef, schema: Schema):
        self.md = md
        self.schema = schema
        self.head_extra = bytes([md.crc_extra])

    def values(self, given: Dict[str, object]) -> list:
        md = self.md
        unknown = set(given) - {f.name for f in md.fields}
        if unknown:
            raise ProtocolError(f"{md.name} has no field(s) {', '.join(sorted(unknown))}; "
                                f"fields: {', '.join(f.name for f in md.fields) or '(none)'}")
        out = []
        for f in md.fields:
            if f.name in given:
                v = given[f.name]
            elif f.default is not None:
                v = f.default
            else:
                raise ProtocolError(f"{md.name}.{f.name} is required")
            items = list(v) if f.count > 1 else [v]
            if f.count > 1 and len(items) != f.count:
                raise ProtocolError(f"{md.name}.{f.name} takes {f.count} values, got {len(items)}")
            for x in items:
                out.append(self._raw(f, x))
        return out

    def _raw(self, f, x):
        where = f"{self.md.name}.{f.name}"
        if isinstance(x, str):
            if f.enum is None:
                raise ProtocolError(f"{where} is a number, got {x!r}")
            try:
                return self.schema.enums[f.enum][x]
            except KeyError:
                raise ProtocolError(f"{where}: {x!r} is not one of {', '.join(self.schema.enums[f.enum])}") from None
        if f.type == "f32":
            try:
                x = float(x)
                struct.pack("<f", x)
            except (TypeError, ValueError, OverflowError):
                raise ProtocolError(f"{where}: {x!r} is not a float32") from None
            return x   # NaN / inf pass: the firmware's own checks are what tests exercise
        lo, hi = f.raw_range
        if f.scale is not None:
            try:
                xf = float(x)
            except (TypeError, ValueError):
                raise ProtocolError(f"{where}: {x!r} is not a number") from None
            if not math.isfinite(xf):
                raise ProtocolError(f"{where}: {x!r} is not finite")
            raw = int(round(xf / f.scale))
            if not lo <= raw <= hi:
                raise ProtocolError(f"{where} = {x!r} {f.unit} is outside its wire range "
                                    f"[{lo * f.scale:g}, {hi * f.scale:g}]")
            return raw
        if isinstance(x, float) and x.is_integer():
            x = int(x)
        if not isinstance(x, int):
            raise ProtocolError(f"{where} is an integer field, got {x!r}")
        if not lo <= x <= hi:
            raise ProtocolError(f"{where} = {x} is outside {f.type} [{lo}, {hi}]")
        return int(x)

    def frame(self, seq: int, values: list) -> bytes:
        md = self.md
        body = bytes((md.id, seq & 0xFF)) + md.struct.pack(*values)
        crc = crc16(self.head_extra, crc16(body))
        return cobs_encode(body + bytes((crc & 0xFF, crc >> 8))) + b"\x00"


_ENCODERS: Dict[str, _Encoder] = {m.name: _Encoder(m, SCHEMA) for m in SCHEMA.messages}


def encode(msg_name: str, seq: int = 0, **fields) -> bytes:
    """A whole frame (COBS-encoded, 0x00 delimiter) for message `msg_name` with sequence number `seq`.

    Scaled fields take physical values (phi_deg=12.5); enum fields take a name or a number; fields with a
    schema default may be omitted. Raises ProtocolError naming the field on bad input."""
    enc = _ENCODERS.get(msg_name)
    if enc is None:
        raise ProtocolError(f"unknown message {msg_name!r}; known: {', '.join(_ENCODERS)}")
    if not isinstance(seq, int) or not 0 <= seq <= 255:
        raise ProtocolError(f"seq must be 0..255, got {seq!r}")
    return enc.frame(seq, enc.values(fields))


def frame_packer(msg_name: str):
    """A fast encoder of one message for a loop that sends it every tick: pack(seq, values) -> the frame
    encode() makes, `values` being the raw wire values of the fields in the schema's order, arrays
    flattened (integers as the wire holds them, no scaling, no enum names, no defaults). The hot path skips
    encode()'s per-field checks; a value that does not fit its type still raises ProtocolError."""
    enc = _ENCODERS.get(msg_name)
    if enc is None:
        raise ProtocolError(f"unknown message {msg_name!r}; known: {', '.join(_ENCODERS)}")
    if any(f.scale is not None for f in enc.md.fields):
        raise ProtocolError(f"{msg_name} has scaled fields: use encode()")

    def pack(seq: int, values) -> bytes:
        try:
            return enc.frame(seq, values)
        except struct.error as exc:
            raise ProtocolError(f"{msg_name}: {exc} (values {list(values)!r})") from None
    return pack


def encode_message(msg: Message) -> bytes:
    """The frame of a Message object (e.g. one decoded earlier: re-encoding gives the same bytes)."""
    return encode(msg.name, msg.seq, **msg.fields)


# ------------------------------------------------------------------ decode
@dataclass
class Counters:
    """What a receiver saw. Every rejected frame lands in exactly one counter; nothing rejected is delivered."""
    frames_ok: int = 0
    cobs_errors: int = 0    # not a valid COBS encoding (e.g. a block running past the delimiter)
    crc_errors: int = 0     # known id, right length, CRC (with the id's CRC extra) wrong
    bad_length: int = 0     # shorter than id+seq+crc, or payload size not the schema's for the id
    unknown_id: int = 0     # id not in the schema (or not accepted by this receiver)
    oversized: int = 0      # more bytes than the longest frame before a delimiter
    seq_gaps: int = 0       # frames missing, from the sequence numbers of good frames
    bytes_in: int = 0

    def as_dict(self) -> Dict[str, int]:
        return {f.name: getattr(self, f.name) for f in dc_fields(self)}

    @property
    def rejected(self) -> int:
        return self.cobs_errors + self.crc_errors + self.bad_length + self.unknown_id + self.oversized


class _Decoder:
    __slots__ = ("md", "name", "extra", "unpack", "plan", "size")

    def __init__(self, md: MessageDef):
        self.md = md
        self.name = md.name
        self.extra = md.crc_extra
        self.unpack = md.struct.unpack_from
        self.size = HEADER_SIZE + md.payload_size + CRC_SIZE
        # plan: (name, start, count, scale) over the flat tuple; None when every field is a plain scalar
        plan, i, simple = [], 0, True
        for f in md.fields:
            plan.append((f.name, i, f.count, f.scale))
            if f.count > 1 or f.scale is not None:
                simple = False
            i += f.count
        self.plan = None if simple else tuple(plan)

    def fields(self, raw) -> Dict[str, object]:
        if self.plan is None:
            return dict(zip([f.name for f in self.md.fields], raw))
        out = {}
        for name, start, count, scale in self.plan:
            if count > 1:
                v = raw[start:start + count]
                out[name] = [x * scale for x in v] if scale is not None else list(v)
            else:
                out[name] = raw[start] * scale if scale is not None else raw[start]
        return out


class FrameDecoder:
    """Streaming decoder: feed() any chunk of bytes, get the complete valid messages in it.

    Garbage between frames is dropped at the next 0x00 (counted by what it looks like); empty frames
    (0x00 0x00) are ignored, so a sender may lead with a 0x00 to resynchronize its peer."""

    def __init__(self, schema: Schema = SCHEMA, accept=None):
        """accept: message names this receiver takes (others count as unknown_id); default all."""
        self.schema = schema
        names = set(accept) if accept is not None else None
        self._dec = {m.id: _Decoder(m) for m in schema.messages if names is None or m.name in names}
        # longer than the longest accepted frame (without its delimiter) = oversized; link.cpp uses the same
        # limit (PROTO_RX_MAX_ENCODED), so the two decoders count every stream identically
        self.max_encoded = max(self._dec[i].md.encoded_size for i in self._dec) - 1 if self._dec else 0
        self.counters = Counters()
        self._buf = bytearray()
        self._discarding = False
        self._last_seq: Optional[int] = None

    def reset_seq(self) -> None:
        """Forget the last sequence number (after a peer reset) so the next frame counts no gap."""
        self._last_seq = None

    def feed(self, data) -> List[Message]:
        c = self.counters
        c.bytes_in += len(data)
        buf = self._buf
        buf += data
        if b"\x00" not in data:
            if len(buf) > self.max_encoded:
                buf.clear()
                self._discarding = True
            return []
        parts = buf.split(b"\x00")
        self._buf = bytearray(parts.pop())
        if len(self._buf) > self.max_encoded:
            self._buf.clear()
            pending_discard = True
        else:
            pending_discard = False
        out = []
        for part in parts:
            if self._discarding:
                self._discarding = False
                c.oversized += 1
                continue
            if not part:
                continue
            if len(part) > self.max_encoded:
                c.oversized += 1
                continue
            m = self.decode_frame(part)
            if m is not None:
                out.append(m)
        self._discarding = pending_discard
        return out

    def decode_frame(self, enc) -> Optional[Message]:
        """One COBS frame without its delimiter -> Message, or None (counted)."""
        c = self.counters
        # COBS decode, inlined for speed (framing.cobs_decode is the readable twin)
        n = len(enc)
        body = bytearray()
        i = 0
        while i < n:
            code = enc[i]
            j = i + code
            if j > n:
                c.cobs_errors += 1
                return None
            body += enc[i + 1:j]
            if j < n and code != 0xFF:
                body.append(0)
            i = j
        if len(body) < HEADER_SIZE + CRC_SIZE:
            c.bad_length += 1
            return None
        d = self._dec.get(body[0])
        if d is None:
            c.unknown_id += 1
            return None
        if len(body) != d.size:
            c.bad_length += 1
            return None
        crc = crc16(body[:-2])
        crc = crc16((d.extra,), crc)
        if crc != body[-2] | (body[-1] << 8):
            c.crc_errors += 1
            return None
        seq = body[1]
        if self._last_seq is not None:
            c.seq_gaps += (seq - self._last_seq - 1) & 0xFF
        self._last_seq = seq
        c.frames_ok += 1
        return Message(d.name, body[0], seq, d.fields(d.unpack(body, HEADER_SIZE)))


def decode(frame: bytes) -> Message:
    """Decode exactly one frame (with or without its trailing 0x00); raises ProtocolError if it is bad."""
    dec = FrameDecoder()
    data = bytes(frame)
    msgs = dec.feed(data if data.endswith(b"\x00") else data + b"\x00")
    if len(msgs) != 1:
        bad = {k: v for k, v in dec.counters.as_dict().items() if v and k not in ("bytes_in", "frames_ok")}
        raise ProtocolError(f"not one valid frame ({len(msgs)} decoded; rejected: {bad or 'none'})")
    return msgs[0]
