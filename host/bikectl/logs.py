"""Link logs: every frame as it crossed the wire, with the host's receive time (format: docs/host.md).

    with LogWriter("run.bikelog", port="/dev/ttyACM0") as log:     # header written and flushed at once
        tap = FrameTap(link, log)                                   # reads the port, logs, decodes
        for rec in tap.read(): rec.message                          # a Message, or None if rejected
    for rec in LogReader("run.bikelog"): rec.t_host, rec.kind, rec.verdict, rec.message

File: one header line `BIKECTL-LOG <format version> <json>\\n`, then binary records
`<kind u8> <verdict u8> <t_host f64> <length u16> <data>` (little-endian). A record is written with one
write() and flushed with the batch it came in, so a crash or kill -9 loses nothing the OS was given; a
record cut short by the crash is reported by the reader (`truncated_bytes`), never an error.
"""
from __future__ import annotations

import json
import os
import select
import struct
import threading
import time
from dataclasses import dataclass
from typing import Iterator, List, Optional

import serial

from . import __version__
from .errors import BikectlError
from .protocol.codec import SCHEMA, FrameDecoder, Message, encode

FORMAT_VERSION = 1
MAGIC = b"BIKECTL-LOG "
HEADER_MAX = 64 * 1024

# record kinds
RX = 1      # a frame received from the firmware: the COBS bytes between two 0x00 (delimiter not stored)
TX = 2      # a frame the host sent (COBS bytes without the delimiter), decoded as the firmware would
EVENT = 3   # host event, UTF-8 JSON object with an "event" key (version, port_lost, end, note)
KIND_NAMES = {RX: "rx", TX: "tx", EVENT: "event"}

# verdicts of RX records: the decoder counter the frame landed in (docs/protocol.md, "Receiving")
# OVERSIZED_PART: a piece of a run without 0x00 that goes on in the next record (the run's last piece,
# ended by the 0x00, is OVERSIZED: counted once, as the decoder counts it)
OK, COBS_ERROR, CRC_ERROR, BAD_LENGTH, UNKNOWN_ID, OVERSIZED, OVERSIZED_PART = range(7)
VERDICT_COUNTERS = {OK: "frames_ok", COBS_ERROR: "cobs_errors", CRC_ERROR: "crc_errors",
                    BAD_LENGTH: "bad_length", UNKNOWN_ID: "unknown_id", OVERSIZED: "oversized"}
VERDICT_NAMES = {OK: "ok", COBS_ERROR: "cobs_error", CRC_ERROR: "crc_error", BAD_LENGTH: "bad_length",
                 UNKNOWN_ID: "unknown_id", OVERSIZED: "oversized", OVERSIZED_PART: "oversized_part"}

_REC = struct.Struct("<BBdH")
MAX_DATA = 0xFFFF
OVERSIZED_CHUNK = 4096    # garbage without a 0x00 is stored in pieces of this size (nothing dropped)


class LogError(BikectlError):
    """A log file that cannot be written or read."""


@dataclass
class Record:
    kind: int                        # RX, TX or EVENT
    verdict: int                     # OK or the rejection (RX); OK for TX and EVENT
    t_host: float                    # host time (s since the epoch) when the bytes were read / written
    data: bytes                      # the COBS frame without delimiter, or the event's JSON
    message: Optional[Message] = None   # decoded frame (RX/TX with verdict OK)
    event: Optional[dict] = None        # EVENT records

    @property
    def kind_name(self) -> str:
        return KIND_NAMES.get(self.kind, str(self.kind))

    @property
    def verdict_name(self) -> str:
        return VERDICT_NAMES.get(self.verdict, str(self.verdict))


def version_info(msg: Message) -> dict:
    return {k: msg.fields[k] for k in ("fw_major", "fw_minor", "fw_patch", "variant", "loop_rate_hz",
                                       "protocol_version", "schema_hash", "param_count")}


# ------------------------------------------------------------------ writer
class LogWriter:
    """Appends records to a new log file; every write() call is flushed to the OS before it returns."""

    def __init__(self, path, port: str = "", firmware: Optional[dict] = None, note: str = ""):
        self.path = os.fspath(path)
        try:
            self._f = open(self.path, "xb")
        except FileExistsError:
            raise LogError(f"{self.path} exists: give another file name (a log is never overwritten)") from None
        except OSError as e:
            raise LogError(f"cannot create log {self.path}: {e.strerror}") from None
        self._failed = False
        self._lock = threading.Lock()
        self.t_start = time.time()
        self.header = {"format": FORMAT_VERSION, "bikectl": __version__,
                       "protocol_version": SCHEMA.version, "schema_hash": SCHEMA.schema_hash,
                       "start_time": self.t_start,
                       "start_time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self.t_start)),
                       "port": port, "baud": SCHEMA.baud, "firmware": firmware, "note": note}
        self._write(MAGIC + f"{FORMAT_VERSION} ".encode() + json.dumps(self.header).encode() + b"\n")
        self.records = 0

    def _write(self, data: bytes) -> None:
        try:
            with self._lock:      # the monitor's port reader and its sender write from two threads
                self._f.write(data)
                self._f.flush()
        except OSError as e:
            self._failed = True
            raise LogError(f"cannot write log {self.path}: {e.strerror}") from None

    @staticmethod
    def pack(kind: int, verdict: int, t_host: float, data: bytes) -> bytes:
        if len(data) > MAX_DATA:
            raise LogError(f"log record of {len(data)} bytes is longer than {MAX_DATA}")
        return _REC.pack(kind, verdict, t_host, len(data)) + data

    def write_batch(self, records) -> None:
        """(kind, verdict, t_host, data) tuples: one write, one flush."""
        buf = b"".join(self.pack(*r) for r in records)
        if buf:
            self._write(buf)
            self.records += len(records)

    def rx(self, data: bytes, verdict: int = OK, t_host: Optional[float] = None) -> None:
        self.write_batch([(RX, verdict, time.time() if t_host is None else t_host, bytes(data))])

    def tx(self, frame: bytes, t_host: Optional[float] = None) -> None:
        """A frame as sent (with or without its 0x00 delimiter; stored without)."""
        frame = bytes(frame).strip(b"\x00")
        self.write_batch([(TX, OK, time.time() if t_host is None else t_host, frame)])

    def event(self, name: str, t_host: Optional[float] = None, **info) -> None:
        body = json.dumps({"event": name, **info}, default=str).encode()
        self.write_batch([(EVENT, OK, time.time() if t_host is None else t_host, body)])

    def close(self) -> None:
        if self._f.closed:
            return
        try:
            self._f.close()     # the file is closed even when this last flush fails
        except OSError as e:
            if not self._failed:    # a failed write has already said so
                raise LogError(f"cannot write log {self.path}: {e.strerror}") from None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ------------------------------------------------------------------ reader
class LogReader:
    """Iterates the records of a log, decoding frames through the codec.

    `header` is the header dict; after iteration, `counters` are the receive counters of the RX frames
    (as the monitor counted them: seq gaps included), `truncated_bytes` the bytes of a record cut short at
    the end (a crash while writing) and `firmware` the last VERSION seen (header or frames)."""

    def __init__(self, path):
        self.path = os.fspath(path)
        try:
            with open(self.path, "rb") as f:
                line = f.readline(HEADER_MAX)
                self._offset = f.tell()
        except FileNotFoundError:
            raise LogError(f"no such log: {self.path}") from None
        except IsADirectoryError:
            raise LogError(f"{self.path} is a directory, not a log") from None
        except OSError as e:
            raise LogError(f"cannot read log {self.path}: {e.strerror}") from None
        if not line.startswith(MAGIC):
            raise LogError(f"{self.path} is not a bikectl log (no '{MAGIC.decode().strip()}' header); "
                           "record one with `bikectl monitor --record FILE`")
        if not line.endswith(b"\n"):
            raise LogError(f"{self.path}: the header line is cut short (the recording died while starting)")
        try:
            version_text, header_text = line[len(MAGIC):].decode().split(" ", 1)
            version = int(version_text)
            self.header = json.loads(header_text)
        except (ValueError, UnicodeDecodeError):
            raise LogError(f"{self.path}: unreadable log header") from None
        if version != FORMAT_VERSION:
            raise LogError(f"{self.path} is log format {version}; this bikectl reads format {FORMAT_VERSION}: "
                           "use the bikectl that recorded it")
        if self.header.get("schema_hash") != SCHEMA.schema_hash:
            raise LogError(f"{self.path} was recorded with protocol schema {self.header.get('schema_hash', 0):08x}, "
                           f"this bikectl has {SCHEMA.schema_hash:08x}: the frames cannot be decoded; use the "
                           f"bikectl of that firmware (bikectl {self.header.get('bikectl')})")
        self.firmware = self.header.get("firmware")
        self.t_start = float(self.header.get("start_time", 0.0))
        self.truncated_bytes = 0
        self.counters = FrameDecoder().counters

    def __iter__(self) -> Iterator[Record]:
        rx_dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "from_fw"])
        tx_dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "to_fw"])
        self.counters = rx_dec.counters
        self.truncated_bytes = 0
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            while True:
                head = f.read(_REC.size)
                if not head:
                    return
                if len(head) < _REC.size:
                    self.truncated_bytes = len(head)
                    return
                kind, verdict, t_host, n = _REC.unpack(head)
                if kind not in KIND_NAMES or verdict not in VERDICT_NAMES:
                    raise LogError(f"{self.path}: corrupt record at byte {f.tell() - _REC.size} "
                                   f"(kind {kind}, verdict {verdict})")
                data = f.read(n)
                if len(data) < n:
                    self.truncated_bytes = _REC.size + len(data)
                    return
                rec = Record(kind, verdict, t_host, data)
                if kind == RX:
                    if verdict == OK:
                        verdict, rec.message = decode_counted(rx_dec, data)
                        if rec.message is None:
                            raise LogError(f"{self.path}: a frame marked good at byte {f.tell() - n} does not "
                                           "decode: the file is damaged")
                        if rec.message.name == "VERSION":
                            self.firmware = version_info(rec.message)
                    elif verdict != OVERSIZED_PART:
                        # count as the monitor did (the frame itself cannot be trusted)
                        name = VERDICT_COUNTERS[verdict]
                        setattr(rx_dec.counters, name, getattr(rx_dec.counters, name) + 1)
                    rx_dec.counters.bytes_in += n + (verdict != OVERSIZED_PART)
                elif kind == TX:
                    rec.message = tx_dec.decode_frame(data)
                    if rec.message is None:
                        rec.verdict = CRC_ERROR   # the host sent garbage on purpose (tests) or the file is damaged
                else:
                    try:
                        rec.event = json.loads(data.decode())
                    except (ValueError, UnicodeDecodeError):
                        raise LogError(f"{self.path}: unreadable event record at byte {f.tell() - n}") from None
                    if rec.event.get("event") == "version":
                        self.firmware = rec.event.get("firmware")
                yield rec

    def messages(self, name: Optional[str] = None) -> Iterator[Record]:
        """Good received frames (of one message name)."""
        for rec in self:
            if rec.kind == RX and rec.message is not None and (name is None or rec.message.name == name):
                yield rec


# ------------------------------------------------------------------ receiving with a log
def decode_counted(dec: FrameDecoder, part: bytes) -> tuple:
    """(verdict, Message or None) of one frame (no delimiter) through `dec`, which counts it.

    A VERSION with nonce 0 is the one the firmware sends after a reset, when its seq restarts at 0: the
    jump to it is no loss, so its gap is not counted (the monitor and the log reader agree on this)."""
    c = dec.counters
    before = (c.cobs_errors, c.crc_errors, c.bad_length, c.unknown_id, c.seq_gaps)
    msg = dec.decode_frame(part)
    if msg is not None:
        if msg.name == "VERSION" and msg.fields["nonce"] == 0:
            c.seq_gaps = before[4]
        return OK, msg
    after = (c.cobs_errors, c.crc_errors, c.bad_length, c.unknown_id)
    for verdict, b, a in zip((COBS_ERROR, CRC_ERROR, BAD_LENGTH, UNKNOWN_ID), before, after):
        if a != b:
            return verdict, None
    raise AssertionError("FrameDecoder rejected a frame without counting it")


class FrameTap:
    """Reads a link's port, splits the bytes into frames, logs every frame (with its verdict) and decodes
    the good ones with the link's decoder (so `link.counters` count exactly what the log holds).

    Frames are split as FrameDecoder.feed splits them; a run of bytes with no 0x00 longer than the longest
    frame counts once as `oversized` and is logged whole, in pieces of OVERSIZED_CHUNK bytes."""

    def __init__(self, link, log: Optional[LogWriter] = None):
        self.link = link
        self.dec = link.decoder
        self.log = log
        self._buf = bytearray()
        self._oversized = False    # the current run is already longer than the longest frame

    def feed(self, data: bytes, t_host: Optional[float] = None) -> List[Record]:
        """Split, decode and log `data` (bytes just read); returns the records of the frames it completed."""
        t = time.time() if t_host is None else t_host
        self.dec.counters.bytes_in += len(data)
        out: List[Record] = []
        rows = []
        parts = bytes(data).split(b"\x00")
        last = parts.pop()    # bytes after the last 0x00 (or all of them): the frame still arriving
        for i, part in enumerate(parts):
            part = bytes(self._buf) + part if i == 0 else part
            if i == 0:
                self._buf.clear()
            if self._oversized or len(part) > self.dec.max_encoded:
                self.dec.counters.oversized += 1
                self._oversized = False
                rows.append((RX, OVERSIZED, t, part))     # even if empty: it ends the run (counted once)
                out.append(Record(RX, OVERSIZED, t, part))
                continue
            if not part:
                continue   # 0x00 0x00: an empty frame, ignored by every receiver
            verdict, msg = decode_counted(self.dec, part)
            rows.append((RX, verdict, t, part))
            out.append(Record(RX, verdict, t, part, message=msg))
        self._buf += last
        while len(self._buf) > max(self.dec.max_encoded, OVERSIZED_CHUNK):
            # a run without a delimiter: log it now (the reader needs nothing from it but the bytes)
            piece = bytes(self._buf[:OVERSIZED_CHUNK])
            del self._buf[:OVERSIZED_CHUNK]
            self._oversized = True
            rows.append((RX, OVERSIZED_PART, t, piece))
            out.append(Record(RX, OVERSIZED_PART, t, piece))
        if len(self._buf) > self.dec.max_encoded:
            self._oversized = True
        if self.log is not None and rows:
            self.log.write_batch(rows)
        return out

    def read(self, timeout: float = 0.0) -> List[Record]:
        """What the port has now (waiting up to `timeout` s for the first byte). Raises LinkError (a
        BikectlError) if the port went away; everything read before is already logged."""
        from .link import LinkError
        port = self.link.port
        try:
            n = port.in_waiting
            if not n and timeout > 0:
                fd = _fileno(port)
                if fd is not None:
                    # wait without touching port.timeout (on a real port, setting it reconfigures termios)
                    if select.select([fd], [], [], timeout)[0]:
                        n = max(port.in_waiting, 1)   # readable with nothing waiting: a vanished device,
                    data = port.read(n) if n else b""   # which this read reports as an error
                else:                                   # loop://, socket://: pyserial's own timeout
                    old = port.timeout
                    try:
                        port.timeout = timeout
                        first = port.read(1)
                    finally:
                        port.timeout = old
                    data = first + (port.read(port.in_waiting) if first else b"")
            else:
                data = port.read(n) if n else b""
        except (serial.SerialException, OSError, TypeError) as e:
            # pyserial raises TypeError from in_waiting on a closed pty in some versions
            raise LinkError(f"lost the serial port {getattr(port, 'name', port)}: {e}") from None
        return self.feed(data) if data else []

    def send(self, name: str, **fields) -> int:
        """Send a message through the link and log the frame as sent; returns its seq."""
        seq = self.link.send(name, **fields)
        if self.log is not None:
            self.log.tx(encode(name, seq=seq, **fields))
        return seq


def _fileno(port) -> Optional[int]:
    try:
        return port.fileno()
    except (AttributeError, NotImplementedError, OSError, ValueError, serial.SerialException):
        return None


# ------------------------------------------------------------------ CSV export
def csv_columns(message: str) -> List[str]:
    """Header of the CSV of one message: host time, seq, then one column per field (arrays: one per item),
    named `field [unit]` when the field has a unit (values are in that unit: scales already applied)."""
    md = _message_def(message)
    cols = ["host_time_s", "seq"]
    for f in md.fields:
        names = [f.name] if f.count == 1 else [f"{f.name}[{i}]" for i in range(f.count)]
        cols += [f"{n} [{f.unit}]" if f.unit and f.unit != "1" else n for n in names]
    return cols


def _message_def(message: str):
    try:
        return SCHEMA.message(message)
    except (KeyError, BikectlError):
        raise LogError(f"unknown message {message!r}; messages: {', '.join(m.name for m in SCHEMA.messages)}") from None


def export_csv(log_path, out, message: str = "TELEMETRY", names: bool = False) -> int:
    """Write the good frames of `message` (received, or sent by the host for host -> fw messages) of a log
    as CSV to the text stream `out`; host_time_s is seconds since the log's start. `names`: enum fields
    as names (bit sets as 'A|B') instead of numbers. Returns the number of rows."""
    import csv
    md = _message_def(message)
    reader = LogReader(log_path)
    kind = RX if md.direction == "from_fw" else TX
    w = csv.writer(out, lineterminator="\n")
    w.writerow(csv_columns(message))
    rows = 0
    for rec in reader:
        m = rec.message
        if rec.kind != kind or m is None or m.name != message:
            continue
        row = [f"{rec.t_host - reader.t_start:.6f}", m.seq]
        for f in md.fields:
            v = m.fields[f.name]
            if f.count > 1:
                row += [_fmt(x) for x in v]
            elif names and f.enum:
                if f.description.startswith("bits"):   # the schema marks bit sets so
                    row.append("|".join(SCHEMA.bit_names(f.enum, v)))
                else:
                    row.append(SCHEMA.enum_name(f.enum, v))
            else:
                row.append(_fmt(v))
        w.writerow(row)
        rows += 1
    return rows


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.7g}"
    return str(v)
