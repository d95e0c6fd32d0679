"""AccelRollQ (firmware/core/accel_roll_q.*) against the double reference hil_sim.control.accel_roll."""
import math

import numpy as np
import pytest

from hil_sim import fixed_core
from hil_sim.control.accel_roll import AccelRoll
from hil_sim.sensors import ACCEL_LSB_PER_G, GYRO_LSB_PER_DPS, MPU6050Model

DT = 0.002


def recovery_like_inputs(n=1500, seed=3):
    """Raw words of a bike swinging through +-25 deg and turning hard, with chip-like noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    phi = 0.45 * np.sin(2.5 * t) * np.exp(-0.3 * t)
    phi_dot = np.gradient(phi, DT)
    phi_ddot = np.gradient(phi_dot, DT)
    psi_dot = 1.2 * np.sin(1.7 * t + 0.4)
    v, h = 2.778, 0.4
    out = []
    for k in range(n):
        f = MPU6050Model.true_signals(phi[k], phi_dot[k], psi_dot[k], v * psi_dot[k] + h * phi_ddot[k])
        ay, az = (int(round(x * ACCEL_LSB_PER_G + rng.normal(0, 8))) for x in f[1:3])
        gx, gz = (int(round(x * GYRO_LSB_PER_DPS + rng.normal(0, 12))) for x in (f[3], f[5]))
        out.append((phi[k], ay, az, gx, gz))
    return out


@pytest.mark.parametrize("v, h", [(2.778, 0.4), (1.389, 1.0), (5.0, 0.0), (0.0, 0.4), (0.0, 0.0)])
def test_fixed_point_matches_the_double_reference(fxlib, v, h):
    ref = AccelRoll(v, h)
    fx = fixed_core.FixedAccelRoll(v, h, lib=fxlib)
    worst = worst_a = 0.0
    for phi, ay, az, gx, gz in recovery_like_inputs():
        gx_dps, gz_dps = gx / GYRO_LSB_PER_DPS, gz / GYRO_LSB_PER_DPS
        want = ref.update(ay, az, gx_dps, gz_dps, phi, DT)
        got = fx.update(ay, az, gx_dps, gz_dps, phi, DT)
        worst = max(worst, abs(got - want))
        worst_a = max(worst_a, abs(fx.a_over_g - ref.a_over_g))
    print(f"v={v} h={h}: max |fixed - double| {worst:.2e} deg, A {worst_a:.2e}")
    assert worst < 0.01      # deg: the atan2 table's own error is ~3e-3 deg
    assert worst_a < 1e-4


def test_rejected_parameters_store_nothing(fxlib):
    fx = fixed_core.FixedAccelRoll(2.0, 0.4, lib=fxlib)
    for bad in [(-1.0, 0.4), (2.0, 2.5), (25.0, 0.4), (float("nan"), 0.4), (2.0, float("inf"))]:
        with pytest.raises(fixed_core.FixedCoreError):
            fx.set_params(*bad)
    ref = AccelRoll(2.0, 0.4)
    for phi, ay, az, gx, gz in recovery_like_inputs(200):
        want = ref.update(ay, az, gx / GYRO_LSB_PER_DPS, gz / GYRO_LSB_PER_DPS, phi, DT)
        got = fx.update(ay, az, gx / GYRO_LSB_PER_DPS, gz / GYRO_LSB_PER_DPS, phi, DT)
    assert got == pytest.approx(want, abs=0.01)


def test_control_step_off_by_default_is_the_plain_atan2(fxlib):
    core = fixed_core.FixedCore(lib=fxlib)
    core.step(3000, 15000, 0, 0, 2000, gz=500)
    assert core.state["phi_acc_deg"] == pytest.approx(math.degrees(math.atan2(3000, 15000)), abs=0.005)
    core.set_speed(2.778)
    with pytest.raises(fixed_core.FixedCoreError):
        core.set_imu_height(-0.1)
    core.step(3000, 15000, 0, 0, 2000, gz=500)   # gz = +3.8 deg/s: turning left, A = -0.019
    assert core.state["phi_acc_deg"] == pytest.approx(math.degrees(math.atan2(3000, 15000)) - 1.1, abs=0.05)


def test_control_step_switches_back_to_the_plain_atan2(fxlib):
    """The step tests a flag the setters keep: speed and height back to 0 is the plain atan2 again,
    and a rejected value leaves the compensation as it was."""
    plain = math.degrees(math.atan2(3000, 15000))
    core = fixed_core.FixedCore(lib=fxlib)
    core.set_speed(2.778)
    core.step(3000, 15000, 0, 0, 2000, gz=500)
    assert abs(core.state["phi_acc_deg"] - plain) > 0.5
    core.set_speed(0.0)
    with pytest.raises(fixed_core.FixedCoreError):
        core.set_speed(float("nan"))
    core.step(3000, 15000, 0, 0, 2000, gz=500)
    assert core.state["phi_acc_deg"] == pytest.approx(plain, abs=0.005)
    core.set_imu_height(0.4)   # height alone switches it on (gx changes: a roll acceleration)
    core.step(3000, 15000, 0, 0, 2000, gz=500)
    core.step(3000, 15000, 2000, 0, 2000, gz=500)
    assert abs(core.state["phi_acc_deg"] - plain) > 0.5
