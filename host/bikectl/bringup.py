"""Bring-up: the first hour with a real bike on a stand (docs/bringup.md). Each step a pass/fail with what to
change (a parameter, or which wire); the parameters found are set as it goes (the later steps need them)
and saved with save=True.

    from bikectl.bringup import Bringup, PersonHands
    with connect(port) as link:
        report = Bringup(link, PersonHands()).run(save=True)     # report.steps, report.params, report.ok

Steps: the firmware (bike build), the IMU answers (WHO_AM_I, address), its axes (gravity on Z, roll sign from a
tilt left and right, the gyro agreeing), gyro noise and bias, the steering encoder (direction and counts per
revolution from a turn of the fork by hand), the steer limit (the fork's stops against delta_max), the motor
(MOTOR_TEST: the PID in MANUAL, disarmed, asked for 3 deg each way, bounded in duty, time and travel), the
loop's load. What a person does (hold still, tilt, turn the fork, let go) is a Hands: PersonHands asks and
waits for Enter; on a virtual bike VbikeHands does it through the vbike's control socket.
"""
from __future__ import annotations

import datetime
import json
import math
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from typing import Callable, Dict, List, Optional

from . import params as params_lib
from .errors import BikectlError
from .protocol import SCHEMA
from .protocol.codec import ProtocolError

G_LSB = 16384.0                 # accelerometer counts per g (+-2 g)
DPS_LSB = 131.0                 # gyro counts per deg/s (+-250 deg/s)
ADDRESSES = (0x68, 0x69)        # AD0 low / high
WHO = {0x68: "MPU6050", 0x98: "a clone (MPU6050-compatible, WHO_AM_I 0x98)", 0x70: "a clone (WHO_AM_I 0x70)"}
OTHER_CHIPS = {0x71: "an MPU-9250", 0x73: "an MPU-9255", 0x12: "an ICM-20602", 0x19: "an MPU-6886",
               0x47: "an ICM-42688"}
TILT_DEG = 10.0                 # what the person is asked to tilt each way
TILT_MIN_G = 0.10               # less than this change of the lateral axis between the tilts: not tilted
GYRO_NOISE_MAX_DPS = 0.3        # datasheet 0.005 deg/s/rtHz at the 256 Hz DLPF: 0.1 rms; 3x for a real bench
GYRO_BIAS_MAX_DPS = 20.0        # the datasheet's zero-rate output tolerance
CAL_SPREAD_DPS = 2.0            # the firmware's calibration restarts when gyro X spreads more (262 LSB)
CPR_TOLERANCE = 0.10            # a fork turned by hand to a mark: +-10 % on counts per revolution
STOP_MARGIN_DEG = 5.0           # delta_max at least this far inside the fork's stops
MOTOR_TEST_MS = 600              # the PID gets the fork there well within it (0.1-0.2 s at a 15 % cap)
MOTOR_STEP_DEG = 3.0             # "a few degrees each way"
MOTOR_TEST_MAX_DEG = 8.0         # further than this from the start: the firmware stops the test (runaway)
LOAD_MAX_PCT = 80.0             # the loop's longest tick against its period


class BringupError(BikectlError):
    """The bring-up cannot go on (no firmware, a refused request, no person at the bike)."""


@dataclass
class Step:
    name: str
    result: str = "pass"             # pass | fixed (a parameter set) | fail (change something) | skipped
    text: str = ""                   # what was found, and what to do
    measured: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)   # parameters this step set


@dataclass
class Report:
    port: str
    started_utc: str
    firmware: dict = field(default_factory=dict)
    steps: List[Step] = field(default_factory=list)
    params: Dict[str, float] = field(default_factory=dict)    # everything set, in order
    saved: bool = False
    virtual_bike: bool = False

    @property
    def ok(self) -> bool:
        return all(s.result in ("pass", "fixed") for s in self.steps)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        return d


# ---------------------------------------------------------------------------------------- hands
class Hands:
    """What a person does to the bike on its stand."""
    virtual = False

    def on_stand(self) -> None: ...
    def tilt(self, roll_deg: float) -> None: ...
    def turn_fork(self, steer_deg: float) -> None: ...
    def fork_to_stop(self, side: str) -> None: ...
    def free_fork(self) -> None: ...
    def straighten_fork(self) -> None: ...


class PersonHands(Hands):
    """Asks the person at the bike and waits for Enter (`ask` is input() by default)."""

    def __init__(self, say: Callable[[str], None] = print, ask: Callable[[str], str] = input):
        self.say, self.ask = say, ask

    def _do(self, what: str) -> None:
        try:
            self.ask(f"  -> {what}, then press Enter ")
        except EOFError:
            raise BringupError("bring-up needs a person at the bike (stdin closed): run it in a terminal") from None

    def on_stand(self):
        self._do("put the bike on its stand, front wheel off the ground, upright (0 deg), still; hold the "
                 "handlebars straight")

    def tilt(self, roll_deg):
        side = "upright" if roll_deg == 0 else f"about {abs(roll_deg):g} deg to the {'right' if roll_deg > 0 else 'left'}"
        self._do(f"tilt the bike {side} and hold it still")

    def turn_fork(self, steer_deg):
        if steer_deg == 0:
            self._do("turn the handlebars straight and hold them")
        else:
            self._do(f"turn the handlebars {abs(steer_deg):g} deg to the {'right' if steer_deg > 0 else 'left'} "
                     "(a protractor, or a mark on the stand) and hold them")

    def fork_to_stop(self, side):
        self._do(f"turn the handlebars to the {side} stop and hold them there")

    def free_fork(self):
        self._do("let go of the handlebars (the motor will turn them a few degrees each way); keep clear")

    def straighten_fork(self):
        self._do("turn the handlebars straight and hold them")


class VbikeHands(Hands):
    """The virtual bike's hand (bikectl vbike's control socket): the same actions, done and waited for."""
    virtual = True

    def __init__(self, client, say: Callable[[str], None] = print, duration_s: float = 0.3):
        self.client, self.say, self.duration_s = client, say, duration_s

    def _wait(self):
        deadline = time.monotonic() + 30.0
        while self.client.status()["hand"] != "still":
            if time.monotonic() > deadline:
                raise BringupError("the virtual bike's hand did not finish its motion within 30 s")
            time.sleep(0.02)

    def _do(self, line: str, text: str):
        self.say(f"  -> (the virtual bike) {text}")
        self.client.request(line)
        self._wait()

    def on_stand(self):
        st = self.client.status()
        if st["state"] != "held":
            self.client.pick_up()
        self._do("turn-fork 0 0.05", "on its stand, upright, handlebars straight")
        self._do(f"tilt 0 {self.duration_s}", "upright, still")

    def tilt(self, roll_deg):
        self._do(f"tilt {roll_deg!r} {self.duration_s}", f"tilted to {roll_deg:+g} deg")

    def turn_fork(self, steer_deg):
        self._do(f"turn-fork {steer_deg!r} {self.duration_s}", f"handlebars turned to {steer_deg:+g} deg")

    def fork_to_stop(self, side):
        self._do(f"turn-fork {(-1 if side == 'left' else 1) * 999} {self.duration_s}", f"handlebars at the {side} stop")

    def free_fork(self):
        self._do("free-fork", "handlebars let go")

    def straighten_fork(self):
        self._do(f"turn-fork 0 {self.duration_s}", "handlebars straight")


# ---------------------------------------------------------------------------------------- the procedure
def _imu_name(who: int) -> str:
    return WHO.get(who) or OTHER_CHIPS.get(who) or f"an unknown chip"


class Bringup:
    def __init__(self, link, hands: Hands, say: Callable[[str], None] = print, turn_deg: float = 45.0,
                 port_name: str = ""):
        if not 10.0 <= turn_deg <= 360.0:
            raise BringupError(f"--turn-deg must be 10 to 360 deg, got {turn_deg:g}")
        self.link, self.hands, self.say, self.turn_deg = link, hands, say, turn_deg
        self.report = Report(port=port_name, started_utc=datetime.datetime.now(datetime.timezone.utc)
                             .strftime("%Y-%m-%d %H:%M:%S UTC"), virtual_bike=hands.virtual)
        self.max_load = 0.0
        self.overruns = None
        self.tel = None
        self.values: Dict[str, float] = {}

    # -- link
    def _drain(self) -> None:
        """Take the TELEMETRY the queue holds (the loop's load); the other messages stay queued, in order."""
        kept = []
        while True:
            m = self.link.recv(0)
            if m is None:
                break
            if m.name == "TELEMETRY":
                self.tel = m
                self.max_load = max(self.max_load, m.loop_load_pct)
                self.overruns = m.overruns
            elif m.name not in ("SENSOR_RAW", "ACK", "PARAM_VALUE"):   # late replies of ours: dropped
                kept.append(m)
        self.link.unread(kept)

    def request(self, name: str, reply: str, timeout: float = 1.0, **fields):
        try:
            m = self.link.request(name, reply, timeout=timeout, **fields)
        except ProtocolError as e:
            raise BringupError(f"{e}") from None
        self._drain()
        return m

    def set(self, name: str, value: float, step: Step) -> None:
        try:
            params_lib.set_param(self.link, name, value)
        except BikectlError as e:
            raise BringupError(f"setting {name} = {value:g}: {e}") from None
        self.values[name] = value
        step.params[name] = value
        self.report.params[name] = value

    def get(self, name: str) -> float:
        if name not in self.values:
            self.values[name] = params_lib.get(self.link, name)
        return self.values[name]

    def raw(self):
        return self.request("SENSOR_GET", "SENSOR_RAW")

    def samples(self, seconds: float, min_n: int = 20) -> list:
        """Distinct SENSOR_RAW samples for `seconds` (at least min_n): the chip never repeats a burst."""
        out, last = [], None
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline or len(out) < min_n:
            m = self.raw()
            key = (tuple(m.accel), m.temp, tuple(m.gyro))
            if key != last:
                out.append(m)
                last = key
            if time.monotonic() > deadline + 10.0:
                break
        return out

    def command(self, command: str, **fields):
        return self.request("COMMAND", "ACK", command=command, **fields)

    def step(self, name: str) -> Step:
        s = Step(name)
        self.report.steps.append(s)
        return s

    def show(self, s: Step) -> None:
        mark = {"pass": "PASS ", "fixed": "FIXED", "fail": "FAIL ", "skipped": "SKIP "}[s.result]
        self.say(f"[{mark}] {s.name}: {s.text}")

    # -- the run
    def run(self, save: bool = False) -> Report:
        self._firmware()
        if self.report.steps[-1].result == "fail":
            return self.report
        self.hands.on_stand()
        self.command("DISARM")
        self.command("SET_MODE", mode="BALANCE")
        imu = self._imu()
        if imu:
            self._axes_noise()
        else:
            for n in ("IMU axes", "gyro noise and bias"):
                s = self.step(n)
                s.result, s.text = "skipped", "no IMU"
                self.show(s)
        self._encoder()
        self._steer_limit()
        self._motor()
        self._load()
        if save:
            self._save()
        return self.report

    def _firmware(self) -> None:
        s = self.step("firmware")
        v = self.link.version
        self.report.firmware = {"version": f"{v.fw_major}.{v.fw_minor}.{v.fw_patch}",
                                "variant": SCHEMA.enum_name("variant", v.variant), "loop_rate_hz": v.loop_rate_hz,
                                "param_source": SCHEMA.enum_name("param_source", v.param_source)}
        if v.variant != SCHEMA.enums["variant"]["BIKE"]:
            s.result = "fail"
            s.text = "the board runs the HIL build (uno_hil): flash the bike build (`bikectl flash --env uno`)"
        else:
            s.text = (f"bike build {self.report.firmware['version']}, {v.loop_rate_hz} Hz loop, parameters from "
                      f"{self.report.firmware['param_source']}")
        self.show(s)

    def _imu(self) -> bool:
        s = self.step("IMU answers")
        m = self.raw()
        here = m.imu_address
        if m.imu_state == SCHEMA.enums["imu_state"]["NO_ANSWER"]:
            other = ADDRESSES[1] if here == ADDRESSES[0] else ADDRESSES[0]
            self.set("imu_address", other, s)
            m = self._wait_probe()
            if m.imu_state == SCHEMA.enums["imu_state"]["NO_ANSWER"]:
                self.set("imu_address", here, s)
                s.params.clear()
                self.report.params.pop("imu_address", None)
                s.result = "fail"
                s.text = (f"nothing answers at 0x{here:02x} or 0x{other:02x}: check the MPU6050's wiring: SDA to A4, "
                          "SCL to A5, VCC (the GY-521 takes 3.3-5 V) and GND")
                s.measured = {"addresses_tried": [here, other]}
                self.show(s)
                return False
            s.result = "fixed"
            s.text = (f"no answer at 0x{here:02x}, {_imu_name(m.who_am_i)} answers at 0x{other:02x}: its AD0 pin is "
                      f"{'high' if other == 0x69 else 'low'}. Set imu_address = {other} (done), or wire AD0 to "
                      f"{'GND' if other == 0x69 else 'VCC'}")
            self.command("CLEAR_FAULTS")
        who, state = m.who_am_i, SCHEMA.enum_name("imu_state", m.imu_state)
        s.measured.update({"address": m.imu_address, "who_am_i": who, "state": state})
        if state == "UNKNOWN_CHIP":
            s.result = "fail"
            s.text = (f"a chip answers at 0x{m.imu_address:02x} with WHO_AM_I 0x{who:02x} ({_imu_name(who)}): not an "
                      "MPU6050 or a known clone; the firmware does not drive it (fit an MPU6050 / GY-521)")
        elif state == "NOT_CONFIGURED":
            s.result = "fail"
            s.text = (f"the MPU6050 at 0x{m.imu_address:02x} did not take its configuration (a register did not read "
                      "back): check its supply and the I2C pull-ups")
        elif s.result == "pass":
            s.text = f"{_imu_name(who)} at 0x{m.imu_address:02x}"
            if who != 0x68:
                s.text += ": accepted by the firmware; clones differ in noise and offsets, see below"
        else:
            if who != 0x68:
                s.text += f" ({_imu_name(who)}: accepted)"
        self.show(s)
        return s.result in ("pass", "fixed")

    def _wait_probe(self):
        """The firmware re-probes an absent chip every 250 ticks (and at once after imu_address)."""
        deadline = time.monotonic() + 3.0
        while True:
            time.sleep(0.05)
            m = self.raw()
            if m.imu_state != SCHEMA.enums["imu_state"]["NO_ANSWER"] or time.monotonic() > deadline:
                return m

    @staticmethod
    def _mean(samples, what, i):
        return sum(getattr(m, what)[i] for m in samples) / len(samples)

    def _axes_noise(self) -> None:
        # upright and still: gravity, the gyro's noise and bias
        s = self.step("IMU axes")
        still = self.samples(1.0, min_n=100)
        g = [self._mean(still, "accel", i) / G_LSB for i in range(3)]
        norm = math.sqrt(sum(x * x for x in g))
        s.measured["gravity_g"] = [round(x, 3) for x in g]
        big = max(range(3), key=lambda i: abs(g[i]))
        flip = 0
        if not 0.85 <= norm <= 1.15:
            s.result, s.text = "fail", (f"the accelerometer reads {norm:.2f} g at rest (1 g expected): a broken chip, "
                                        "or not the +-2 g range")
            self.show(s)
            self._noise(still)
            return
        if big != 2:
            s.result = "fail"
            s.text = (f"gravity is on the chip's {'XYZ'[big]} axis ({g[big]:+.2f} g): the board is mounted on its side; "
                      "mount it flat (Z up, or Z down with imu_upside_down = 1)")
            self.show(s)
            self._noise(still)
            return
        if g[2] < 0:
            flip = 1
        # tilt left, then right: the lateral axis and its sign; the gyro during the move must agree
        self.hands.tilt(-TILT_DEG)
        left = self.samples(0.3, min_n=30)
        moving = []
        t0 = time.monotonic()
        done = threading.Event()

        def tilt_right():
            self.hands.tilt(TILT_DEG)
            done.set()
        th = threading.Thread(target=tilt_right, daemon=True)
        th.start()
        last_t = time.monotonic()
        while not done.is_set():
            m = self.raw()
            now = time.monotonic()
            moving.append((now - last_t, m))
            last_t = now
            if now - t0 > 60:
                break
        th.join(5)
        right = self.samples(0.3, min_n=30)
        self.hands.tilt(0.0)
        sign_y = -1.0 if flip else 1.0      # turned over: the chip's Y and Z negated first (as the firmware)
        dx = (self._mean(right, "accel", 0) - self._mean(left, "accel", 0)) / G_LSB
        dy = sign_y * (self._mean(right, "accel", 1) - self._mean(left, "accel", 1)) / G_LSB
        size = math.hypot(dx, dy)
        s.measured.update({"tilt_change_g": [round(dx, 3), round(dy, 3)], "upside_down": bool(flip)})
        if size < TILT_MIN_G:
            s.result = "fail"
            s.text = (f"tilting {TILT_DEG:g} deg left then right changed the lateral acceleration by only {size:.2f} g "
                      f"({2 * math.sin(TILT_DEG * math.pi / 180):.2f} expected): tilt it further, or the IMU is loose")
            self.show(s)
            self._noise(still)
            return
        # bike = R(yaw) chip: the bike's +Y (a lean right) reads (sin yaw, cos yaw) on the chip's X, Y
        yaw = math.degrees(math.atan2(dx, dy)) % 360.0
        quarter = int(round(yaw / 90.0)) % 4
        off = abs(((yaw - 90 * quarter) + 180) % 360 - 180)
        s.measured["yaw_deg"] = round(yaw, 1)
        # the gyro's roll axis under the same mounting, integrated over the move (right is positive): its sign
        # (the host's clock integrates: its size is only as good as the host's time against the bike's)
        gx_sel = {0: (0, 1), 1: (1, -1), 2: (0, -1), 3: (1, 1)}[quarter]
        gsign = gx_sel[1] * (sign_y if gx_sel[0] == 1 else 1.0)
        rolled = sum(dt * gsign * (m.gyro[gx_sel[0]] / DPS_LSB) for dt, m in moving[1:])
        s.measured["gyro_roll_during_tilt_deg"] = round(rolled, 1)
        if off > 20.0:
            s.result = "fail"
            s.text = (f"the tilt moved the chip's lateral axis at {yaw:.0f} deg, not a quarter turn: mount the board "
                      "square to the frame (its X along the bike, or across)")
        elif rolled < 0:
            s.result = "fail"
            s.text = ("the gyro turned the other way than the accelerometer during the tilt: the chip's axes are not "
                      "a rotation of the bike's (a mirrored mounting): not a parameter: remount the board")
        else:
            turns = 90 * quarter
            if turns != int(self.get("imu_yaw_deg")):
                self.set("imu_yaw_deg", turns, s)
            if flip != int(self.get("imu_upside_down")):
                self.set("imu_upside_down", flip, s)
            if s.params:
                s.result = "fixed"
                what = []
                if "imu_upside_down" in s.params:
                    what.append("upside down (gravity on -Z)" if flip else "Z up")
                if "imu_yaw_deg" in s.params:
                    what.append(f"rotated {turns} deg about Z: a lean right reads on the chip's "
                                f"{['+Y', '+X', '-Y', '-X'][quarter]}")
                s.text = ("the IMU is mounted " + ", ".join(what) + ": set " +
                          ", ".join(f"{k} = {v:g}" for k, v in s.params.items()) +
                          " (done), or turn the board so that X points forward, Y left, Z up")
            else:
                s.text = (f"gravity on +Z ({g[2]:+.2f} g); leaning right reads on the bike's +Y; the gyro's roll "
                          "axis turned the same way during the tilt")
        self.show(s)
        self._noise(still)

    def _noise(self, still) -> None:
        s = self.step("gyro noise and bias")
        n = len(still)
        st = {}
        for i, axis in enumerate("xyz"):
            vals = [m.gyro[i] / DPS_LSB for m in still]
            mean = sum(vals) / n
            sd = math.sqrt(sum((x - mean) ** 2 for x in vals) / max(1, n - 1))
            st[axis] = (mean, sd, max(vals) - min(vals))
        s.measured = {f"{a}_bias_dps": round(v[0], 3) for a, v in st.items()}
        s.measured.update({f"{a}_noise_dps": round(v[1], 3) for a, v in st.items()})
        s.measured["x_spread_dps"] = round(st["x"][2], 3)
        s.measured["samples"] = n
        worst_bias = max(abs(v[0]) for v in st.values())
        worst_noise = max(v[1] for v in st.values())
        if worst_bias > GYRO_BIAS_MAX_DPS:
            s.result, s.text = "fail", (f"gyro bias {worst_bias:.1f} deg/s beyond the datasheet's +-{GYRO_BIAS_MAX_DPS:g}: "
                                        "a damaged chip")
        elif worst_noise > GYRO_NOISE_MAX_DPS or st["x"][2] > CAL_SPREAD_DPS:
            s.result = "fail"
            s.text = (f"gyro noise {worst_noise:.2f} deg/s rms, X spread {st['x'][2]:.2f} deg/s over {n} samples "
                      f"(at most {GYRO_NOISE_MAX_DPS:g} rms and {CAL_SPREAD_DPS:g} spread, or the firmware's start-up "
                      "calibration keeps restarting): hold the bike still, damp the vibration (motor, stand), "
                      "or raise imu_dlpf")
        else:
            s.text = (f"bias {', '.join(f'{a} {v[0]:+.2f}' for a, v in st.items())} deg/s (removed by the start-up "
                      f"calibration), noise {worst_noise:.3f} deg/s rms, over {n} still samples")
        tel = self.tel
        if tel is not None and not tel.status & SCHEMA.enums["status"]["CALIBRATED"]:
            s.text += "; the firmware's gyro calibration has not finished (it needs 256 still samples)"
        self.show(s)

    def _encoder(self) -> None:
        s = self.step("steering encoder")
        self.hands.straighten_fork()
        a = self.raw().encoder
        self.hands.turn_fork(self.turn_deg)
        b = self.raw().encoder
        self.hands.straighten_fork()
        c = self.raw().encoder
        d = b - a
        s.measured = {"counts_straight": a, "counts_turned": b, "counts_back": c, "turn_deg": self.turn_deg}
        if abs(d) < 2:
            s.result = "fail"
            s.text = (f"the encoder did not count when the fork turned {self.turn_deg:g} deg ({d} counts): check A on "
                      "D2, B on D3, its supply and GND (an open-collector encoder needs pull-ups: ENC_PULLUPS)")
            self.show(s)
            return
        cpr = abs(d) * 360.0 / self.turn_deg
        want = self.get("steer_counts_per_rev")
        s.measured["counts_per_rev"] = round(cpr, 1)
        parts = []
        if d < 0:
            reverse = 0 if int(self.get("encoder_reverse")) else 1
            self.set("encoder_reverse", reverse, s)
            parts.append(f"it counts backwards ({d} counts for {self.turn_deg:g} deg right): swap its A and B wires "
                         f"(D2 and D3), or set encoder_reverse = {reverse} (done)")
        if abs(cpr - want) > CPR_TOLERANCE * want:
            new = int(round(cpr / 4.0)) * 4
            self.set("steer_counts_per_rev", new, s)
            parts.append(f"{cpr:.0f} counts per revolution measured, the parameter said {want:g}: set "
                         f"steer_counts_per_rev = {new} (done; the encoder's pulses x 4 x the gear ratio, if you know "
                         "them exactly)")
        if parts:
            s.result, s.text = "fixed", "; ".join(parts)
        else:
            s.text = f"counts up turning right, {cpr:.0f} counts per revolution (steer_counts_per_rev {want:g})"
        self.show(s)

    def _angle(self, counts: int) -> float:
        """Degrees of steer from a raw count, with the parameters found so far."""
        c = -counts if int(self.get("encoder_reverse")) else counts
        return c * 360.0 / self.get("steer_counts_per_rev")

    def _steer_limit(self) -> None:
        s = self.step("steer limit")
        self.hands.fork_to_stop("left")
        left = self._angle(self.raw().encoder)
        self.hands.fork_to_stop("right")
        right = self._angle(self.raw().encoder)
        self.hands.straighten_fork()
        centre = self._angle(self.raw().encoder)
        lim = math.degrees(self.get("delta_max"))
        room = min(abs(left - centre), abs(right - centre))
        s.measured = {"left_stop_deg": round(left - centre, 1), "right_stop_deg": round(right - centre, 1),
                      "delta_max_deg": round(lim, 1)}
        if left - centre > -5 or right - centre < 5:
            s.result = "fail"
            s.text = (f"the stops read {left - centre:+.0f} and {right - centre:+.0f} deg: the left stop should be "
                      "negative and the right one positive (fix the encoder's direction first)")
        elif lim > room - STOP_MARGIN_DEG:
            new = round(math.radians(room - STOP_MARGIN_DEG), 3)
            s.result = "fail"
            s.text = (f"delta_max is {lim:.1f} deg but the fork stops at {room:.1f} deg: the controller could steer "
                      f"into the stop. Set delta_max = {new} rad ({room - STOP_MARGIN_DEG:.1f} deg) with "
                      f"`bikectl params set delta_max {new}`, or free the fork's travel")
        else:
            s.text = f"the fork turns {left - centre:+.0f} / {right - centre:+.0f} deg; delta_max {lim:.1f} deg leaves room"
        self.show(s)

    def _still_fork(self, timeout: float = 3.0) -> int:
        """The raw encoder count once the fork has stopped moving (unchanged for 0.2 s)."""
        last, since = self.raw().encoder, time.monotonic()
        deadline = since + timeout
        while time.monotonic() < deadline:
            time.sleep(0.02)
            now = self.raw().encoder
            if now != last:
                last, since = now, time.monotonic()
            elif time.monotonic() - since >= 0.2:
                break
        return last

    def _from_here(self, step_deg: float) -> float:
        """The target step_deg from where the fork stands. A fork that a reversed motor ran off (it coasts on
        after the test stops it at MOTOR_TEST_MAX_DEG: 30 deg on the virtual bike) could put the target
        beyond delta_max, which MANUAL refuses: then a hand straightens it and lets go first."""
        here = self._angle(self._still_fork())
        if abs(here + step_deg) > math.degrees(self.get("delta_max")) - MOTOR_STEP_DEG:
            self.hands.straighten_fork()
            self.hands.free_fork()
            here = self._angle(self._still_fork())
        return here + step_deg

    def _motor_test(self, target_deg: float):
        """MANUAL at target_deg, then MOTOR_TEST: the PID holds it, disarmed, its duty capped."""
        self.command("SET_MODE", mode="MANUAL", ref_deg=target_deg)
        duty = int(self.get("motor_test_duty"))
        self.request("MOTOR_TEST", "ACK", duty=duty, duration_ms=MOTOR_TEST_MS)
        try:
            r = self.link.recv(2.0 + MOTOR_TEST_MS / 1000.0 * 4, name="MOTOR_TEST_RESULT")
        finally:
            self._drain()
        if r is None:
            raise BringupError("no MOTOR_TEST_RESULT: the firmware did not finish its motor test")
        return r        # the next test waits for the fork to stop (_from_here)

    def _motor(self) -> None:
        """The steering PID, disarmed in MANUAL, asked for MOTOR_STEP_DEG right of where the fork is, then left:
        a motor that turns the fork the way DIR says gets there; one with its leads swapped runs the other way
        until the firmware stops it (motor_test_max_counts: MOTOR_TEST_MAX_DEG)."""
        s = self.step("motor direction")
        cpr = self.get("steer_counts_per_rev")
        counts = max(2, int(round(MOTOR_TEST_MAX_DEG / 360.0 * cpr)))
        if int(self.get("motor_test_max_counts")) != counts:
            self.set("motor_test_max_counts", counts, s)
        per_deg = cpr / 360.0
        self.hands.free_fork()
        try:
            moves = []
            for sign in (1, -1):
                r = self._motor_test(self._from_here(sign * MOTOR_STEP_DEG))
                moves.append(((r.encoder_end - r.encoder_start) / per_deg, SCHEMA.enum_name("motor_test_stop", r.stop)))
            (right, rstop), (left, lstop) = moves
            s.measured = {"asked_deg": MOTOR_STEP_DEG, "right_moved_deg": round(right, 2), "right_stop": rstop,
                          "left_moved_deg": round(left, 2), "left_stop": lstop,
                          "duty_cap": int(self.get("motor_test_duty"))}
            duty_pct = 100.0 * self.get("motor_test_duty") / 799
            low = 0.5 * MOTOR_STEP_DEG
            if {rstop, lstop} - {"TIME", "MOVED"}:
                s.result = "fail"
                s.text = f"the motor test was stopped ({rstop}, {lstop}): see the faults (`bikectl monitor`)"
            elif abs(right) < 2 / per_deg and abs(left) < 2 / per_deg:
                s.result = "fail"
                s.text = (f"the motor did not turn the fork (duty capped at {duty_pct:.0f} %): check the H-bridge's "
                          "supply, PWM (D9) and DIR (D8), the motor's leads; or raise motor_test_duty")
            elif right < -low and left > low:
                rev = 0 if int(self.get("motor_reverse")) else 1
                self.set("motor_reverse", rev, s)
                again = self._motor_test(self._from_here(MOTOR_STEP_DEG))
                s.measured["right_moved_deg_after"] = round((again.encoder_end - again.encoder_start) / per_deg, 2)
                s.result = "fixed"
                s.text = (f"asked {MOTOR_STEP_DEG:g} deg right, the fork ran {right:+.1f} deg (DIR = 1 turns it left: the "
                          f"motor's leads are swapped): swap them at the H-bridge, or set motor_reverse = {rev} (done; "
                          f"then it moved {s.measured['right_moved_deg_after']:+.1f} deg)")
            elif right > low and left < -low:
                s.text = (f"asked {MOTOR_STEP_DEG:g} deg each way: the fork moved {right:+.1f} and {left:+.1f} deg "
                          f"(duty capped at {duty_pct:.0f} %): DIR turns it the way the firmware means")
            else:
                s.result = "fail"
                s.text = (f"asked {MOTOR_STEP_DEG:g} deg right then left, the fork moved {right:+.1f} and {left:+.1f} deg: "
                          "DIR does not reverse the motor (check the DIR wire, D8) or the fork binds")
        finally:
            self.command("SET_MODE", mode="BALANCE")
            self.hands.straighten_fork()
        self.show(s)

    def _load(self) -> None:
        s = self.step("loop load")
        # The loop over this step's own second: a tick of an earlier step may carry one-off work (after
        # imu_address changes, the re-probe's dozen bus transfers take about 15k cycles at 400 kHz on the
        # chip), which is not the loop's load.
        self.max_load, before = 0.0, self.overruns
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            m = self.link.recv(0.1)
            if m is not None and m.name == "TELEMETRY":
                self.tel = m
                self.max_load = max(self.max_load, m.loop_load_pct)
                self.overruns = m.overruns
        if self.tel is None:
            s.result, s.text = "fail", "no TELEMETRY (telemetry_divider 0?): cannot see the loop's load"
        else:
            overruns = (self.overruns - before) & 0xFFFF if before is not None else self.overruns
            s.measured = {"max_load_pct": self.max_load, "overruns": overruns}
            if self.max_load > LOAD_MAX_PCT or overruns:
                s.result = "fail"
                s.text = (f"the longest tick took {self.max_load:.0f} % of the period, {overruns} overruns: lower "
                          "loop_rate_hz or the telemetry rate (telemetry_divider)")
            else:
                s.text = f"the longest tick {self.max_load:.0f} % of the period (disarmed), no overruns"
        self.show(s)

    def _save(self) -> None:
        if not self.report.params:
            return
        try:
            params_lib.save(self.link)
        except BikectlError as e:
            raise BringupError(f"saving the parameters: {e}") from None
        self.report.saved = True


def write_report(report: Report, path) -> None:
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "w") as f:
        json.dump(report.as_dict(), f, indent=1)
        f.write("\n")
    os.replace(tmp, path)
