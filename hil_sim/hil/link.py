"""The links to a firmware in the loop, one class per way to reach it, all with the interface run_hil drives
(hil_sim/hil/interface.py):

- `VunoHil`: the `uno_hil` build on the virtual UNO, its serial port carried in simulated time (the vuno's
  `serial` channel, `_VunoSerial`): each tick's HIL_SENSOR enters the UART at the tick's first cycle, the AVR
  runs until its HIL_ACTUATOR has gone out, then to the end of the period. Bit-for-bit deterministic.
- `VunoPeripherals` (`--peripherals`): the bike build `uno`, unmodified, on the virtual UNO; the sensor words
  go into its MPU6050 registers and encoder pins, the motor is read from its Timer1 / DIR pins.
- `PortHil` (`--port`): the same frames as VunoHil over a serial port to a real UNO running `uno_hil`, paced by
  the wall clock at the loop rate.

`open_firmware` picks one from the command line's options; `firmware_elf` builds the firmware it runs.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

from .interface import F_CPU, MOTOR_TOP, HilError, TickReply, host_protocol, read_consequents
from .statistics import TickTiming


def firmware_elf(env: str, project_dir=None) -> Path:
    """Build `env` (uno_hil or uno) with bikectl.build (incremental: a no-op when up to date)."""
    from bikectl.build import build
    res = build(env, project_dir)
    if res.elf is None:
        raise HilError(f"the {env} build produced no ELF in {res.build_dir}")
    return res.elf


class _VunoSerial:
    """The serial link of a firmware on the virtual UNO, in simulated time (vuno `serial` channel)."""

    def __init__(self, uno, loop_rate_hz: int):
        SCHEMA, FrameDecoder, encode = host_protocol()
        self.uno = uno
        self.encode = encode
        self.decoder = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "from_fw"])
        from bikectl.protocol.codec import frame_packer
        self._pack_sensor = frame_packer("HIL_SENSOR")
        self.period = F_CPU // loop_rate_hz
        self.seq = 0
        self.inbox = []           # (message, cycle of its delimiter)
        self.bytes_to_fw = 0
        self.bytes_from_fw = 0
        self.now = 0              # AVR cycles after the last command that moved time (saves asking the vuno)
        uno.serial_on()

    def frame(self, name, **fields) -> bytes:
        f = self.encode(name, seq=self.seq, **fields)
        self.seq = (self.seq + 1) & 0xFF
        return f

    def sensor_frame(self, k: int, counts, encoder: int, fault_bits: int) -> bytes:
        """The HIL_SENSOR of tick k (the frame("HIL_SENSOR", ...) bytes, by the codec's fast packer: the
        counts are the seven register words, accel x y z, temp, gyro x y z, the schema's field order)."""
        f = self._pack_sensor(self.seq, (k & 0xFFFFFFFF, *counts, int(encoder), fault_bits))
        self.seq = (self.seq + 1) & 0xFF
        return f

    def send(self, name, **fields) -> int:
        return self.send_raw(self.frame(name, **fields))

    def send_raw(self, data: bytes) -> int:
        self.bytes_to_fw += len(data)
        self.now = self.uno.serial_send(data)
        return self.now

    def absorb(self, out):
        """The firmware's output (a vuno SerialOutput) into the inbox, each message with its delimiter's cycle."""
        if out.dropped:
            raise HilError(f"the virtual UNO dropped {out.dropped} bytes of the firmware's output")
        self.bytes_from_fw += len(out.data)
        data, stamps, start = out.data, out.delimiter_cycles, 0
        for cyc in stamps:
            end = data.index(0, start) + 1
            for m in self.decoder.feed(data[start:end]):
                self.inbox.append((m, cyc))
            start = end
        if start < len(data):
            self.decoder.feed(data[start:])

    def take(self, pred):
        for i, (m, cyc) in enumerate(self.inbox):
            if pred(m):
                del self.inbox[i]
                return m, cyc
        return None

    def wait(self, pred, max_cycles: int):
        """Run until a message matching pred has come (returns (message, cycle)) or max_cycles have passed."""
        now = self.now      # every command that moves the AVR's time goes through this link and sets it
        deadline = now + max_cycles
        got = self.take(pred)
        while got is None and now < deadline:
            self.exchange(deadline - now, until_delimiter=True)
            now = self.now
            got = self.take(pred)
        return got

    def run(self, cycles: int):
        return self.exchange(cycles) if cycles > 0 else None

    def exchange(self, cycles: int, send: bytes = b"", until_delimiter: bool = False, **pins):
        """In one vuno command (one round trip): `send` into the UART at this cycle, the pins (imu=, encoder=)
        set, `cycles` run (or to the first frame delimiter out), the firmware's output into the inbox."""
        if cycles <= 0:
            return self.send_raw(send) if send else None
        self.bytes_to_fw += len(send)
        step, out = self.uno.exchange(cycles, send=send, until_delimiter=until_delimiter, **pins)
        if step.exit_code is not None:
            raise HilError(f"the virtual UNO stopped (exit {step.exit_code}): {self.uno.stderr[-300:]}")
        self.now = step.cycles
        self.absorb(out)
        return step

    def request(self, name, reply=("ACK", "ERROR", "PARAM_VALUE"), max_periods=50, **fields):
        self.send(name, **fields)
        got = self.wait(lambda m: m.name in reply, max_periods * self.period)
        if got is None:
            raise HilError(f"no reply to {name} from the firmware within {max_periods} control periods")
        return got[0]

    def telemetry(self):
        """The TELEMETRY frames received so far (removed from the inbox)."""
        tel = [m for m, _ in self.inbox if m.name == "TELEMETRY"]
        self.inbox = [(m, c) for m, c in self.inbox if m.name != "TELEMETRY"]
        return tel


class VunoHil:
    """The uno_hil build on the virtual UNO, HIL frames in simulated time."""
    name = "virtual UNO, uno_hil, HIL frames"
    deterministic = True

    def __init__(self, elf=None, loop_rate_hz: int = 500, max_late_periods: int = 20, flash_file=None, uno=None,
                 eeprom_file=None):
        """elf: the uno_hil ELF; or flash_file: a flash image the virtual UNO boots (e.g. one avrdude wrote
        through optiboot); or uno: a VirtualUno already running it, fresh or power-cycled (not closed by
        close(): a sweep worker keeps one for many runs). eeprom_file: its EEPROM, loaded at start and saved at
        close (the parameters and a saved table outlive the run: `bikectl learn`); not with uno."""
        from ..vuno import VirtualUno
        if uno is not None and eeprom_file is not None:
            raise ValueError("VunoHil: eeprom_file is for a virtual UNO this link starts, not one passed as uno")
        self.own = uno is None
        self.uno = VirtualUno(elf, flash_file=flash_file, eeprom_file=eeprom_file) if uno is None else uno
        self.link = _VunoSerial(self.uno, loop_rate_hz)
        self.period = self.link.period
        self.max_late = max_late_periods
        self.tick_start = None
        self.timing = TickTiming(F_CPU)      # latencies in AVR cycles
        # realtime (run_hil(..., realtime=True) sets it after release): frames on a fixed 500 Hz grid of AVR
        # time whatever the replies do; tick() then returns every reply of the period with its time in it
        self.realtime = False
        self.was_realtime = False
        self.sent_at = {}
        self.unanswered = 0

    def close(self):
        if self.own:
            self.uno.close()

    def boot(self):
        got = self.link.wait(lambda m: m.name == "VERSION", 200 * self.period)
        if got is None:
            raise HilError("the firmware sent no VERSION after reset: is it the bike firmware?")
        if got[0].variant != 1:
            raise HilError("this firmware is the bike build, not uno_hil (VERSION.variant is not HIL)")
        self.tick_start = self.link.now
        return got[0]

    def request(self, name, reply=("ACK", "ERROR", "PARAM_VALUE"), max_periods=50, **fields):
        m = self.link.request(name, reply=reply, max_periods=max_periods, **fields)
        self.tick_start = self.link.now
        return m

    def consequents(self):
        return read_consequents(self)

    def _period_replies(self, start, frame=b""):
        """Send `frame` (if any) now and run to the end of the period starting at `start`; the HIL_ACTUATORs
        that came in it, as (seconds into the period, TickReply), and the period's end becomes the next start."""
        self.link.exchange(start + self.period - self.link.now, frame)
        self.tick_start = start + self.period
        out = []
        while True:
            got = self.link.take(lambda m: m.name == "HIL_ACTUATOR")
            if got is None:
                return out
            m, cyc = got
            sent = self.sent_at.pop(m.tick, None)
            if sent is None:
                continue
            lat = cyc - sent
            self.timing.reply(lat)
            if lat > self.period:
                self.timing.late()
            out.append((max(0, cyc - start) / F_CPU, TickReply(m.duty / MOTOR_TOP, m.direction, m.status, lat / F_CPU)))

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False):
        """One control period: the sensor frame at its first cycle, the reply, the rest of the period.
        Realtime: the frame at the period's first cycle and whatever replies come within the period (a list).

        One round trip to the vuno per tick: the frame goes in and the whole period runs in one `step`
        command; the reply is looked up in what came out. Only a reply later than the period needs more: the
        AVR then runs on, frame by frame, until it has come (a late tick; the next starts there)."""
        start = self.tick_start
        end = start + self.period
        frame = self.link.sensor_frame(k, counts, encoder, fault_bits)
        if corrupt:
            # one payload byte changed before COBS framing would be a different frame: change an encoded
            # byte that is not the delimiter and not a COBS code (the CRC then fails at the firmware)
            b = bytearray(frame)
            b[len(b) // 2] ^= 0x55 if b[len(b) // 2] ^ 0x55 else 0x5A
            frame = bytes(b)
        if self.realtime:
            if not corrupt:
                self.sent_at[k & 0xFFFFFFFF] = start
                stale = [t for t in self.sent_at if t < k - self.max_late]
                for t in stale:          # never answered (lost in a full RX buffer, or rejected)
                    del self.sent_at[t]
                self.unanswered += len(stale)
            return self._period_replies(start, frame)
        self.link.exchange(end - self.link.now, frame)
        if corrupt:
            self.tick_start = end
            return None
        tick = k & 0xFFFFFFFF
        got = self.link.take(lambda m: m.name == "HIL_ACTUATOR" and m.tick == tick)
        if got is None:
            # late: the reply's delimiter did not go out within the period
            got = self.link.wait(lambda m: m.name == "HIL_ACTUATOR" and m.tick == tick,
                                 start + self.max_late * self.period - self.link.now)
            if got is None:
                raise HilError(f"no HIL_ACTUATOR for tick {k} within {self.max_late} periods")
            self.timing.late()
            self.tick_start = self.link.now
        else:
            self.tick_start = end
        m, cyc = got
        latency = cyc - start
        self.timing.reply(latency)
        return TickReply(m.duty / MOTOR_TOP, m.direction, m.status, latency / F_CPU)

    def idle(self):
        """One period with no frame (link loss); realtime: the replies that still come in it."""
        if self.realtime:
            return self._period_replies(self.tick_start)
        self.link.run(self.tick_start + self.period - self.link.now)
        self.tick_start += self.period

    def telemetry(self):
        return self.link.telemetry()

    def stats(self) -> dict:
        ticks = max(1, len(self.timing.latencies))
        return {"link": self.name + (", realtime" if self.was_realtime else ""), **self.timing.stats(),
                "unanswered": self.unanswered + len(self.sent_at),
                "bytes_to_fw_per_tick": self.link.bytes_to_fw / ticks,
                "bytes_from_fw_per_tick": self.link.bytes_from_fw / ticks,
                "firmware_cycles": self.uno.cycles()}


class VunoPeripherals:
    """The bike build `uno`, unmodified, on the virtual UNO: sensors at register level, motor from the pins."""
    name = "virtual UNO, uno (bike build), registers and pins"
    deterministic = True

    def __init__(self, elf=None, loop_rate_hz: int = 500, uno=None):
        """elf: the bike build's ELF; or uno: a VirtualUno already running it, fresh or power-cycled (not
        closed by close())."""
        from ..vuno import VirtualUno
        self.own = uno is None
        self.uno = VirtualUno(elf) if uno is None else uno
        self.link = _VunoSerial(self.uno, loop_rate_hz)
        self.period = self.link.period
        self.last_counts = (0, 0, 16384, -1500, 0, 0, 0)
        self.fault = "none"
        self.ticks = 0

    def close(self):
        if self.own:
            self.uno.close()

    def boot(self):
        self.uno.set_imu(*self.last_counts)
        got = self.link.wait(lambda m: m.name == "VERSION", 200 * self.period)
        if got is None:
            raise HilError("the firmware sent no VERSION after reset")
        if got[0].variant != 0:
            raise HilError("--peripherals runs the bike build (uno), this is uno_hil")
        return got[0]

    def request(self, name, reply=("ACK", "ERROR", "PARAM_VALUE"), max_periods=50, **fields):
        # The bike build samples its MPU6050 on its own timer: while a reply is awaited the registers keep
        # getting the held bike's samples (identical bursts for 20 ms would be a stale IMU).
        self.link.send(name, **fields)
        for _ in range(max_periods):
            got = self.link.take(lambda m: m.name in reply)
            if got is not None:
                return got[0]
            self.tick(-1, self.held_sample() if self.held_sample else self.last_counts, self.last_encoder)
        raise HilError(f"no reply to {name} from the firmware within {max_periods} control periods")

    def consequents(self):
        return read_consequents(self)

    held_sample = None       # run_hil sets it: the sensor words of the bike held at its start attitude
    last_encoder = 0

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False) -> Optional[TickReply]:
        self.last_counts, self.last_encoder = tuple(counts), int(encoder)
        want = "absent" if fault_bits & 1 else "frozen" if fault_bits & 2 else "none"
        if want != self.fault:
            self.uno.mpu_fault(want)
            self.fault = want
        step = self.link.exchange(self.period, imu=counts, encoder=int(encoder))   # one round trip
        self.ticks += 1
        tel = [m for m, _ in self.link.inbox if m.name == "TELEMETRY"]
        status = tel[-1].status if tel else 0
        return TickReply(step.duty, step.direction, status, None)

    def idle(self):
        raise HilError("link faults need HIL frames: not available with --peripherals")

    def telemetry(self):
        return self.link.telemetry()

    def stats(self) -> dict:
        prof = self.uno.profile()
        return {"link": self.name, "ticks": self.ticks, "cpu_load": prof.get("cpu_load"),
                "firmware_cycles": self.uno.cycles()}


class PortHil:
    """The uno_hil build on a real UNO (or anything behind a serial port), paced by the wall clock."""
    deterministic = False

    def __init__(self, port: str, loop_rate_hz: int = 500, reply_timeout_s: float = 0.05):
        from bikectl.link import Link
        self.link = Link(port)
        self.name = f"serial port {port}, uno_hil, HIL frames"
        self.period_s = 1.0 / loop_rate_hz
        self.timeout = reply_timeout_s
        self.t_next = None
        self.timing = TickTiming(1.0)        # latencies in wall seconds
        self._tel = []

    def close(self):
        self.link.close()

    def boot(self):
        v = self.link.handshake(timeout=3.0)
        if v.variant != 1:
            raise HilError("the board runs the bike build, not uno_hil: flash uno_hil for `bikectl hil --port`")
        return v

    def consequents(self):
        return read_consequents(self)

    def request(self, name, reply=None, max_periods=None, **fields):
        from bikectl.protocol import ProtocolError
        want = reply[0] if isinstance(reply, tuple) else reply
        want = want or ("ACK" if name == "COMMAND" else "PARAM_VALUE")
        timeout = max(0.5, (max_periods or 0) * self.period_s)   # max_periods: as the virtual UNO's links
        try:
            m = self.link.request(name, want, timeout=timeout, **fields)
        except ProtocolError as exc:
            # the refusal is what the caller reports
            raise HilError(str(exc)) from None
        self.t_next = None
        return m

    def _keep_telemetry(self, m):
        if m.name == "TELEMETRY":
            self._tel.append(m)
            return True
        return False

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False) -> Optional[TickReply]:
        now = time.monotonic()
        if self.t_next is None:
            self.t_next = now
        if now < self.t_next:
            time.sleep(self.t_next - now)
        t0 = time.monotonic()
        if corrupt:
            from bikectl.protocol import encode
            b = bytearray(encode("HIL_SENSOR", seq=0, tick=k, accel=list(counts[0:3]), temp=counts[3],
                                 gyro=list(counts[4:7]), encoder=int(encoder), fault_inject=fault_bits))
            b[len(b) // 2] ^= 0x55
            self.link.send_raw(bytes(b))
            self.t_next += self.period_s
            return None
        self.link.send("HIL_SENSOR", tick=k, accel=list(counts[0:3]), temp=counts[3], gyro=list(counts[4:7]),
                       encoder=int(encoder), fault_inject=fault_bits)
        deadline = t0 + self.timeout
        while True:
            m = self.link.recv(max(0.0, deadline - time.monotonic()))
            if m is None:
                raise HilError(f"no HIL_ACTUATOR for tick {k} within {self.timeout * 1e3:.0f} ms on {self.link.port.name}")
            if self._keep_telemetry(m):
                continue
            if m.name == "HIL_ACTUATOR" and m.tick == k:
                break
        lat = time.monotonic() - t0
        self.timing.reply(lat)
        self.t_next += self.period_s
        if time.monotonic() > self.t_next:
            self.timing.late()
            self.t_next = time.monotonic()
        return TickReply(m.duty / MOTOR_TOP, m.direction, m.status, lat)

    def idle(self):
        if self.t_next is None:
            self.t_next = time.monotonic()
        self.t_next += self.period_s
        time.sleep(max(0.0, self.t_next - time.monotonic()))

    def telemetry(self):
        self.link.poll()
        while True:
            m = self.link.recv(0)
            if m is None:
                break
            self._keep_telemetry(m)
        tel, self._tel = self._tel, []
        return tel

    def stats(self) -> dict:
        return {"link": self.name, **self.timing.stats()}


def open_firmware(port: Optional[str] = None, peripherals: bool = False, elf=None):
    """The firmware to put in the loop: a real board on `port`, else the virtual UNO with the uno_hil build
    (or the bike build with peripherals=True), built on demand unless `elf` is given."""
    if port is not None:
        if peripherals:
            raise HilError("--peripherals drives the virtual UNO's pins; it cannot be combined with --port")
        return PortHil(port)
    if peripherals:
        return VunoPeripherals(elf or firmware_elf("uno"))
    return VunoHil(elf or firmware_elf("uno_hil"))
