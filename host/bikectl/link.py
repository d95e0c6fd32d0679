"""A protocol link over any pyserial port: a real UNO, the virtual UNO's pty, loop://, socket://.

    with Link("/dev/ttyACM0") as link:          # or Link(serial_object), Link("loop://")
        version = link.handshake()
        link.send("COMMAND", command="ARM")
        msg = link.recv(timeout=0.5)            # a Message or None

The link numbers the frames it sends (seq per direction) and counts what its decoder rejects or misses
(`counters`). The codec is bikectl.protocol; the format is docs/protocol.md."""
from __future__ import annotations

import collections
import os
import time
from typing import Optional, Union

import serial

from .autoreset import keep_dtr_on_close
from .errors import BikectlError
from .protocol.codec import SCHEMA, FrameDecoder, Message, ProtocolError, encode

DEFAULT_BAUD = SCHEMA.baud


class LinkError(BikectlError):
    """The port cannot be opened or used."""


class Link:
    def __init__(self, port: Union[str, "serial.SerialBase"], baudrate: int = DEFAULT_BAUD, accept=None,
                 open_timeout: float = 0.0, owns: Optional[bool] = None):
        """port: a URL or path for serial.serial_for_url, or an open pyserial object (not closed by us
        unless we opened it, or owns=True: bikectl.connection opens the port itself to name open errors).
        accept: message names to deliver (default all; others count as unknown_id)."""
        if isinstance(port, (str, os.PathLike)):
            try:
                self.port = serial.serial_for_url(os.fspath(port), baudrate=baudrate, timeout=open_timeout)
            except (serial.SerialException, ValueError, OSError) as e:
                raise LinkError(f"cannot open serial port {port}: {e}") from None
            keep_dtr_on_close(self.port)   # our close leaves the board running (bikectl.autoreset)
            self._owns = True
        else:
            self.port = port
            self._owns = bool(owns)
        self.decoder = FrameDecoder(accept=accept)
        self._queue = collections.deque()
        self._tx_seq = 0
        self.frames_sent = 0

    # -- context manager
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._owns and self.port is not None:
            self.port.close()

    @property
    def counters(self) -> dict:
        d = self.decoder.counters.as_dict()
        d["frames_sent"] = self.frames_sent
        return d

    # -- sending
    def send(self, msg: Union[str, Message], **fields) -> int:
        """Send a message (a name plus fields, or a Message whose fields are used); returns its seq."""
        if isinstance(msg, Message):
            if fields:
                raise ProtocolError("send(Message) takes no extra fields")
            name, fields = msg.name, msg.fields
        else:
            name = msg
        seq = self._tx_seq
        frame = encode(name, seq=seq, **fields)
        try:
            self.port.write(frame)
            self.port.flush()
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"cannot write to {getattr(self.port, 'name', self.port)}: {e}") from None
        self._tx_seq = (seq + 1) & 0xFF
        self.frames_sent += 1
        return seq

    def send_raw(self, data: bytes) -> None:
        """Bytes as they are (tests: garbage, corrupted frames). Does not advance seq."""
        self.port.write(data)
        self.port.flush()

    # -- receiving
    def poll(self) -> int:
        """Read what the port has now, without waiting; returns the number of messages queued."""
        try:
            n = self.port.in_waiting
            if n:
                self._queue.extend(self.decoder.feed(self.port.read(n)))
        except (serial.SerialException, OSError) as e:
            raise LinkError(f"cannot read from {getattr(self.port, 'name', self.port)}: {e}") from None
        return len(self._queue)

    def recv(self, timeout: Optional[float] = 0.1, name: Optional[str] = None) -> Optional[Message]:
        """The next message (of `name`, if given: others are kept in order) or None after `timeout` s."""
        deadline = time.monotonic() + (timeout or 0.0)
        while True:
            m = self._take(name)
            if m is not None:
                return m
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            self.poll()
            if self._take(name, peek=True) is None:
                # block for the first byte (up to the time left), then drain what followed it
                old = self.port.timeout
                try:
                    self.port.timeout = min(left, 0.05)
                    first = self.port.read(1)
                finally:
                    self.port.timeout = old
                if first:
                    self._queue.extend(self.decoder.feed(first))
                    self.poll()

    def unread(self, messages) -> None:
        """Put messages back at the front of the queue, in order (a reply matcher keeps what it skipped)."""
        self._queue.extendleft(reversed(list(messages)))

    def _take(self, name, peek=False):
        if not self._queue:
            return None
        if name is None:
            return self._queue[0] if peek else self._queue.popleft()
        for i, m in enumerate(self._queue):
            if m.name == name:
                if not peek:
                    del self._queue[i]
                return m
        return None

    def request(self, name: str, reply: str, timeout: float = 0.5, **fields) -> Message:
        """Send a request and wait for `reply` (ACK, PARAM_VALUE, ...). Raises ProtocolError on the peer's
        ERROR about this request (code named) or on timeout. Other messages stay queued for recv()."""
        seq = self.send(name, **fields)
        req_id = SCHEMA.message(name).id
        deadline = time.monotonic() + timeout
        kept = []
        try:
            while True:
                m = self.recv(max(deadline - time.monotonic(), 0.0))
                if m is None:
                    raise ProtocolError(f"no {reply} reply to {name} within {timeout:g} s")
                if m.name == "ERROR" and m.request_seq == seq and m.request_id == req_id:
                    raise ProtocolError(f"{name} refused: {SCHEMA.enum_name('error', m.code)} (detail {m.detail})")
                if m.name == reply:
                    return m
                kept.append(m)
        finally:
            self._queue.extendleft(reversed(kept))

    # -- handshake
    def handshake(self, timeout: float = 1.0, retries: int = 3) -> Message:
        """HELLO -> VERSION. Checks protocol version and schema hash; returns the VERSION message.

        Leads with a 0x00 so a firmware that saw half a frame resynchronizes; retries because the UNO's
        auto-reset swallows what arrives during its bootloader (when the open did reset it)."""
        nonce = int.from_bytes(os.urandom(2), "little") or 1
        for _ in range(max(1, retries)):
            self.send_raw(b"\x00")
            self.send("HELLO", nonce=nonce)
            deadline = time.monotonic() + timeout / max(1, retries)
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                m = self.recv(left, name="VERSION")
                if m is None:
                    break
                if m.nonce == 0:
                    break      # the board announces a reset: it missed our HELLO, send it again now
                if m.nonce != nonce:
                    continue   # a stale reply
                if m.protocol_version != SCHEMA.version or m.schema_hash != SCHEMA.schema_hash:
                    raise ProtocolError(
                        f"firmware speaks protocol {m.protocol_version} (schema {m.schema_hash:08x}), this host "
                        f"{SCHEMA.version} (schema {SCHEMA.schema_hash:08x}): flash the firmware built from "
                        "this checkout (bikectl flash) or use the matching bikectl")
                self.decoder.reset_seq()
                return m
        raise ProtocolError(f"no VERSION reply to HELLO within {timeout:g} s on "
                            f"{getattr(self.port, 'name', self.port)}: is the bike firmware running on that port?")
