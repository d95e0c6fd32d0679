"""Load and check schema.toml: message layouts, enums and parameters, the per-message CRC extra and the
schema hash. Everything else (host codec, firmware header generator, docs tables) reads it from here."""
from __future__ import annotations

import json
import math
import re
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Tuple

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

from ..errors import BikectlError
from .crc import crc16

SCHEMA_PATH = Path(__file__).with_name("schema.toml")

# wire type -> (struct code, C type, min, max)
TYPES = {
    "u8": ("B", "uint8_t", 0, 0xFF),
    "i8": ("b", "int8_t", -0x80, 0x7F),
    "u16": ("H", "uint16_t", 0, 0xFFFF),
    "i16": ("h", "int16_t", -0x8000, 0x7FFF),
    "u32": ("I", "uint32_t", 0, 0xFFFFFFFF),
    "i32": ("i", "int32_t", -0x80000000, 0x7FFFFFFF),
    "f32": ("f", "float", None, None),
}
HEADER_SIZE = 2      # msg_id, seq
CRC_SIZE = 2
DIRECTIONS = ("to_fw", "from_fw")
_IDENT = re.compile(r"^[a-z][a-z0-9_]*$")
_UPPER = re.compile(r"^[A-Z][A-Z0-9_]*$")
_RESERVED = {"seq", "name", "id", "fields", "msg"}


class SchemaError(BikectlError):
    """schema.toml is inconsistent (the message says where)."""


@dataclass(frozen=True)
class FieldDef:
    name: str
    type: str
    count: int = 1
    scale: Optional[float] = None
    unit: str = ""
    enum: Optional[str] = None
    default: object = None
    description: str = ""
    min: Optional[float] = None   # the firmware refuses a value outside [min, max] (BAD_ARGUMENT)
    max: Optional[float] = None

    @property
    def size(self) -> int:
        return struct.calcsize("<" + TYPES[self.type][0]) * self.count

    @property
    def raw_range(self) -> Tuple[Optional[int], Optional[int]]:
        return TYPES[self.type][2], TYPES[self.type][3]


@dataclass(frozen=True)
class MessageDef:
    name: str
    id: int
    direction: str
    fields: Tuple[FieldDef, ...]
    description: str
    crc_extra: int
    struct: struct.Struct

    @property
    def payload_size(self) -> int:
        return self.struct.size

    @property
    def frame_size(self) -> int:
        """Decoded frame: id, seq, payload, CRC."""
        return HEADER_SIZE + self.payload_size + CRC_SIZE

    @property
    def encoded_size(self) -> int:
        """Worst case on the wire: COBS overhead (1 per 254, plus 1) and the 0x00 delimiter."""
        n = self.frame_size
        return n + n // 254 + 1 + 1


@dataclass(frozen=True)
class ParamDef:
    name: str
    id: int
    type: str           # "float" or "int"
    unit: str
    default: float
    min: float
    max: float
    live: bool
    description: str
    allowed: Tuple[float, ...] = ()

    def problem(self, value) -> Optional[Tuple[str, str]]:
        """(error enum name, text) if `value` would be refused by the firmware, else None."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            return "OUT_OF_RANGE", f"{self.name}: {value!r} is not a number"
        if not math.isfinite(v):
            return "NOT_FINITE", f"{self.name}: {value!r} is not finite"
        # the wire is float32: check what the firmware will actually see; same order as link.cpp
        v32 = struct.unpack("<f", struct.pack("<f", v))[0] if abs(v) < 3.4e38 else v
        # the firmware's table holds float32 bounds: compare against those (0.0001 is below 1e-4 in float32)
        if v32 < _f32(self.min) or v32 > _f32(self.max):
            return "OUT_OF_RANGE", f"{self.name} = {value!r} is outside [{_num(self.min)}, {_num(self.max)}] {self.unit}"
        if self.type == "int" and v32 != math.floor(v32):
            return "NOT_INTEGER", f"{self.name} is an integer parameter, got {value!r}"
        if self.allowed and v32 not in [_f32(x) for x in self.allowed]:
            return "OUT_OF_RANGE", f"{self.name} = {value!r} is not one of {', '.join(_num(a) for a in self.allowed)}"
        return None


def _f32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else repr(float(v))


@dataclass
class Schema:
    version: int
    baud: int
    max_encoded_frame: int
    max_telemetry_hz: int
    enums: Dict[str, Dict[str, int]]
    messages: List[MessageDef]
    params: List[ParamDef]
    schema_hash: int = 0
    by_name: Dict[str, MessageDef] = field(default_factory=dict)
    by_id: Dict[int, MessageDef] = field(default_factory=dict)
    param_by_name: Dict[str, ParamDef] = field(default_factory=dict)

    def message(self, name: str) -> MessageDef:
        try:
            return self.by_name[name]
        except KeyError:
            raise SchemaError(f"unknown message {name!r}; known: {', '.join(self.by_name)}") from None

    def param(self, key) -> ParamDef:
        """A parameter by name or id."""
        if isinstance(key, int) and not isinstance(key, bool):
            if 0 <= key < len(self.params):
                return self.params[key]
            raise SchemaError(f"unknown parameter id {key} (0..{len(self.params) - 1})")
        try:
            return self.param_by_name[key]
        except KeyError:
            raise SchemaError(f"unknown parameter {key!r}; known: {', '.join(self.param_by_name)}") from None

    def enum_name(self, enum: str, value: int) -> str:
        for k, v in self.enums[enum].items():
            if v == value:
                return k
        return str(value)

    def bit_names(self, enum: str, value: int) -> List[str]:
        return [k for k, v in self.enums[enum].items() if value & v]


def crc_extra(name: str, fields) -> int:
    """MAVLink-style CRC extra: a byte from the message's layout, folded into every frame's CRC, so that a
    host and a firmware built from different layouts reject each other's frames instead of misreading them.
    Beyond MAVLink it also covers each field's scale: a changed scale reinterprets the same bytes."""
    text = name + " "
    for f in fields:
        text += f"{f.type} {f.name} "
        if f.scale is not None:
            text += f"*{f.scale!r} "
    data = text.encode() + bytes(f.count for f in fields if f.count > 1)
    c = crc16(data)
    return (c & 0xFF) ^ (c >> 8)


def _canonical(version, enums, messages, params, max_telemetry_hz) -> bytes:
    """What the schema hash covers: everything that changes bytes or their meaning, not the prose."""
    doc = {
        "version": version,
        "enums": enums,
        "messages": [[m.name, m.id, m.direction, [[f.name, f.type, f.count, f.scale, f.min, f.max]
                                                  for f in m.fields]] for m in messages],
        "max_telemetry_hz": max_telemetry_hz,
        "params": [[p.name, p.id, p.type, p.default, p.min, p.max, list(p.allowed), p.live] for p in params],
    }
    return json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()


def _need(d, key, where, types):
    if key not in d:
        raise SchemaError(f"{where}: missing '{key}'")
    v = d[key]
    if not isinstance(v, types) or (isinstance(v, bool) and types is not bool):
        raise SchemaError(f"{where}: '{key}' has the wrong type ({d[key]!r})")
    return d[key]


def load_schema(path=SCHEMA_PATH) -> Schema:
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except OSError as e:
        raise SchemaError(f"cannot read the protocol schema {path}: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise SchemaError(f"{path} is not valid TOML: {e}") from None
    return parse_schema(doc)


def parse_schema(doc: dict) -> Schema:
    proto = doc.get("protocol", {})
    version = _need(proto, "version", "[protocol]", int)
    baud = _need(proto, "baud", "[protocol]", int)
    max_enc = _need(proto, "max_encoded_frame", "[protocol]", int)
    max_tel = _need(proto, "max_telemetry_hz", "[protocol]", int)

    enums: Dict[str, Dict[str, int]] = {}
    for ename, table in doc.get("enum", {}).items():
        if not _IDENT.match(ename):
            raise SchemaError(f"enum name {ename!r} must be lower_snake_case")
        seen = set()
        for k, v in table.items():
            if not _UPPER.match(k) or not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= 0xFFFF:
                raise SchemaError(f"enum.{ename}.{k}: names are UPPER_CASE, values integers 0..65535")
            if v in seen:
                raise SchemaError(f"enum.{ename}: value {v} used twice")
            seen.add(v)
        enums[ename] = dict(table)

    messages: List[MessageDef] = []
    for i, m in enumerate(doc.get("message", [])):
        where = f"message #{i + 1}"
        name = _need(m, "name", where, str)
        where = f"message {name}"
        if not _UPPER.match(name):
            raise SchemaError(f"{where}: names are UPPER_CASE")
        mid = _need(m, "id", where, int)
        if not 1 <= mid <= 254:
            raise SchemaError(f"{where}: id {mid} outside 1..254")
        direction = _need(m, "direction", where, str)
        if direction not in DIRECTIONS:
            raise SchemaError(f"{where}: direction must be one of {DIRECTIONS}")
        fields_ = []
        for j, f in enumerate(m.get("fields", [])):
            fw = f"{where} field #{j + 1}"
            fname = _need(f, "name", fw, str)
            fw = f"{where}.{fname}"
            if not _IDENT.match(fname) or fname in _RESERVED:
                raise SchemaError(f"{fw}: field names are lower_snake_case and not one of {sorted(_RESERVED)}")
            ftype = _need(f, "type", fw, str)
            if ftype not in TYPES:
                raise SchemaError(f"{fw}: unknown type {ftype!r} (one of {', '.join(TYPES)})")
            count = f.get("count", 1)
            if not isinstance(count, int) or not 1 <= count <= 64:
                raise SchemaError(f"{fw}: count must be an integer 1..64")
            scale = f.get("scale")
            if scale is not None:
                if ftype == "f32" or not isinstance(scale, (int, float)) or not scale > 0:
                    raise SchemaError(f"{fw}: scale must be a positive number on an integer field")
                scale = float(scale)
            enum = f.get("enum")
            if enum is not None and enum not in enums:
                raise SchemaError(f"{fw}: unknown enum {enum!r}")
            unknown = set(f) - {"name", "type", "count", "scale", "unit", "enum", "default", "description",
                                "min", "max"}
            if unknown:
                raise SchemaError(f"{fw}: unknown keys {sorted(unknown)}")
            lim = []
            for k in ("min", "max"):
                v = f.get(k)
                if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or count != 1
                                      or direction != "to_fw"):
                    raise SchemaError(f"{fw}: '{k}' is a number, on a single field of a host -> fw message")
                lim.append(None if v is None else float(v))
            if (lim[0] is None) != (lim[1] is None) or (lim[0] is not None and not lim[0] <= lim[1]):
                raise SchemaError(f"{fw}: give both min and max, min <= max")
            fields_.append(FieldDef(fname, ftype, count, scale, f.get("unit", ""), enum, f.get("default"),
                                    f.get("description", ""), lim[0], lim[1]))
        if len({f.name for f in fields_}) != len(fields_):
            raise SchemaError(f"{where}: a field name is used twice")
        fmt = "<" + "".join(f"{f.count}{TYPES[f.type][0]}" if f.count > 1 else TYPES[f.type][0] for f in fields_)
        md = MessageDef(name, mid, direction, tuple(fields_), m.get("description", ""),
                        crc_extra(name, fields_), struct.Struct(fmt))
        if md.encoded_size > max_enc:
            raise SchemaError(f"{where}: {md.encoded_size} bytes on the wire, over max_encoded_frame = {max_enc}")
        messages.append(md)
    if len({m.id for m in messages}) != len(messages) or len({m.name for m in messages}) != len(messages):
        raise SchemaError("message ids and names must be unique")

    params: List[ParamDef] = []
    for i, p in enumerate(doc.get("param", [])):
        where = f"param #{i + 1}"
        name = _need(p, "name", where, str)
        where = f"param {name}"
        if not _IDENT.match(name):
            raise SchemaError(f"{where}: names are lower_snake_case")
        pid = _need(p, "id", where, int)
        if pid != i:
            raise SchemaError(f"{where}: id {pid} out of order: ids are 0, 1, 2... in file order "
                              "(the firmware indexes its table by id)")
        ptype = _need(p, "type", where, str)
        if ptype not in ("float", "int"):
            raise SchemaError(f"{where}: type must be 'float' or 'int'")
        vals = {k: float(_need(p, k, where, (int, float))) for k in ("default", "min", "max")}
        allowed = tuple(float(a) for a in p.get("allowed", ()))
        pd = ParamDef(name, pid, ptype, p.get("unit", ""), vals["default"], vals["min"], vals["max"],
                      bool(_need(p, "live", where, bool)), p.get("description", ""), allowed)
        if not pd.min <= pd.max:
            raise SchemaError(f"{where}: min > max")
        for a in allowed + (pd.min, pd.max, pd.default):
            if struct.unpack("<f", struct.pack("<f", a))[0] != a and ptype == "int":
                raise SchemaError(f"{where}: {a} is not exact in float32")
        bad = pd.problem(pd.default)
        if bad:
            raise SchemaError(f"{where}: default refused by its own range: {bad[1]}")
        params.append(pd)
    if len(params) > 254:
        raise SchemaError("at most 254 parameters (255 means 'all' in PARAM_GET)")
    if len({p.name for p in params}) != len(params):
        raise SchemaError("parameter names must be unique")

    s = Schema(version, baud, max_enc, max_tel, enums, messages, params)
    s.schema_hash = zlib.crc32(_canonical(version, enums, messages, params, max_tel)) & 0xFFFFFFFF
    s.by_name = {m.name: m for m in messages}
    s.by_id = {m.id: m for m in messages}
    s.param_by_name = {p.name: p for p in params}
    return s


def example_fields(md: MessageDef, rng, extreme: bool = False) -> dict:
    """Random values for every field of `md` (tests, benchmarks) that survive the wire exactly:
    integers in range, scaled fields on their grid, float32s."""
    out = {}
    for f in md.fields:
        vals = []
        for _ in range(f.count):
            if f.type == "f32":
                x = rng.choice([0.0, -1.5, 3.4e38, -1e-30]) if extreme else rng.uniform(-1e3, 1e3)
                vals.append(struct.unpack("<f", struct.pack("<f", x))[0])
            else:
                lo, hi = f.raw_range
                raw = rng.choice([lo, hi]) if extreme else rng.randint(lo, hi)
                vals.append(raw * f.scale if f.scale is not None else raw)
        out[f.name] = vals if f.count > 1 else vals[0]
    return out
