"""bikectl.logs: the log format loses nothing (good, corrupted and garbage frames, host frames, events),
reads back through the codec, survives a truncated tail and a kill -9 of the recording process, and names
every problem it refuses."""
import json
import os
import pty
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bikectl.link import Link
from bikectl.logs import (CRC_ERROR, EVENT, MAGIC, OK, OVERSIZED, OVERSIZED_PART, RX, TX, COBS_ERROR, UNKNOWN_ID, BAD_LENGTH,
                          FrameTap, LogError, LogReader, LogWriter)
from bikectl.protocol import SCHEMA, FrameDecoder, cobs_decode, cobs_encode, encode

REPO = Path(__file__).resolve().parents[2]


def telemetry(k, **over):
    f = dict(time_ms=2 * k, phi_deg=-18.0 + 0.01 * k, phi_ref_deg=0.0, gyro_rate_dps=1.5, gyro_bias_dps=-0.2,
             delta_deg=3.0, delta_ref_deg=3.5, motor_cmd=0.25, critic_r=-0.01, loop_load_pct=40.0,
             status=1 | 8 | 16, mode="BALANCE", faults=0, rx_rejected=0, overruns=0)
    f.update(over)
    return encode("TELEMETRY", seq=k & 0xFF, **f)


def corrupt(frame: bytes) -> bytes:
    """The same frame with one payload bit flipped (valid COBS, wrong CRC)."""
    body = bytearray(cobs_decode(frame[:-1]))
    body[4] ^= 0x01
    return cobs_encode(body) + b"\x00"


def test_round_trip_keeps_every_frame_with_its_verdict(tmp_path):
    good = [telemetry(k) for k in range(5)]
    bad_crc = corrupt(telemetry(5))
    unknown = bytes([3, 200, 1]) + b"\x00"            # COBS of id 200, seq 1... too short / unknown
    stream = b"".join(good[:3]) + bad_crc + b"\x07\x01\x00" + b"\x00\x00" + good[3] + good[4] + unknown
    path = tmp_path / "a.bikelog"
    with Link("loop://") as link, LogWriter(path, port="loop://") as log:
        tap = FrameTap(link, log)
        link.send_raw(stream)
        recs = []
        for _ in range(20):
            recs += tap.read(0.05)
            if len(recs) >= 8:
                break
        tap.send("COMMAND", command="ARM")
        log.event("note", text="hello")
        live_counters = dict(link.counters)
    assert [r.verdict for r in recs] == [OK, OK, OK, CRC_ERROR, COBS_ERROR, OK, OK, BAD_LENGTH]
    reader = LogReader(path)
    assert reader.header["port"] == "loop://" and reader.header["schema_hash"] == SCHEMA.schema_hash
    assert reader.header["protocol_version"] == SCHEMA.version and reader.header["format"] == 1
    back = list(reader)
    rx = [r for r in back if r.kind == RX]
    # the raw bytes of every frame, as received, good or not
    assert [r.data + b"\x00" for r in rx] == [good[0], good[1], good[2], bad_crc, b"\x07\x01\x00", good[3],
                                               good[4], unknown]
    assert [r.verdict for r in rx] == [r.verdict for r in recs]
    assert [r.message.seq for r in rx if r.message] == [0, 1, 2, 3, 4]
    assert rx[1].message.phi_deg == pytest.approx(-17.99)
    tx = [r for r in back if r.kind == TX]
    assert len(tx) == 1 and tx[0].message.name == "COMMAND" and tx[0].message.command == SCHEMA.enums["command"]["ARM"]
    ev = [r for r in back if r.kind == EVENT]
    assert ev[0].event == {"event": "note", "text": "hello"}
    # the reader counts as the live link did (the lost frame 5 is a CRC error, not a gap: seq 3 follows 2)
    c = reader.counters.as_dict()
    for k in ("frames_ok", "crc_errors", "cobs_errors", "bad_length", "seq_gaps", "oversized", "unknown_id"):
        assert c[k] == live_counters[k], k
    assert c["frames_ok"] == 5 and c["crc_errors"] == 1 and c["cobs_errors"] == 1 and c["bad_length"] == 1
    assert reader.truncated_bytes == 0


def test_tap_counts_like_the_frame_decoder_and_logs_oversized_runs_whole(tmp_path):
    garbage = bytes((i % 255) + 1 for i in range(9000))            # no 0x00 at all
    stream = telemetry(0) + garbage + b"\x00" + telemetry(1) + b"\x11" * 70 + b"\x00" + telemetry(3)
    ref = FrameDecoder()
    ref.feed(stream)
    path = tmp_path / "o.bikelog"
    with Link("loop://") as link, LogWriter(path) as log:
        tap = FrameTap(link, log)
        for i in range(0, len(stream), 997):                       # odd chunks, as a port delivers them
            tap.feed(stream[i:i + 997])
        assert link.decoder.counters.as_dict() == ref.counters.as_dict()
    rx = [r for r in LogReader(path) if r.kind == RX]
    over = [r for r in rx if r.verdict in (OVERSIZED, OVERSIZED_PART)]
    assert b"".join(r.data for r in over) == garbage + b"\x11" * 70    # nothing dropped
    assert [r.message.seq for r in rx if r.message] == [0, 1, 3]
    reader = LogReader(path)
    list(reader)
    assert reader.counters.oversized == 2 and reader.counters.seq_gaps == 1


def test_version_after_reset_is_not_counted_as_loss(tmp_path):
    version = encode("VERSION", seq=0, nonce=0, protocol_version=1, schema_hash=SCHEMA.schema_hash, fw_major=0,
                     fw_minor=1, fw_patch=0, variant="BIKE", loop_rate_hz=500, reset_cause="EXTERNAL",
                     param_source="EEPROM", uptime_ms=0, param_count=len(SCHEMA.params))
    stream = telemetry(7) + telemetry(8) + version + telemetry(1)   # reset: the firmware's seq restarts
    path = tmp_path / "v.bikelog"
    with Link("loop://") as link, LogWriter(path) as log:
        FrameTap(link, log).feed(stream)
        assert link.counters["seq_gaps"] == 0
    reader = LogReader(path)
    list(reader)
    assert reader.counters.seq_gaps == 0 and reader.firmware["fw_minor"] == 1 and reader.firmware["variant"] == 0


def test_truncated_last_record_reads_back_to_the_last_whole_frame(tmp_path):
    path = tmp_path / "t.bikelog"
    with LogWriter(path) as log:
        for k in range(10):
            log.rx(telemetry(k)[:-1])
    full = path.read_bytes()
    for cut in (1, 5, 13, 20):
        p = tmp_path / f"cut{cut}.bikelog"
        p.write_bytes(full[:-cut])
        r = LogReader(p)
        got = [rec.message.seq for rec in r]
        assert got == list(range(9)) and r.truncated_bytes > 0


FAKE_FIRMWARE_RATE = 0.002   # s between TELEMETRY frames (500 Hz)


def test_kill_9_while_recording_keeps_every_frame_read(tmp_path):
    """A real recording process (FrameTap + LogWriter on a pty) is killed with SIGKILL mid-stream; the log
    reads back every frame up to the last one it logged, in order, none missing."""
    master, slave = pty.openpty()
    slave_path = os.ttyname(slave)
    path = tmp_path / "k.bikelog"
    script = (
        "import sys, time\n"
        "from bikectl.link import Link\n"
        "from bikectl.logs import FrameTap, LogWriter\n"
        "link = Link(sys.argv[1])\n"
        "log = LogWriter(sys.argv[2], port=sys.argv[1])\n"
        "tap = FrameTap(link, log)\n"
        "print('ready', flush=True)\n"
        "while True:\n"
        "    tap.read(0.05)\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "host"), str(REPO)]))
    proc = subprocess.Popen([sys.executable, "-c", script, slave_path, str(path)], stdout=subprocess.PIPE,
                            env=env, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        sent = []
        k = 0
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            f = telemetry(k)
            os.write(master, f)
            sent.append(f)
            k += 1
            time.sleep(FAKE_FIRMWARE_RATE)
            if k % 50 == 0 and sum(1 for _ in LogReader(path)) >= 200:
                break
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        os.close(master)
        os.close(slave)
    reader = LogReader(path)
    got = [r.data + b"\x00" for r in reader]
    assert len(got) >= 200
    assert got == sent[:len(got)]                 # a prefix of what was sent: nothing lost or reordered
    assert reader.counters.seq_gaps == 0 and reader.counters.rejected == 0


# ------------------------------------------------------------------ every error message
def test_writer_errors(tmp_path):
    p = tmp_path / "x.bikelog"
    p.write_bytes(b"old")
    with pytest.raises(LogError, match="exists: give another file name"):
        LogWriter(p)
    assert p.read_bytes() == b"old"             # never overwritten
    with pytest.raises(LogError, match="cannot create log .*No such file"):
        LogWriter(tmp_path / "missing-dir" / "x.bikelog")
    with LogWriter(tmp_path / "y.bikelog") as log:
        with pytest.raises(LogError, match="longer than 65535"):
            log.rx(b"\x01" * 70000)
    # a full disk: the writer's file swapped for /dev/full (every write fails with ENOSPC)
    log = LogWriter(tmp_path / "z.bikelog")
    log._f.close()
    log._f = open("/dev/full", "wb")
    with pytest.raises(LogError, match="cannot write log .*z.bikelog: No space left on device"):
        log.rx(telemetry(0)[:-1])
    log.close()


def header(**over):
    h = {"format": 1, "schema_hash": SCHEMA.schema_hash, "start_time": 0.0}
    h.update(over)
    return MAGIC + f"{h['format']} ".encode() + json.dumps(h).encode() + b"\n"


@pytest.mark.parametrize("content, message", [
    (b"time,phi\n1,2\n", "is not a bikectl log"),
    (MAGIC + b"1 {\"format\": 1", "header line is cut short"),
    (MAGIC + b"1 {not json}\n", "unreadable log header"),
    (header(format=9), "is log format 9; this bikectl reads format 1"),
    (header(schema_hash=0x1234), "recorded with protocol schema 00001234.*cannot be decoded"),
    (header() + bytes([9, 0]) + b"\0" * 10, "corrupt record at byte"),
    (header() + LogWriter.pack(RX, OK, 0.0, corrupt(telemetry(1))[:-1]), "marked good .* does not decode"),
    (header() + LogWriter.pack(EVENT, OK, 0.0, b"{nope"), "unreadable event record"),
])
def test_reader_errors(tmp_path, content, message):
    p = tmp_path / "bad.bikelog"
    p.write_bytes(content)
    with pytest.raises(LogError, match=message):
        list(LogReader(p))


def test_reader_file_errors(tmp_path):
    with pytest.raises(LogError, match="no such log"):
        LogReader(tmp_path / "nope.bikelog")
    with pytest.raises(LogError, match="is a directory, not a log"):
        LogReader(tmp_path)
