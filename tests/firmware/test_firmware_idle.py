"""The idle sleep (docs/firmware.md, "The control tick"): with nothing to do the bike firmware's loop sleeps in
idle mode (SMCR = SE, SM = idle) and every interrupt that brings work wakes it; the ticks, the IMU bursts and
the telemetry go on as before, and the virtual UNO skips the sleeping cycles (docs/vuno.md, "Sleep and the run
step")."""
import pytest

from bikectl.protocol import SCHEMA
from firmware_vuno import Bike, build_firmware

SMCR = 0x53
F = SCHEMA.enums["fault"]


@pytest.fixture(scope="module")
def bike_fw(tmp_path_factory):
    return build_firmware("uno", tmp_path_factory.mktemp("fw_idle"))


def test_the_loop_sleeps_between_ticks_and_keeps_them(bike_fw, tmp_path):
    with Bike(bike_fw.elf, eeprom_file=tmp_path / "eeprom.bin") as b:
        b.boot()
        b.calibrate()
        p0, bursts0 = b.uno.profile(), b.uno.mpu_registers()["bursts"]
        b.seconds(1.0)
        p, bursts = b.uno.profile(), b.uno.mpu_registers()["bursts"]
        assert b.uno.peek(SMCR, 1) == b"\x01"              # idle mode, SE set
        slept = (p["sleep_cycles"] - p0["sleep_cycles"]) / (p["cycles"] - p0["cycles"])
        print(f"asleep {slept:.1%} of the second, awake_load {p['awake_load']:.3f}, cpu_load {p['cpu_load']:.3f}")
        # the control step is about half of each 2 ms tick; the rest, less the interrupts, is sleep
        assert 0.25 < slept < 1 - p["cpu_load"]
        assert bursts - bursts0 == 500                      # one IMU burst per tick: no tick lost
        t = b.last_telemetry()
        assert t.status & SCHEMA.enums["status"]["CALIBRATED"] and not t.faults & F["OVERRUNS"]
