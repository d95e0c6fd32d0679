"""Firmware parameters by name: read, write, save to EEPROM, and to and from TOML files.

    from bikectl import params
    with connect(port) as link:
        params.get_all(link)                   # {"pid_kp": 40.0, ...} in id order
        params.set_param(link, "pid_kp", 55)   # checked against the schema first; returns the value stored
        params.apply(link, params.read_toml("bench.toml"))  # sets only what differs
        params.save(link)                      # PARAM_SAVE: the firmware writes its EEPROM

The schema (bikectl/protocol/schema.toml) is the one definition of names, ids, types and ranges; a value
it refuses never leaves the host (ParamDef.problem, the firmware's own check order). The firmware may
still refuse (a non-live parameter while armed, its own limits beyond the schema's): its ERROR reply is
raised as FirmwareRefused with the code named and a hint.

Parameter files are flat TOML, one `name = value` per line (see write_toml); values travel as float32,
so they are compared as float32 and written with the fewest digits that give the same float32."""
from __future__ import annotations

import os
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Tuple

from .errors import BikectlError
from .protocol.codec import SCHEMA
from .protocol.schema import ParamDef, SchemaError

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

ALL = 255            # PARAM_GET param_id for every parameter
REPLY_TIMEOUT_S = 2.0      # the firmware answers within a control tick; slack for a loaded host (virtual UNO)


class ParamError(BikectlError):
    """A parameter name, value or file the host refuses before anything is sent."""


class FirmwareRefused(BikectlError):
    """The firmware answered ERROR: nothing was changed on the board."""

    def __init__(self, request: str, code: str, detail: int, text: str):
        super().__init__(text)
        self.request, self.code, self.detail = request, code, detail


# What to do about each ERROR code the firmware can send to a parameter request.
HINTS = {
    "UNKNOWN_PARAM": "the firmware was built from another schema: flash the firmware of this checkout (bikectl flash)",
    "OUT_OF_RANGE": "the firmware's own limit is tighter than the schema's here (TELEMETRY above "
                    f"max_telemetry_hz = {SCHEMA.max_telemetry_hz} Hz, loop_rate_hz / telemetry_divider: docs/host.md)",
    "NOT_FINITE": "give a finite number",
    "NOT_INTEGER": "this parameter takes whole numbers",
    "BAD_STATE": "disarm first (this parameter, saving and loading defaults cannot change while armed)",
    "EEPROM_FAILED": "the EEPROM write or its verify failed: try again; if it keeps failing the EEPROM is worn",
    "UNSUPPORTED": "this firmware build does not support it",
}


def f32(v: float) -> float:
    """The float32 nearest v, as the wire carries it."""
    return struct.unpack("<f", struct.pack("<f", float(v)))[0]


def format_value(pd: ParamDef, v: float):
    """The value for a file or a table: an int for int parameters, else the shortest decimal of the float32."""
    if pd.type == "int":
        return int(v)
    target = f32(v)
    for digits in range(1, 10):
        s = float(f"{target:.{digits}g}")
        if f32(s) == target:
            return s
    return target


def lookup(name: str) -> ParamDef:
    try:
        return SCHEMA.param(name)
    except SchemaError as e:
        raise ParamError(str(e)) from None


def check(name: str, value) -> Tuple[ParamDef, float]:
    """(definition, value as a float) if the firmware would accept `value` for `name`, else ParamError."""
    pd = lookup(name)
    if isinstance(value, bool):
        raise ParamError(f"{name}: {value!r} is a boolean; give a number (0 or 1)")
    if isinstance(value, str):
        value = parse_value(pd, value)
    problem = pd.problem(value)
    if problem:
        code, text = problem
        raise ParamError(f"{text} ({code}; {pd.description})")
    return pd, float(value)


def parse_value(pd: ParamDef, text: str) -> float:
    """A value typed on the command line: a number, for int parameters a whole number."""
    try:
        return float(text.strip())
    except ValueError:
        kind = "a whole number" if pd.type == "int" else "a number"
        raise ParamError(f"{pd.name}: {text!r} is not {kind}") from None


def defaults() -> Dict[str, float]:
    """Every parameter's schema default (as float32 values, what the firmware holds)."""
    return {p.name: f32(p.default) for p in SCHEMA.params}


# ------------------------------------------------------------------ talking to the board
def _reply(link, request: str, seq: int, want, timeout: float):
    """The reply to the request sent with `seq`: the first message for which want(m) is true, or the
    ERROR naming that request. Other messages stay queued for link.recv()."""
    req_id = SCHEMA.message(request).id
    deadline = time.monotonic() + timeout
    kept = []
    try:
        while True:
            m = link.recv(max(deadline - time.monotonic(), 0.0))
            if m is None:
                raise BikectlError(f"no reply to {request} within {timeout:g} s: is the board still connected "
                                   "and running the bike firmware?")
            if m.name == "ERROR" and m.request_seq == seq and m.request_id == req_id:
                raise _refused(request, m.code, m.detail)
            if want(m):
                return m
            kept.append(m)
    finally:
        link.unread(kept)


def _refused(request: str, code_value: int, detail: int) -> FirmwareRefused:
    code = SCHEMA.enum_name("error", code_value)
    what = request
    if request in ("PARAM_SET", "PARAM_GET"):
        try:
            what = f"{request} {SCHEMA.param(int(detail)).name}"
        except SchemaError:
            what = f"{request} (parameter id {detail})"
    hint = HINTS.get(code, "")
    return FirmwareRefused(request, code, detail,
                           f"the firmware refused {what}: {code}" + (f" — {hint}" if hint else ""))


def get(link, name: str, timeout: float = REPLY_TIMEOUT_S) -> float:
    """One parameter's value on the board."""
    pd = lookup(name)
    seq = link.send("PARAM_GET", param_id=pd.id)
    m = _reply(link, "PARAM_GET", seq, lambda m: m.name == "PARAM_VALUE" and m.param_id == pd.id, timeout)
    return m.value


def get_all(link, timeout: float = REPLY_TIMEOUT_S) -> Dict[str, float]:
    """Every parameter's value on the board, in id order (one PARAM_GET 255, one PARAM_VALUE each)."""
    n = len(SCHEMA.params)
    seq = link.send("PARAM_GET", param_id=ALL)
    got: Dict[int, float] = {}
    while len(got) < n:
        m = _reply(link, "PARAM_GET", seq, lambda m: m.name == "PARAM_VALUE", timeout)
        if m.param_count != n:
            raise BikectlError(f"the firmware has {m.param_count} parameters, this host {n}: flash the firmware of "
                               "this checkout (bikectl flash)")
        got[m.param_id] = m.value
    return {SCHEMA.params[i].name: got[i] for i in range(n)}


def set_param(link, name: str, value, timeout: float = REPLY_TIMEOUT_S) -> float:
    """Check on the host, send, and return the value the firmware stored (FirmwareRefused if it did not)."""
    pd, v = check(name, value)
    seq = link.send("PARAM_SET", param_id=pd.id, value=v)
    m = _reply(link, "PARAM_SET", seq, lambda m: m.name == "PARAM_VALUE" and m.param_id == pd.id, timeout)
    return m.value


def _simple(link, request: str, timeout: float) -> None:
    req_id = SCHEMA.message(request).id
    seq = link.send(request)
    _reply(link, request, seq, lambda m: m.name == "ACK" and m.request_id == req_id and m.request_seq == seq,
           timeout)


def save(link, timeout: float = 5.0) -> None:
    """PARAM_SAVE: the firmware writes every parameter to its EEPROM (3.4 ms per byte that changes: up to
    about 0.5 s for 31 parameters, more on a loaded host running the virtual UNO)."""
    _simple(link, "PARAM_SAVE", timeout)


def load_defaults(link, timeout: float = REPLY_TIMEOUT_S) -> None:
    """PARAM_LOAD_DEFAULTS: every parameter back to the schema default (RAM only; save() to persist)."""
    _simple(link, "PARAM_LOAD_DEFAULTS", timeout)


@dataclass
class Change:
    name: str
    old: Optional[float]      # on the board before (None: not read)
    new: float                # the value the firmware stored


class PartialApply(BikectlError):
    """apply() stopped at a refusal: `done` were set before it, nothing after."""

    def __init__(self, text: str, done: List[Change]):
        super().__init__(text)
        self.done = done


def apply(link, values: Mapping[str, float], timeout: float = REPLY_TIMEOUT_S) -> Tuple[List[Change], List[str]]:
    """Set every value that differs from the board's (all checked on the host before the first is sent).

    Returns (changes, names already equal). On a firmware refusal raises PartialApply naming what was set."""
    checked = check_all(values)
    board = get_all(link, timeout)
    changes: List[Change] = []
    same: List[str] = []
    for name, v in checked.items():
        if f32(board[name]) == f32(v):
            same.append(name)
            continue
        try:
            stored = set_param(link, name, v, timeout)
        except FirmwareRefused as e:
            done = ", ".join(c.name for c in changes) or "none"
            raise PartialApply(f"{e}; set before it: {done}; not set: {name} and the "
                               f"{len(checked) - len(changes) - len(same) - 1} after it", changes) from None
        changes.append(Change(name, board[name], stored))
    return changes, same


def check_all(values: Mapping[str, object]) -> Dict[str, float]:
    """Every name and value checked; one ParamError listing every problem (so a bad file sends nothing)."""
    problems, out = [], {}
    for name, v in values.items():
        try:
            out[name] = check(name, v)[1]
        except ParamError as e:
            problems.append(str(e))
    if problems:
        raise ParamError("; ".join(problems))
    return out


def diff(a: Mapping[str, float], b: Mapping[str, float]) -> List[Tuple[str, Optional[float], Optional[float]]]:
    """(name, a's value, b's value) for every parameter that differs as float32 or is in one side only,
    in schema id order."""
    out = []
    for p in SCHEMA.params:
        va, vb = a.get(p.name), b.get(p.name)
        if va is None and vb is None:
            continue
        if va is None or vb is None or f32(va) != f32(vb):
            out.append((p.name, va, vb))
    return out


# ------------------------------------------------------------------ files
def read_toml(path: os.PathLike) -> Dict[str, float]:
    """A parameter file: flat `name = number` (any subset of the parameters), every value checked."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise ParamError(f"parameter file {path} not found") from None
    except OSError as e:
        raise ParamError(f"cannot read parameter file {path}: {e.strerror}") from None
    except tomllib.TOMLDecodeError as e:
        raise ParamError(f"{path} is not valid TOML: {e}") from None
    bad = [k for k, v in doc.items() if isinstance(v, dict)]
    if bad:
        raise ParamError(f"{path}: tables are not used in a parameter file (found [{bad[0]}]); write "
                         "`name = value` lines at the top level")
    try:
        return check_all(doc)
    except ParamError as e:
        raise ParamError(f"{path}: {e}") from None


def toml_text(values: Mapping[str, float], header: Iterable[str] = ()) -> str:
    """`name = value  # unit, range, default` lines in id order (the values as the firmware holds them)."""
    lines = [f"# {h}" for h in header]
    lines.append(f"# bikectl params file (protocol {SCHEMA.version}, schema {SCHEMA.schema_hash:08x}); "
                 "`bikectl params load FILE` sets these")
    for p in SCHEMA.params:
        if p.name not in values:
            continue
        v = format_value(p, values[p.name])
        lo, hi, d = (format_value(p, x) for x in (p.min, p.max, p.default))
        live = "" if p.live else ", not while armed"
        lines.append(f"{p.name} = {v!r}  # {p.unit}, [{lo}, {hi}], default {d}{live}")
    return "\n".join(lines) + "\n"


def write_toml(path: os.PathLike, values: Mapping[str, float], header: Iterable[str] = ()) -> Path:
    """Write a parameter file atomically (a crash leaves the old file or the new one, never half)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(toml_text(values, header))
        os.replace(tmp, path)
    except OSError as e:
        raise ParamError(f"cannot write {path}: {e.strerror}") from None
    return path
