"""Firmware in the loop: a scenario run with the real firmware as the controller (docs/hil.md).

Per control tick (the firmware's 500 Hz): plant state -> MPU6050 and encoder models (hil_sim.sensors) ->
the firmware -> PWM duty and direction -> H-bridge and DC motor (hil_sim.motor) -> plant step. The plant,
sensor and motor stepping is the reference loop's motor mode (hil_sim/loop.py); only the controller stack
(FirmwareTwin there) is the firmware here. Three ways to reach the firmware:

- `VunoHil` (default): the `uno_hil` build on the virtual UNO, its serial port carried in simulated time
  (the vuno's `serial` channel): each tick's HIL_SENSOR enters the UART at the tick's first cycle, the AVR
  runs until its HIL_ACTUATOR has gone out, then to the end of the period. Bit-for-bit deterministic.
- `PortHil` (`--port`): the same frames over a serial port to a real UNO running `uno_hil`, paced by the wall
  clock at the loop rate.
- `VunoPeripherals` (`--peripherals`): the bike build `uno`, unmodified, on the virtual UNO; the sensor
  words go into its MPU6050 registers and encoder pins, the motor is read from its Timer1 / DIR pins.

Commands (ARM, SET_MODE, PARAM_SET) travel over the same serial link as on the bike.

Timing model (lockstep, the default): the duty the firmware answers for tick k acts on the plant over tick k
(as FirmwareTwin's does), so the two loops are comparable tick for tick. The firmware's real latency (frame
in, compute, frame out) is measured per tick and reported; a reply later than the period is a late tick
(counted), and the next tick then starts when it came. `realtime=True`: frames on a fixed 500 Hz grid of AVR
time, each reply acting from the cycle it came (the plant sees the latency; lost frames are counted).

Yardsticks: `TwinHil` is the double-precision FirmwareTwin with the firmware's start-up and safety around it,
behind the same interface; `open_loop_compare` feeds the firmware the twin's own sensor words.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Optional

import numpy as np

from .bikes import get_bike, scale_mass
from .events import LINK_KINDS, FaultState, expectation
from .loop import (DEG, ControllerConfig, RunResult, _Log, _fallen, _plant_row, _scenario_inputs, _steps,
                   run_scenario)
from .metrics import compute_metrics
from .motor import DCMotor
from .plant import Bicycle
from .scenario import Scenario
from .sensors import MPU6050Model, QuadratureEncoder

F_CPU = 16_000_000
MOTOR_TOP = 799                # Timer1 TOP: HIL_ACTUATOR.duty 0..799
CAL_MAX_TICKS = 1500           # gyro calibration needs 256 still samples; 3 s at 500 Hz is its own timeout


class HilError(RuntimeError):
    """The firmware in the loop did not do what the run needs (no reply, refused a parameter, ...)."""


def _bikectl():
    """The host protocol (bikectl is the host package; hil_sim imports it lazily)."""
    from bikectl.protocol import SCHEMA, FrameDecoder, encode
    return SCHEMA, FrameDecoder, encode


def firmware_elf(env: str, project_dir=None) -> Path:
    """Build `env` (uno_hil or uno) with bikectl.build (incremental: a no-op when up to date)."""
    from bikectl.build import build
    res = build(env, project_dir)
    if res.elf is None:
        raise HilError(f"the {env} build produced no ELF in {res.build_dir}")
    return res.elf


@dataclass
class TickReply:
    duty: float                  # 0..1
    direction: int
    status: int
    latency_s: Optional[float]   # frame sent -> reply complete (simulated s on the vuno, wall s on a port)


# ---------------------------------------------------------------------------------------------- links
class _VunoSerial:
    """The serial link of a firmware on the virtual UNO, in simulated time (vuno `serial` channel)."""

    def __init__(self, uno, loop_rate_hz: int):
        SCHEMA, FrameDecoder, encode = _bikectl()
        self.uno = uno
        self.encode = encode
        self.decoder = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "from_fw"])
        self.period = F_CPU // loop_rate_hz
        self.seq = 0
        self.inbox = []           # (message, cycle of its delimiter)
        self.bytes_to_fw = 0
        self.bytes_from_fw = 0
        uno.serial_on()

    def frame(self, name, **fields) -> bytes:
        f = self.encode(name, seq=self.seq, **fields)
        self.seq = (self.seq + 1) & 0xFF
        return f

    def send(self, name, **fields) -> int:
        f = self.frame(name, **fields)
        self.bytes_to_fw += len(f)
        return self.uno.serial_send(f)

    def send_raw(self, data: bytes) -> int:
        self.bytes_to_fw += len(data)
        return self.uno.serial_send(data)

    def collect(self):
        out = self.uno.serial_recv()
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
        now = self.uno.cycles()
        deadline = now + max_cycles
        got = self.take(pred)
        while got is None and now < deadline:
            step = self.uno.run_until_delimiter(deadline - now)
            if step.exit_code is not None:
                raise HilError(f"the virtual UNO stopped (exit {step.exit_code}): {self.uno.stderr[-300:]}")
            now = step.cycles
            self.collect()
            got = self.take(pred)
        return got

    def run(self, cycles: int):
        if cycles > 0:
            step = self.uno.run_cycles(cycles)
            if step.exit_code is not None:
                raise HilError(f"the virtual UNO stopped (exit {step.exit_code}): {self.uno.stderr[-300:]}")
            self.collect()
            return step
        return None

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

    def __init__(self, elf=None, loop_rate_hz: int = 500, max_late_periods: int = 20, flash_file=None):
        """elf: the uno_hil ELF; or flash_file: a flash image the virtual UNO boots (e.g. one avrdude wrote
        through optiboot)."""
        from .vuno import VirtualUno
        self.uno = VirtualUno(elf, flash_file=flash_file)
        self.link = _VunoSerial(self.uno, loop_rate_hz)
        self.period = self.link.period
        self.max_late = max_late_periods
        self.tick_start = None
        self.late_ticks = 0
        self.latencies = []
        # realtime (run_hil(..., realtime=True) sets it after release): frames on a fixed 500 Hz grid of AVR
        # time whatever the replies do; tick() then returns every reply of the period with its time in it
        self.realtime = False
        self.was_realtime = False
        self.sent_at = {}
        self.unanswered = 0

    def close(self):
        self.uno.close()

    def boot(self):
        got = self.link.wait(lambda m: m.name == "VERSION", 200 * self.period)
        if got is None:
            raise HilError("the firmware sent no VERSION after reset: is it the bike firmware?")
        if got[0].variant != 1:
            raise HilError("this firmware is the bike build, not uno_hil (VERSION.variant is not HIL)")
        self.tick_start = self.uno.cycles()
        return got[0]

    def request(self, name, reply=("ACK", "ERROR", "PARAM_VALUE"), **fields):
        m = self.link.request(name, reply=reply, **fields)
        self.tick_start = self.uno.cycles()
        return m

    def consequents(self):
        return _read_consequents(self)

    def _period_replies(self, start):
        """Run to the end of the period starting at `start`; the HIL_ACTUATORs that came in it, as
        (seconds into the period, TickReply), and the period's end becomes the next start."""
        self.link.run(start + self.period - self.uno.cycles())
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
            self.latencies.append(lat)
            if lat > self.period:
                self.late_ticks += 1
            out.append((max(0, cyc - start) / F_CPU, TickReply(m.duty / MOTOR_TOP, m.direction, m.status, lat / F_CPU)))

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False):
        """One control period: the sensor frame at its first cycle, the reply, the rest of the period.
        Realtime: the frame at the period's first cycle and whatever replies come within the period (a list)."""
        start = self.tick_start
        frame = self.link.frame("HIL_SENSOR", tick=k & 0xFFFFFFFF, accel=list(counts[0:3]), temp=counts[3],
                                gyro=list(counts[4:7]), encoder=int(encoder), fault_inject=fault_bits)
        if corrupt:
            # one payload byte changed before COBS framing would be a different frame: change an encoded
            # byte that is not the delimiter and not a COBS code (the CRC then fails at the firmware)
            b = bytearray(frame)
            b[len(b) // 2] ^= 0x55 if b[len(b) // 2] ^ 0x55 else 0x5A
            frame = bytes(b)
        self.link.send_raw(frame)
        if self.realtime:
            if not corrupt:
                self.sent_at[k & 0xFFFFFFFF] = start
                stale = [t for t in self.sent_at if t < k - self.max_late]
                for t in stale:          # never answered (lost in a full RX buffer, or rejected)
                    del self.sent_at[t]
                self.unanswered += len(stale)
            return self._period_replies(start)
        if corrupt:
            self.link.run(start + self.period - self.uno.cycles())
            self.tick_start = start + self.period
            return None
        got = self.link.wait(lambda m: m.name == "HIL_ACTUATOR" and m.tick == (k & 0xFFFFFFFF),
                             self.max_late * self.period)
        if got is None:
            raise HilError(f"no HIL_ACTUATOR for tick {k} within {self.max_late} periods")
        m, cyc = got
        latency = cyc - start
        self.latencies.append(latency)
        end = start + self.period
        now = self.uno.cycles()
        if now < end:
            self.link.run(end - now)
            self.tick_start = end
        else:
            self.late_ticks += 1
            self.tick_start = now
        return TickReply(m.duty / MOTOR_TOP, m.direction, m.status, latency / F_CPU)

    def idle(self):
        """One period with no frame (link loss); realtime: the replies that still come in it."""
        if self.realtime:
            return self._period_replies(self.tick_start)
        self.link.run(self.tick_start + self.period - self.uno.cycles())
        self.tick_start += self.period

    def telemetry(self):
        return self.link.telemetry()

    def stats(self) -> dict:
        lat = np.array(self.latencies, dtype=float) / F_CPU * 1e3 if self.latencies else np.zeros(1)
        ticks = max(1, len(self.latencies))
        return {"link": self.name + (", realtime" if self.was_realtime else ""), "latency_ms_mean": float(lat.mean()),
                "latency_ms_max": float(lat.max()), "late_ticks": self.late_ticks, "ticks": len(self.latencies),
                "unanswered": self.unanswered + len(self.sent_at),
                "bytes_to_fw_per_tick": self.link.bytes_to_fw / ticks,
                "bytes_from_fw_per_tick": self.link.bytes_from_fw / ticks,
                "firmware_cycles": self.uno.cycles()}


class VunoPeripherals:
    """The bike build `uno`, unmodified, on the virtual UNO: sensors at register level, motor from the pins."""
    name = "virtual UNO, uno (bike build), registers and pins"
    deterministic = True

    def __init__(self, elf, loop_rate_hz: int = 500):
        from .vuno import VirtualUno
        self.uno = VirtualUno(elf)
        self.link = _VunoSerial(self.uno, loop_rate_hz)
        self.period = self.link.period
        self.last_counts = (0, 0, 16384, -1500, 0, 0, 0)
        self.fault = "none"
        self.ticks = 0

    def close(self):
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
        return _read_consequents(self)

    held_sample = None       # run_hil sets it: the sensor words of the bike held at its start attitude
    last_encoder = 0

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False) -> Optional[TickReply]:
        self.last_counts, self.last_encoder = tuple(counts), int(encoder)
        want = "absent" if fault_bits & 1 else "frozen" if fault_bits & 2 else "none"
        if want != self.fault:
            self.uno.mpu_fault(want)
            self.fault = want
        step = self.uno.step(self.period, imu=counts, encoder=int(encoder))
        if step.exit_code is not None:
            raise HilError(f"the virtual UNO stopped (exit {step.exit_code}): {self.uno.stderr[-300:]}")
        self.link.collect()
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
        self.latencies = []
        self.late_ticks = 0
        self._tel = []

    def close(self):
        self.link.close()

    def boot(self):
        v = self.link.handshake(timeout=3.0)
        if v.variant != 1:
            raise HilError("the board runs the bike build, not uno_hil: flash uno_hil for `bikectl hil --port`")
        return v

    def consequents(self):
        return _read_consequents(self)

    def request(self, name, reply=None, **fields):
        from bikectl.protocol import ProtocolError
        want = reply[0] if isinstance(reply, tuple) else reply
        want = want or ("ACK" if name == "COMMAND" else "PARAM_VALUE")
        try:
            m = self.link.request(name, want, timeout=0.5, **fields)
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
        self.latencies.append(lat)
        self.t_next += self.period_s
        if time.monotonic() > self.t_next:
            self.late_ticks += 1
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
        lat = np.array(self.latencies or [0.0]) * 1e3
        return {"link": self.name, "latency_ms_mean": float(lat.mean()), "latency_ms_max": float(lat.max()),
                "late_ticks": self.late_ticks, "ticks": len(self.latencies)}


def _read_consequents(fw):
    """The firmware's current consequents (9 rules x (a0, a1, a2)) through CONSEQUENTS_GET."""
    table = []
    for g in range(3):
        m = fw.request("CONSEQUENTS_GET", reply=("CONSEQUENTS", "ERROR"), group=g)
        if m.name != "CONSEQUENTS":
            raise HilError(f"the firmware refused CONSEQUENTS_GET {g}")
        table += [list(m.a[3 * i:3 * i + 3]) for i in range(3)]
    return table


class _Reply:
    """A reply of the twin, shaped like the protocol's Message where run_hil reads it."""

    def __init__(self, name, **kw):
        self.name = name
        self.__dict__.update(kw)


class TwinHil:
    """The double-precision reference of the firmware in the same loop: hil_sim.loop.FirmwareTwin (Kalman,
    outer controller, PID in double) wrapped in what the firmware does around its control step (app.cpp):
    gyro bias calibration (256 still samples, rounded mean, Kalman reseeded), ARM resetting the PID, the
    reference of SET_MODE, duty quantized to Timer1 counts, and the safety latches (FALL, IMU_ABSENT,
    IMU_STALE, HIL_TIMEOUT). The yardstick for "the firmware in the loop stays within X of the reference"."""
    name = "double-precision twin (FirmwareTwin + the firmware's start-up and safety)"
    deterministic = True

    CAL_SAMPLES, CAL_SPREAD_LSB = 256, 262

    def __init__(self, loop_rate_hz: int = 500, consequents=None):
        """consequents: the initial table of the firmware it stands for (default: the reference's motor-mode
        table); give a firmware run's `config.consequents` to compare with that run."""
        SCHEMA = _bikectl()[0]
        self.schema = SCHEMA
        self.table = [list(r) for r in (consequents if consequents is not None
                                        else ControllerConfig().resolved("motor").consequents)]
        self.rate = loop_rate_hz
        self.params = {p.name: p.default for p in SCHEMA.params}
        self.F = SCHEMA.enums["fault"]
        self.S = SCHEMA.enums["status"]
        self.twin = None
        self.armed = False
        self.faults = 0
        self.calibrated = False
        self.cal = []
        self.bias = 0
        self.last = None
        self.same = 0
        self.idle_ms = 0.0
        self.tick_no = 0
        self.mode = ("BALANCE", None, 0)
        self.ticks = 0
        self._tel = []

    def close(self):
        pass

    def boot(self):
        return _Reply("VERSION", variant=1, fw_major=0, fw_minor=0, fw_patch=0)

    def _config(self):
        p = self.params
        return ControllerConfig(loop_period_s=1.0 / self.rate,
                                outer_period_s=p["outer_decimation"] / self.rate, k1=p["critic_k1"],
                                k2=p["critic_k2"], eta=p["eta"], delta_max_rad=p["delta_max"], pid_kp=p["pid_kp"],
                                pid_ki=p["pid_ki"], pid_kd=p["pid_kd"], consequents=self.table)

    def _new_twin(self):
        from .loop import FirmwareTwin, make_outer_controller
        cfg = self._config()
        outer = make_outer_controller("critic" if self.params["adaptation"] else "fis", cfg)
        self.twin = FirmwareTwin(cfg, outer, QuadratureEncoder().counts_per_rad,
                                 speed_mps=self.params["speed_mps"], imu_height_m=self.params["imu_height_m"])

    def consequents(self):
        return [list(r) for r in self.table]

    def request(self, name, reply=None, **fields):
        if name == "PARAM_SET":
            pname = self.schema.param(fields["param_id"]).name
            self.params[pname] = fields["value"]
            return _Reply("PARAM_VALUE", value=fields["value"])
        if name == "PARAM_GET":
            return _Reply("PARAM_VALUE", value=self.params[self.schema.param(fields["param_id"]).name])
        if fields.get("command") == "ARM":
            blocking = self.F["FALL"] | self.F["IMU_ABSENT"] | self.F["IMU_STALE"] | self.F["HIL_TIMEOUT"]
            if not self.calibrated or self.faults & blocking:
                return _Reply("ERROR", code=self.schema.enums["error"]["BAD_STATE"], detail=0)
            self.armed = True
            self.twin.pid.reset()
            return _Reply("ACK")
        if fields.get("command") == "RESET_ADAPTATION":
            self.twin.outer.reset()
            return _Reply("ACK")
        if fields.get("command") == "SET_MODE":
            self.mode = (fields["mode"], dict(fields), self.tick_no)
            return _Reply("ACK")
        return _Reply("ACK")

    def _phi_ref_rad(self):
        mode, f, t0 = self.mode
        if mode != "TRACK":
            return 0.0
        t = (self.tick_no - t0 - 1) / self.rate   # app.cpp: the first tick after SET_MODE takes phase 0
        deg = f.get("ref_deg", 0.0)
        if f.get("shape") == "STEP" and t < f.get("delay_s", 0.0):
            deg = 0.0
        elif f.get("shape") == "SINE":
            deg += f.get("amplitude_deg", 0.0) * math.sin(2 * math.pi * f.get("freq_hz", 0.0) * t)
        return deg * DEG

    def _latch(self, bit):
        self.faults |= self.F[bit]
        self.armed = False

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False) -> Optional[TickReply]:
        if corrupt:
            self.idle()
            return None
        self.idle_ms = 0.0
        self.tick_no += 1
        self.ticks += 1
        ok = not fault_bits & 1
        s = self.last if (fault_bits & 2 or not ok) and self.last is not None else tuple(counts)
        imu_ok = True
        if not ok:
            imu_ok = False
            self._latch("IMU_ABSENT")
        else:
            if s == self.last:
                self.same += 1
                if self.same >= int(self.params["imu_timeout_ms"]) * self.rate // 1000:
                    self._latch("IMU_STALE")
            else:
                self.same = 0
            imu_ok = not self.faults & (self.F["IMU_STALE"] | self.F["IMU_ABSENT"])
            self.last = s
        if self.twin is None:
            self._new_twin()
        if imu_ok and not self.calibrated:
            self.cal.append(s)
            gxs = [c[4] for c in self.cal]
            if max(gxs) - min(gxs) > self.CAL_SPREAD_LSB:
                self.cal = []
            elif len(self.cal) >= self.CAL_SAMPLES:
                # app.cpp: biases from the 256 samples, ctl.reset(), then this tick's step on this sample
                self._new_twin()
                self.twin.calibrate(self.cal)
                self.calibrated = True
        u_duty, direction = self.twin.step(tuple(s), encoder, self._phi_ref_rad())
        if self.armed and abs(self.twin.phi_est_rad) > self.params["fall_limit_deg"] * DEG:
            self._latch("FALL")
        run = self.armed and imu_ok
        d = min(int(math.floor(u_duty * MOTOR_TOP + 0.5)), int(self.params["motor_duty_limit"])) if run else 0
        status = ((self.S["ARMED"] if self.armed else 0) | (self.S["FAULT_LATCHED"] if self.faults else 0)
                  | (self.S["CALIBRATED"] if self.calibrated else 0) | (self.S["IMU_OK"] if imu_ok else 0))
        if self.ticks % int(self.params["telemetry_divider"] or 1) == 0:
            o = self.twin.outer
            self._tel.append(_Reply("TELEMETRY", phi_deg=self.twin.phi_est_rad / DEG, delta_ref_deg=self.twin.delta_ref / DEG,
                                    critic_r=getattr(o, "r", 0.0), faults=self.faults, rx_rejected=0, overruns=0,
                                    status=status))
        return TickReply(d / MOTOR_TOP, direction if run else 0, status, 0.0)

    def idle(self):
        self.idle_ms += 1000.0 / self.rate
        if self.armed and self.idle_ms > self.params["hil_timeout_ms"]:
            self._latch("HIL_TIMEOUT")

    def telemetry(self):
        tel, self._tel = self._tel, []
        return tel

    def stats(self) -> dict:
        return {"link": self.name, "ticks": self.ticks}


# ---------------------------------------------------------------------------------------------- the run
@dataclass
class HilResult(RunResult):
    """RunResult of a firmware-in-the-loop run, plus what the firmware did about safety and timing."""
    safety: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def _BLOCKING(SCHEMA) -> int:
    F = SCHEMA.enums["fault"]
    return sum(F[n] for n in ("FALL", "IMU_ABSENT", "IMU_STALE", "IMU_CAL_FAILED", "HIL_TIMEOUT", "OVERRUNS"))


def motor_scenario(sc: Scenario) -> Scenario:
    """The scenario as the firmware runs it: with the DC motor and the MPU6050 (the paper's cases 1-3 use
    an ideal torque actuator and the true roll in the reference; the firmware always drives the motor)."""
    return replace(sc, actuator="motor", sensors="mpu6050")


def reference_run(sc: Scenario, controller: Optional[str] = None) -> RunResult:
    """The double-precision reference loop on the same scenario in motor mode (FirmwareTwin)."""
    return run_scenario(motor_scenario(sc), controller)


def firmware_params(cfg: ControllerConfig, controller: str, speed_mps: float = 2.778, imu_height_m: float = 0.0) -> dict:
    """The firmware parameters that make it the controller of `cfg` (the reference's motor-mode config):
    gains, critic, limits, decimation, adaptation, and the accelerometer-roll compensation's speed and height
    ("yaw": height 0; "none": both 0, the plain atan2)."""
    rate = 1.0 / cfg.loop_period_s
    if abs(rate - 500.0) > 1e-9:
        raise HilError(f"the firmware in the loop runs at its default 500 Hz; loop_period_s {cfg.loop_period_s} "
                       "would need loop_rate_hz saved to EEPROM and a reset")
    comp = getattr(cfg, "accel_compensation", "full")
    return {"pid_kp": cfg.pid_kp, "pid_ki": cfg.pid_ki, "pid_kd": cfg.pid_kd, "eta": cfg.eta,
            "critic_k1": cfg.k1, "critic_k2": cfg.k2, "delta_max": cfg.delta_max_rad,
            "outer_decimation": float(int(round(cfg.outer_period_s / cfg.loop_period_s))),
            "adaptation": 1.0 if controller == "critic" else 0.0,
            "speed_mps": speed_mps if comp != "none" else 0.0,
            "imu_height_m": imu_height_m if comp == "full" else 0.0}


def _mode_command(sc: Scenario) -> dict:
    ref = sc.reference
    if ref.kind == "constant" and ref.value_deg == 0.0:
        return dict(command="SET_MODE", mode="BALANCE")
    if ref.kind == "constant":
        return dict(command="SET_MODE", mode="TRACK", shape="CONSTANT", ref_deg=ref.value_deg)
    if ref.kind == "step":
        return dict(command="SET_MODE", mode="TRACK", shape="STEP", ref_deg=ref.value_deg, delay_s=ref.start_s)
    return dict(command="SET_MODE", mode="TRACK", shape="SINE", ref_deg=0.0, amplitude_deg=ref.amplitude_deg,
                freq_hz=ref.frequency_rad_s / (2 * math.pi))


def run_hil(sc: Scenario, fw, controller: Optional[str] = None, cfg: Optional[ControllerConfig] = None,
            on_tick=None, realtime: bool = False) -> HilResult:
    """Run scenario `sc` with the firmware behind `fw` (VunoHil, VunoPeripherals or PortHil) in the loop.

    Sequence: boot (VERSION), parameters, gyro calibration with the bike held at phi0 (the plant does not
    move), ARM, SET_MODE, release at t = 0, then one tick per control period until duration_s or the fall.
    on_tick(t_s, row) is called every tick (the live plot).

    realtime (VunoHil only): after release the sensor frames go out on a fixed 500 Hz grid of AVR time, the
    firmware's replies act on the plant from the moment their last byte is out (quantized to 1/32 of the
    period), late or not: the plant sees the firmware's real latency. Default: lockstep (the reply to tick k
    acts over tick k, as FirmwareTwin's), the latency only measured."""
    SCHEMA = _bikectl()[0]
    if controller is not None:
        sc = sc.with_controller(controller)
    if sc.controller not in ("critic", "fis"):
        raise HilError("the firmware carries the critic and the fixed FIS controllers (not lqr)")
    sc = motor_scenario(sc)
    base = cfg or ControllerConfig()
    base = replace(base, **sc.controller_params) if sc.controller_params else base
    if base.consequents is not None:
        raise HilError("the firmware has no parameter for initial consequents: remove 'consequents' from "
                       "[controller_params] for a HIL run")
    cfg = base.resolved("motor")
    bike = scale_mass(get_bike(sc.bike), sc.mass_scale)
    params = firmware_params(cfg, sc.controller,
                             speed_mps=cfg.speed_mps if cfg.speed_mps is not None else sc.speed_mps,
                             imu_height_m=cfg.imu_height_m if cfg.imu_height_m is not None else bike.imu_height_m)
    faults = FaultState(sc.faults)
    if isinstance(fw, VunoPeripherals) and any(f.kind in LINK_KINDS for f in faults.faults):
        raise HilError("link_loss and corrupt_frames act on HIL frames: run them without --peripherals")
    plant = Bicycle(bike, sc.speed_mps, phi_rad=sc.phi0_deg * DEG)
    rng = np.random.default_rng(sc.seed)
    dt = cfg.loop_period_s
    motor = DCMotor(supply_V=cfg.supply_V)
    imu = MPU6050Model(rng=rng, noise_scale=sc.sensor_noise_scale)
    enc = QuadratureEncoder()
    F = SCHEMA.enums["fault"]
    S = SCHEMA.enums["status"]

    fw.held_sample = lambda: imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
    version = fw.boot()
    for name, value in params.items():
        r = fw.request("PARAM_SET", param_id=SCHEMA.param(name).id, value=float(value))
        if r.name != "PARAM_VALUE":
            raise HilError(f"the firmware refused {name} = {value}: {SCHEMA.enum_name('error', r.code)}")
    hil_timeout_ms = int(fw.request("PARAM_GET", param_id=SCHEMA.param("hil_timeout_ms").id).value)
    imu_timeout_ms = int(fw.request("PARAM_GET", param_id=SCHEMA.param("imu_timeout_ms").id).value)
    fall_limit = fw.request("PARAM_GET", param_id=SCHEMA.param("fall_limit_deg").id).value

    # The bench's held start (as hil_sim.loop.held_start): still at phi0 for hold_s, the firmware's gyro
    # calibration in it (longer if it needs it), the filter settling on the static roll; then released:
    # RESET_ADAPTATION and ARM.
    k = 0
    calibrated = False
    hold_ticks = _steps(sc.hold_s, dt)
    while k < max(CAL_MAX_TICKS, hold_ticks) and not (calibrated and k >= hold_ticks):
        # held: no roll rate, no acceleration (sample() of the held attitude, not the free plant's)
        counts = imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
        rep = fw.tick(k, counts, enc.count(plant.delta_rad))
        k += 1
        if rep is not None and rep.status & S["CALIBRATED"]:
            calibrated = True
    if not calibrated:
        raise HilError("the firmware did not finish its gyro calibration with the bike held still "
                       "(sensor_noise_scale 0 gives identical samples, which the firmware takes for a stale IMU)")
    fw.telemetry()
    r = fw.request("COMMAND", command="RESET_ADAPTATION")
    if r.name != "ACK":
        raise HilError(f"the firmware refused RESET_ADAPTATION: {SCHEMA.enum_name('error', r.code)}")
    # the firmware's built-in initial table (no parameter sets it): the run's config says which it was
    cfg = replace(cfg, consequents=fw.consequents())
    r = fw.request("COMMAND", command="ARM")
    if r.name != "ACK":
        raise HilError(f"the firmware refused ARM: {SCHEMA.enum_name('error', r.code)} "
                       f"(roll {sc.phi0_deg} deg; arm_roll_limit_deg applies)")
    mode = _mode_command(sc)
    sine_later = mode.get("shape") == "SINE" and sc.reference.start_s > 0
    if not sine_later:
        r = fw.request("COMMAND", **mode)
        if r.name != "ACK":
            raise HilError(f"the firmware refused SET_MODE: {SCHEMA.enum_name('error', r.code)} (detail {r.detail})")
    first_tick = k
    if realtime:
        if not isinstance(fw, VunoHil):
            raise HilError("realtime runs need the virtual UNO with HIL frames (not --port or --peripherals)")
        fw.realtime = fw.was_realtime = True

    log = _Log()
    duty, direction, status = 0.0, 0, 0
    phi_est, delta_ref, critic_r = sc.phi0_deg, 0.0, 0.0
    fault_tick = None            # first tick (from release) whose reply shows a latched fault
    fault_bits_seen = 0
    onset = faults.first_onset()
    last_tel = None
    n_steps = _steps(sc.duration_s, dt)
    for i in range(n_steps + 1):
        t = i * dt
        if sine_later and abs(t - sc.reference.start_s) < dt / 2:
            fw.request("COMMAND", **mode)
        v_kmh, phi_ref, tau_d = _scenario_inputs(sc, plant, t)
        active = faults.active(t)
        counts = imu.sample_bicycle(plant, dt)
        if "imu_dropout" in active:
            counts = (0, 0, 0, 0, 0, 0, 0)
        bits = (1 if "i2c_failure" in active else 0) | (2 if "imu_frozen" in active else 0)
        count = enc.count(plant.delta_rad) + faults.encoder_offset(t)
        if "link_loss" in active:
            rep = fw.idle()
        else:
            rep = fw.tick(first_tick + i, counts, count, bits, corrupt="corrupt_frames" in active)
        segments = None
        if isinstance(rep, list):
            # realtime: the duty changes inside the tick when a reply comes (quantized: the plant's exact
            # steps are cached per step length)
            segments, held = [], (duty, direction)
            for off, r in rep:
                q = min(32, int(round(off / dt * 32)))
                segments.append((q, r))
            rep = rep[-1][1] if rep else None
        if rep is not None:
            duty, direction, status = rep.duty, rep.direction, rep.status
            if status & S["FAULT_LATCHED"] and fault_tick is None:
                fault_tick = i
        for m in fw.telemetry():
            last_tel = m
            phi_est, delta_ref, critic_r = m.phi_deg, m.delta_ref_deg, m.critic_r
            fault_bits_seen |= m.faults
        volts = 0.0 if "motor_stall" in active else motor.voltage(duty, direction)
        pre = _plant_row(plant)
        if "motor_stall" in active:
            torque = plant.step(dt, 0.0, roll_torque_Nm=tau_d,
                                extra_steer_inertia_kgm2=motor.reflected_inertia_kgm2).mean_Nm
        elif segments is not None:
            torque, q0, (d_now, dir_now) = 0.0, 0, held
            for q, r in segments + [(32, None)]:
                if q > q0:
                    seg = (q - q0) * dt / 32
                    torque += plant.step_motor(seg, motor.voltage(d_now, dir_now), motor,
                                               roll_torque_Nm=tau_d).mean_Nm * seg / dt
                    q0 = q
                if r is not None:
                    d_now, dir_now = r.duty, r.direction
        else:
            torque = plant.step_motor(dt, volts, motor, roll_torque_Nm=tau_d).mean_Nm
        row = dict(t_s=t, phi_ref_deg=phi_ref / DEG, delta_ref_deg=delta_ref, torque_Nm=torque, phi_est_deg=phi_est,
                   critic_r=critic_r, duty=duty if direction else -duty, roll_torque_Nm=tau_d, speed_kmh=v_kmh, **pre)
        log.add(**row)
        if on_tick is not None:
            on_tick(t, row)
        if _fallen(plant):
            log.add(**dict(row, t_s=t + dt, **_plant_row(plant)))
            break
    # after the run: a few more frames with the plant stopped where it is (or, after link faults, the first
    # ones back), until a TELEMETRY reports the latched fault bits
    # A fallen bike lies at its last attitude (held): the firmware's fall detection gets up to 1 s more.
    fell = _fallen(plant)
    if realtime:
        fw.realtime = False      # the after-run frames are lockstep (their replies are only looked at)
        fw.sent_at.clear()       # still in flight: not lost
    after_duty = []
    for j in range(1, 501 if fell else 7):
        counts = imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
        rep = fw.tick(first_tick + i + j, counts, enc.count(plant.delta_rad))
        if rep is not None:
            status, duty = rep.status, rep.duty
            after_duty.append(rep.duty)
            if status & S["FAULT_LATCHED"] and fault_tick is None:
                fault_tick = i + j
        tel = fw.telemetry()
        for m in tel:
            last_tel = m
            fault_bits_seen |= m.faults
        if (not fell and tel and j >= 2) or (fell and fault_bits_seen & _BLOCKING(SCHEMA)):
            break
    logged = log.rows["duty"][:-1] if fell else log.rows["duty"]   # a fall logs one extra row (the state past the limit)
    duties = np.concatenate([np.abs(np.asarray(logged, dtype=float)), np.abs(after_duty)])
    nonzero = np.flatnonzero(duties != 0.0)
    off_tick = int(nonzero[-1] + 1) if len(nonzero) else 0   # from this tick on the motor stayed off
    if off_tick >= len(duties):
        off_tick = None                                       # still driving at the end
    traj = log.trajectory()
    m = compute_metrics(traj["t_s"], traj["phi_deg"], traj["phi_ref_deg"], traj["torque_Nm"],
                        band_deg=sc.settling_band_deg, period_s=sc.reference.period_s, duration_s=sc.duration_s)
    faults_named = SCHEMA.bit_names("fault", fault_bits_seen)
    safety = {"armed_at_end": bool(status & S["ARMED"]),
              "fault_latched": bool(status & S["FAULT_LATCHED"]) or bool(fault_bits_seen & _BLOCKING(SCHEMA)),
              "faults": faults_named, "motor_off_at_end": duty == 0.0, "fault_tick": fault_tick,
              "motor_off_tick": off_tick, "fault_onset_tick": None if onset is None else int(round(onset / dt)),
              "fall_limit_deg": fall_limit, "hil_timeout_ms": hil_timeout_ms, "imu_timeout_ms": imu_timeout_ms,
              "rx_rejected": None if last_tel is None else last_tel.rx_rejected,
              "overruns": None if last_tel is None else last_tel.overruns,
              "firmware": f"{version.fw_major}.{version.fw_minor}.{version.fw_patch}"}
    expect = {}
    for f in faults.faults:
        e = expectation(f.kind, imu_timeout_ms, hil_timeout_ms)
        expect[f.kind] = {"fault": e.fault, "deadline_ticks": e.deadline_ticks, "why": e.why}
    safety["expected"] = expect
    safety["fell_at_tick"] = i if fell else None
    # ticks from the plant passing the loop's fall limit to the firmware's FALL (motor off)
    safety["fall_detect_ticks"] = (fault_tick - i) if fell and fault_tick is not None and fault_tick >= i else None
    return HilResult(sc, cfg, traj, m, None, safety=safety, stats=fw.stats())


class _Recorder:
    """Wraps a firmware link and records every tick's inputs and signed duty (open_loop_compare)."""

    def __init__(self, fw, inputs=None):
        self.fw, self.inputs, self.duties = fw, inputs, []
        self.recorded = []

    def __getattr__(self, name):
        return getattr(self.fw, name)

    def __setattr__(self, name, value):
        if name in ("fw", "inputs", "duties", "recorded"):
            object.__setattr__(self, name, value)
        else:
            setattr(self.fw, name, value)

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False):
        if self.inputs is not None and len(self.recorded) < len(self.inputs):
            # beyond the recording (the replayed run's own plant went on longer) its own inputs go in
            counts, encoder, fault_bits, corrupt = self.inputs[len(self.recorded)]
        self.recorded.append((tuple(counts), encoder, fault_bits, corrupt))
        rep = self.fw.tick(k, counts, encoder, fault_bits, corrupt)
        if isinstance(rep, list):
            raise HilError("open-loop comparison runs in lockstep")
        self.duties.append(None if rep is None else (rep.duty if rep.direction else -rep.duty))
        return rep


def open_loop_compare(sc: Scenario, fw, controller: str, twin: Optional["TwinHil"] = None) -> dict:
    """The firmware against the double-precision twin with the closed loop's amplification taken out: the
    twin runs the scenario in the loop, and the firmware is fed the very sensor words the twin got, tick for
    tick (the same boot, parameters, hold, commands). Returns both signed duty sequences (fractions of full
    duty) and their largest difference in Timer1 counts."""
    rec = _Recorder(twin or TwinHil())
    twin_run = run_hil(sc, rec, controller)
    rep = _Recorder(fw, inputs=rec.recorded)
    run_hil(sc, rep, controller, cfg=None)
    n = min(len(rec.duties), len(rep.duties))
    a = np.array([np.nan if d is None else d for d in rec.duties[:n]])
    b = np.array([np.nan if d is None else d for d in rep.duties[:n]])
    ok = ~(np.isnan(a) | np.isnan(b))
    diff = np.abs(a[ok] - b[ok]) * MOTOR_TOP
    return {"twin": a, "firmware": b, "ticks": int(ok.sum()), "max_counts": float(diff.max()) if len(diff) else 0.0,
            "p99_counts": float(np.percentile(diff, 99)) if len(diff) else 0.0,
            "mean_counts": float(diff.mean()) if len(diff) else 0.0, "twin_run": twin_run}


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


def trajectory_distance(a, b, until_s: Optional[float] = None) -> dict:
    """Largest and RMS |phi_a - phi_b| (deg) over the common time span of two trajectories sampled at the
    same ticks (both at the loop period), or its first `until_s` seconds, and the span compared."""
    n = min(len(a["t_s"]), len(b["t_s"]))
    if until_s is not None:
        n = min(n, int(np.searchsorted(a["t_s"], until_s, side="right")))
    d = np.abs(a["phi_deg"][:n] - b["phi_deg"][:n])
    return {"max_deg": float(d.max()), "rms_deg": float(np.sqrt(np.mean(d * d))), "span_s": float(a["t_s"][n - 1])}
