"""The stack's worst case, measured: both firmware builds on the virtual UNO, driven through every message
handler and every fault path, armed with telemetry, while the vuno tracks the stack pointer after every
instruction (docs/vuno.md, Profiling). The painted scan (bottom up) is the second method the figure is
checked against.

    python tests/firmware/firmware_stack.py        # builds uno and uno_hil, prints the table (about 1 min)
"""
from __future__ import annotations

import math
import struct
import time
from pathlib import Path

from bikectl.protocol import SCHEMA
from bikectl.protocol.crc import crc16
from firmware_vuno import Bike, TICK_CYCLES, build_firmware, imu_counts

F = SCHEMA.enums["fault"]
E = SCHEMA.enums["error"]
ARMED = SCHEMA.enums["status"]["ARMED"]
CALIBRATED = SCHEMA.enums["status"]["CALIBRATED"]


def pid(name):
    return SCHEMA.param(name).id


# The firmware's built-in initial table (app.cpp setup(): a0 0, a1 -2.0, a2 -8.0 on every rule) as FXQ_A words
BUILTIN_TABLE_WORDS = [0, -2 << 22, -8 << 22] * 9


def eeprom_image(values: dict | None = None, *, schema_hash: int | None = None, raw: dict | None = None,
                 table_words: list | None = None) -> bytes:
    """A 1 KiB EEPROM holding a parameter image as firmware/src/params.cpp writes it (docs/firmware.md):
    header {magic "BK", layout 2, count, schema hash}, every value as float32, the 27 consequents as FXQ_A
    int32 words (the built-in table by default), CRC-16/MCRF4XX over all. `values` overrides defaults by name
    (checked by nobody: out-of-range values are the point of some tests); `raw` sets values by id as float32
    bit patterns' floats; the rest of the EEPROM is blank."""
    vals = [p.default for p in SCHEMA.params]
    for name, v in (values or {}).items():
        vals[pid(name)] = v
    for i, v in (raw or {}).items():
        vals[i] = v
    words = BUILTIN_TABLE_WORDS if table_words is None else table_words
    head = struct.pack("<HBBI", 0x4B42, 2, len(vals), SCHEMA.schema_hash if schema_hash is None else schema_hash)
    body = struct.pack(f"<{len(vals)}f", *vals) + struct.pack("<27i", *words)
    image = head + body + struct.pack("<H", crc16(head + body))
    return image + b"\xff" * (1024 - len(image))


class TourBike(Bike):
    """A Bike that remembers which messages it sent and which faults the firmware reported."""
    sent: set = set()
    faults: int = 0

    def send(self, name, **fields):
        TourBike.sent.add(name)
        super().send(name, **fields)

    def _read(self):
        n = len(self.msgs)
        super()._read()
        for m in self.msgs[n:]:
            if m.name == "TELEMETRY":
                TourBike.faults |= m.faults
            elif m.name == "FAULT_COUNTS":
                TourBike.faults |= sum(1 << i for i, c in enumerate(m.counts) if c)


class Tour:
    """One firmware session and the stack after each named phase (the low-water mark only grows)."""

    def __init__(self, bike: Bike, label: str, log: list):
        self.b = bike
        self.label = label
        self.log = log

    def mark(self, phase: str):
        s = self.b.uno.profile()["stack"]
        self.log.append((self.label, phase, s))
        return s

    def ok(self, name, reply=("ACK", "PARAM_VALUE"), **fields):
        r = self.b.request(name, **fields)
        assert r.name in reply, (name, fields, r)
        return r

    def refused(self, name, code, **fields):
        r = self.b.request(name, **fields)
        assert r.name == "ERROR" and r.code == E[code], (name, fields, r)
        return r

    def moving_ticks(self, n):
        """Ticks with the X gyro swinging by 600 LSB (more than the calibration's 262): never still."""
        b = self.b
        for k in range(n):
            ax, ay, az, t, gx, gy, gz = imu_counts(b.phi_deg, b.rng)
            b.last_step = b.uno.step(TICK_CYCLES, imu=(ax, ay, az, t, gx + (300 if k % 2 else -300), gy, gz),
                                     encoder=b.encoder)
            b._read()

    def wait_fault(self, bit, max_ticks=2000):
        t = self.b.until(lambda t: t.faults & bit, max_ticks)
        assert t is not None and t.faults & bit, (self.label, bit, t)
        return t

    def arm(self):
        self.ok("COMMAND", command="ARM")
        self.b.encoder = 40
        self.b.until(lambda t: t.status & ARMED)

    def clear(self):
        self.b.phi_deg = 0.0
        self.b.uno.mpu_fault("none")
        self.ok("COMMAND", command="CLEAR_FAULTS")
        t = self.b.until(lambda t: t.status & CALIBRATED and not t.faults & ~F["EEPROM_FALLBACK"]
                         and abs(t.phi_deg) < 2.0, 1500)
        assert t and not t.faults & ~F["EEPROM_FALLBACK"], t


def every_message(t: Tour, armed: bool):
    """Each host -> firmware message and each of its branches (as far as the state allows)."""
    b = t.b
    b.send("HELLO", nonce=7)
    b.wait_for("VERSION", max_ticks=200)
    t.ok("PARAM_GET", param_id=0)
    t.refused("PARAM_GET", "UNKNOWN_PARAM", param_id=200)
    b.send("PARAM_GET", param_id=255)
    b.send("CONSEQUENTS_GET", group=255)
    b.ticks(60)
    for g in (0, 1, 2):
        b.send("CONSEQUENTS_GET", group=g)
        b.ticks(5)
    t.refused("CONSEQUENTS_GET", "BAD_ARGUMENT", group=7)
    # CONSEQUENTS_SET: refusals, then (disarmed) a rule set to the built-in table's own words
    t.refused("CONSEQUENTS_SET", "BAD_STATE" if armed else "BAD_ARGUMENT", rule=9, a=[0, 0, 0])
    if armed:
        t.refused("CONSEQUENTS_SET", "BAD_STATE", rule=0, a=BUILTIN_TABLE_WORDS[:3])
    else:
        t.refused("CONSEQUENTS_SET", "OUT_OF_RANGE", rule=4, a=[0, (500 << 22) + 1, 0])
        t.ok("CONSEQUENTS_SET", rule=4, a=BUILTIN_TABLE_WORDS[12:15])
    b.request("FAULT_COUNTS_GET", reply=("FAULT_COUNTS",))
    # PARAM_SET: refusals of every kind, then every parameter set to its own value (each apply() branch);
    # non-live ones only while disarmed
    t.refused("PARAM_SET", "UNKNOWN_PARAM", param_id=200, value=1.0)
    t.refused("PARAM_SET", "NOT_FINITE", param_id=pid("pid_kp"), value=math.nan)
    t.refused("PARAM_SET", "OUT_OF_RANGE", param_id=pid("pid_kp"), value=5000.0)
    t.refused("PARAM_SET", "NOT_INTEGER", param_id=pid("adaptation"), value=0.5)
    t.refused("PARAM_SET", "OUT_OF_RANGE", param_id=pid("loop_rate_hz"), value=400.0)
    if not armed:                                     # (armed, a non-live parameter is BAD_STATE first)
        t.refused("PARAM_SET", "OUT_OF_RANGE", param_id=pid("steer_counts_per_rev"), value=8.0)   # firmware's own
    for p in SCHEMA.params:
        if armed and not p.live:
            t.refused("PARAM_SET", "BAD_STATE", param_id=p.id, value=p.default)
            continue
        r = b.request("PARAM_SET", param_id=p.id, value=b.request("PARAM_GET", param_id=p.id).value)
        assert r.name == "PARAM_VALUE", (p.name, r)
    # COMMAND: SET_MODE in every mode and shape, and its refusals
    for kw in (dict(mode="TRACK", shape="SINE", ref_deg=1.0, amplitude_deg=5.0, freq_hz=2.0),
               dict(mode="TRACK", shape="STEP", ref_deg=3.0, delay_s=0.05),
               dict(mode="TRACK", shape="CONSTANT", ref_deg=-2.0),
               dict(mode="MANUAL", ref_deg=5.0), dict(mode="MOTOR_OFF"), dict(mode="BALANCE")):
        t.ok("COMMAND", command="SET_MODE", **kw)
        b.ticks(30)
    for kw in (dict(mode=9), dict(mode="TRACK", shape=9), dict(mode="TRACK", ref_deg=math.inf),
               dict(mode="TRACK", ref_deg=50.0), dict(mode="TRACK", shape="SINE", freq_hz=80.0),
               dict(mode="TRACK", shape="STEP", delay_s=-1.0), dict(mode="MANUAL", ref_deg=80.0)):
        r = b.request("COMMAND", command="SET_MODE", **kw)
        assert r.name == "ERROR", (kw, r)
    t.ok("COMMAND", command="RESET_ADAPTATION")
    t.refused("COMMAND", "UNKNOWN_COMMAND", command=99)
    # bring-up: SENSOR_GET in any state; MOTOR_TEST runs only disarmed in MANUAL (bike build), its refusals
    b.request("SENSOR_GET", reply=("SENSOR_RAW",))
    hil = b.request("MOTOR_TEST", reply=("ACK", "ERROR"), duty=1, duration_ms=1)
    if hil.name == "ERROR" and hil.code == E["UNSUPPORTED"]:
        pass                                          # the HIL build has no motor
    elif armed:
        assert hil.name == "ERROR" and hil.code == E["BAD_STATE"], hil
    else:
        t.refused("MOTOR_TEST", "BAD_STATE", duty=60, duration_ms=100)   # mode BALANCE: not MANUAL
        t.ok("COMMAND", command="SET_MODE", mode="MANUAL", ref_deg=3.0)
        t.refused("MOTOR_TEST", "BAD_ARGUMENT", duty=0, duration_ms=100)
        t.refused("MOTOR_TEST", "BAD_ARGUMENT", duty=60, duration_ms=5000)
        t.ok("MOTOR_TEST", duty=60, duration_ms=40)
        b.encoder += 5
        b.wait_for("MOTOR_TEST_RESULT", max_ticks=200)
        t.ok("COMMAND", command="SET_MODE", mode="BALANCE")
    if armed:
        t.refused("COMMAND", "BAD_STATE", command="REBOOT")
        t.refused("PARAM_SAVE", "BAD_STATE")
        t.refused("PARAM_LOAD_DEFAULTS", "BAD_STATE")
        t.refused("COMMAND", "BAD_STATE", command="CLEAR_FAULTS")
    # garbage: rejected by the parser, never handled
    b.ser.write(bytes(range(1, 120)) + b"\x00" + b"\x05\x00\x03\x00")
    b.ticks(20)


def bike_tour(elf, tmp: Path, log: list):
    """The bike build (`uno`): every path, in three sessions (blank, valid and refused EEPROM images)."""
    ee = tmp / "ee.bin"
    with TourBike(elf, eeprom_file=ee) as b:
        t = Tour(b, "uno, blank EEPROM", log)
        b.boot()
        t.mark("boot (blank EEPROM)")
        t.moving_ticks(1600)                                # never still for 3 s: IMU_CAL_FAILED
        t.wait_fault(F["IMU_CAL_FAILED"], 50)
        t.mark("IMU_CAL_FAILED")
        t.clear()
        t.mark("calibrated")
        every_message(t, armed=False)
        t.mark("every message, disarmed")
        t.arm()
        b.seconds(1.0)
        t.mark("armed, BALANCE, telemetry")
        every_message(t, armed=True)
        b.seconds(0.5)
        t.mark("every message, armed (TRACK sine/step, MANUAL)")
        b.phi_deg = 60.0
        t.wait_fault(F["FALL"])
        t.mark("FALL")
        t.clear()
        t.arm()
        b.uno.mpu_fault("frozen")
        t.wait_fault(F["IMU_STALE"])
        t.mark("IMU_STALE")
        t.clear()
        t.arm()
        b.uno.mpu_fault("absent")
        t.wait_fault(F["IMU_ABSENT"])
        b.seconds(1.2)                                       # re-probed (absent) every 250 ticks
        t.mark("IMU_ABSENT, re-probes")
        t.clear()
        for name in ("eta", "critic_k1"):
            t.ok("PARAM_SET", param_id=pid(name), value=100.0)
        t.ok("COMMAND", command="SET_MODE", mode="TRACK", shape="CONSTANT", ref_deg=10.0)
        t.arm()
        t.wait_fault(F["NOT_FINITE"], 1500)
        t.mark("NOT_FINITE")
        t.ok("PARAM_LOAD_DEFAULTS")
        t.ok("COMMAND", command="RESET_ADAPTATION")          # the consequents are still at their limit
        t.clear()
        t.ok("COMMAND", command="SET_MODE", mode="BALANCE")
        for name, v in (("loop_rate_hz", 1000.0), ("outer_decimation", 1.0)):
            t.ok("PARAM_SET", param_id=pid(name), value=v)
        t.arm()
        t.wait_fault(F["OVERRUNS"])
        t.mark("OVERRUNS (1 kHz, outer loop every tick)")
        t.ok("PARAM_LOAD_DEFAULTS")
        t.ok("PARAM_SET", param_id=pid("pid_kp"), value=41.0)
        t.ok("PARAM_SAVE")
        t.mark("PARAM_LOAD_DEFAULTS, PARAM_SAVE")
        b.take()
        t.ok("COMMAND", command="REBOOT")
        v = b.wait_for("VERSION", max_ticks=400)             # the watchdog's interrupt, then its reset
        assert v.param_source == SCHEMA.enums["param_source"]["EEPROM"], v
        b.ticks(50)
        t.mark("REBOOT: watchdog reset, boot from the saved EEPROM")
    # a CRC-valid image whose value the schema refuses, and another schema's image: defaults, EEPROM_FALLBACK
    for label, image in (("uno, refused EEPROM value", eeprom_image({"pid_kp": 5000.0})),
                         ("uno, other schema's EEPROM", eeprom_image(schema_hash=SCHEMA.schema_hash ^ 1))):
        ee.write_bytes(image)
        with TourBike(elf, eeprom_file=ee) as b:
            t = Tour(b, label, log)
            b.boot()
            t.wait_fault(F["EEPROM_FALLBACK"], 50)
            t.mark("boot")


def hil_exchange(b, k, ay=0, gx=0, encoder=0, **extra):
    """One lockstep HIL tick: HIL_SENSOR out, run until its HIL_ACTUATOR comes back."""
    b.send("HIL_SENSOR", tick=k, accel=[0, ay, 16384], temp=-1500 + k % 3, gyro=[gx, 0, 0], encoder=encoder,
           **extra)
    deadline = time.monotonic() + 5.0
    n = 0
    while n < 200 or time.monotonic() < deadline:
        b.ticks(1, cycles=4000 if n < 200 else 200)
        n += 1
        acts = b.take("HIL_ACTUATOR")
        if acts:
            return acts[-1]
    raise AssertionError(f"no HIL_ACTUATOR for tick {k}")


def hil_tour(elf, log: list):
    """The HIL build (`uno_hil`): HIL frames armed with telemetry, its fault injections and its link timeout."""
    with TourBike(elf) as b:
        t = Tour(b, "uno_hil", log)
        b.boot()
        k = 0
        for k in range(300):
            hil_exchange(b, k, ay=k % 7, gx=k % 5)
        t.mark("boot, HIL frames, calibrated")
        t.ok("COMMAND", command="ARM")
        for k in range(k + 1, k + 300):
            hil_exchange(b, k, ay=k % 5, gx=k % 3, encoder=40)
        t.mark("armed, HIL frames, telemetry")
        for kw in (dict(fault_inject="IMU_FROZEN"), dict(fault_inject="IMU_NACK"), dict(ay=28377)):
            for k in range(k + 1, k + 300):
                a = hil_exchange(b, k, gx=k % 5, encoder=40, **kw)
                if not a.status & ARMED:
                    break
            assert not a.status & ARMED, kw
            for k in range(k + 1, k + 300):
                hil_exchange(b, k, ay=k % 7, gx=k % 5)
            t.ok("COMMAND", command="CLEAR_FAULTS")
            t.ok("COMMAND", command="ARM")
            k += 1
            assert hil_exchange(b, k, ay=3, encoder=40).status & ARMED
        t.mark("IMU_FROZEN, IMU_NACK, FALL")
        b.ticks(150)                                          # no frames while armed: HIL_TIMEOUT
        assert not hil_exchange(b, k + 1).status & ARMED
        b.take("FAULT_COUNTS")                                # (the unasked ones of the faults before)
        fc = b.request("FAULT_COUNTS_GET", reply=("FAULT_COUNTS",))
        assert fc.counts[F["HIL_TIMEOUT"].bit_length() - 1] == 1, fc
        t.mark("HIL_TIMEOUT")
        every_message(t, armed=False)
        t.mark("every message")


def measure(tmp: Path, uno_elf=None, hil_elf=None) -> dict:
    """Build (unless given) and tour both firmwares; the per-build worst figures and the phase log."""
    if uno_elf is None:
        uno_elf = build_firmware("uno", tmp / "fw").elf
    if hil_elf is None:
        hil_elf = build_firmware("uno_hil", tmp / "fw").elf
    log: list = []
    TourBike.sent, TourBike.faults = set(), 0
    bike_tour(uno_elf, tmp, log)
    hil_tour(hil_elf, log)
    # the tour must stay complete: a new message or fault path joins it, or the figure is not the worst case
    unsent = {m.name for m in SCHEMA.messages if m.direction == "to_fw"} - TourBike.sent
    assert not unsent, f"the stack tour sends no {sorted(unsent)}: add them to firmware_stack.every_message"
    # WATCHDOG_RESET (a stall, unasked) and BROWNOUT_RESET cannot be caused from outside; the watchdog's
    # interrupt and the reset-cause code run on the REBOOT path
    missed = [k for k, v in F.items() if not TourBike.faults & v and k not in ("WATCHDOG_RESET", "BROWNOUT_RESET")]
    assert not missed, f"the stack tour never latched {missed}"
    worst = {}
    for label, phase, s in log:
        env = label.split(",")[0]
        w = worst.setdefault(env, {"used": 0, "bound_used": 0})
        for key in ("used", "bound_used"):
            if s[key] > w[key]:
                w[key] = s[key]
                w[key + "_phase"] = f"{label}: {phase}"
        w.update(free=s["ramend"] + 1 - s["painted_from"] - w["used"],
                 bound_free=s["ramend"] + 1 - s["painted_from"] - w["bound_used"],
                 static_end=s["painted_from"], isr_max=max(w.get("isr_max", 0), s["isr_max"]),
                 painted_used=max(w.get("painted_used", 0), s["painted"]["used"]))
    return {"worst": worst, "log": log}


def main(argv=None):
    import argparse
    import tempfile
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        r = measure(Path(d))
    print("| build | session | phase | used (SP) | painted used | deepest main + deepest interrupt |")
    print("|---|---|---|---|---|---|")
    for label, phase, s in r["log"]:
        print(f"| {label.split(',')[0]} | {label} | {phase} | {s['used']} | {s['painted']['used']} | "
              f"{s['main_used']} + {s['isr_max']} = {s['bound_used']} |")
    for env, w in r["worst"].items():
        print(f"{env}: worst {w['used']} B used ({w['used_phase']}), {w['free']} B free above the static RAM "
              f"(ends at 0x{w['static_end']:03X}); painted scan {w['painted_used']} B; bound (deepest main line + "
              f"deepest interrupt, {w['isr_max']} B) {w['bound_used']} B, {w['bound_free']} B free")


if __name__ == "__main__":
    main()
