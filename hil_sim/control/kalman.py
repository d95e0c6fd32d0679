"""Two-state roll / gyro-bias Kalman filter of the paper (eq 25-36).

State ``x = [angle_deg, bias_dps]``; input the gyro rate (deg/s); measurement the accelerometer roll
(deg); time step in seconds. Units are degrees because the paper's Q = diag(0.001, 0.003) and
R = 0.03 were tuned in degrees (they are the TKJ Electronics Arduino ``Kalman.cpp`` values).

Two implementations of the same filter:

- :class:`KalmanRoll` is the scalar form the firmware runs (the TKJ form). It keeps the ``dt*P11``
  and ``-P10`` terms of the covariance prediction and updates P from saved copies: ports that drop
  either are wrong, and the tests check this form against the matrix form below.
- :class:`KalmanRollMatrix` is eq 30-36 written literally with F, B, H and Q*dt (eq 28).
"""
import math

import numpy as np

from hil_sim.control import ParameterError, _finite, _positive

Q_ANGLE = 0.001   # process noise of the angle, per second (eq 28, Q_phi)
Q_BIAS = 0.003    # process noise of the gyro bias, per second (eq 28, Q_phi_b)
R_MEASURE = 0.03  # variance of the accelerometer roll (eq 29), deg^2


def roll_from_accel(ay, az):
    """Roll angle in **radians** from the accelerometer's Y and Z readings (any common unit).

    Chip axes: X forward, Y left, Z up. The accelerometer measures the specific force, +g upward at
    rest. When the bike leans right by phi (Meijaard: phi > 0 to the right) the chip's Y axis (left)
    tilts upward, so ay = g sin(phi) and az = g cos(phi): atan2(ay, az) = phi with the project's sign.
    Multiply by 180/pi (``math.degrees``) before feeding :class:`KalmanRoll`, which works in degrees.
    """
    ay = _finite("ay", ay)
    az = _finite("az", az)
    return math.atan2(ay, az)


def _check_step(new_angle_deg, new_rate_dps, dt_s):
    return (_finite("new_angle_deg", new_angle_deg), _finite("new_rate_dps", new_rate_dps),
            _positive("dt_s", dt_s))


class KalmanRoll:
    """Scalar (TKJ) form of eq 25-36: the form the firmware implements, line for line.

    ``P`` starts at zeros (as in TKJ), so the first step's gain is driven by the process noise only.
    """

    def __init__(self, q_angle=Q_ANGLE, q_bias=Q_BIAS, r_measure=R_MEASURE):
        self.q_angle = _positive("q_angle", q_angle)
        self.q_bias = _positive("q_bias", q_bias)
        self.r_measure = _positive("r_measure", r_measure)
        self.reset()

    def reset(self, angle_deg=0.0):
        """Angle to ``angle_deg``, bias and covariance to zero."""
        self.angle_deg = _finite("angle_deg", angle_deg)
        self.bias_dps = 0.0
        self.P = [[0.0, 0.0], [0.0, 0.0]]
        self._rate = 0.0

    def set_angle(self, angle_deg):
        """Set the starting angle (e.g. the first accelerometer roll); bias and P are kept."""
        self.angle_deg = _finite("angle_deg", angle_deg)

    @property
    def rate_dps(self):
        """Bias-corrected rate of the last step (deg/s)."""
        return self._rate

    def step(self, new_angle_deg, new_rate_dps, dt_s):
        """One predict + update; returns the filtered angle (deg)."""
        new_angle_deg, new_rate_dps, dt = _check_step(new_angle_deg, new_rate_dps, dt_s)
        P = self.P
        # Predict (eq 31, 33): x = F x + B u, P = F P F^T + Q dt, expanded.
        rate = new_rate_dps - self.bias_dps
        self._rate = rate
        self.angle_deg += dt * rate
        P[0][0] += dt * (dt * P[1][1] - P[0][1] - P[1][0] + self.q_angle)
        P[0][1] -= dt * P[1][1]
        P[1][0] -= dt * P[1][1]
        P[1][1] += self.q_bias * dt
        # Update (eq 30, 32, 34, 35, 36). H = [1 0], so S and K need only column 0 of P.
        S = P[0][0] + self.r_measure
        K0 = P[0][0] / S
        K1 = P[1][0] / S
        y = new_angle_deg - self.angle_deg
        self.angle_deg += K0 * y
        self.bias_dps += K1 * y
        # P = (I - K H) P, from copies of row 0 taken before it is overwritten.
        P00t = P[0][0]
        P01t = P[0][1]
        P[0][0] -= K0 * P00t
        P[0][1] -= K0 * P01t
        P[1][0] -= K1 * P00t
        P[1][1] -= K1 * P01t
        return self.angle_deg


class KalmanRollMatrix:
    """Eq 30-36 written literally with numpy matrices (the check on :class:`KalmanRoll`)."""

    H = np.array([[1.0, 0.0]])

    def __init__(self, q_angle=Q_ANGLE, q_bias=Q_BIAS, r_measure=R_MEASURE):
        self.Qc = np.diag([_positive("q_angle", q_angle), _positive("q_bias", q_bias)])
        self.R = _positive("r_measure", r_measure)
        self.reset()

    def reset(self, angle_deg=0.0):
        self.x = np.array([_finite("angle_deg", angle_deg), 0.0])
        self.P = np.zeros((2, 2))

    def set_angle(self, angle_deg):
        self.x[0] = _finite("angle_deg", angle_deg)

    @property
    def angle_deg(self):
        return float(self.x[0])

    @property
    def bias_dps(self):
        return float(self.x[1])

    def step(self, new_angle_deg, new_rate_dps, dt_s):
        z, u, dt = _check_step(new_angle_deg, new_rate_dps, dt_s)
        F = np.array([[1.0, -dt], [0.0, 1.0]])
        B = np.array([dt, 0.0])
        Qk = self.Qc * dt                                   # eq 28
        x_prior = F @ self.x + B * u                        # eq 31
        P_prior = F @ self.P @ F.T + Qk                     # eq 33
        S = (self.H @ P_prior @ self.H.T)[0, 0] + self.R    # eq 34
        K = (P_prior @ self.H.T)[:, 0] / S                  # eq 32
        y = z - (self.H @ x_prior)[0]                       # eq 35
        self.x = x_prior + K * y                            # eq 30
        self.P = (np.eye(2) - np.outer(K, self.H[0])) @ P_prior  # eq 36
        return float(self.x[0])


__all__ = ["KalmanRoll", "KalmanRollMatrix", "roll_from_accel", "Q_ANGLE", "Q_BIAS", "R_MEASURE",
           "ParameterError"]
