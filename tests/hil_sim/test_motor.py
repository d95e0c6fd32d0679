import math

import pytest

from hil_sim.motor import DCMotor


def test_stall_and_no_load_figures():
    m = DCMotor()
    assert m.torque(24.0, 0.0) == pytest.approx(2.5)
    w0 = 130 * 2 * math.pi / 60
    assert m.torque(24.0, w0) == pytest.approx(0.0, abs=1e-12)
    assert m.free_speed_rad_s(24.0) == pytest.approx(w0)
    assert m.back_emf_V_s * w0 == pytest.approx(24.0)
    # torque-speed line: half speed, half torque
    assert m.torque(24.0, w0 / 2) == pytest.approx(1.25)


def test_supply_voltage_scales_stall_and_speed():
    m = DCMotor(supply_V=12.0)
    V = m.voltage(1.0, 1)
    assert V == 12.0
    assert m.torque(V, 0.0) == pytest.approx(1.25)
    assert m.free_speed_rad_s(V) == pytest.approx(65 * 2 * math.pi / 60)
    assert m.voltage(0.5, 1, supply_V=24.0) == pytest.approx(12.0)


def test_direction_and_duty():
    m = DCMotor()
    assert m.voltage(0.25, 1) == pytest.approx(6.0)
    assert m.voltage(0.25, 0) == pytest.approx(-6.0)
    assert m.voltage(0.0, 0) == 0.0
    # driven backwards at the no-load speed of the other direction: brake torque twice the stall
    assert m.torque(-24.0, 130 * 2 * math.pi / 60) == pytest.approx(-5.0)


@pytest.mark.parametrize("duty", [-0.01, 1.01, float("nan"), "half"])
def test_bad_duty(duty):
    with pytest.raises(ValueError, match="duty"):
        DCMotor().voltage(duty, 1)


@pytest.mark.parametrize("direction", [2, -1, 0.5, None])
def test_bad_direction(direction):
    with pytest.raises(ValueError, match="DIR"):
        DCMotor().voltage(0.5, direction)


def test_bad_parameters():
    with pytest.raises(ValueError, match="supply_V"):
        DCMotor(supply_V=0)
    with pytest.raises(ValueError, match="stall_torque_Nm"):
        DCMotor(stall_torque_Nm=-2.5)
    with pytest.raises(ValueError, match="reflected_inertia"):
        DCMotor(reflected_inertia_kgm2=-1.0)
