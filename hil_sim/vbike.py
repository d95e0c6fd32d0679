"""The virtual bike: the unmodified bike build (`uno`) on the virtual UNO, its MPU6050, encoder and motor at
register level, closed with the bicycle and motor model, paced to the wall clock, behind a pty that every
bikectl command uses as it would a UNO's port (docs/vbike.md).

    with VirtualBike(get_scenario("case1"), pty="/tmp/bike") as bike:   # builds `uno` unless firmware= is given
        print(bike.port)                  # /dev/pts/N (and /tmp/bike -> it)
        bike.serve()                      # until stop() / a signal; the control socket answers meanwhile

Each physics step (STEP_S of AVR time, one round trip to the virtual UNO in lockstep, paced by it): the
bike's state -> hil_sim.sensors' MPU6050 counts into the chip's registers, and the encoder's edges onto
PD2/PD3 spread over the step from where the fork is to where it will be at the step's end (extrapolated with
its rate) -> the AVR runs the step -> the OC1A duty and DIR the pins held on average during the step (the
vuno's `motor mean`) -> hil_sim.motor's H-bridge and DC motor over the same step -> hil_sim.plant's bicycle.
Both as on a chip, to the step's first order: the firmware reads the fork where it is, and the motor sees a
duty from when it was written (docs/vbike.md, "Timing"). The firmware samples on its own Timer2 at its own rate (500 or 1000 Hz): the
bike follows whatever rate the firmware runs, it never asks.

The bike is a thing, not a test rig: nobody sends it commands over the bike's protocol. It watches the
firmware's serial traffic (the vuno's `uart tap`, a copy; the client keeps the port) only to do what a
person holding a bike does: let go when the firmware arms. States:
- held: at the scenario's phi0 (upright after a pick-up), still, the handlebars straight (as hil_sim.hil's
  held start: the plant does not move). The firmware calibrates its gyro here. (A fork left turned would be
  the encoder's zero at the firmware's next boot: an incremental encoder counts from where it powers up.)
- riding: released at the firmware's ARM; the scenario's pushes and speed changes run from this moment
  (t = 0), and pushes / speed changes from the control socket any time.
- fallen: past the plant's fall limit (hil_sim.metrics FALL_LIMIT_DEG) it lies at that roll, still (the
  firmware's fall detection sees it), until picked up: held again until the next ARM.

A held bike is also the bring-up's bike on a stand (docs/bringup.md): a hand can tilt it (`tilt`: the IMU sees
the motion, rate and roll acceleration included), turn the fork (`turn_fork`, up to the stops) and let the
fork go (`free_fork`: the front wheel off the ground, only the motor turns it: MOTOR_TEST).
"""
from __future__ import annotations

import json
import math
import os
import selectors
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from .bikes import get_bike, scale_mass
from .events import LINK_KINDS, FaultState
from .metrics import FALL_LIMIT_DEG
from .motor import DCMotor
from .plant import Bicycle
from .scenario import Scenario
from .sensors import INT16_MAX, INT16_MIN, MPU6050Model, QuadratureEncoder

DEG = math.pi / 180.0
F_CPU = 16_000_000
STEP_S = 0.001                 # physics step: 16,000 AVR cycles, one lockstep round trip
STEP_CYCLES = int(round(STEP_S * F_CPU))
POLL_EVERY = 10                # steps between looks at the control socket (10 ms)
CSV_EVERY = 10                 # steps between rows of the true-state CSV (100 Hz, the telemetry's rate at 500 Hz)
STDERR_EVERY = 500             # steps between looks at the virtual UNO's messages (its baud-rate warning...)
CSV_COLUMNS = ("t_s", "state", "ride_s", "phi_deg", "delta_deg", "phi_dot_dps", "speed_kmh", "roll_torque_Nm",
               "duty", "firmware_armed")
MAX_SPEED_KMH = 40.0           # the plant is linear: far beyond the bench's speeds it means little
STEER_STOP_DEG = 60.0          # the fork's mechanical stops, either way (the hand and the motor on the stand)
HELD, RIDING, FALLEN = "held", "riding", "fallen"


class VbikeError(RuntimeError):
    """The virtual bike cannot start or go on (bad option, no firmware, the virtual UNO stopped)."""


class VbikeStopped(VbikeError):
    """The virtual UNO ended normally (a signal reached it too, or the firmware stopped the AVR)."""


@dataclass(frozen=True)
class Mistakes:
    """Wiring and mounting mistakes of a first build, for `bikectl bringup` to find (docs/bringup.md)."""
    swap_encoder: bool = False     # encoder A and B wires swapped: the count runs backwards
    reverse_motor: bool = False    # motor leads swapped: DIR = 1 turns the fork left
    imu_yaw_deg: float = 0.0       # the IMU board mounted rotated about the vertical (180: X back, Y right)
    imu_address: int = 0x68        # AD0 pulled high: 0x69
    who_am_i: int = 0x68           # a clone chip: 0x98 or 0x70

    def names(self) -> list[str]:
        out = []
        if self.swap_encoder:
            out.append("encoder A/B swapped")
        if self.reverse_motor:
            out.append("motor leads reversed")
        if self.imu_yaw_deg % 360:
            out.append(f"IMU rotated {self.imu_yaw_deg:g} deg about Z")
        if self.imu_address != 0x68:
            out.append(f"IMU at address 0x{self.imu_address:02x}")
        if self.who_am_i != 0x68:
            out.append(f"IMU answers WHO_AM_I 0x{self.who_am_i:02x}")
        return out


def mounted(counts, yaw_deg: float):
    """The chip's counts of a board rotated by yaw_deg about its Z axis (up) from the bike's X forward / Y left:
    a vector (x, y) of the bike reads (x cos + y sin, -x sin + y cos) on the chip; Z and temperature stay."""
    if not yaw_deg % 360:
        return counts
    c, s = math.cos(yaw_deg * DEG), math.sin(yaw_deg * DEG)
    ax, ay, az, t, gx, gy, gz = counts

    def clip(v):
        return int(min(INT16_MAX, max(INT16_MIN, round(v))))
    return (clip(ax * c + ay * s), clip(-ax * s + ay * c), az, t, clip(gx * c + gy * s), clip(-gx * s + gy * c), gz)


class FirmwareWatch:
    """What the firmware says on its serial line, from the tapped traffic: whether it is armed (TELEMETRY's
    status, or the ACK of an ARM the client sent), its VERSION (loop rate) and the newest TELEMETRY."""

    def __init__(self):
        from bikectl.protocol import SCHEMA, FrameDecoder
        self.schema = SCHEMA
        self.out = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "from_fw"])
        self.inp = FrameDecoder(accept=[m.name for m in SCHEMA.messages if m.direction == "to_fw"])
        self.ARMED = SCHEMA.enums["status"]["ARMED"]
        self.ARM = SCHEMA.enums["command"]["ARM"]
        self.COMMAND_ID = SCHEMA.message("COMMAND").id
        self.armed = False
        self.arm_edges = 0              # disarmed -> armed transitions seen
        self.version = None
        self.telemetry = None
        self.resets = 0                 # VERSION with nonce 0: the firmware (re)started
        self._arm_seqs = set()          # seqs of ARM commands the client sent and the firmware has not answered

    def feed(self, from_fw: bytes, to_fw: bytes) -> None:
        if to_fw:
            for m in self.inp.feed(to_fw):
                if m.name == "COMMAND":
                    if m.command == self.ARM:
                        self._arm_seqs.add(m.seq)
                    else:
                        self._arm_seqs.discard(m.seq)
        if not from_fw:
            return
        for m in self.out.feed(from_fw):
            if m.name == "TELEMETRY":
                self.telemetry = m
                self._set(bool(m.status & self.ARMED))
            elif m.name in ("ACK", "ERROR") and m.request_id == self.COMMAND_ID and m.request_seq in self._arm_seqs:
                self._arm_seqs.discard(m.request_seq)
                if m.name == "ACK":
                    self._set(True)
            elif m.name == "VERSION":
                self.version = m
                if m.nonce == 0:
                    self.resets += 1
                    self._set(False)    # a reset disarms

    def _set(self, armed: bool) -> None:
        if armed and not self.armed:
            self.arm_edges += 1
        self.armed = armed


@dataclass
class Push:
    start_s: float                 # bike time (s since the vbike started)
    duration_s: float
    torque_Nm: float


@dataclass
class VbikeStats:
    steps: int = 0
    releases: int = 0
    falls: int = 0
    pick_ups: int = 0
    pushes: int = 0
    wall_s: float = 0.0
    cpu_s: float = 0.0
    tap_dropped: int = 0
    events: list = field(default_factory=list)


class VirtualBike:
    """One virtual bike: a VirtualUno process (lockstep, paced) and the physics around it."""

    def __init__(self, scenario: Scenario, firmware=None, *, bootloader: bool = False, pty=None,
                 flash_file=None, eeprom_file=None, speed_kmh: Optional[float] = None,
                 mistakes: Mistakes = Mistakes(), realtime: bool = True, on_event: Optional[Callable] = None,
                 csv=None, steer_stop_deg: float = STEER_STOP_DEG):
        """firmware: an ELF or HEX to program (default: the `uno` build, built on demand), unless flash_file
        exists and no firmware is given: then the flash image is what the bike runs (a vbike flashed
        through its bootloader keeps its new firmware). on_event(text) hears releases, falls, pushes...
        csv: a file for the bike's true state every CSV_EVERY steps (CSV_COLUMNS; the telemetry's roll is the
        firmware's estimate, this is the plant's)."""
        from .vuno import VirtualUno, VunoError
        bad = [f.kind for f in scenario.faults if f.kind in LINK_KINDS]
        if bad:
            raise VbikeError(f"{', '.join(bad)} act on HIL frames; the virtual bike has the bike build and its "
                             "real serial line (run them with `bikectl hil`)")
        speed = scenario.speed_kmh if speed_kmh is None else float(speed_kmh)
        _check_speed(speed)
        self.scenario = scenario
        self.mistakes = mistakes
        self.on_event = on_event
        self.bike = scale_mass(get_bike(scenario.bike), scenario.mass_scale)
        self.start_phi_rad = scenario.phi0_deg * DEG
        self.plant = Bicycle(self.bike, speed / 3.6, phi_rad=self.start_phi_rad)
        self.speed_kmh = speed
        self.imu = MPU6050Model(rng=np.random.default_rng(scenario.seed), noise_scale=scenario.sensor_noise_scale)
        self.encoder = QuadratureEncoder()
        self.motor = DCMotor()
        self.faults = FaultState(scenario.faults)
        self.watch = FirmwareWatch()
        self.stats = VbikeStats()
        self.state = HELD
        self.held_phi_rad = self.start_phi_rad
        self.held_rate = self.held_accel = 0.0    # rad/s, rad/s^2 of the held roll while a hand tilts it
        self.fallen_phi_rad = 0.0
        if not (math.isfinite(steer_stop_deg) and 5.0 <= steer_stop_deg <= 90.0):
            raise VbikeError(f"the steering stops must be 5 to 90 deg, got {steer_stop_deg!r}")
        self.steer_stop_rad = steer_stop_deg * DEG
        self.fork_free = False          # held: the hand holds the handlebars (False) or has let go (on a stand)
        self.motion = None              # a hand's motion: (what, t0, t1, from, to), bike time
        self.t = 0.0                    # bike time: simulated seconds since start
        self.release_t = None           # bike time of the last release
        self._speed_events = []         # the scenario's speed changes still to come in this ride
        self.pushes: list[Push] = []
        self.duty, self.direction = 0.0, 0      # the motor's input over the step being run
        self._mpu_fault = "none"
        self._arm_edges_seen = 0
        self._stop = False
        self._stderr_seen = 0
        self._csv = None
        if csv is not None:
            try:
                self._csv = open(csv, "x")
            except OSError as e:
                raise VbikeError(f"cannot create {csv}: {e.strerror} (an existing file is never overwritten)") from None
            self._csv.write(",".join(CSV_COLUMNS) + "\n")
        if firmware is None and not (flash_file and Path(flash_file).is_file() and Path(flash_file).stat().st_size):
            from .hil import HilError, firmware_elf
            try:
                firmware = firmware_elf("uno")
            except HilError as e:
                raise VbikeError(str(e)) from None
        import resource
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        self._children_cpu0 = kids.ru_utime + kids.ru_stime     # (the firmware build's compiler, if it ran)
        try:
            self.uno = VirtualUno(firmware, bootloader=bootloader, pty=pty, flash_file=flash_file,
                                  eeprom_file=eeprom_file, lockstep=True, realtime=realtime,
                                  who_am_i=mistakes.who_am_i, imu_address=mistakes.imu_address,
                                  swap_encoder=mistakes.swap_encoder)
            self.uno.uart_tap(True)
            self.uno.motor_mean(True)
        except VunoError as e:
            raise VbikeError(str(e)) from None
        self.port = self.uno.port                  # /dev/pts/N
        self.link = os.fspath(pty) if pty else None
        self._wall0, self._cpu0 = time.monotonic(), time.process_time()

    # -- lifecycle
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> int:
        self.stats.wall_s = time.monotonic() - self._wall0
        self.stats.cpu_s = time.process_time() - self._cpu0
        if self._csv is not None:
            self._csv.close()
        return self.uno.close()

    def stop(self) -> None:
        self._stop = True

    def _event(self, text: str) -> None:
        line = f"t {self.t:8.3f} s: {text}"
        self.stats.events.append(line)
        if self.on_event is not None:
            self.on_event(line)

    # -- what a person does to the bike (the control socket, the monitor's keys)
    def push(self, torque_Nm: float, duration_s: float = 0.2) -> str:
        """A lateral push (roll torque, positive to the right) from now on for duration_s."""
        if not (math.isfinite(torque_Nm) and math.isfinite(duration_s) and 0 < duration_s <= 5.0):
            raise VbikeError("a push needs a finite torque (N m) and a duration in (0, 5] s")
        if abs(torque_Nm) > 200.0:
            raise VbikeError(f"a {torque_Nm:g} N m push would throw the bike off its linear model: at most 200 N m")
        if self.state == HELD:
            raise VbikeError("the bike is held (released when the firmware arms): nothing to push")
        if self.state == FALLEN:
            raise VbikeError("the bike lies on the ground: pick it up first (--pick-up, key u)")
        self.pushes.append(Push(self.t, duration_s, torque_Nm))
        self.stats.pushes += 1
        self._event(f"push {torque_Nm:+g} N m for {duration_s:g} s")
        return f"push {torque_Nm:+g} N m for {duration_s:g} s at t {self.t:.3f} s"

    def pick_up(self) -> str:
        """Stand the bike up at its start roll, still, fork straight; held until the next ARM."""
        was = self.state
        self.plant.set_state(phi_rad=self.start_phi_rad, delta_rad=0.0, phi_dot_rad_s=0.0, delta_dot_rad_s=0.0)
        self.held_phi_rad = self.start_phi_rad
        self.state = HELD
        self.pushes.clear()
        self.fork_free, self.motion, self.held_rate, self.held_accel = False, None, 0.0, 0.0
        self._arm_edges_seen = self.watch.arm_edges   # only a new ARM releases it
        self.stats.pick_ups += 1
        self._event(f"picked up ({was}), held at {self.start_phi_rad / DEG:g} deg until the firmware arms")
        return f"picked up, held at {self.start_phi_rad / DEG:g} deg until the next ARM"

    def set_speed(self, speed_kmh: float) -> str:
        _check_speed(speed_kmh)
        self.speed_kmh = float(speed_kmh)
        self.plant.set_speed(self.speed_kmh / 3.6)
        self._event(f"speed {self.speed_kmh:g} km/h")
        return f"speed {self.speed_kmh:g} km/h"

    def _held(self, what: str) -> None:
        if self.state != HELD:
            raise VbikeError(f"a hand can {what} only a held bike (it is {self.state}: pick it up first)")

    def tilt(self, roll_deg: float, duration_s: float = 0.5) -> str:
        """A hand tilts the held bike to roll_deg (positive right) over duration_s, then holds it there."""
        self._held("tilt")
        if not (math.isfinite(roll_deg) and abs(roll_deg) <= 30.0 and 0.05 <= duration_s <= 10.0):
            raise VbikeError("tilt needs a roll of at most 30 deg either way and a duration of 0.05 to 10 s")
        self.motion = ("tilt", self.t, self.t + duration_s, self.held_phi_rad, roll_deg * DEG)
        self._event(f"a hand tilts the bike to {roll_deg:+g} deg")
        return f"tilting to {roll_deg:+g} deg in {duration_s:g} s"

    def turn_fork(self, steer_deg: float, duration_s: float = 0.5) -> str:
        """A hand turns the held bike's fork to steer_deg (positive right; stopped at the stops), then holds it."""
        self._held("turn the fork of")
        if not (math.isfinite(steer_deg) and 0.05 <= duration_s <= 10.0):
            raise VbikeError("turn-fork needs a finite angle (deg) and a duration of 0.05 to 10 s")
        to = max(-self.steer_stop_rad, min(self.steer_stop_rad, steer_deg * DEG))
        self.fork_free = False
        self.plant.set_state(delta_dot_rad_s=0.0)
        self.motion = ("steer", self.t, self.t + duration_s, self.plant.delta_rad, to)
        self._event(f"a hand turns the fork to {to / DEG:+g} deg")
        return f"turning the fork to {to / DEG:+g} deg in {duration_s:g} s"

    def free_fork(self) -> str:
        """The hand lets go of the handlebars (the bike on a stand, front wheel off the ground)."""
        self._held("let go of the fork of")
        self.fork_free, self.motion = True, None
        self._event("the fork is free (on a stand: only the motor turns it)")
        return "fork free"

    def hold_fork(self) -> str:
        self._held("hold the fork of")
        self.fork_free = False
        self.plant.set_state(delta_dot_rad_s=0.0)
        return f"fork held at {self.plant.delta_rad / DEG:+.2f} deg"

    def _move_hand(self) -> None:
        """The hand's motion one step on: a half-cosine from `from` to `to` (smooth: rate and acceleration
        zero at both ends)."""
        what, t0, t1, a, b = self.motion
        u = min(1.0, (self.t + STEP_S - t0) / (t1 - t0))
        x = a + (b - a) * (1.0 - math.cos(math.pi * u)) / 2.0
        rate = 0.0 if u >= 1.0 else (b - a) * math.pi / (2.0 * (t1 - t0)) * math.sin(math.pi * u)
        accel = 0.0 if u >= 1.0 else (b - a) * math.pi ** 2 / (2.0 * (t1 - t0) ** 2) * math.cos(math.pi * u)
        if what == "tilt":
            self.held_phi_rad, self.held_rate, self.held_accel = x, rate, accel
            self.plant.set_state(phi_rad=x)
        else:
            self.plant.set_state(delta_rad=x, delta_dot_rad_s=rate)
        if u >= 1.0:
            self.motion = None
            self.plant.set_state(delta_dot_rad_s=0.0)

    def status(self) -> dict:
        p = self.plant
        tel = self.watch.telemetry
        return {"state": self.state, "t_s": round(self.t, 4), "roll_deg": round(p.phi_rad / DEG, 3),
                "steer_deg": round(p.delta_rad / DEG, 3), "speed_kmh": self.speed_kmh,
                "firmware_armed": self.watch.armed,
                "ride_s": None if self.release_t is None or self.state != RIDING else round(self.t - self.release_t, 3),
                "releases": self.stats.releases, "falls": self.stats.falls, "pushes": self.stats.pushes,
                "loop_rate_hz": None if self.watch.version is None else self.watch.version.loop_rate_hz,
                "firmware_faults": None if tel is None else self.watch.schema.bit_names("fault", tel.faults),
                "port": self.link or self.port, "mistakes": self.mistakes.names(),
                "hand": "moving" if self.motion else "still", "fork": "free" if self.fork_free else "held"}

    # -- one physics step
    def _sample(self):
        p, dt = self.plant, STEP_S
        if self.state == RIDING:
            counts = self.imu.sample_bicycle(p, dt)
        elif self.state == HELD:   # still at its attitude, as hil.run_hil's hold (or tilted by a hand)
            counts = self.imu.sample(self.held_phi_rad, self.held_rate, 0.0, self.bike.imu_height_m * self.held_accel,
                                     dt_s=dt)
        else:                      # lying still
            counts = self.imu.sample(self.fallen_phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
        return mounted(counts, self.mistakes.imu_yaw_deg)

    def _ride_t(self) -> Optional[float]:
        return None if self.state != RIDING else self.t - self.release_t

    def step(self) -> None:
        ride_t = self._ride_t()
        active = self.faults.active(ride_t) if ride_t is not None else set()
        want = "absent" if "i2c_failure" in active else "frozen" if "imu_frozen" in active else "none"
        if want != self._mpu_fault:
            self.uno.mpu_fault(want)
            self._mpu_fault = want
        counts = self._sample()
        if "imu_dropout" in active:
            counts = (0, 0, 0, 0, 0, 0, 0)
        # where the fork will be at the step's end: its edges are spread over the step from where it is now
        ahead = self.plant.delta_rad + self.plant.delta_dot_rad_s * STEP_S
        enc = self.encoder.count(ahead) + (self.faults.encoder_offset(ride_t) if ride_t is not None else 0)
        st, (from_fw, to_fw, dropped) = self.uno.step_tapped(STEP_CYCLES, counts, enc)
        if st.exit_code is not None:
            err = VbikeStopped if st.exit_code == 0 else VbikeError
            raise err(f"the virtual UNO stopped (exit {st.exit_code}): {self.uno.stderr.strip()[-300:]}")
        self.stats.tap_dropped = dropped
        self.watch.feed(from_fw, to_fw)
        # what the pins held during this step drives the motor over it
        self.duty, self.direction = abs(st.mean_duty), 1 if st.mean_duty >= 0 else 0
        tau = self._advance(active)
        if self._csv is not None and self.stats.steps % CSV_EVERY == 0:
            p, d = self.plant, self.duty if self.direction else -self.duty
            ride = "" if self.state != RIDING else f"{self.t - self.release_t:.3f}"
            self._csv.write(f"{self.t:.3f},{self.state},{ride},{p.phi_rad / DEG:.4f},{p.delta_rad / DEG:.4f},"
                            f"{p.phi_dot_rad_s / DEG:.3f},{self.speed_kmh:g},{tau:g},{d:.4f},{int(self.watch.armed)}\n")
        self.t += STEP_S
        self.stats.steps += 1

    def _volts(self, active) -> float:
        if "motor_stall" in active:
            return 0.0
        v = self.motor.voltage(self.duty, self.direction)
        return -v if self.mistakes.reverse_motor else v

    def _advance(self, active) -> float:
        """One step of the physics in the current state; returns the roll torque applied (N m)."""
        if self.state == HELD and self.watch.arm_edges > self._arm_edges_seen:
            self._release()
        self._arm_edges_seen = self.watch.arm_edges
        if self.state == HELD:
            # held still, the handlebars too (hil_sim.hil's held start): only a hand moves it, or the motor
            # the fork once the hand has let go of it
            if self.motion is not None:
                self._move_hand()
            elif self.fork_free:
                self._turn_fork(self._volts(active))
            return 0.0
        if self.state == FALLEN:
            return 0.0
        t = self.t - self.release_t
        while self._speed_events and self._speed_events[0][0] <= t:
            self.set_speed(self._speed_events.pop(0)[1])
        tau = self.scenario.roll_torque_at(t) + sum(
            p.torque_Nm for p in self.pushes if p.start_s <= self.t < p.start_s + p.duration_s)
        self.pushes = [p for p in self.pushes if self.t < p.start_s + p.duration_s]
        if "motor_stall" in active:
            self.plant.step(STEP_S, 0.0, roll_torque_Nm=tau, extra_steer_inertia_kgm2=self.motor.reflected_inertia_kgm2)
        else:
            self.plant.step_motor(STEP_S, self._volts(active), self.motor, roll_torque_Nm=tau)
        if abs(self.plant.phi_rad) > FALL_LIMIT_DEG * DEG:
            self.fallen_phi_rad = math.copysign(FALL_LIMIT_DEG * DEG, self.plant.phi_rad)
            self.plant.set_state(phi_rad=self.fallen_phi_rad, phi_dot_rad_s=0.0, delta_dot_rad_s=0.0)
            self.state = FALLEN
            self.stats.falls += 1
            self._event(f"fell to {self.fallen_phi_rad / DEG:+g} deg after {t:.2f} s: lies there until picked up")
        return tau

    def _release(self) -> None:
        self.state = RIDING
        self.release_t = self.t
        self.stats.releases += 1
        self._speed_events = sorted((c.at_s, c.speed_kmh) for c in self.scenario.speed_change)
        self._event(f"the firmware armed: released at {self.plant.phi_rad / DEG:g} deg, {self.speed_kmh:g} km/h")

    def _turn_fork(self, volts: float) -> None:
        """Held (or on a stand): the frame still, the fork turned only by the motor against its own inertia and
        the motor's damping (exact over the step for a constant voltage: the fork off the ground)."""
        j = self.bike.M[1, 1] + self.motor.reflected_inertia_kgm2
        b, kv = self.motor.damping_Nms, self.motor.torque_per_volt_NmV
        w0, w_inf, tau = self.plant.delta_dot_rad_s, kv * volts / b, j / b
        e = math.exp(-STEP_S / tau)
        delta = self.plant.delta_rad + w_inf * STEP_S + (w0 - w_inf) * tau * (1.0 - e)
        rate = w_inf + (w0 - w_inf) * e
        if abs(delta) >= self.steer_stop_rad:       # at a stop: it holds the fork there
            delta, rate = math.copysign(self.steer_stop_rad, delta), 0.0
        self.plant.set_state(delta_rad=delta, delta_dot_rad_s=rate)

    # -- the loop
    def serve(self, duration_s: Optional[float] = None, server: Optional["ControlServer"] = None) -> None:
        """Step until stop(), `duration_s` of bike time, or an exception (KeyboardInterrupt from a signal)."""
        end = None if duration_s is None else self.t + duration_s
        while not self._stop and (end is None or self.t < end - STEP_S / 2):
            self.step()
            if server is not None and self.stats.steps % POLL_EVERY == 0:
                server.poll()
            if self.stats.steps % STDERR_EVERY == 0:
                self.pass_on_uno_messages()

    def pass_on_uno_messages(self) -> None:
        """What the virtual UNO said since the last look (a client at the wrong baud rate ...) to on_event."""
        text = self.uno.stderr
        new, self._stderr_seen = text[self._stderr_seen:], len(text)
        for line in new.splitlines():
            if line.strip():
                self._event(line.strip().removeprefix("vuno: "))

    def summary(self) -> str:
        """Bike time against wall time and the CPU both processes took (after close(): the virtual UNO's CPU
        is known once it has ended)."""
        import resource
        s = self.stats
        wall = time.monotonic() - self._wall0
        cpu = time.process_time() - self._cpu0
        kids = resource.getrusage(resource.RUSAGE_CHILDREN)
        uno = kids.ru_utime + kids.ru_stime - self._children_cpu0
        return (f"{self.t:.2f} s of bike time in {wall:.2f} s wall ({self.t / wall if wall else 0:.2f}x real time; "
                f"CPU: this process {cpu:.2f} s, the virtual UNO {uno:.2f} s); {s.releases} releases, {s.falls} falls, "
                f"{s.pushes} pushes, {s.pick_ups} pick-ups")


def _check_speed(v) -> None:
    if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= MAX_SPEED_KMH):
        raise VbikeError(f"speed must be 0 to {MAX_SPEED_KMH:g} km/h, got {v!r}")


# ---------------------------------------------------------------------------------------- control socket
class ControlServer:
    """The side channel (bikectl.vbike_control): Unix sockets beside the port and in the per-user run
    directory, one request line per connection, answered between physics steps."""

    def __init__(self, bike: VirtualBike):
        from bikectl.vbike_control import beside_path, registry_path
        self.bike = bike
        self.paths = [registry_path(bike.port)]
        if bike.link:
            self.paths.insert(0, beside_path(bike.link))
        self.sel = selectors.DefaultSelector()
        self.listeners = []
        self.pending = {}        # connection -> (bytes so far, opened at)
        try:
            for p in self.paths:
                self.listeners.append(self._listen(p))
        except BaseException:
            self.close()
            raise

    def _listen(self, path: Path) -> socket.socket:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        if path.is_symlink() or (path.exists() and not path.is_socket()):
            raise VbikeError(f"{path} exists and is not a control socket: remove it or give another --pty")
        if path.exists():
            from bikectl.vbike_control import VbikeClient, VbikeError as ClientError
            try:
                VbikeClient(path, timeout=0.5).request("ping")
            except ClientError:
                path.unlink()        # left by a vbike that died
            else:
                raise VbikeError(f"another virtual bike serves {path}: stop it first, or give another --pty")
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.bind(os.fspath(path))
        s.listen(8)
        s.setblocking(False)
        self.sel.register(s, selectors.EVENT_READ, "listen")
        return s

    def poll(self) -> None:
        for key, _ in self.sel.select(0):
            sock = key.fileobj
            if key.data == "listen":
                try:
                    conn, _ = sock.accept()
                except OSError:
                    continue
                conn.setblocking(False)
                self.pending[conn] = (b"", time.monotonic())
                self.sel.register(conn, selectors.EVENT_READ, "client")
                continue
            buf, t0 = self.pending.get(sock, (b"", time.monotonic()))
            try:
                chunk = sock.recv(4096)
            except OSError:
                chunk = b""
            if not chunk:
                self._drop(sock)
                continue
            buf += chunk
            if b"\n" in buf or len(buf) > 4096:
                line = buf.split(b"\n", 1)[0].decode(errors="replace")
                try:
                    sock.sendall((self.answer(line) + "\n").encode())
                except OSError:
                    pass
                self._drop(sock)
            else:
                self.pending[sock] = (buf, t0)
        now = time.monotonic()
        for conn, (_, t0) in list(self.pending.items()):
            if now - t0 > 2.0:       # a client that never finishes its line
                self._drop(conn)

    def _drop(self, conn) -> None:
        self.pending.pop(conn, None)
        try:
            self.sel.unregister(conn)
        except (KeyError, ValueError):
            pass
        conn.close()

    def answer(self, line: str) -> str:
        """One request line -> one reply line (docs/vbike.md, "Control socket")."""
        words = line.split()
        if not words:
            return "err empty request"
        cmd, args = words[0], words[1:]
        bike = self.bike
        try:
            nums = [float(a) for a in args]
        except ValueError:
            return f"err {cmd}: numbers expected, got {' '.join(args)!r}"
        try:
            if cmd == "ping" and not args:
                return "ok vbike"
            if cmd == "status" and not args:
                return "ok " + json.dumps(bike.status())
            if cmd == "push" and len(nums) in (1, 2):
                return "ok " + bike.push(nums[0], nums[1] if len(nums) == 2 else 0.2)
            if cmd == "pick-up" and not args:
                return "ok " + bike.pick_up()
            if cmd == "speed" and len(nums) == 1:
                return "ok " + bike.set_speed(nums[0])
            if cmd == "speed-by" and len(nums) == 1:
                return "ok " + bike.set_speed(min(MAX_SPEED_KMH, max(0.0, bike.speed_kmh + nums[0])))
            if cmd == "tilt" and len(nums) in (1, 2):
                return "ok " + bike.tilt(*nums)
            if cmd == "turn-fork" and len(nums) in (1, 2):
                return "ok " + bike.turn_fork(*nums)
            if cmd == "free-fork" and not args:
                return "ok " + bike.free_fork()
            if cmd == "hold-fork" and not args:
                return "ok " + bike.hold_fork()
        except VbikeError as e:
            return f"err {e}"
        return (f"err unknown request {line.strip()!r}: ping | status | push NM [S] | pick-up | speed KMH | "
                "speed-by DKMH | tilt DEG [S] | turn-fork DEG [S] | free-fork | hold-fork")

    def close(self) -> None:
        for conn in list(self.pending):
            self._drop(conn)
        for s in self.listeners:
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()
        self.listeners = []
        for p in self.paths:
            try:
                if p.is_socket():
                    p.unlink()
            except OSError:
                pass
