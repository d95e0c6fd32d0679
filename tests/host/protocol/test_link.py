import os
import threading
import time

import pytest
import serial

from bikectl.link import Link, LinkError
from bikectl.protocol import SCHEMA, FrameDecoder, ProtocolError, encode


def test_loop_url_round_trip_and_counters():
    with Link("loop://") as link:
        link.send("PARAM_SET", param_id=0, value=42.0)
        link.send_raw(b"\x05\x01\x00")                    # a COBS error on the wire
        link.send("COMMAND", command="ARM")
        a = link.recv(0.5)
        b = link.recv(0.5)
        assert (a.name, a.seq, a.value) == ("PARAM_SET", 0, 42.0)
        assert (b.name, b.seq, b.command) == ("COMMAND", 1, SCHEMA.enums["command"]["ARM"])
        assert link.recv(0.05) is None
        c = link.counters
        assert c["frames_ok"] == 2 and c["cobs_errors"] == 1 and c["frames_sent"] == 2 and c["seq_gaps"] == 0


def test_recv_by_name_keeps_other_messages():
    with Link("loop://") as link:
        link.send("HELLO", nonce=1)
        link.send("ACK", request_id=1, request_seq=2)
        assert link.recv(0.5, name="ACK").request_seq == 2
        assert link.recv(0.5).name == "HELLO"


def test_handshake_timeout_is_a_clear_error():
    with Link("loop://") as link:
        t0 = time.monotonic()
        with pytest.raises(ProtocolError, match="no VERSION reply"):
            link.handshake(timeout=0.3)
        assert time.monotonic() - t0 < 1.0


def test_bad_port_is_a_clear_error(tmp_path):
    with pytest.raises(LinkError, match="cannot open serial port"):
        Link(str(tmp_path / "no-such-tty"))


class FakeFirmware(threading.Thread):
    """The far end of a pty: answers HELLO with VERSION and PARAM_SET with ERROR, like the firmware does."""

    def __init__(self, fd, schema_hash=SCHEMA.schema_hash):
        super().__init__(daemon=True)
        self.fd = fd
        self.hash = schema_hash
        self.dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "to_fw"])
        self.stop = False
        self.seq = 0

    def reply(self, name, **f):
        os.write(self.fd, encode(name, seq=self.seq, **f))
        self.seq = (self.seq + 1) & 0xFF

    def run(self):
        import select
        while not self.stop:
            r, _, _ = select.select([self.fd], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self.fd, 256)
            except OSError:
                return
            for m in self.dec.feed(data):
                if m.name == "HELLO":
                    self.reply("TELEMETRY", **{f.name: 0 for f in SCHEMA.message("TELEMETRY").fields})
                    self.reply("VERSION", nonce=m.nonce, protocol_version=SCHEMA.version, schema_hash=self.hash,
                               fw_major=0, fw_minor=1, fw_patch=0, variant="HIL", loop_rate_hz=500,
                               reset_cause="EXTERNAL", param_source="EEPROM", uptime_ms=1234,
                               param_count=len(SCHEMA.params))
                elif m.name == "PARAM_SET":
                    self.reply("ERROR", request_id=m.id, request_seq=m.seq, code="OUT_OF_RANGE", detail=m.param_id)


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    name = os.ttyname(slave)
    yield master, name
    os.close(master)
    os.close(slave)


def test_pty_handshake_and_error_reply(pty_pair):
    master, name = pty_pair
    fw = FakeFirmware(master)
    fw.start()
    try:
        with Link(name) as link:
            v = link.handshake(timeout=2.0)
            assert v.loop_rate_hz == 500 and v.variant == SCHEMA.enums["variant"]["HIL"]
            with pytest.raises(ProtocolError, match="PARAM_SET refused: OUT_OF_RANGE"):
                link.request("PARAM_SET", "PARAM_VALUE", timeout=2.0, param_id=14, value=400.0)
            # the TELEMETRY sent before VERSION is still there for recv()
            assert link.recv(0.5).name == "TELEMETRY"
            assert link.counters["crc_errors"] == 0 and fw.dec.counters.frames_ok == 2   # HELLO, PARAM_SET
    finally:
        fw.stop = True
        fw.join(2)


def test_pty_schema_mismatch_is_refused(pty_pair):
    master, name = pty_pair
    fw = FakeFirmware(master, schema_hash=SCHEMA.schema_hash ^ 1)
    fw.start()
    try:
        with Link(name) as link:
            with pytest.raises(ProtocolError, match="flash the firmware built from this checkout"):
                link.handshake(timeout=2.0)
    finally:
        fw.stop = True
        fw.join(2)


def test_link_over_an_open_serial_object_and_socket_url():
    port = serial.serial_for_url("loop://", timeout=0)
    link = Link(port)
    link.send("PARAM_GET", param_id=255)
    assert link.recv(0.5).param_id == 255
    link.close()
    assert port.is_open                               # not ours to close
    port.close()
