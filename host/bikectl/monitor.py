"""Live monitor: record every frame, plot TELEMETRY, show status / faults / link health, send COMMANDs.

Library API (the command `bikectl monitor` is a thin layer over it):

    from bikectl.link import Link
    with Monitor(Link(port), channels=["phi_deg", "delta_deg"], record="run.bikelog", port_name=port) as mon:
        mon.handshake()                      # HELLO -> VERSION, both frames logged
        mon.command("SET_MODE", mode="TRACK", ref_deg=2.0)   # waits for ACK; BikectlError on ERROR
        mon.run(duration_s=10, plot=None)    # None: headless; a LivePlot: drawn at draw_hz

Keyboard in the plot window (KEYS): a arm, d disarm, m next mode, r reset adaptation, c clear faults,
up/down reference +-1 deg, right/left +-0.1 deg, 0 reference 0, q close. On a virtual bike (`bikectl vbike`,
found by its control socket beside the port) also its keys (bikectl.vbike_control.KEYS: ] and [ push, u pick
up, + and - speed), sent over that side channel, never the bike's protocol.
"""
from __future__ import annotations

import os
import queue
import sys
import threading
import time
from typing import List, Optional, Sequence

from .errors import BikectlError
from .link import LinkError
from .liveplot import LivePlot, TelemetryBuffer
from .logs import RX, FrameTap, LogError, LogWriter, Record, version_info
from .protocol.codec import SCHEMA, Message
from . import vbike_control

MODES = list(SCHEMA.enums["mode"])           # MOTOR_OFF, BALANCE, TRACK, MANUAL
KEYS = {"a": "arm", "d": "disarm", "m": "next mode", "r": "reset adaptation", "c": "clear faults",
        "up": "reference +1 deg", "down": "reference -1 deg", "right": "reference +0.1 deg",
        "left": "reference -0.1 deg", "0": "reference 0", "q": "close"}
ARMED = SCHEMA.enums["status"]["ARMED"]
IMU_OK = SCHEMA.enums["status"]["IMU_OK"]
CALIBRATED = SCHEMA.enums["status"]["CALIBRATED"]
REPLY_TIMEOUT_S = 1.0


class MonitorError(BikectlError):
    """The monitor could not do what was asked (refused command, lost port, no firmware)."""


class PortReader:
    """A thread that reads the port through a FrameTap (splitting, decoding, logging) and queues the
    records for the monitor's thread, which only draws and sends. It ends on stop() or at the first
    error (kept in `error`: LinkError when the port vanished, LogError when the log cannot be written)."""

    def __init__(self, tap: FrameTap):
        self.tap = tap
        self.queue: "queue.Queue[List[Record]]" = queue.Queue()
        self.error: Optional[BaseException] = None
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="bikectl-port-reader", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                recs = self.tap.read(0.02)
                if recs:
                    self.queue.put(recs)
        except BikectlError as e:
            self.error = e
        finally:
            self.queue.put([])     # wakes a waiting take()

    def take(self, timeout: float = 0.0) -> List[Record]:
        """Everything queued, waiting up to timeout for the first batch."""
        out: List[Record] = []
        try:
            out += self.queue.get(timeout=timeout) if timeout > 0 else self.queue.get_nowait()
            while True:
                out += self.queue.get_nowait()
        except queue.Empty:
            pass
        return out

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(5)


def fault_counts_text(m: Optional[Message]) -> str:
    """'latched: IMU_STALE 2, ...; TWI timeouts 1' from a FAULT_COUNTS message ('' when all are zero)."""
    if m is None:
        return ""
    names = list(SCHEMA.enums["fault"])        # bit order, as FAULT_COUNTS.counts
    parts = [f"{n} {c}" for n, c in zip(names, m.counts) if c]
    low = [f"{label} {m.fields[k]}" for k, label in (("twi_timeouts", "TWI timeouts"),
                                                    ("encoder_errors", "encoder errors"),
                                                    ("rx_overflows", "rx overflows")) if m.fields[k]]
    text = ("latched: " + ", ".join(parts)) if parts else ""
    return "; ".join(t for t in (text, ", ".join(low)) if t)


def status_line(tel: Optional[Message], counters: dict, extra: str = "") -> str:
    """The status shown above the plot: flags and faults by name, mode, link health (host and firmware)."""
    if tel is None:
        head = "no TELEMETRY yet"
    else:
        f = tel.fields
        flags = " ".join(SCHEMA.bit_names("status", f["status"])) or "-"
        faults = " ".join(SCHEMA.bit_names("fault", f["faults"])) or "none"
        head = (f"t {f['time_ms'] / 1000:9.3f} s  mode {SCHEMA.enum_name('mode', f['mode'])}  status {flags}  "
                f"faults {faults}  load {f['loop_load_pct']:.0f} %  overruns {f['overruns']}  "
                f"fw rejected {f['rx_rejected']}")
    c = counters
    rejected = sum(c.get(k, 0) for k in ("cobs_errors", "crc_errors", "bad_length", "unknown_id", "oversized"))
    link = (f"frames {c.get('frames_ok', 0)}  lost {c.get('seq_gaps', 0)}  CRC errors {c.get('crc_errors', 0)}  "
            f"rejected {rejected}")
    return head + "\n" + link + (("  " + extra) if extra else "")


class Monitor:
    """A link, its log, the telemetry window and the controls. Use as a context manager (closes the log)."""

    def __init__(self, link, channels: Sequence[str] = (), record=None, port_name: str = "",
                 window_s: float = 10.0, buffer: Optional[TelemetryBuffer] = None, out=None,
                 vbike: Optional["vbike_control.VbikeClient"] = None):
        """link: a bikectl.link.Link (bikectl.connection.connect(port, handshake=False)); record: a new
        log file, or None; buffer: the plot's TelemetryBuffer (default: a new one of `channels`); vbike: the
        control socket of the virtual bike behind the port (vbike_control.find_vbike), for its keys."""
        self.link = link
        self.out = out if out is not None else sys.stderr
        self.log = LogWriter(record, port=port_name) if record else None
        self.record_path = record
        self.tap = FrameTap(link, self.log)
        self.buffer = buffer if buffer is not None else TelemetryBuffer(channels or ["phi_deg"], window_s=window_s)
        self.version: Optional[Message] = None
        self.last_tel: Optional[Message] = None
        self.ref_deg = 0.0
        self.reply_text = ""
        self.pending = {}           # seq -> (what, sent time) of commands sent from the keyboard
        self.replies: List[Message] = []
        self.quit = False           # set by the q key: run() returns
        self.fault_counts: Optional[Message] = None   # the newest FAULT_COUNTS (sent after each new latch)
        self.frames_logged = 0
        self._closed = False
        self._reader: Optional[PortReader] = None
        self._lost_logged = False
        self.vbike = vbike
        self.vbike_text = ""        # the virtual bike's state, polled once a second
        self._vbike_stop = threading.Event()
        self._vbike_thread: Optional[threading.Thread] = None

    # -- lifecycle
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close(error=exc[1] if exc and exc[1] is not None else None)

    def close(self, error=None) -> None:
        if self._closed:
            return
        self._closed = True
        self._vbike_stop.set()
        if self._reader is not None:
            self._reader.stop()
        if self.log is not None:
            info = {"counters": self.link.counters}
            if error is not None and not isinstance(error, KeyboardInterrupt):
                info["error"] = str(error)
            try:
                self.log.event("end", **info)
            except LogError:
                if error is None:
                    raise
            finally:
                self.log.close()

    # -- receiving
    def poll(self, timeout: float = 0.0) -> List[Record]:
        """The frames read (and logged) since the last poll, waiting up to timeout for one; updates the
        state (telemetry window, replies). The port is read by a thread of its own (PortReader), so a slow
        redraw never leaves bytes waiting in the OS buffer."""
        if self._reader is None:
            self._reader = PortReader(self.tap)
        recs = self._reader.take(timeout)
        if self._reader.error is not None and not recs:
            e = self._reader.error
            if not isinstance(e, LinkError):
                raise e       # a LogError (disk full ...) says what it is
            if self.log is not None and not self._lost_logged:
                self._lost_logged = True
                self.log.event("port_lost", error=str(e))
            where = f"; the log {self.record_path} holds every frame received until then" if self.log else ""
            raise MonitorError(f"{e}{where}. Check the cable / that the port still exists, then start again") from None
        for r in recs:
            m = r.message
            if m is None:
                continue
            if m.name == "TELEMETRY":
                self.buffer.append(m)
                self.last_tel = m
            elif m.name in ("ACK", "ERROR"):
                self.replies.append(m)
                self._note_reply(m)
            elif m.name == "VERSION":
                self.version = m
            elif m.name == "FAULT_COUNTS":
                self.fault_counts = m
        self.frames_logged += len(recs)
        return recs

    def _note_reply(self, m: Message) -> None:
        what = self.pending.pop(m.request_seq, (None, 0))[0]
        if what is None:
            return
        if m.name == "ACK":
            self.reply_text = f"{what}: ok"
        else:
            self.reply_text = f"{what}: refused, {SCHEMA.enum_name('error', m.code)} ({self.refusal_hint(m)})"

    def refusal_hint(self, err: Message) -> str:
        """Why the firmware probably refused, from the newest telemetry (the ERROR itself only has a code)."""
        code = SCHEMA.enum_name("error", err.code)
        tel = self.last_tel
        if code != "BAD_STATE" or tel is None:
            return f"detail {err.detail}"
        f = tel.fields
        why = []
        if f["faults"]:
            why.append(f"faults latched: {' '.join(SCHEMA.bit_names('fault', f['faults']))} (clear them: c / --clear-faults)")
        if not f["status"] & IMU_OK:
            why.append("IMU not OK")
        if not f["status"] & CALIBRATED:
            why.append("gyro not calibrated yet (hold the bike still)")
        lim = SCHEMA.param("arm_roll_limit_deg").default
        if abs(f["phi_deg"]) > lim:
            why.append(f"roll {f['phi_deg']:.1f} deg beyond arm_roll_limit_deg (default {lim:g})")
        if f["status"] & ARMED:
            why.append("armed (disarm first)")
        return "; ".join(why) or "firmware state"

    # -- sending
    def send(self, name: str, **fields) -> int:
        return self.tap.send(name, **fields)

    def wait_reply(self, seq: int, request: str = "COMMAND", timeout: float = REPLY_TIMEOUT_S) -> Message:
        """The ACK or ERROR for the request with this seq (recording everything meanwhile)."""
        rid = SCHEMA.message(request).id
        deadline = time.monotonic() + timeout
        while True:
            for m in self.replies:
                if m.request_seq == seq and m.request_id == rid:
                    self.replies.remove(m)
                    return m
            left = deadline - time.monotonic()
            if left <= 0:
                raise MonitorError(f"no reply to {request} within {timeout:g} s: is the bike firmware running?")
            self.poll(min(left, 0.05))

    def command(self, command: str, **fields) -> Message:
        """Send a COMMAND and wait for its ACK; MonitorError (with the probable reason) on ERROR."""
        seq = self.send("COMMAND", command=command, **fields)
        reply = self.wait_reply(seq)
        if reply.name == "ERROR":
            what = command if command != "SET_MODE" else f"SET_MODE {fields.get('mode')}"
            raise MonitorError(f"{what} refused by the firmware: {SCHEMA.enum_name('error', reply.code)} "
                               f"({self.refusal_hint(reply)})")
        return reply

    def command_async(self, what: str, command: str, **fields) -> None:
        """From the keyboard: send, show the reply on screen when it arrives (never blocks the plot)."""
        seq = self.send("COMMAND", command=command, **fields)
        self.pending[seq] = (what, time.monotonic())
        self.reply_text = f"{what}: sent"

    def set_reference(self, ref_deg: float, mode: Optional[str] = None) -> dict:
        """SET_MODE fields for a constant reference: TRACK roll reference (deg), or MANUAL steering (deg)."""
        mode = mode or ("MANUAL" if self.mode_name() == "MANUAL" else "TRACK")
        self.ref_deg = ref_deg
        return dict(mode=mode, shape="CONSTANT", ref_deg=ref_deg)

    def mode_name(self) -> str:
        if self.last_tel is None:
            return "MOTOR_OFF"
        return SCHEMA.enum_name("mode", self.last_tel.fields["mode"])

    def wait_ready(self, timeout: float) -> Message:
        """Until a TELEMETRY shows IMU_OK and CALIBRATED (arming needs both)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.poll(0.05)
            t = self.last_tel
            if t is not None and t.status & IMU_OK and t.status & CALIBRATED and not t.faults:
                return t
        t = self.last_tel
        if t is None:
            raise MonitorError(f"no TELEMETRY within {timeout:g} s (telemetry_divider 0?): cannot arm blind")
        raise MonitorError(f"not ready to arm after {timeout:g} s: status "
                           f"{' '.join(SCHEMA.bit_names('status', t.status)) or '-'}, faults "
                           f"{' '.join(SCHEMA.bit_names('fault', t.faults)) or 'none'}; hold the bike still "
                           "until CALIBRATED, clear faults with --clear-faults")

    # -- the virtual bike's side channel
    def _vbike_poll(self) -> None:
        while not self._vbike_stop.wait(1.0):
            try:
                st = self.vbike.status()
            except vbike_control.VbikeError:
                self.vbike_text = "vbike: no answer"
                continue
            ride = f" {st['ride_s']:.1f} s" if st.get("ride_s") is not None else ""
            self.vbike_text = (f"vbike {st['state']}{ride}, {st['speed_kmh']:g} km/h, true roll "
                               f"{st['roll_deg']:+.1f} deg")

    def start_vbike_status(self) -> None:
        """Show the virtual bike's state in the status line (a thread asks it once a second)."""
        if self.vbike is not None and self._vbike_thread is None:
            self._vbike_thread = threading.Thread(target=self._vbike_poll, name="bikectl-vbike-status", daemon=True)
            self._vbike_thread.start()

    def vbike_key(self, key: str) -> None:
        """A vbike key: the request goes out from a thread (the plot never waits), its reply to the status line."""
        what = vbike_control.KEYS[key]

        def send():
            try:
                self.reply_text = f"vbike: {vbike_control.key_request(self.vbike, key)}"
            except vbike_control.VbikeError as e:
                self.reply_text = f"vbike {what}: {e}"
        self.reply_text = f"vbike {what}: sent"
        threading.Thread(target=send, name="bikectl-vbike-key", daemon=True).start()

    def on_key(self, key: str) -> bool:
        """A key from the plot window; returns False for q (close)."""
        if self.vbike is not None and key in vbike_control.KEYS:
            self.vbike_key(key)
        elif key == "a":
            self.command_async("arm", "ARM")
        elif key == "d":
            self.command_async("disarm", "DISARM")
        elif key == "m":
            nxt = MODES[(MODES.index(self.mode_name()) + 1) % len(MODES)]
            # each mode starts at reference 0: a roll reference is no steering angle (MANUAL), nor vice versa
            self.command_async(f"mode {nxt}", "SET_MODE", **self.set_reference(0.0, nxt))
        elif key == "r":
            self.command_async("reset adaptation", "RESET_ADAPTATION")
        elif key == "c":
            self.command_async("clear faults", "CLEAR_FAULTS")
        elif key in ("up", "down", "right", "left", "0"):
            step = {"up": 1.0, "down": -1.0, "right": 0.1, "left": -0.1, "0": None}[key]
            ref = 0.0 if step is None else round(self.ref_deg + step, 3)
            f = self.set_reference(ref)
            self.command_async(f"{f['mode']} ref {ref:g} deg", "SET_MODE", **f)
        elif key == "q":
            return False
        return True

    # -- handshake
    def handshake(self, timeout: float = 4.0, resend_s: float = 0.5) -> Message:
        """HELLO -> VERSION through the log (both frames recorded); checks the schema like Link.handshake.
        HELLO is resent every resend_s: a UNO that just reset (the port's open) is in its bootloader."""
        nonce = int.from_bytes(os.urandom(2), "little") or 1
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.link.send_raw(b"\x00")    # resynchronize a parser that holds half a frame
            self.send("HELLO", nonce=nonce)
            resend = min(deadline, time.monotonic() + resend_s)
            while time.monotonic() < resend:
                for r in self.poll(0.05):
                    m = r.message
                    if m is None or m.name != "VERSION" or m.nonce != nonce:
                        continue
                    if m.protocol_version != SCHEMA.version or m.schema_hash != SCHEMA.schema_hash:
                        raise MonitorError(
                            f"firmware speaks protocol {m.protocol_version} (schema {m.schema_hash:08x}), this "
                            f"host {SCHEMA.version} (schema {SCHEMA.schema_hash:08x}): flash the firmware built "
                            "from this checkout (bikectl flash) or use the matching bikectl")
                    self.version = m
                    if self.log is not None:
                        self.log.event("version", firmware=version_info(m))
                    return m
        from .connection import NoReplyError, no_reply_text   # one wording for every command
        c = self.link.decoder.counters
        port = self.link.port
        raise NoReplyError(no_reply_text(str(getattr(port, "name", port)), getattr(port, "baudrate", SCHEMA.baud),
                                         timeout, c.bytes_in, c.frames_ok, c.rejected))

    # -- the loop
    def attach_keys(self, plot: LivePlot) -> None:
        """Route the plot's key presses to on_key (q ends run()). Once per plot."""
        if getattr(plot, "_monitor_keys", None) is self:
            return
        plot._monitor_keys = self

        def on_key(event):
            if event.key and not self.on_key(event.key):
                self.quit = True
        plot.canvas.mpl_connect("key_press_event", on_key)

    def status(self, fps: Optional[float] = None) -> str:
        extra = []
        counts = fault_counts_text(self.fault_counts)
        if counts:
            extra.append(counts)
        if self.vbike_text:
            extra.append(self.vbike_text)
        if self.log is not None:
            extra.append(f"recording {os.path.basename(os.fspath(self.record_path))}")
        if fps is not None:
            extra.append(f"{fps:.0f} fps")
        if self.reply_text:
            extra.append(self.reply_text)
        return status_line(self.last_tel, self.link.counters, "  ".join(extra))

    def run(self, duration_s: Optional[float] = None, plot: Optional[LivePlot] = None, draw_hz: float = 30.0,
            print_every_s: float = 1.0) -> None:
        """Record (and draw, with a plot) until duration_s, the window closes, q, or Ctrl-C."""
        self.start_vbike_status()
        if plot is not None:
            self.attach_keys(plot)
            if plot.interactive:
                import matplotlib.pyplot as plt
                plt.show(block=False)
        self.quit = False
        t0 = time.monotonic()
        next_draw = next_print = t0
        frames_at, fps_t, fps = plot.frames_drawn if plot else 0, t0, None
        try:
            while not self.quit:
                now = time.monotonic()
                if duration_s is not None and now - t0 >= duration_s:
                    break
                self.poll(0.005 if plot is not None else 0.02)
                now = time.monotonic()
                if plot is not None and now >= next_draw:
                    if plot.closed:
                        break
                    plot.draw(self.status(fps))
                    next_draw = now + 1.0 / draw_hz
                    if now - fps_t >= 1.0:
                        fps = (plot.frames_drawn - frames_at) / (now - fps_t)
                        frames_at, fps_t = plot.frames_drawn, now
                if (plot is None or not plot.interactive) and print_every_s and now >= next_print:
                    print(self.status().replace("\n", " | "), file=self.out, flush=True)
                    next_print = now + print_every_s
        except KeyboardInterrupt:
            pass    # the normal way to stop a recording: everything is already in the log


def replay(path, channels: Sequence[str], speed: float = 1.0, plot: Optional[LivePlot] = None,
           draw_hz: float = 30.0, buffer: Optional[TelemetryBuffer] = None) -> dict:
    """Feed a log's TELEMETRY to the plot at `speed` x the recorded pace (host receive times);
    speed 0 = as fast as possible. Returns what was replayed (frames, counters, duration)."""
    from .logs import LogReader
    if not speed >= 0:
        raise BikectlError(f"--speed must be >= 0 (0 = as fast as possible), got {speed}")
    reader = LogReader(path)
    buf = buffer if buffer is not None else (plot.buffer if plot is not None else TelemetryBuffer(channels))
    stop = {"now": False}
    if plot is not None and plot.interactive:
        plot.canvas.mpl_connect("key_press_event", lambda e: stop.update(now=e.key == "q"))
        import matplotlib.pyplot as plt
        plt.show(block=False)
    wall0 = time.monotonic()
    t_first = None
    next_draw = 0.0
    last_tel = None
    n = 0
    try:
        for rec in reader:
            if stop["now"] or (plot is not None and plot.closed):
                break
            if rec.kind != RX or rec.message is None or rec.message.name != "TELEMETRY":
                continue
            if t_first is None:
                t_first = rec.t_host
            while speed > 0 and not stop["now"]:
                wait = (rec.t_host - t_first) / speed - (time.monotonic() - wall0)
                if wait <= 0:
                    break
                if plot is not None and time.monotonic() >= next_draw:
                    plot.draw(status_line(last_tel, reader.counters.as_dict(), f"replay x{speed:g}"))
                    next_draw = time.monotonic() + 1.0 / draw_hz
                time.sleep(min(wait, 1.0 / draw_hz))
            buf.append(rec.message)
            last_tel = rec.message
            n += 1
            now = time.monotonic()
            if plot is not None and now >= next_draw:
                plot.draw(status_line(last_tel, reader.counters.as_dict(), f"replay x{speed:g}"))
                next_draw = now + 1.0 / draw_hz
    except KeyboardInterrupt:
        pass
    if plot is not None:
        plot.draw(status_line(last_tel, reader.counters.as_dict(), "replay: end of log"), force_status=True)
    return {"telemetry_frames": n, "counters": reader.counters.as_dict(), "truncated_bytes": reader.truncated_bytes,
            "wall_s": time.monotonic() - wall0}
