"""The accelerometer-roll compensation and the bench table in the bike firmware, on the virtual UNO:
a steady turn read through the real firmware (MPU6050 driver, calibration, ControlStep, TELEMETRY)."""
import math

import pytest

from bikectl.protocol import SCHEMA
from firmware_vuno import LSB_G, TICK_CYCLES, Bike, build_firmware
from hil_sim.control.fuzzy import BENCH_CONSEQUENTS
from hil_sim.sensors import GYRO_LSB_PER_DPS, MPU6050Model

pytestmark = pytest.mark.vuno


@pytest.fixture(scope="module")
def bike_fw(tmp_path_factory):
    return build_firmware("uno", tmp_path_factory.mktemp("fw_comp"))


def turning_imu(bike, phi_deg, yaw_rate_rad_s, speed_mps):
    """Raw words of a bike in a steady turn (hil_sim.sensors' kinematics), with a little noise."""
    f = MPU6050Model.true_signals(math.radians(phi_deg), 0.0, yaw_rate_rad_s, speed_mps * yaw_rate_rad_s)
    r = bike.rng.randint
    return (r(-8, 8), int(round(f[1] * LSB_G)) + r(-8, 8), int(round(f[2] * LSB_G)) + r(-8, 8), -1500 + r(-3, 3),
            20 + r(-3, 3), int(round(f[4] * GYRO_LSB_PER_DPS)) + r(-3, 3),
            int(round(f[5] * GYRO_LSB_PER_DPS)) + r(-3, 3))


def run_turn(bike, seconds, **turn):
    for _ in range(int(seconds * 500)):
        bike.last_step = bike.uno.step(TICK_CYCLES, imu=turning_imu(bike, **turn), encoder=0)
        bike._read()
    return bike.last_telemetry()


def test_steady_turn_roll_with_and_without_the_compensation(bike_fw, tmp_path):
    v, psi_dot, phi = 10 / 3.6, 0.5, 10.0
    plain = phi - math.degrees(math.atan(v * psi_dot / 9.80665))      # what atan2(ay, az) reads: 1.9 deg
    with Bike(bike_fw.elf, eeprom_file=tmp_path / "e.bin") as bike:
        bike.calibrate()                                   # still: gyro X and Z biases
        t = run_turn(bike, 2.0, phi_deg=phi, yaw_rate_rad_s=psi_dot, speed_mps=v)
        assert t.phi_deg == pytest.approx(phi, abs=0.5)    # defaults: speed 2.778 m/s, IMU at 0.4 m
        for name in ("speed_mps", "imu_height_m"):
            assert bike.request("PARAM_SET", param_id=SCHEMA.param(name).id, value=0.0).name == "PARAM_VALUE"
        t = run_turn(bike, 2.0, phi_deg=phi, yaw_rate_rad_s=psi_dot, speed_mps=v)
        assert t.phi_deg == pytest.approx(plain, abs=0.5)  # off: the paper's plain accelerometer roll


def test_speed_is_live_height_is_not_and_both_are_checked(bike_fw, tmp_path):
    E = SCHEMA.enums["error"]
    with Bike(bike_fw.elf, eeprom_file=tmp_path / "e.bin") as bike:
        bike.calibrate()
        r = bike.request("PARAM_SET", param_id=SCHEMA.param("speed_mps").id, value=25.0)
        assert r.name == "ERROR" and r.code == E["OUT_OF_RANGE"]
        assert bike.request("COMMAND", command="ARM").name == "ACK"
        assert bike.request("PARAM_SET", param_id=SCHEMA.param("speed_mps").id, value=1.5).name == "PARAM_VALUE"
        r = bike.request("PARAM_SET", param_id=SCHEMA.param("imu_height_m").id, value=0.5)
        assert r.name == "ERROR" and r.code == E["BAD_STATE"]


def test_firmware_starts_from_the_bench_table(bike_fw, tmp_path):
    with Bike(bike_fw.elf, eeprom_file=tmp_path / "e.bin") as bike:
        bike.boot()
        bike.take()
        bike.send("CONSEQUENTS_GET", group=255)
        frames = []
        for _ in range(100):
            bike.ticks(1)
            frames += bike.take("CONSEQUENTS")
            if len(frames) >= 3:
                break
        table = [frame.a[3 * i: 3 * i + 3] for frame in sorted(frames, key=lambda f: f.group) for i in range(3)]
        # abs 1e-3: the critic already adapts a little in the disarmed boot ticks (a0 moves by ~1e-5)
        assert table == [pytest.approx(list(row), abs=1e-3) for row in BENCH_CONSEQUENTS]
