"""The bike firmware (firmware/src) on the virtual UNO: boot, MPU6050, encoder, motor pins, arming rules,
fault paths, parameters in EEPROM across a reset, telemetry rate without loss, sizes and stack headroom.
Builds the `uno` and `uno_hil` environments from a private copy of the tree (about 5 s each)."""
import math
import time

import pytest

from bikectl.protocol import SCHEMA, encode
from firmware_vuno import Bike, build_firmware, imu_counts

pytestmark = pytest.mark.vuno

FLASH_MAX, RAM_MAX = 32256, 2048
ARMED, FAULT_LATCHED, IMU_OK, CALIBRATED, PARAMS_DEFAULTS, ADAPTING = 1, 2, 8, 16, 32, 64
F = SCHEMA.enums["fault"]
RC = SCHEMA.enums["reset_cause"]


def fault_index(name):
    """FAULT_COUNTS.counts index of a fault: its bit number."""
    return F[name].bit_length() - 1


def fault_counts(bike):
    """FAULT_COUNTS on request (unasked ones received before are dropped)."""
    bike.take("FAULT_COUNTS")
    return bike.request("FAULT_COUNTS_GET", reply=("FAULT_COUNTS",))


def consequents(bike):
    """The 27 current consequents, rule by rule (CONSEQUENTS_GET 255: three frames)."""
    bike.take("CONSEQUENTS")
    bike.send("CONSEQUENTS_GET", group=255)
    got = []
    deadline = time.monotonic() + 3.0
    while len(got) < 3 and time.monotonic() < deadline:
        bike.ticks(1)
        got += bike.take("CONSEQUENTS")
    assert [c.group for c in got] == [0, 1, 2]
    return [a for c in got for a in c.a]


@pytest.fixture(scope="module")
def bike_fw(tmp_path_factory):
    return build_firmware("uno", tmp_path_factory.mktemp("fw_uno"))


@pytest.fixture(scope="module")
def hil_fw(tmp_path_factory):
    return build_firmware("uno_hil", tmp_path_factory.mktemp("fw_hil"))


@pytest.fixture
def bike(bike_fw, tmp_path):
    with Bike(bike_fw.elf, eeprom_file=tmp_path / "eeprom.bin") as b:
        yield b


def pid(name):
    return SCHEMA.param(name).id


# ---------------------------------------------------------------- sizes
@pytest.mark.parametrize("env", ["uno", "uno_hil"])
def test_fits_the_uno_with_margin(env, bike_fw, hil_fw):
    r = bike_fw if env == "uno" else hil_fw
    assert r.flash_max == FLASH_MAX and r.ram_max == RAM_MAX
    # margin: >= 4 KiB of flash free (issue 13 item 8). fw/m4 made 4,460 B free, issue 12's low-speed extension
    # with CONSEQUENTS_SET and the consequents in the EEPROM image took 1,374 B of it, and fw/m5-m8 took back
    # 1,192 B (the controller zero-initialized instead of its .data image, the add/sub saturation tail, the
    # resets' memsets, the calibration window in locals, three compiler flags: docs/firmware.md, "Flash and RAM by module"; `bikectl bench size`
    # says where the rest goes). >= 600 B of RAM above the static data (the stack's worst case, about 250 B,
    # and its 400 B floor are tested in test_firmware_stack.py)
    assert r.flash_used <= FLASH_MAX - 4096, r.summary()
    assert r.ram_used <= RAM_MAX - 600, r.summary()


# ---------------------------------------------------------------- boot, IMU, telemetry
def test_boot_reads_mpu6050_and_reports(bike):
    v = bike.boot()
    assert v.nonce == 0 and v.variant == 0 and v.loop_rate_hz == 1000 and v.param_count == len(SCHEMA.params)
    assert v.schema_hash == SCHEMA.schema_hash and v.protocol_version == SCHEMA.version
    assert v.param_source == SCHEMA.enums["param_source"]["DEFAULTS_BLANK"]
    regs = bike.uno.mpu_registers()
    assert regs["pwr_mgmt_1"] == 0x01            # awake, PLL on the X gyro
    assert regs["config"] == 0 and regs["gyro_config"] == 0 and regs["accel_config"] == 0
    b0 = regs["bursts"]
    bike.ticks(50)
    assert bike.uno.mpu_registers()["bursts"] - b0 == 50   # one 14-byte burst per control tick
    t = bike.last_telemetry()
    assert t.status & IMU_OK and not t.status & ARMED and t.faults == 0
    bike.calibrate()
    t = bike.last_telemetry()
    assert t.status & CALIBRATED
    assert abs(t.gyro_bias_dps - 20 / 131) < 0.01      # the helper's gyro X bias of 20 LSB
    assert abs(t.phi_deg) < 0.5


def test_calibration_starts_again_when_moved_and_fails_after_3_s_of_motion(bike):
    """calibration.cpp: a window whose X gyro spreads over more than 262 LSB starts again, so a bike that never
    holds still for 256 samples is never calibrated; 3 s of ticks without it latch IMU_CAL_FAILED (the ticks of
    the boot count too); after CLEAR_FAULTS a still bike calibrates to the still window's mean."""
    bike.boot()
    for k in range(1700):
        ax, ay, az, tmp, gx, gy, gz = imu_counts(0.0, bike.rng)
        bike.imu_frozen = (ax, ay, az, tmp, gx + (300 if k % 2 else -300), gy, gz)   # swinging by 600 LSB
        bike.ticks(1)
        if k == 1000:    # 2 s of motion: still trying
            t = bike.last_telemetry()
            assert not t.status & CALIBRATED and not t.faults & F["IMU_CAL_FAILED"], t
    t = bike.last_telemetry()
    assert not t.status & CALIBRATED and t.faults & F["IMU_CAL_FAILED"], t
    bike.imu_frozen = None
    assert bike.request("COMMAND", command="CLEAR_FAULTS").name == "ACK"
    t = bike.until(lambda t: t.status & CALIBRATED, 1000)
    assert t.status & CALIBRATED and not t.faults & F["IMU_CAL_FAILED"], t
    assert abs(t.gyro_bias_dps - 20 / 131) < 0.01      # the still window's: the helper's 20 LSB


def test_roll_estimate_follows_the_accelerometer(bike):
    bike.calibrate()
    bike.phi_deg = 10.0
    bike.seconds(2.0)
    assert abs(bike.until(lambda t: abs(t.phi_deg - 10.0) < 0.5).phi_deg - 10.0) < 0.5


def test_clone_who_am_i_accepted(bike_fw, tmp_path):
    with Bike(bike_fw.elf, who_am_i=0x98) as b:
        b.boot()
        assert b.until(lambda t: t.status & IMU_OK).status & IMU_OK


def test_unknown_who_am_i_is_a_fault(bike_fw):
    with Bike(bike_fw.elf, who_am_i=0x12) as b:
        b.boot()
        t = b.until(lambda t: t.faults & F["IMU_ABSENT"])
        assert t.faults & F["IMU_ABSENT"] and not t.status & IMU_OK
        b.seconds(1.2)                                   # re-probed (and absent) every 250 ticks
        fc = fault_counts(b)
        assert fc.counts[fault_index("IMU_ABSENT")] == 1   # one latch, however often it is seen again
        assert sum(fc.counts) == 1


def window(tel, ms):
    """The frames of the first `ms` milliseconds of firmware time in tel."""
    t0 = tel[0].time_ms
    return [m for m in tel if t0 <= m.time_ms < t0 + ms]


def test_telemetry_rate_and_no_frame_lost(bike):
    bike.boot()
    bike.take()
    bike.seconds(2.2)
    bike.drain(0.2)
    tel = window(bike.telemetry(), 2000)
    assert 199 <= len(tel) <= 201                        # divider 5 at 500 Hz: 100 Hz
    assert all((b.seq - a.seq) % 256 == 1 for a, b in zip(tel, tel[1:]))   # every frame of the firmware's
    assert all(9 <= b.time_ms - a.time_ms <= 11 for a, b in zip(tel, tel[1:]))   # millis() steps 1.024 ms
    assert bike.dec.counters.rejected == 0 and bike.dec.counters.seq_gaps == 0
    r = bike.request("PARAM_SET", param_id=pid("telemetry_divider"), value=2.0)     # 250 Hz
    assert r.name == "PARAM_VALUE" and r.value == 2.0
    bike.take()
    bike.seconds(1.2)
    bike.drain(0.2)
    tel = window(bike.telemetry(), 1000)
    assert 249 <= len(tel) <= 251                        # millis() jitter at the window edges
    assert all(3 <= b.time_ms - a.time_ms <= 5 for a, b in zip(tel, tel[1:]))
    assert bike.dec.counters.seq_gaps == 0 and bike.dec.counters.rejected == 0
    r = bike.request("PARAM_SET", param_id=pid("telemetry_divider"), value=0.0)     # off
    assert r.name == "PARAM_VALUE"
    bike.ticks(20)
    bike.drain(0.2)
    bike.take()
    bike.ticks(50)
    bike.drain(0.2)
    assert bike.telemetry() == []


# ---------------------------------------------------------------- encoder and motor
def test_encoder_counts_and_motor_only_when_armed(bike):
    bike.calibrate()
    for k in range(20):                                  # a quarter turn (90 deg) in 40 ms
        bike.encoder = 10 * (k + 1)
        bike.ticks(1)
    t = bike.until(lambda t: abs(t.delta_deg - 90.0) < 0.01, 100)
    assert abs(t.delta_deg - 90.0) < 0.01                # every edge counted
    assert bike.uno.motor()[0] == 0.0                    # disarmed: the PID wants torque, the pins stay off
    assert abs(t.motor_cmd) > 0.5
    bike.encoder = 0
    bike.ticks(20)
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    bike.encoder = 40                                    # steer right of the reference: torque to the left
    bike.ticks(10)
    duty, direction = bike.uno.motor()
    assert duty > 0.05 and direction == 0
    bike.encoder = -40
    bike.ticks(10)
    duty, direction = bike.uno.motor()
    assert duty > 0.05 and direction == 1
    assert bike.request("COMMAND", command="DISARM").name == "ACK"
    bike.ticks(1)
    assert bike.uno.motor()[0] == 0.0


def test_duty_limit(bike):
    bike.calibrate()
    assert bike.request("PARAM_SET", param_id=pid("motor_duty_limit"), value=200.0).name == "PARAM_VALUE"
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    bike.encoder = 300
    bike.ticks(10)
    duty, _ = bike.uno.motor()
    assert abs(duty - 200 / 799) < 1e-3


# ---------------------------------------------------------------- arming and faults
def test_arming_rules(bike):
    bike.boot(settle_ticks=1)
    r = bike.request("COMMAND", command="ARM")          # not calibrated yet
    assert r.name == "ERROR" and r.code == SCHEMA.enums["error"]["BAD_STATE"]
    bike.calibrate()
    bike.phi_deg = 30.0                                  # beyond arm_roll_limit_deg = 25
    bike.seconds(1.5)
    r = bike.request("COMMAND", command="ARM")
    assert r.name == "ERROR" and r.code == SCHEMA.enums["error"]["BAD_STATE"]
    assert bike.uno.motor()[0] == 0.0
    bike.phi_deg = 5.0
    bike.seconds(1.5)
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    assert bike.until(lambda t: t.status & ARMED).status & ARMED
    r = bike.request("COMMAND", command=99)
    assert r.name == "ERROR" and r.code == SCHEMA.enums["error"]["UNKNOWN_COMMAND"]


def armed_bike(bike):
    bike.calibrate()
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    bike.encoder = 40
    bike.ticks(5)
    assert bike.uno.motor()[0] > 0


def test_fall_disarms_and_latches(bike):
    armed_bike(bike)
    bike.phi_deg = 60.0
    t = bike.until(lambda t: t.faults & F["FALL"])
    assert t.faults & F["FALL"] and t.status & FAULT_LATCHED and not t.status & ARMED
    assert bike.uno.motor()[0] == 0.0
    bike.phi_deg = 0.0
    bike.seconds(1.0)
    # the latch was reported unasked, and counted once
    unasked = bike.take("FAULT_COUNTS")
    assert unasked and unasked[-1].counts[fault_index("FALL")] == 1
    assert bike.request("COMMAND", command="ARM").name == "ERROR"     # latched
    assert bike.request("COMMAND", command="CLEAR_FAULTS").name == "ACK"
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    armed = bike.until(lambda t: t.status & ARMED)                    # (older frames may still arrive)
    assert armed.status & ARMED and not armed.faults
    bike.phi_deg = 60.0                                               # a second fall: a second count
    bike.until(lambda t: t.time_ms > armed.time_ms and t.faults & F["FALL"])
    assert bike.uno.motor()[0] == 0.0
    assert fault_counts(bike).counts[fault_index("FALL")] == 2


def test_imu_absent_stops_the_motor_within_a_period(bike):
    armed_bike(bike)
    bike.uno.mpu_fault("absent")
    bike.ticks(1)
    assert bike.uno.motor()[0] == 0.0
    t = bike.until(lambda t: t.faults & F["IMU_ABSENT"])
    assert t.faults & F["IMU_ABSENT"] and not t.status & (ARMED | IMU_OK)


def test_stuck_bus_times_out_releases_and_recovers(bike):
    """A slave holding SCL low: the interrupt-driven burst never ends, its bounded wait runs out (a TWI
    timeout, counted), the TWI is reset (bus released), IMU_ABSENT stops the motor; once the bus is free
    the re-probe finds the chip again and CLEAR_FAULTS lets it arm."""
    armed_bike(bike)
    before = fault_counts(bike).twi_timeouts
    bike.uno.mpu_fault("stuck")
    bike.ticks(2)
    assert bike.uno.motor()[0] == 0.0
    t = bike.until(lambda t: t.faults & F["IMU_ABSENT"])
    assert t.faults & F["IMU_ABSENT"] and not t.status & (ARMED | IMU_OK)
    assert fault_counts(bike).twi_timeouts > before
    bike.uno.mpu_fault("none")
    assert bike.request("COMMAND", command="CLEAR_FAULTS").name == "ACK"
    t = bike.until(lambda t: t.status & IMU_OK and not t.faults & F["IMU_ABSENT"])
    assert t.status & IMU_OK
    assert bike.request("COMMAND", command="ARM").name == "ACK"


@pytest.mark.parametrize("rate", [500, 1000])
def test_burst_on_the_interrupt_this_ticks_or_the_last(bike_fw, rate):
    """At 500 Hz the tick waits for the burst it started (region 6: every tick); at 1 kHz it takes the one
    started at the last tick's top, without waiting; a bus fault stops the motor in the tick that takes the
    failed burst: the same tick at 500 Hz, the next at 1 kHz."""
    with Bike(bike_fw.elf, loop_rate_hz=rate) as b:
        armed_bike(b)
        p0 = b.uno.profile()["regions"]
        b.ticks(50)
        p = b.uno.profile()["regions"]
        n = {k: p.get(k, {"count": 0})["count"] - p0.get(k, {"count": 0})["count"] for k in ("1", "2", "6")}
        assert n["1"] == n["2"] == 50 and n["6"] == (50 if rate == 500 else 0)
        b.uno.mpu_fault("absent")
        b.ticks(1)
        assert (b.uno.motor()[0] == 0.0) == (rate == 500)
        b.ticks(1)
        assert b.uno.motor()[0] == 0.0
        t = b.until(lambda t: t.faults & F["IMU_ABSENT"])
        assert t.faults & F["IMU_ABSENT"] and not t.status & ARMED


def test_imu_frozen_is_stale(bike):
    armed_bike(bike)
    bike.uno.mpu_fault("frozen")
    bike.ticks(15)                                      # imu_timeout_ms = 20: 10 ticks
    assert bike.uno.motor()[0] == 0.0
    t = bike.until(lambda t: t.faults & F["IMU_STALE"])
    assert t.faults & F["IMU_STALE"] and not t.status & ARMED
    assert bike.uno.motor()[0] == 0.0


def test_diverging_critic_is_not_finite(bike):
    """With the largest learning rate and k1 and a roll that never follows the reference (the bench holds
    the bike upright), the consequents run into their fixed-point limit: NOT_FINITE disarms and latches."""
    bike.calibrate()
    for name in ("eta", "critic_k1"):
        assert bike.request("PARAM_SET", param_id=pid(name), value=100.0).name == "PARAM_VALUE"
    r = bike.request("COMMAND", command="SET_MODE", mode="TRACK", shape="CONSTANT", ref_deg=10.0)
    assert r.name == "ACK"
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    bike.encoder = 40
    t = bike.until(lambda t: t.faults & F["NOT_FINITE"], 1500)
    assert t.faults & F["NOT_FINITE"] and t.status & FAULT_LATCHED and not t.status & ARMED
    assert bike.uno.motor()[0] == 0.0
    assert not t.faults & F["FALL"]
    assert fault_counts(bike).counts[fault_index("NOT_FINITE")] == 1
    assert max(abs(a) for a in consequents(bike)) > 511.0    # at the FXQ_A limit (+-512)
    assert bike.request("COMMAND", command="ARM").name == "ERROR"


def test_set_mode_limits_hold_on_both_sides(bike):
    """reference.cpp: MANUAL's steering angle within delta_max (0.6 rad, 34.4 deg), TRACK's offset plus
    amplitude within arm_roll_limit_deg (25 deg), either sign; a refusal names ref_deg (field 3)."""
    bike.boot()
    for sign in (1.0, -1.0):
        for kw, ok in ((dict(mode="MANUAL", ref_deg=30.0 * sign), True), (dict(mode="MANUAL", ref_deg=40.0 * sign), False),
                       (dict(mode="TRACK", shape="SINE", ref_deg=10.0 * sign, amplitude_deg=-12.0 * sign, freq_hz=1.0), True),
                       (dict(mode="TRACK", shape="SINE", ref_deg=10.0 * sign, amplitude_deg=-16.0 * sign, freq_hz=1.0), False)):
            r = bike.request("COMMAND", command="SET_MODE", **kw)
            assert (r.name == "ACK") if ok else (r.name == "ERROR" and r.detail == 3), (kw, r)
    assert bike.request("COMMAND", command="SET_MODE", mode="BALANCE").name == "ACK"


def test_manual_mode_bypasses_the_outer_loop(bike):
    bike.calibrate()
    bike.phi_deg = 5.0                         # a roll error the outer loop would act on and adapt to
    bike.seconds(1.0)
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    assert bike.request("COMMAND", command="SET_MODE", mode="MANUAL", ref_deg=10.0).name == "ACK"
    before = consequents(bike)
    bike.take()
    bike.seconds(1.0)
    bike.drain(0.2)
    tel = [t for t in bike.telemetry() if t.mode == SCHEMA.enums["mode"]["MANUAL"]]
    assert len(tel) > 80
    assert all(t.delta_ref_deg == pytest.approx(10.0, abs=0.006) for t in tel)   # the PID holds 10 deg
    assert all(t.status & ARMED and not t.status & ADAPTING for t in tel)
    duty, direction = bike.uno.motor()
    assert duty > 0 and direction == 1         # steering at 0, reference 10 deg right: torque to the right
    assert consequents(bike) == before         # no critic adaptation meanwhile
    # back to BALANCE: the outer loop takes over again (from a clean error history) and adapts
    assert bike.request("COMMAND", command="SET_MODE", mode="BALANCE").name == "ACK"
    t = bike.until(lambda t: t.mode == SCHEMA.enums["mode"]["BALANCE"] and abs(t.delta_ref_deg - 10.0) > 0.1)
    assert t.status & ADAPTING and abs(t.delta_ref_deg - 10.0) > 0.1   # the outer loop's own reference
    bike.seconds(0.5)
    assert consequents(bike) != before


def test_no_adaptation_while_disarmed(bike):
    """The bike held before release: a roll error the critic would learn from, but the loop is not closed
    (disarmed), so the consequents stay; armed in BALANCE they adapt."""
    bike.calibrate()
    bike.phi_deg = 5.0
    before = consequents(bike)
    bike.take()
    bike.seconds(1.0)
    bike.drain(0.2)
    tel = bike.telemetry()
    assert tel and all(not t.status & ARMED and not t.status & ADAPTING for t in tel)
    assert consequents(bike) == before
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    t = bike.until(lambda t: t.status & ARMED)
    assert t.status & ADAPTING
    bike.seconds(0.5)
    assert consequents(bike) != before


def test_track_references(bike):
    """TRACK's sine and step, computed on the tick in integers: checked against the formula."""
    bike.calibrate()
    r = bike.request("COMMAND", command="SET_MODE", mode="TRACK", shape="SINE", ref_deg=1.0,
                     amplitude_deg=5.0, freq_hz=2.0)
    assert r.name == "ACK"
    bike.take()
    bike.seconds(1.2)
    bike.drain(0.2)
    refs = [t.phi_ref_deg for t in bike.telemetry() if t.mode == SCHEMA.enums["mode"]["TRACK"]]
    assert len(refs) > 100
    # frame k is tick n0 + 5 k since the command (n0 unknown: the first frames may still be in flight);
    # the first tick after SET_MODE is t = 0, as hil_sim's twin
    def err(n0):
        return max(abs(v - (1.0 + 5.0 * math.sin(2 * math.pi * 2.0 * (n0 + 5 * k) / 500))) for k, v in enumerate(refs))
    assert min(err(n0) for n0 in range(500)) < 0.0051       # TELEMETRY's rounding (0.005 deg); sine within 1e-7
    r = bike.request("COMMAND", command="SET_MODE", mode="TRACK", shape="STEP", ref_deg=8.0, delay_s=0.3)
    assert r.name == "ACK"
    bike.take()
    bike.seconds(0.6)
    bike.drain(0.2)
    refs = [t.phi_ref_deg for t in bike.telemetry() if t.mode == SCHEMA.enums["mode"]["TRACK"]]
    # a frame built on the tick before SET_MODE STEP (the sine's value) is sent on the tick after it, behind
    # the ACK (docs/firmware.md, TELEMETRY): at most that one frame
    if refs[0] != 0.0:
        refs = refs[1:]
    assert set(refs) == {0.0, 8.0}
    first = refs.index(8.0)
    assert all(v == 0.0 for v in refs[:first]) and all(v == 8.0 for v in refs[first:])
    assert 25 <= first <= 31                                  # 0.3 s = 30 frames (some may be in flight)


# ---------------------------------------------------------------- reset cause and watchdog
def test_reboot_is_a_watchdog_reset_that_says_so(bike):
    armed_bike(bike)
    r = bike.request("COMMAND", command="REBOOT")
    assert r.name == "ERROR" and r.code == SCHEMA.enums["error"]["BAD_STATE"]   # never while armed
    assert bike.request("COMMAND", command="DISARM").name == "ACK"
    bike.take()
    assert bike.request("COMMAND", command="REBOOT").name == "ACK"
    v = bike.wait_for_reset()             # the watchdog bites after 128 ms
    assert v.reset_cause == RC["WATCHDOG"] | RC["REQUESTED"] and v.nonce == 0
    t = bike.until(lambda t: t.status & IMU_OK)
    assert not t.faults & F["WATCHDOG_RESET"]               # asked for: not a fault
    assert not t.status & ARMED and bike.uno.motor()[0] == 0.0


def test_watchdog_cause_known_behind_optiboot(bike_fw):
    """Debian's optiboot 4.4 clears MCUSR and hands nothing over: the firmware's own watchdog marker
    still tells a watchdog reset; other causes read 0 (unknown) behind it."""
    with Bike(bike_fw.elf, bootloader=True) as b:
        v = b.boot()                                         # optiboot waits for avrdude, then starts us
        assert v.reset_cause == 0
        b.take()
        assert b.request("COMMAND", command="REBOOT").name == "ACK"
        v = b.wait_for_reset()
        assert v.reset_cause == RC["WATCHDOG"] | RC["REQUESTED"]


# ---------------------------------------------------------------- parameters
def test_parameter_errors(bike):
    bike.boot()
    E = SCHEMA.enums["error"]
    cases = [(pid("pid_kp"), 5000.0, "OUT_OF_RANGE"), (pid("pid_kp"), math.nan, "NOT_FINITE"),
             (pid("loop_rate_hz"), 400.0, "OUT_OF_RANGE"), (pid("adaptation"), 0.5, "NOT_INTEGER"),
             (200, 1.0, "UNKNOWN_PARAM")]
    for p, v, code in cases:
        r = bike.request("PARAM_SET", param_id=p, value=v)
        assert r.name == "ERROR" and r.code == E[code] and r.detail == p, (p, v, r)
    r = bike.request("PARAM_GET", param_id=pid("pid_kp"))
    assert r.name == "PARAM_VALUE" and r.value == 40.0
    # the firmware's own limit: no TELEMETRY above 500 Hz (1000 Hz loop, divider 1), whichever is set last
    assert bike.request("PARAM_SET", param_id=pid("telemetry_divider"), value=1.0).name == "PARAM_VALUE"
    r = bike.request("PARAM_SET", param_id=pid("loop_rate_hz"), value=1000.0)
    assert r.name == "ERROR" and r.code == E["OUT_OF_RANGE"]
    assert bike.request("PARAM_SET", param_id=pid("telemetry_divider"), value=5.0).name == "PARAM_VALUE"
    assert bike.request("PARAM_SET", param_id=pid("loop_rate_hz"), value=1000.0).name == "PARAM_VALUE"
    r = bike.request("PARAM_SET", param_id=pid("telemetry_divider"), value=1.0)
    assert r.name == "ERROR" and r.code == E["OUT_OF_RANGE"]
    assert bike.request("PARAM_SET", param_id=pid("loop_rate_hz"), value=500.0).name == "PARAM_VALUE"
    bike.calibrate()
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    r = bike.request("PARAM_SET", param_id=pid("loop_rate_hz"), value=250.0)   # not live
    assert r.name == "ERROR" and r.code == E["BAD_STATE"]
    r = bike.request("PARAM_SAVE")
    assert r.name == "ERROR" and r.code == E["BAD_STATE"]


def test_param_get_all(bike):
    bike.boot()
    bike.take()
    bike.send("PARAM_GET", param_id=255)
    vals = []
    n = len(SCHEMA.params)
    for _ in range(200):                                 # the pty delivers on wall time: wait for all
        bike.ticks(1)
        vals += bike.take("PARAM_VALUE")
        if len(vals) >= n:
            break
    assert [m.param_id for m in vals] == list(range(n))
    assert [m.value for m in vals][:3] == pytest.approx([40.0, 0.001, 1.0])


def test_parameters_persist_across_reset(bike_fw, tmp_path):
    ee = tmp_path / "ee.bin"
    with Bike(bike_fw.elf, eeprom_file=ee) as b:
        b.boot()
        assert b.request("PARAM_SET", param_id=pid("pid_kp"), value=55.5).name == "PARAM_VALUE"
        assert b.request("PARAM_SET", param_id=pid("loop_rate_hz"), value=250.0).name == "PARAM_VALUE"
        assert b.request("PARAM_SAVE").name == "ACK"
    with Bike(bike_fw.elf, eeprom_file=ee) as b:
        v = b.boot()
        assert v.param_source == SCHEMA.enums["param_source"]["EEPROM"] and v.loop_rate_hz == 250
        assert b.request("PARAM_GET", param_id=pid("pid_kp")).value == pytest.approx(55.5)
        assert not b.last_telemetry().status & PARAMS_DEFAULTS
    # one flipped bit in the stored values: CRC fails, defaults, and the firmware says so
    data = bytearray(ee.read_bytes())
    data[10] ^= 0x01
    ee.write_bytes(bytes(data))
    with Bike(bike_fw.elf, eeprom_file=ee) as b:
        v = b.boot()
        assert v.param_source == SCHEMA.enums["param_source"]["DEFAULTS_CORRUPT"] and v.loop_rate_hz == 1000
        t = b.last_telemetry()
        assert t.faults & F["EEPROM_FALLBACK"] and t.status & PARAMS_DEFAULTS
        assert b.request("PARAM_GET", param_id=pid("pid_kp")).value == 40.0
    # an image of another schema (its hash in the header differs): older version, defaults, said so
    data[10] ^= 0x01
    data[4] ^= 0x01                                      # header: magic(2) layout(1) count(1) hash(4)
    ee.write_bytes(bytes(data))
    with Bike(bike_fw.elf, eeprom_file=ee) as b:
        v = b.boot()
        assert v.param_source == SCHEMA.enums["param_source"]["DEFAULTS_OLD_VERSION"] and v.loop_rate_hz == 1000
        assert b.last_telemetry().faults & F["EEPROM_FALLBACK"]


def test_garbage_is_counted_never_obeyed(bike):
    bike.calibrate()
    good = encode("COMMAND", seq=1, command="ARM")
    bad = bytearray(good)
    bad[5] ^= 0xFF
    bike.ser.write(bytes(bad) + bytes(range(1, 200)) + b"\x00" + b"\x05\x00")
    for _ in range(200):
        bike.ticks(5)
        t = bike.last_telemetry()
        if t.rx_rejected >= 2:
            break
    assert t.rx_rejected >= 2 and not t.status & ARMED
    assert bike.uno.motor()[0] == 0.0


# ---------------------------------------------------------------- stack and load
def test_stack_headroom_and_load(bike):
    armed_bike(bike)
    bike.send("PARAM_GET", param_id=255)
    bike.send("CONSEQUENTS_GET", group=255)
    bike.seconds(0.5)
    prof = bike.uno.profile()
    assert prof["stack"]["free"] >= 400, prof["stack"]   # the worst case: test_firmware_stack.py
    regions = prof["regions"]
    assert regions["2"]["count"] > 0 and regions["3"]["count"] > 0 and regions["4"]["count"] > 0
    assert len(bike.take("CONSEQUENTS")) == 3


# ---------------------------------------------------------------- HIL build
def hil_exchange(b, k, ay=0, gx=0, encoder=0, temp=-1500, **extra):
    """One lockstep HIL tick as the simulator does it: HIL_SENSOR out, run until its HIL_ACTUATOR."""
    b.send("HIL_SENSOR", tick=k, accel=[0, ay, 16384], temp=temp, gyro=[gx, 0, 0], encoder=encoder, **extra)
    deadline = time.monotonic() + 5.0
    n = 0
    while n < 200 or time.monotonic() < deadline:  # the pty delivers on wall time: a loaded host is late
        # after 200 steps (50 ms simulated) only short ones: waiting for the pty must not run the
        # firmware's clock into its HIL link timeout
        b.ticks(1, cycles=4000 if n < 200 else 200)
        n += 1
        acts = b.take("HIL_ACTUATOR")
        if acts:
            assert [a.tick for a in acts] == [k]          # exactly one reply, to this frame
            return acts[0]
    raise AssertionError(f"no HIL_ACTUATOR for tick {k}")


def test_hil_lockstep_frames(hil_fw):
    with Bike(hil_fw.elf) as b:
        v = b.boot()
        assert v.variant == 1
        b.take()
        acts = [hil_exchange(b, k, ay=(k % 7) - 3, gx=(k % 5) - 2, temp=-1500 + k % 3) for k in range(300)]
        assert all(a.duty == 0 for a in acts)                 # disarmed
        assert acts[-1].status & CALIBRATED
        assert b.request("COMMAND", command="ARM").name == "ACK"
        acts = [hil_exchange(b, k, ay=k % 5, gx=k % 3, encoder=40) for k in range(300, 320)]
        assert acts[-1].duty > 0 and acts[-1].direction == 0 and acts[-1].status & ARMED
        assert b.uno.motor()[0] == 0.0                         # HIL never drives the pins
        assert b.last_telemetry().rx_rejected == 0
        # link loss while armed: HIL_TIMEOUT (200 ms) disarms
        b.ticks(150)
        r = b.request("PARAM_GET", param_id=0)                 # the link still answers
        assert r.name == "PARAM_VALUE"
        b.send("HIL_SENSOR", tick=999, accel=[0, 0, 16384], temp=-1, gyro=[1, 0, 0], encoder=40)
        a = b.wait_for("HIL_ACTUATOR")
        assert a.duty == 0 and not a.status & ARMED and a.status & FAULT_LATCHED


def test_hil_fault_injection(hil_fw):
    with Bike(hil_fw.elf) as b:
        b.boot()
        for k in range(300):
            hil_exchange(b, k, ay=k % 7, gx=k % 5)
        assert b.request("COMMAND", command="ARM").name == "ACK"
        b.send("HIL_SENSOR", tick=300, accel=[0, 1, 16384], temp=-1, gyro=[1, 0, 0], encoder=40,
               fault_inject="IMU_NACK")
        a = b.wait_for("HIL_ACTUATOR")
        assert a.duty == 0 and not a.status & ARMED


def test_hil_motor_off_in_the_tick_of_the_fault(hil_fw):
    """Lockstep makes it exact: the HIL_ACTUATOR answering the sensor frame in which a fault is found
    already has duty 0; every one before it drove the motor."""
    def run_until_fault(b, k, **frame):
        acts = []
        while True:
            a = hil_exchange(b, k, gx=k % 5, encoder=40, **frame)
            k += 1
            acts.append(a)
            if a.status & FAULT_LATCHED:
                return k, acts
            assert len(acts) < 200

    with Bike(hil_fw.elf) as b:
        b.boot()
        for k in range(300):
            hil_exchange(b, k, ay=k % 7, gx=k % 5)
        assert b.request("COMMAND", command="ARM").name == "ACK"
        k, acts = run_until_fault(b, 300, ay=28377)          # 60 deg of roll (ay / az = tan 60 deg)
        assert len(acts) > 1
        assert acts[-1].duty == 0 and not acts[-1].status & ARMED
        assert all(a.duty > 0 and a.status & ARMED for a in acts[:-1])
        for k in range(k, k + 300):                          # back upright, still: clear and arm again
            hil_exchange(b, k, ay=k % 7, gx=k % 5)
        assert b.request("COMMAND", command="CLEAR_FAULTS").name == "ACK"
        assert b.request("COMMAND", command="ARM").name == "ACK"
        hil_exchange(b, k + 1, ay=3, encoder=40)
        k, acts = run_until_fault(b, k + 2, ay=3, fault_inject="IMU_FROZEN")   # stale after 20 ms
        # exactly: the Nth identical burst in a row latches IMU_STALE in its own tick, N = imu_timeout_ms at the
        # loop rate (docs/firmware.md, IMU): 20 ms at 500 Hz = 10 frames, the 10th answered with duty 0
        stale_ticks = SCHEMA.param("imu_timeout_ms").default * 500 // 1000
        assert len(acts) == stale_ticks == 10
        assert acts[-1].duty == 0 and all(a.duty > 0 for a in acts[:-1])
        fc = fault_counts(b)
        assert fc.counts[fault_index("FALL")] == 1 and fc.counts[fault_index("IMU_STALE")] == 1


def test_repeated_overruns_disarm(bike):
    """At 1000 Hz with the whole fuzzy tick on every tick (outer_decimation 1), all 9 rules firing (wide
    memberships), the compensated accelerometer roll and TELEMETRY at 500 Hz, the steps (about 19k cycles on
    average, measured) overrun their 16k-cycle period: max_overruns (10) in a row while armed latch
    OVERRUNS and stop the motor."""
    bike.calibrate()
    for name, v in (("telemetry_divider", 2.0), ("loop_rate_hz", 1000.0), ("outer_decimation", 1.0), ("mf_e_slope", 0.5),
                    ("mf_e_sigma", 4.0), ("mf_de_slope", 0.5), ("mf_de_sigma", 4.0), ("speed_mps", 2.778),
                    ("imu_height_m", 0.4)):
        assert bike.request("PARAM_SET", param_id=pid(name), value=v).name == "PARAM_VALUE"
    t = bike.until(lambda t: t.overruns > 20)
    assert t.overruns > 20 and not t.faults & F["OVERRUNS"]       # disarmed: counted, not a fault
    assert bike.request("COMMAND", command="ARM").name == "ACK"
    bike.encoder = 40
    bike.ticks(30)
    t = bike.until(lambda t: t.faults & F["OVERRUNS"])
    assert t.faults & F["OVERRUNS"] and not t.status & ARMED
    assert bike.uno.motor()[0] == 0.0
