"""The compensated accelerometer roll against the sensor model's own kinematics (hil_sim.sensors)."""
import math

import numpy as np
import pytest

from hil_sim.control import ParameterError
from hil_sim.control.accel_roll import AccelRoll, compensated_roll_rad, sec_series
from hil_sim.sensors import G0_MPS2, MPU6050Model

DEG = math.pi / 180


@pytest.mark.parametrize("phi_deg", [-40.0, -18.0, 0.0, 7.0, 30.0])
@pytest.mark.parametrize("a_mps2", [-8.0, -1.0, 0.0, 3.0, 12.0])
def test_rotation_back_is_exact(phi_deg, a_mps2):
    f = MPU6050Model.true_signals(phi_deg * DEG, 0.0, 0.0, a_mps2)
    assert compensated_roll_rad(f[1], f[2], a_mps2 / G0_MPS2) == pytest.approx(phi_deg * DEG, abs=1e-12)
    if a_mps2:  # the plain atan2 is off by atan(A)
        assert abs(math.atan2(f[1], f[2]) - phi_deg * DEG) > 0.05


def test_secant_series():
    for deg, rel in ((0, 1e-12), (10, 2e-4), (20, 4e-3), (30, 1.6e-2)):
        assert sec_series(deg * DEG) == pytest.approx(1 / math.cos(deg * DEG), rel=rel)
    assert sec_series(2.0) == sec_series(0.8)  # clamped: flat beyond 46 deg


def test_yaw_term_from_the_z_gyro():
    """A steady turn: psi_dot from gz = -psi_dot cos(phi), a = v psi_dot; the roll comes back exactly
    up to the secant series."""
    v, psi_dot, phi = 2.778, 0.6, 15 * DEG
    f = MPU6050Model.true_signals(phi, 0.0, psi_dot, v * psi_dot)
    ar = AccelRoll(speed_mps=v, imu_height_m=0.4)
    for _ in range(3):  # constant rates: the roll-acceleration term stays 0
        got = ar.update(f[1], f[2], f[3], f[5], phi, 0.002)
    assert got == pytest.approx(15.0, abs=0.05)   # the secant series is 0.5 % low at 15 deg
    assert math.degrees(math.atan2(f[1], f[2])) == pytest.approx(15.0 - math.degrees(math.atan(v * psi_dot / G0_MPS2)),
                                                                 abs=1e-9)


def test_roll_acceleration_term_follows_a_ramp_of_the_roll_rate():
    """phi_ddot constant: the gyro difference over dt is it, and the roll is exact from the second step."""
    h, phi_ddot, dt = 0.4, 3.0, 0.002
    ar = AccelRoll(speed_mps=0.0, imu_height_m=h)
    for k in range(3):
        phi = 5 * DEG
        f = MPU6050Model.true_signals(phi, phi_ddot * k * dt, 0.0, h * phi_ddot)
        got = ar.update(f[1], f[2], f[3], f[5], phi, dt)
    assert ar.phi_ddot_rad_s2 == pytest.approx(phi_ddot, rel=1e-9)
    assert got == pytest.approx(5.0, abs=1e-6)


def test_off_is_the_plain_atan2():
    ar = AccelRoll()
    assert ar.update(1000, 16000, 5.0, 7.0, 0.3, 0.002) == pytest.approx(math.degrees(math.atan2(1000, 16000)))


@pytest.mark.parametrize("setter, bad", [("set_speed", -1.0), ("set_speed", float("nan")), ("set_speed", 25.0),
                                         ("set_imu_height", 3.0), ("set_imu_height", -0.1)])
def test_bad_parameters_are_rejected_and_not_stored(setter, bad):
    ar = AccelRoll(speed_mps=2.0, imu_height_m=0.4)
    before = (ar.speed_mps, ar.imu_height_m)
    with pytest.raises(ParameterError):
        getattr(ar, setter)(bad)
    assert (ar.speed_mps, ar.imu_height_m) == before
