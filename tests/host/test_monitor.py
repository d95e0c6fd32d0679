"""bikectl monitor, replay and the live plot.

- End to end: `bikectl monitor --headless --record --arm` against the virtual UNO running the `uno` build
  (driven in lockstep with a live-looking MPU6050 by a thread), then export, replay (headless) and report
  on that log.
- Error paths on a pty pair with a fake firmware on the master side (port vanishing mid-recording,
  garbage, no reply, other schema, refused commands) and on pyserial's loop://.
- The keyboard controls, the status line, the plot (Agg) and the monitor benchmark's output."""
import csv
import json
import os
import pty
import sys
import threading
import time
from pathlib import Path

import pytest

from bikectl import cli
from bikectl.link import Link
from bikectl.liveplot import PLOTTABLE, LivePlot, TelemetryBuffer, parse_channels
from bikectl.logs import CRC_ERROR, EVENT, RX, TX, LogReader
from bikectl.monitor import Monitor, MonitorError, status_line
from bikectl.protocol import SCHEMA, FrameDecoder, cobs_decode, cobs_encode, encode
from bikectl.errors import BikectlError

from board_helpers import TickedUno, uno_build

CMD = SCHEMA.enums["command"]


# ------------------------------------------------------------------ the virtual UNO, end to end
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    fw = uno_build(tmp_path_factory.getbasetemp())       # shared with the other host tests
    d = tmp_path_factory.mktemp("monitor")
    log, png = d / "run.bikelog", d / "live.png"
    with TickedUno(fw.elf) as bike:     # lockstep, ticked by a thread with a live-looking level IMU
        rc = cli.main(["monitor", "--headless", "--port", bike.port, "--record", str(log), "--duration", "2.5",
                       "--channels", "phi_deg,phi_ref_deg,delta_deg,motor_cmd,critic_r", "--mode", "BALANCE",
                       "--arm", "--png", str(png)])
    return {"rc": rc, "log": log, "png": png, "dir": d}


@pytest.mark.vuno
def test_monitor_records_the_virtual_uno_and_arms_it(recorded, capsys):
    assert recorded["rc"] == 0
    reader = LogReader(recorded["log"])
    recs = list(reader)
    assert reader.header["port"].startswith("/dev/pts/") and reader.truncated_bytes == 0
    assert reader.firmware["variant"] == 0 and reader.firmware["loop_rate_hz"] == 1000   # the bike build's default
    rx = [r for r in recs if r.kind == RX]
    tel = [r.message for r in rx if r.message is not None and r.message.name == "TELEMETRY"]
    assert len(tel) > 100
    assert all(r.verdict == 0 for r in rx)                  # a clean link: nothing rejected ...
    assert reader.counters.seq_gaps == 0                    # ... and nothing lost
    sent = [r.message for r in recs if r.kind == TX]
    assert [m.name for m in sent][:1] == ["HELLO"]
    commands = [m for m in sent if m.name == "COMMAND"]
    assert [m.command for m in commands] == [CMD["SET_MODE"], CMD["ARM"]]
    acks = [r.message for r in rx if r.message is not None and r.message.name == "ACK"]
    assert {a.request_seq for a in acks} >= {m.seq for m in commands}
    assert tel[-1].status & 1 and SCHEMA.enum_name("mode", tel[-1].mode) == "BALANCE"
    events = [r.event["event"] for r in recs if r.kind == EVENT]
    assert events[0] == "version" and events[-1] == "end"
    assert recorded["png"].stat().st_size > 10_000


@pytest.mark.vuno
def test_export_replay_report_on_the_recording(recorded, capsys):
    log, d = recorded["log"], recorded["dir"]
    n_tel = sum(1 for _ in LogReader(log).messages("TELEMETRY"))
    assert cli.main(["export", str(log), "--csv", str(d / "run.csv")]) == 0
    rows = list(csv.DictReader(open(d / "run.csv")))
    assert len(rows) == n_tel and abs(float(rows[-1]["phi_deg [deg]"])) < 1.0
    capsys.readouterr()
    assert cli.main(["replay", str(log), "--headless", "--speed", "0", "--png", str(d / "replay.png")]) == 0
    assert f"replayed {n_tel} TELEMETRY frames" in capsys.readouterr().out
    assert (d / "replay.png").stat().st_size > 10_000
    assert cli.main(["report", str(log), "--out", str(d / "rep"), "--json", "--band", "0.5"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["telemetry_frames"] == n_tel and r["counters"]["seq_gaps"] == 0
    armed = [s for s in r["segments"] if s["armed"]]
    assert armed and armed[0]["mode"] == "BALANCE" and armed[0]["metrics"]["balanced"]
    assert len(r["figures"]) == 4


# ------------------------------------------------------------------ a fake firmware on a pty pair
class FakeFirmware(threading.Thread):
    """The master side of a pty: answers HELLO with VERSION and COMMAND with ACK (or `refuse`: ERROR),
    streams TELEMETRY every 2 ms; `garbage` bytes and corrupted frames between them on request;
    `vanish_after` frames: closes the master (the port disappears, as an unplugged USB cable)."""

    def __init__(self, schema_hash=SCHEMA.schema_hash, refuse=None, answer_hello=True, vanish_after=None,
                 status=8 | 16, faults=0, stream=True, answer_commands=True):
        super().__init__(daemon=True)
        self.master, slave = pty.openpty()
        self.port = os.ttyname(slave)
        os.close(slave)      # the client opens its own; keeping none here lets a close be seen
        os.set_blocking(self.master, False)
        self.hash, self.refuse, self.answer_hello = schema_hash, refuse, answer_hello
        self.vanish_after, self.status, self.faults = vanish_after, status, faults
        self.stream, self.answer_commands = stream, answer_commands
        self.dec = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "to_fw"])
        self.seq, self.k, self.stop = 0, 0, False
        self.sent_tel = []
        self.garbage = []
        self.got = []
        self.streaming = threading.Event()

    def write(self, frame) -> bool:
        """Write a whole frame, or nothing if the client has stopped reading (a full pty buffer)."""
        try:
            n = os.write(self.master, frame)
        except BlockingIOError:
            return False
        deadline = time.monotonic() + 0.2
        while n < len(frame):      # a partial write: finish it if the client is still reading
            if time.monotonic() > deadline or self.stop:
                return False
            time.sleep(0.001)
            try:
                n += os.write(self.master, frame[n:])
            except BlockingIOError:
                pass
        return True

    def reply(self, name, **f):
        self.write(encode(name, seq=self.seq, **f))
        self.seq = (self.seq + 1) & 0xFF

    def telemetry(self):
        f = dict(time_ms=2 * self.k, phi_deg=1.0, phi_ref_deg=0.0, gyro_rate_dps=0, gyro_bias_dps=0, delta_deg=0,
                 delta_ref_deg=0, motor_cmd=0, critic_r=0, loop_load_pct=30, status=self.status, mode=1,
                 faults=self.faults, rx_rejected=0, overruns=0)
        frame = encode("TELEMETRY", seq=self.seq, **f)
        self.seq = (self.seq + 1) & 0xFF
        self.k += 1
        return frame

    def run(self):
        import select
        try:
            while not self.stop:
                r, _, _ = select.select([self.master], [], [], 0.002)
                if r:
                    try:
                        data = os.read(self.master, 512)
                    except OSError:
                        data = b""      # no client yet (EIO until the slave is opened)
                    for m in self.dec.feed(data):
                        self.got.append(m)
                        if m.name == "HELLO" and self.answer_hello:
                            self.reply("VERSION", nonce=m.nonce, protocol_version=SCHEMA.version, schema_hash=self.hash,
                                       fw_major=0, fw_minor=1, fw_patch=0, variant="BIKE", loop_rate_hz=500,
                                       reset_cause="EXTERNAL", param_source="EEPROM", uptime_ms=1,
                                       param_count=len(SCHEMA.params))
                            if self.stream:
                                self.streaming.set()
                        elif m.name == "COMMAND" and self.answer_commands:
                            name = SCHEMA.enum_name("command", m.command)
                            if self.refuse and name in self.refuse:
                                self.reply("ERROR", request_id=m.id, request_seq=m.seq, code=self.refuse[name],
                                           detail=m.command)
                            else:
                                self.reply("ACK", request_id=m.id, request_seq=m.seq)
                if self.streaming.is_set():
                    frame = self.telemetry()
                    if self.write(frame):
                        self.sent_tel.append(frame)
                    while self.garbage:
                        self.write(self.garbage.pop(0))
                    if self.vanish_after is not None and len(self.sent_tel) >= self.vanish_after:
                        time.sleep(1.0)     # let the client read what was sent (a hangup drops the rest)
                        os.close(self.master)
                        return
        except OSError:
            pass

    def close(self):
        self.stop = True
        self.join(5)
        try:
            os.close(self.master)
        except OSError:
            pass


@pytest.fixture
def fake():
    made = []

    def make(**kw):
        f = FakeFirmware(**kw)
        f.start()
        made.append(f)
        return f
    yield make
    for f in made:
        f.close()


def corrupt(frame):
    body = bytearray(cobs_decode(frame[:-1]))
    body[5] ^= 0x10
    return cobs_encode(body) + b"\x00"


def test_port_vanishing_mid_recording_keeps_a_complete_log(fake, tmp_path):
    fw = fake(vanish_after=150)
    log = tmp_path / "v.bikelog"
    with Link(fw.port) as link:
        with pytest.raises(MonitorError, match="lost the serial port .*the log .* holds every frame"):
            with Monitor(link, ["phi_deg"], record=log, port_name=fw.port) as mon:
                mon.handshake()
                mon.run(duration_s=20)
    reader = LogReader(log)
    recs = list(reader)
    got = [r.data + b"\x00" for r in recs if r.kind == RX and r.message is not None and r.message.name == "TELEMETRY"]
    assert got == fw.sent_tel                       # every frame the firmware sent, none lost
    events = [r.event for r in recs if r.kind == EVENT]
    assert [e["event"] for e in events] == ["version", "port_lost", "end"]
    assert "lost the serial port" in events[1]["error"] and events[2]["counters"]["frames_ok"] >= 151


def test_cli_port_vanishing_is_a_clear_error(fake, tmp_path, capsys):
    fw = fake(vanish_after=60)
    log = tmp_path / "c.bikelog"
    assert cli.main(["monitor", "--headless", "--port", fw.port, "--record", str(log), "--duration", "20"]) == 2
    err = capsys.readouterr().err
    assert "error: lost the serial port" in err and f"the log {log} holds every frame" in err
    assert sum(1 for _ in LogReader(log).messages("TELEMETRY")) == 60


def sigint_default():
    """preexec_fn of the children a test stops with SIGINT: a test run started with SIGINT ignored (a
    background job, nohup) passes the ignore on, and the child would never see the Ctrl-C it is sent."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_ctrl_c_ends_a_recording_cleanly(fake, tmp_path):
    """SIGINT (Ctrl-C) to a real `bikectl monitor --headless --record` process: exit 0, the log complete
    (every frame in order, the end event with the counters)."""
    import signal
    import subprocess
    fw = fake()
    log = tmp_path / "i.bikelog"
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(repo / "host"), str(repo)]))
    proc = subprocess.Popen([sys.executable, "-m", "bikectl.cli", "monitor", "--headless", "--port", fw.port,
                             "--record", str(log)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            time.sleep(0.1)
            if log.exists() and sum(1 for _ in LogReader(log).messages("TELEMETRY")) >= 100:
                break
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert "frames " in out and "lost 0" in out
    recs = list(LogReader(log))
    seqs = [r.message.seq for r in recs if r.kind == RX and r.message is not None and r.message.name == "TELEMETRY"]
    assert len(seqs) >= 100 and all((b - a) & 255 == 1 for a, b in zip(seqs, seqs[1:]))
    assert recs[-1].kind == EVENT and recs[-1].event["event"] == "end" and "error" not in recs[-1].event
    assert recs[-1].event["counters"]["seq_gaps"] == 0


def test_garbage_and_crc_errors_are_counted_on_screen_and_logged(fake, tmp_path):
    fw = fake()
    log = tmp_path / "g.bikelog"
    with Link(fw.port) as link, Monitor(link, ["phi_deg"], record=log) as mon:
        mon.handshake()
        mon.run(duration_s=0.2)
        bad = corrupt(fw.telemetry())                # a frame with a wrong CRC (its seq is then missing)
        fw.garbage += [b"\x01\x02\x03garbage\x00", bad]
        mon.run(duration_s=0.3)
        text = mon.status()
        c = link.counters
    assert c["crc_errors"] == 1 and c["cobs_errors"] + c["bad_length"] + c["unknown_id"] >= 1
    assert c["seq_gaps"] == 1                        # the corrupted frame's seq is lost
    assert f"CRC errors 1" in text and f"lost 1" in text and f"rejected {c['crc_errors'] + c['cobs_errors'] + c['bad_length'] + c['unknown_id']}" in text
    rx = [r for r in LogReader(log) if r.kind == RX]
    assert [r.data + b"\x00" for r in rx if r.verdict == CRC_ERROR] == [bad]
    assert any(r.data == b"\x01\x02\x03garbage" for r in rx)


def test_no_reply_and_other_schema_are_clear_errors(fake):
    fw = fake(answer_hello=False)
    with Link(fw.port) as link, Monitor(link) as mon:
        with pytest.raises(BikectlError, match="no reply from the bike firmware on /dev/pts/.* within 0.6 s .*nothing arrived"):
            mon.handshake(timeout=0.6, resend_s=0.2)
    fw2 = fake(schema_hash=0xDEADBEEF)
    with Link(fw2.port) as link, Monitor(link) as mon:
        with pytest.raises(MonitorError, match="schema deadbeef.*flash the firmware built from this checkout"):
            mon.handshake(timeout=1.0)


def test_refused_commands_name_the_reason(fake, tmp_path, capsys):
    fw = fake(refuse={"ARM": "BAD_STATE"}, faults=SCHEMA.enums["fault"]["IMU_STALE"])
    with Link(fw.port) as link, Monitor(link) as mon:
        mon.handshake()
        mon.run(duration_s=0.1)
        with pytest.raises(MonitorError, match="ARM refused by the firmware: BAD_STATE .*faults latched: IMU_STALE"):
            mon.command("ARM")
        mon.on_key("a")                                 # from the keyboard: shown, never raised
        mon.run(duration_s=0.2)
        assert "arm: refused, BAD_STATE" in mon.status()
    # the CLI's --arm waits for readiness first, and says why it is not ready
    fw2 = fake(status=8)                                # IMU_OK, never CALIBRATED
    assert cli.main(["monitor", "--headless", "--port", fw2.port, "--arm", "--ready-timeout", "0.5"]) == 2
    assert "not ready to arm after 0.5 s: status IMU_OK" in capsys.readouterr().err


def test_cli_control_flags_send_their_commands(fake, tmp_path, capsys):
    fw = fake()
    log = tmp_path / "f.bikelog"
    assert cli.main(["monitor", "--headless", "--port", fw.port, "--record", str(log), "--duration", "0.2",
                     "--clear-faults", "--sine", "4:0.5", "--ref", "1", "--reset-adaptation", "--arm"]) == 0
    err = capsys.readouterr().err
    assert "SET_MODE mode=TRACK shape=SINE ref_deg=1.0 amplitude_deg=4.0 freq_hz=0.5: ok" in err and "ARM: ok" in err
    cmds = [r.message for r in LogReader(log) if r.kind == TX and r.message.name == "COMMAND"]
    assert [SCHEMA.enum_name("command", m.command) for m in cmds] == ["CLEAR_FAULTS", "SET_MODE", "RESET_ADAPTATION",
                                                                        "ARM"]
    assert SCHEMA.enum_name("ref_shape", cmds[1].shape) == "SINE" and cmds[1].amplitude_deg == 4.0


def test_full_disk_is_named_not_taken_for_a_lost_port(fake, tmp_path):
    from bikectl.logs import LogError
    fw = fake()
    with Link(fw.port) as link:
        with pytest.raises(LogError, match="cannot write log .*No space left on device"):
            with Monitor(link, record=tmp_path / "d.bikelog") as mon:
                mon.handshake()
                mon.log._f.close()
                mon.log._f = open("/dev/full", "wb")     # every later write fails with ENOSPC
                mon.run(duration_s=2)


def test_plot_keys_reach_the_firmware(fake, tmp_path):
    """Key presses on the plot's canvas (matplotlib KeyEvents, as a window delivers them) send COMMANDs."""
    from matplotlib.backend_bases import KeyEvent
    fw = fake()
    plot = LivePlot(TelemetryBuffer(["phi_deg"]))
    with Link(fw.port) as link, Monitor(link, buffer=plot.buffer) as mon:
        mon.handshake()
        mon.attach_keys(plot)
        for key in ("a", "up"):
            plot.canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", plot.canvas, key))
        mon.run(duration_s=0.3, plot=plot)
        assert mon.reply_text == "TRACK ref 1 deg: ok"
        plot.canvas.callbacks.process("key_press_event", KeyEvent("key_press_event", plot.canvas, "q"))
        assert mon.quit
    got = [(SCHEMA.enum_name("command", m.command), m.ref_deg) for m in fw.got if m.name == "COMMAND"]
    assert got == [("ARM", 0.0), ("SET_MODE", 1.0)]


def test_silent_firmware_errors(fake, tmp_path, capsys):
    fw = fake(stream=False, answer_commands=False)      # answers HELLO, then nothing
    with Link(fw.port) as link, Monitor(link) as mon:
        mon.handshake()
        with pytest.raises(MonitorError, match="no TELEMETRY within 0.3 s .*cannot arm blind"):
            mon.wait_ready(0.3)
        with pytest.raises(MonitorError, match="no reply to COMMAND within 0.3 s: is the bike firmware running"):
            mon.wait_reply(mon.send("COMMAND", command="DISARM"), timeout=0.3)


def test_fault_counts_are_shown_by_name(fake):
    fw = fake()
    with Link(fw.port) as link, Monitor(link) as mon:
        mon.handshake()
        mon.run(duration_s=0.1)
        assert "latched" not in mon.status()
        counts = [0] * 10
        counts[2] = 3                                   # IMU_STALE latched three times
        fw.garbage.append(encode("FAULT_COUNTS", seq=99, counts=counts, twi_timeouts=1, encoder_errors=0,
                                 rx_overflows=0))
        mon.run(duration_s=0.3)
        assert "latched: IMU_STALE 3; TWI timeouts 1" in mon.status()


def test_keyboard_sends_commands(fake, tmp_path):
    fw = fake()
    log = tmp_path / "k.bikelog"
    with Link(fw.port) as link, Monitor(link, record=log) as mon:
        mon.handshake()
        mon.run(duration_s=0.1)
        for key in ("a", "m", "up", "up", "right", "down", "0", "r", "c", "d"):
            assert mon.on_key(key)
            mon.run(duration_s=0.05)
        assert mon.on_key("q") is False
        mon.run(duration_s=0.2)
        assert mon.reply_text == "disarm: ok"
    cmds = [r.message for r in LogReader(log) if r.kind == TX and r.message.name == "COMMAND"]
    name = lambda m: SCHEMA.enum_name("command", m.command)
    assert [name(m) for m in cmds] == ["ARM", "SET_MODE", "SET_MODE", "SET_MODE", "SET_MODE", "SET_MODE", "SET_MODE",
                                       "RESET_ADAPTATION", "CLEAR_FAULTS", "DISARM"]
    modes = [SCHEMA.enum_name("mode", m.mode) for m in cmds[1:7]]
    assert modes[0] == "TRACK"                        # telemetry says BALANCE: m goes to the next mode
    assert [round(m.ref_deg, 3) for m in cmds[2:7]] == [1.0, 2.0, 2.1, 1.1, 0.0]
    assert [m.name for m in fw.got if m.name == "COMMAND"] == ["COMMAND"] * 10


# ------------------------------------------------------------------ command-line errors
@pytest.mark.parametrize("argv, message", [
    (["--channels", "phi_deg,status"], r"unknown TELEMETRY channel\(s\) status .*shown by name"),
    (["--channels", "phi_deg,phi_deg"], "channel listed twice"),
    (["--arm", "--disarm"], "--arm and --disarm together"),
    (["--mode", "BALANCE", "--ref", "2"], "--ref is the TRACK roll reference or the MANUAL steering angle"),
    (["--duration", "0"], "--duration must be > 0 s"),
    (["--sine", "5"], "--sine takes AMPLITUDE_DEG:FREQ_HZ, e.g. 5:0.5"),
    (["--sine", "5:0"], "the frequency must be > 0 Hz"),
    (["--sine", "5:0.5", "--mode", "MANUAL"], "--sine is a TRACK reference"),
    (["--window", "0", "--png", "x.png"], "the plot window must be > 0 s"),
])
def test_monitor_argument_errors(argv, message, capsys):
    assert cli.main(["monitor", "--headless", "--port", "loop://"] + argv) == 2
    import re
    assert re.search(message, capsys.readouterr().err)


def test_monitor_refuses_to_overwrite_a_log(tmp_path, capsys):
    p = tmp_path / "old.bikelog"
    p.write_text("keep")
    assert cli.main(["monitor", "--headless", "--port", "loop://", "--record", str(p)]) == 2
    assert "exists: give another file name" in capsys.readouterr().err and p.read_text() == "keep"


def test_monitor_on_loop_url_without_firmware(capsys):
    """loop:// echoes our HELLO: no VERSION ever comes back."""
    assert cli.main(["monitor", "--headless", "--port", "loop://", "--duration", "1"]) == 2
    assert "no reply from the bike firmware on loop://" in capsys.readouterr().err


def test_window_needs_a_display(monkeypatch, capsys):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert cli.main(["monitor", "--port", "loop://"]) == 2
    err = capsys.readouterr().err
    assert "no display for the live plot" in err and "use --headless" in err


def test_replay_errors(tmp_path, capsys):
    assert cli.main(["replay", str(tmp_path / "none.bikelog"), "--headless"]) == 2
    assert "no such log" in capsys.readouterr().err
    from test_export import write_step_log
    log = tmp_path / "s.bikelog"
    write_step_log(log, seconds=0.5)
    assert cli.main(["replay", str(log), "--headless", "--speed", "-1"]) == 2
    assert "--speed must be >= 0" in capsys.readouterr().err


def test_png_that_cannot_be_written(tmp_path, capsys):
    from test_export import write_step_log
    log = tmp_path / "s.bikelog"
    write_step_log(log, seconds=0.3)
    assert cli.main(["replay", str(log), "--headless", "--speed", "0", "--png", str(tmp_path / "no" / "x.png")]) == 2
    assert "cannot write" in capsys.readouterr().err


def test_replay_paces_by_the_recorded_host_time(tmp_path, capsys):
    from test_export import write_step_log
    log = tmp_path / "s.bikelog"
    write_step_log(log, seconds=1.0)                     # 1 s of host time
    t0 = time.monotonic()
    assert cli.main(["replay", str(log), "--headless", "--speed", "4"]) == 0
    assert time.monotonic() - t0 >= 0.2                  # 1 s / 4, never faster than asked
    assert "replayed 100 TELEMETRY frames" in capsys.readouterr().out


# ------------------------------------------------------------------ the plot and the status line
def test_status_line_names_flags_faults_and_counts():
    msg = FrameDecoder().feed(encode("TELEMETRY", seq=1, time_ms=1500, phi_deg=1, phi_ref_deg=0, gyro_rate_dps=0,
                                     gyro_bias_dps=0, delta_deg=0, delta_ref_deg=0, motor_cmd=0, critic_r=0,
                                     loop_load_pct=70, status=1 | 8 | 16, mode="TRACK", faults=4 | 32,
                                     rx_rejected=3, overruns=9))[0]
    text = status_line(msg, {"frames_ok": 10, "seq_gaps": 2, "crc_errors": 1, "cobs_errors": 4})
    assert "mode TRACK" in text and "status ARMED IMU_OK CALIBRATED" in text
    assert "faults IMU_STALE OVERRUNS" in text and "fw rejected 3" in text and "overruns 9" in text
    assert "frames 10  lost 2  CRC errors 1  rejected 5" in text
    assert status_line(None, {}).startswith("no TELEMETRY yet")


def test_plot_blits_and_grows_its_range(tmp_path):
    buf = TelemetryBuffer(["phi_deg", "phi_ref_deg", "delta_deg"], window_s=2.0)
    plot = LivePlot(buf)
    assert len(plot.axes) == 2                           # the reference shares the roll's axes
    dec = FrameDecoder()
    for k in range(1500):                                 # 3 s at 500 Hz: the window keeps the last 2 s
        buf.append(dec.feed(encode("TELEMETRY", seq=k & 255, time_ms=2 * k, phi_deg=-18 + 0.01 * k, phi_ref_deg=0,
                                   gyro_rate_dps=0, gyro_bias_dps=0, delta_deg=40 if k > 1400 else 0, delta_ref_deg=0,
                                   motor_cmd=0, critic_r=0, loop_load_pct=0, status=0, mode=0, faults=0,
                                   rx_rejected=0, overruns=0))[0])
        if k % 100 == 0:
            plot.draw(f"k {k}")
    plot.draw("end")
    x, ys = buf.window()
    assert x[0] >= -2.0 and x[-1] == 0.0 and ys.shape == (3, len(x)) and len(x) == 1001
    assert plot.axes[1].get_ylim()[1] > 40                # delta 40 deg left the initial +-35 range
    assert plot.full_redraws >= 2 and plot.frames_drawn == 16
    plot.save(tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 5000
    # a firmware reset (time goes back) starts the window afresh
    buf.append(dec.feed(encode("TELEMETRY", seq=0, time_ms=0, phi_deg=0, phi_ref_deg=0, gyro_rate_dps=0,
                               gyro_bias_dps=0, delta_deg=0, delta_ref_deg=0, motor_cmd=0, critic_r=0,
                               loop_load_pct=0, status=0, mode=0, faults=0, rx_rejected=0, overruns=0))[0])
    assert buf.n == 1


def test_channels_parse():
    assert parse_channels(None)[:2] == ["phi_deg", "phi_ref_deg"]
    assert parse_channels("delta_deg, motor_cmd") == ["delta_deg", "motor_cmd"]
    assert "time_ms" not in PLOTTABLE and "status" not in PLOTTABLE
    with pytest.raises(BikectlError, match="choose from: phi_deg"):
        parse_channels("roll")


def test_bench_monitor_prints_its_figures(capsys):
    assert cli.main(["bench", "monitor", "--seconds", "0.5", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert len(r["channels"]) == 8 and r["telemetry_rate_hz"] == 500 and r["frames_drawn"] > 0
    assert r["samples_per_line"] == 5001 and r["fps"] > 0 and r["required_fps"] == 30


def test_envelope_keeps_spikes_and_the_newest_sample():
    import numpy as np
    from bikectl.liveplot import envelope
    x = np.linspace(-10, 0, 5001)
    ys = np.zeros((2, 5001))
    ys[0, 1234] = 7.0          # a single-sample spike
    ys[1, 4321] = -3.0
    xe, ye = envelope(x, ys, 700)
    assert len(xe) == 1400 and ye.shape == (2, 1400)
    assert ye[0].max() == 7.0 and ye[1].min() == -3.0 and xe[-1] == 0.0 and xe[0] == -10.0
    assert np.all(np.diff(xe) >= 0)
    assert envelope(x[:100], ys[:, :100], 700)[0] is not None and len(envelope(x[:100], ys[:, :100], 700)[0]) == 100


# ------------------------------------------------------------------ the window, on a virtual X display
@pytest.fixture(scope="module")
def xdisplay():
    """A private X server (Xvfb; scripts/setup.sh installs it with python3-tk): the display's name."""
    import shutil
    import subprocess
    if shutil.which("Xvfb") is None:
        pytest.fail("Xvfb is needed for the window tests: run scripts/setup.sh (Debian packages xvfb, python3-tk)")
    r, w = os.pipe()
    proc = subprocess.Popen(["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x900x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    try:
        number = os.read(r, 16).decode().strip()    # r stays open: a write to a closed pipe kills Xvfb
        assert number.isdigit(), "Xvfb did not report its display"
        wait_for_display(f":{number}")
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(10)
        os.close(r)


def wait_for_display(display, timeout=15.0):
    """Until a client can open the display (Xvfb reports its number before it accepts clients)."""
    import subprocess
    probe = "from matplotlib import _c_internal_utils as u; raise SystemExit(0 if u.display_is_valid() else 1)"
    deadline = time.monotonic() + timeout
    while subprocess.run([sys.executable, "-c", probe], env=dict(os.environ, DISPLAY=display)).returncode:
        if time.monotonic() > deadline:
            pytest.fail(f"the X server on {display} never accepted a client")
        time.sleep(0.2)


def run_bikectl(args, display, **kw):
    import subprocess
    repo = Path(__file__).resolve().parents[2]
    env = dict(os.environ, DISPLAY=display, PYTHONPATH=os.pathsep.join([str(repo / "host"), str(repo)]))
    env.pop("MPLBACKEND", None)
    return subprocess.Popen([sys.executable, "-m", "bikectl.cli"] + args, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default, **kw)


def test_monitor_window_draws_and_records(fake, tmp_path, xdisplay):
    """The interactive monitor (TkAgg, blitting) on a real X server, against the fake firmware."""
    fw = fake()
    log, png = tmp_path / "w.bikelog", tmp_path / "w.png"
    proc = run_bikectl(["monitor", "--port", fw.port, "--record", str(log), "--duration", "2", "--png", str(png),
                        "--channels", "phi_deg,phi_ref_deg,delta_deg,motor_cmd"], xdisplay)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    drawn = int(out.split("plot: ")[1].split(" frames drawn")[0])
    # the loop draws (about 30/s when idle; the rate is the benchmark's business, `bikectl bench monitor`)
    assert drawn >= 1
    assert png.stat().st_size > 10_000
    assert sum(1 for _ in LogReader(log).messages("TELEMETRY")) > 100


def test_replay_window_stays_until_closed(tmp_path, xdisplay):
    import signal
    from test_export import write_step_log
    log, png = tmp_path / "r.bikelog", tmp_path / "r.png"
    write_step_log(log, seconds=1.0)
    proc = run_bikectl(["replay", str(log), "--speed", "0", "--png", str(png)], xdisplay)
    try:
        deadline = time.monotonic() + 30
        while not png.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.1)
        time.sleep(0.3)
        assert proc.poll() is None                      # the last picture stays up
        proc.send_signal(signal.SIGINT)                 # as Ctrl-C in its terminal
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert "replayed 100 TELEMETRY frames" in out and png.stat().st_size > 10_000
    assert proc.returncode == 130 and "interrupted" in err
