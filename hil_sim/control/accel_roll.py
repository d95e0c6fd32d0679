"""Roll from the accelerometer of a moving, steering bicycle: the lateral acceleration compensated.

A steering bike's frame point at height h accelerates sideways by a = v psi' + h phi'' (the turn and the
roll acceleration), so the chip (X forward, Y left, Z up) reads, in g (hil_sim.sensors.MPU6050Model):

    ay = sin(phi) - A cos(phi),   az = cos(phi) + A sin(phi),   A = a / g

and atan2(ay, az) is off by atan(A): tens of degrees while a bike recovers from a lean. Rotating the
measured vector back removes it exactly:

    ay + A az = (1 + A^2) sin(phi),   az - A ay = (1 + A^2) cos(phi)
    phi_acc = atan2(ay + A az, az - A ay)

A comes from the gyro and two parameters, since the firmware has no speed sensor:
- yaw rate from the Z gyro: gz = -psi' cos(phi), so psi' = -gz sec(phi_prev), phi_prev the filtered roll
  of the previous step (sec ~ 1 + x^2/2, the same in fixed point: 1.5 % low at 30 deg, 7.5 % at 45 deg, where
  the bike is falling anyway);
- `speed_mps` (live parameter: the rider/host knows the speed) and `imu_height_m`;
- the roll acceleration h phi'' as the difference of successive X-gyro rates over dt, unfiltered
  (imu_height_m = 0 turns the term off): the Kalman filter downstream averages its noise, and any low-pass
  lags it (bench1, estimate error RMS: 0.05 deg unfiltered, 0.6 deg with a 10 ms low-pass, 2.2 deg with
  20 ms; docs/controllers.md). Speed and height both 0: the plain atan2(ay, az).

`AccelRoll` is the double-precision reference of firmware/core/accel_roll_q.{h,cpp}, step for step.
"""
import math

from hil_sim.control import ParameterError, _finite

G_MPS2 = 9.80665            # the chip's g (hil_sim.sensors.G0_MPS2)
SEC_PHI_LIMIT_RAD = 0.8     # |phi_prev| is clamped here before the secant series (46 deg; the bike is down)
DEG = math.pi / 180.0


def sec_series(phi_rad: float) -> float:
    """1/cos(phi) as 1 + x^2/2 with x clamped to +-SEC_PHI_LIMIT_RAD (the firmware's form)."""
    x = max(-SEC_PHI_LIMIT_RAD, min(SEC_PHI_LIMIT_RAD, phi_rad))
    return 1.0 + 0.5 * x * x


def compensated_roll_rad(ay, az, a_over_g):
    """atan2(ay + A az, az - A ay): the roll with the lateral acceleration A (in g) removed."""
    return math.atan2(ay + a_over_g * az, az - a_over_g * ay)


class AccelRoll:
    """Compensated accelerometer roll, one call per loop tick.

    update(ay, az, gx_dps, gz_dps, phi_prev_rad, dt_s) -> roll in degrees (the Kalman filter's measurement).
    ay, az in any common unit (raw counts); gx, gz bias-corrected rates in deg/s.
    """

    def __init__(self, speed_mps=0.0, imu_height_m=0.0):
        self.set_speed(speed_mps)
        self.set_imu_height(imu_height_m)
        self.reset()

    def set_speed(self, v):
        v = _finite("speed_mps", v)
        if not 0.0 <= v <= 20.0:
            raise ParameterError(f"speed_mps must be in [0, 20] m/s, got {v}")
        self.speed_mps = v

    def set_imu_height(self, h):
        h = _finite("imu_height_m", h)
        if not 0.0 <= h <= 2.0:
            raise ParameterError(f"imu_height_m must be in [0, 2] m, got {h}")
        self.imu_height_m = h

    def reset(self):
        """Forget the previous rate (the next step has no roll-acceleration term)."""
        self.prev_gx_dps = None
        self.phi_ddot_rad_s2 = 0.0
        self.a_over_g = 0.0

    def update(self, ay, az, gx_dps, gz_dps, phi_prev_rad, dt_s):
        if self.speed_mps == 0.0 and self.imu_height_m == 0.0:
            self.a_over_g = 0.0
            return math.degrees(math.atan2(ay, az))
        yaw_rate = -gz_dps * DEG * sec_series(phi_prev_rad)
        a = self.speed_mps * yaw_rate
        if self.prev_gx_dps is not None:
            self.phi_ddot_rad_s2 = (gx_dps - self.prev_gx_dps) * DEG / dt_s
            a += self.imu_height_m * self.phi_ddot_rad_s2
        self.prev_gx_dps = gx_dps
        self.a_over_g = a / G_MPS2
        return math.degrees(compensated_roll_rad(ay, az, self.a_over_g))
