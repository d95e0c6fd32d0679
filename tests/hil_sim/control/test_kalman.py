"""KalmanRoll (scalar TKJ form) against a hand-computed step, against eq 30-36 in matrix form, and on a
real job: recovering a constant gyro bias."""
import math

import numpy as np
import pytest

from hil_sim.control import KalmanRoll, KalmanRollMatrix, ParameterError, roll_from_accel


def test_first_step_by_hand():
    # P = 0, angle = bias = 0; z = 10 deg, gyro = 2 deg/s, dt = 0.01 s.
    #   rate = 2, angle = 0.02
    #   P00 = dt*(0 - 0 - 0 + 0.001) = 1e-5, P01 = P10 = 0, P11 = 0.003*0.01 = 3e-5
    #   S = 1e-5 + 0.03 = 0.03001, K0 = 1e-5/0.03001 = 1/3001, K1 = 0
    #   y = 10 - 0.02 = 9.98, angle = 0.02 + 9.98/3001, bias = 0
    #   P00 = 1e-5 (1 - 1/3001) = 3e-2/3001, P01 = P10 = 0, P11 = 3e-5
    kf = KalmanRoll()
    angle = kf.step(10.0, 2.0, 0.01)
    assert angle == pytest.approx(0.02 + 9.98 / 3001, rel=1e-14)
    assert kf.bias_dps == 0.0
    assert kf.P[0][0] == pytest.approx(3e-2 / 3001, rel=1e-13)
    assert kf.P[0][1] == 0.0 and kf.P[1][0] == 0.0
    assert kf.P[1][1] == pytest.approx(3e-5, rel=1e-13)


def test_second_step_by_hand():
    # From the state after the first step, the cross terms appear: P01 = P10 = -dt*P11.
    kf = KalmanRoll()
    kf.step(10.0, 2.0, 0.01)
    a1 = 0.02 + 9.98 / 3001
    P00, P11, dt = 3e-2 / 3001, 3e-5, 0.01
    # predict
    angle = a1 + dt * 2.0
    p00 = P00 + dt * (dt * P11 + 0.001)
    p01 = p10 = -dt * P11
    p11 = P11 + 0.003 * dt
    # update
    S = p00 + 0.03
    k0, k1 = p00 / S, p10 / S
    y = 10.0 - angle
    exp_angle, exp_bias = angle + k0 * y, k1 * y
    exp_P = [[p00 - k0 * p00, p01 - k0 * p01], [p10 - k1 * p00, p11 - k1 * p01]]
    assert kf.step(10.0, 2.0, 0.01) == pytest.approx(exp_angle, rel=1e-14)
    assert kf.bias_dps == pytest.approx(exp_bias, rel=1e-12)
    # y > 0 (the accelerometer is ahead of the gyro's prediction) and K1 = P10/S < 0 (P10 = -dt P11):
    # the filter explains the gap by a smaller bias, i.e. a larger true rate.
    assert exp_bias < 0.0
    for i in range(2):
        for j in range(2):
            assert kf.P[i][j] == pytest.approx(exp_P[i][j], rel=1e-12, abs=1e-20)


def test_scalar_form_equals_matrix_form():
    rng = np.random.default_rng(1)
    a, b = KalmanRoll(), KalmanRollMatrix()
    a.set_angle(3.0)
    b.set_angle(3.0)
    for _ in range(3000):
        z = rng.normal(0.0, 5.0)
        w = rng.normal(0.0, 50.0)
        dt = rng.uniform(0.001, 0.05)
        assert a.step(z, w, dt) == pytest.approx(b.step(z, w, dt), rel=1e-9, abs=1e-9)
    assert a.bias_dps == pytest.approx(b.bias_dps, rel=1e-9, abs=1e-9)
    np.testing.assert_allclose(np.array(a.P), b.P, rtol=1e-9, atol=1e-15)


def test_common_port_mistake_is_detected():
    # A port that drops dt*P11 and -P10 in the P00 prediction drifts away from the equations: the
    # matrix-form comparison above must be able to see such a difference.
    class Broken(KalmanRoll):
        def step(self, z, w, dt):
            P = self.P
            rate = w - self.bias_dps
            self.angle_deg += dt * rate
            P[0][0] += dt * (-P[0][1] + self.q_angle)
            P[0][1] -= dt * P[1][1]
            P[1][0] -= dt * P[1][1]
            P[1][1] += self.q_bias * dt
            S = P[0][0] + self.r_measure
            K0, K1 = P[0][0] / S, P[1][0] / S
            y = z - self.angle_deg
            self.angle_deg += K0 * y
            self.bias_dps += K1 * y
            P00t, P01t = P[0][0], P[0][1]
            P[0][0] -= K0 * P00t
            P[0][1] -= K0 * P01t
            P[1][0] -= K1 * P00t
            P[1][1] -= K1 * P01t
            return self.angle_deg

    a, b = Broken(), KalmanRollMatrix()
    rng = np.random.default_rng(2)
    diff = 0.0
    for _ in range(2000):
        z, w = rng.normal(0, 5), rng.normal(0, 50)
        diff = max(diff, abs(a.step(z, w, 0.01) - b.step(z, w, 0.01)))
    assert diff > 1e-6


def test_recovers_gyro_bias_and_angle():
    # Bike held at 5 deg, gyro reading a constant 1.5 deg/s bias, accelerometer roll with noise.
    rng = np.random.default_rng(3)
    kf = KalmanRoll()
    kf.set_angle(0.0)
    for _ in range(6000):  # 60 s at 100 Hz
        kf.step(5.0 + rng.normal(0.0, math.sqrt(0.03)), 1.5 + rng.normal(0.0, 0.05), 0.01)
    assert kf.bias_dps == pytest.approx(1.5, abs=0.1)
    assert kf.angle_deg == pytest.approx(5.0, abs=0.15)
    assert kf.rate_dps == pytest.approx(0.0, abs=0.2)


def test_roll_from_accel_sign_and_value():
    phi = 0.3  # lean right
    assert roll_from_accel(math.sin(phi), math.cos(phi)) == pytest.approx(phi)
    assert roll_from_accel(-math.sin(phi) * 16384, math.cos(phi) * 16384) == pytest.approx(-phi)
    assert roll_from_accel(0.0, 1.0) == 0.0


@pytest.mark.parametrize("kwargs, name", [
    ({"q_angle": 0.0}, "q_angle"), ({"q_bias": float("nan")}, "q_bias"), ({"r_measure": -1.0}, "r_measure"),
])
def test_bad_parameters_are_rejected(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        KalmanRoll(**kwargs)
    with pytest.raises(ValueError, match=name):
        KalmanRollMatrix(**kwargs)


@pytest.mark.parametrize("args, name", [
    ((1.0, 0.0, 0.0), "dt_s"), ((1.0, 0.0, -0.01), "dt_s"), ((float("nan"), 0.0, 0.01), "new_angle_deg"),
    ((0.0, float("inf"), 0.01), "new_rate_dps"),
])
def test_bad_step_inputs_are_rejected_and_state_untouched(args, name):
    kf = KalmanRoll()
    kf.step(1.0, 0.5, 0.01)
    before = (kf.angle_deg, kf.bias_dps, [row[:] for row in kf.P])
    with pytest.raises(ParameterError, match=name):
        kf.step(*args)
    assert (kf.angle_deg, kf.bias_dps, kf.P) == before
