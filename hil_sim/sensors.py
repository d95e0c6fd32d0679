"""Sensor models producing what the chips produce: MPU6050 raw counts and a quadrature encoder's count.

Every random draw comes from the numpy Generator passed in, so a seed reproduces a run exactly.

MPU6050 mounting (docs/architecture.md): chip X forward, Y left, Z up. With roll phi (right lean
positive), at rest ay = +g sin(phi), az = +g cos(phi) and gx = +phi_dot. Figures from the MPU-6000/6050
product specification rev 3.4: accel 16384 LSB/g (+-2 g), noise 400 ug/sqrt(Hz); gyro 131 LSB/(deg/s)
(+-250 deg/s), noise 0.005 deg/s/sqrt(Hz); temperature 340 LSB/degC, 36.53 degC at 0 counts; DLPF table
(register 0x1A).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

G0_MPS2 = 9.80665                 # the chip's "g"
ACCEL_LSB_PER_G = 16384.0         # AFS_SEL = 0, +-2 g
GYRO_LSB_PER_DPS = 131.0          # FS_SEL = 0, +-250 deg/s
TEMP_LSB_PER_C = 340.0
TEMP_OFFSET_C = 36.53
ACCEL_NOISE_G_PER_RTHZ = 400e-6
GYRO_NOISE_DPS_PER_RTHZ = 0.005
INT16_MIN, INT16_MAX = -32768, 32767

#: DLPF_CFG -> (accelerometer bandwidth Hz, gyroscope bandwidth Hz). 0 is the paper's 260/256 Hz.
DLPF_BANDWIDTH_HZ = {0: (260.0, 256.0), 1: (184.0, 188.0), 2: (94.0, 98.0), 3: (44.0, 42.0),
                     4: (21.0, 20.0), 5: (10.0, 10.0), 6: (5.0, 5.0)}


# --- counts <-> SI (what the controller side uses) ----------------------------------------------------
def accel_counts_to_mps2(counts) -> float | np.ndarray:
    return np.asarray(counts, dtype=float) * (G0_MPS2 / ACCEL_LSB_PER_G)


def gyro_counts_to_rad_s(counts) -> float | np.ndarray:
    return np.asarray(counts, dtype=float) * (math.pi / 180.0 / GYRO_LSB_PER_DPS)


def gyro_counts_to_dps(counts) -> float | np.ndarray:
    return np.asarray(counts, dtype=float) / GYRO_LSB_PER_DPS


def temp_counts_to_C(counts) -> float | np.ndarray:
    return np.asarray(counts, dtype=float) / TEMP_LSB_PER_C + TEMP_OFFSET_C


def accel_roll_rad(ay_counts, az_counts) -> float:
    """Roll from the accelerometer as the controller computes it: atan2(ay, az) (right lean positive)."""
    return math.atan2(float(ay_counts), float(az_counts))


def _to_int16(x: float) -> int:
    """Round to nearest and saturate: the chip's output registers clip, they do not wrap."""
    if not math.isfinite(x):
        return INT16_MAX if x > 0 else INT16_MIN
    return int(min(INT16_MAX, max(INT16_MIN, round(x))))


class MPU6050Model:
    """Raw int16 counts from the true motion of the bike's frame.

    Per axis: a first-order low-pass with the DLPF bandwidth (the chip's digital filter, approximated),
    white noise from the datasheet density filtered by the same low-pass (an exact Ornstein-Uhlenbeck
    discretization, so its sampled variance is right at any dt: density^2 * (pi/2) * bandwidth), a gyro
    bias (drawn at start-up unless given) that random-walks, and saturation. noise_scale multiplies all
    of the noise, the bias and its drift (0 = ideal chip).
    """

    def __init__(self, rng: np.random.Generator, dlpf_cfg: int = 0, noise_scale: float = 1.0,
                 gyro_bias_dps: tuple[float, float, float] | None = None, gyro_bias_sigma_dps: float = 2.0,
                 gyro_bias_walk_dps_rt_s: float = 0.005, temperature_C: float = 25.0):
        if not isinstance(rng, np.random.Generator):
            raise TypeError("MPU6050Model needs a numpy.random.Generator (np.random.default_rng(seed))")
        if dlpf_cfg not in DLPF_BANDWIDTH_HZ:
            raise ValueError(f"DLPF_CFG must be 0..6, got {dlpf_cfg!r}")
        if not (math.isfinite(noise_scale) and noise_scale >= 0):
            raise ValueError(f"noise_scale must be >= 0, got {noise_scale!r}")
        self.rng = rng
        self.dlpf_cfg = dlpf_cfg
        self.noise_scale = float(noise_scale)
        self.accel_bw_hz, self.gyro_bw_hz = DLPF_BANDWIDTH_HZ[dlpf_cfg]
        self.gyro_bias_walk_dps_rt_s = float(gyro_bias_walk_dps_rt_s)
        self.temperature_C = float(temperature_C)
        if gyro_bias_dps is None:
            bias = rng.normal(0.0, gyro_bias_sigma_dps, 3)
        else:
            bias = np.array(gyro_bias_dps, dtype=float)
            if bias.shape != (3,):
                raise ValueError("gyro_bias_dps must have three values (x, y, z)")
        self._bias = (bias * self.noise_scale).tolist()
        # sampled noise standard deviations (SI-like: g and deg/s)
        self._accel_sigma_g = ACCEL_NOISE_G_PER_RTHZ * math.sqrt(math.pi / 2 * self.accel_bw_hz)
        self._gyro_sigma_dps = GYRO_NOISE_DPS_PER_RTHZ * math.sqrt(math.pi / 2 * self.gyro_bw_hz)
        self._filt = None               # low-passed true signal: ax, ay, az (g), gx, gy, gz (deg/s)
        self._noise = [0.0] * 6         # OU noise states, same units
        self._consts = {}               # dt_s -> _step_constants

    @property
    def accel_noise_sigma_g(self) -> float:
        return self._accel_sigma_g * self.noise_scale

    @property
    def gyro_noise_sigma_dps(self) -> float:
        return self._gyro_sigma_dps * self.noise_scale

    @staticmethod
    def true_signals(phi_rad: float, phi_dot_rad_s: float, yaw_rate_rad_s: float = 0.0,
                     lateral_accel_mps2: float = 0.0) -> np.ndarray:
        """Noise-free specific force (g) and rate (deg/s) along chip X, Y, Z.

        Ground frame x forward, y right, z down; the frame point accelerates a_right to the right (v psi_dot
        + h phi_ddot). Specific force f = a - g: (0, a_right, -g). Chip Y (left) = (0, -cos phi, -sin phi),
        chip Z (up) = (0, sin phi, -cos phi). Rate: (phi_dot, 0, psi_dot) in the ground frame (steady speed,
        no pitch)."""
        s, c = math.sin(phi_rad), math.cos(phi_rad)
        a = lateral_accel_mps2
        ay = (G0_MPS2 * s - a * c) / G0_MPS2
        az = (G0_MPS2 * c + a * s) / G0_MPS2
        d = 180.0 / math.pi
        return np.array([0.0, ay, az, phi_dot_rad_s * d, -yaw_rate_rad_s * s * d, -yaw_rate_rad_s * c * d])

    def _step_constants(self, dt_s: float):
        """Per-axis filter factor a = exp(-dt/tau), and the noise gain sqrt(1 - a^2) * sigma, for a step of
        dt_s (cached: a run steps at one or two periods; computed as numpy arrays, as they always were)."""
        k = self._consts.get(dt_s)
        if k is None:
            tau = np.array([1 / (2 * math.pi * self.accel_bw_hz)] * 3 + [1 / (2 * math.pi * self.gyro_bw_hz)] * 3)
            a = np.exp(-dt_s / tau)
            sig = np.array([self._accel_sigma_g] * 3 + [self._gyro_sigma_dps] * 3) * self.noise_scale
            k = (a.tolist(), (1 - a).tolist(), (np.sqrt(1 - a * a) * sig).tolist(),
                 self.gyro_bias_walk_dps_rt_s * self.noise_scale * math.sqrt(dt_s))
            self._consts[dt_s] = k
        return k

    def sample(self, phi_rad: float, phi_dot_rad_s: float, yaw_rate_rad_s: float = 0.0,
               lateral_accel_mps2: float = 0.0, *, dt_s: float) -> tuple[int, int, int, int, int, int, int]:
        """Advance the filters, noise and bias by dt_s and return (ax, ay, az, temp, gx, gy, gz) counts,
        the register order of the 14-byte burst from 0x3B.

        Scalar arithmetic on Python floats, one axis at a time, with no array made per sample: the same
        operations in the same order as the array form (true_signals, then filt = a filt + (1 - a) truth,
        noise = a noise + sqrt(1 - a^2) sigma z), so the same bits, at a fraction of the cost (it runs every
        tick of every HIL run)."""
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        a, one_minus_a, gain, walk = self._step_constants(dt_s)
        # Python floats (numpy scalars from the plant are the same doubles, but slow in scalar arithmetic)
        phi_rad, phi_dot_rad_s, yaw_rate_rad_s = float(phi_rad), float(phi_dot_rad_s), float(yaw_rate_rad_s)
        acc = float(lateral_accel_mps2)
        s, c = math.sin(phi_rad), math.cos(phi_rad)
        d = 180.0 / math.pi
        truth = (0.0, (G0_MPS2 * s - acc * c) / G0_MPS2, (G0_MPS2 * c + acc * s) / G0_MPS2, phi_dot_rad_s * d,
                 -yaw_rate_rad_s * s * d, -yaw_rate_rad_s * c * d)
        filt = self._filt
        if filt is None:
            filt = list(truth)           # chip powered up in this attitude: filter settled
        else:
            filt = [a[i] * filt[i] + one_minus_a[i] * truth[i] for i in range(6)]
        self._filt = filt
        noise = self._noise
        if self.noise_scale > 0:
            z = self.rng.standard_normal(6).tolist()
            noise = [a[i] * noise[i] + gain[i] * z[i] for i in range(6)]
            self._noise = noise
            w = self.rng.standard_normal(3).tolist()
            self._bias = [self._bias[i] + walk * w[i] for i in range(3)]
        bias = self._bias
        ax, ay, az = (_to_int16((filt[i] + noise[i]) * ACCEL_LSB_PER_G) for i in range(3))
        gx, gy, gz = (_to_int16((filt[i] + noise[i] + bias[i - 3]) * GYRO_LSB_PER_DPS) for i in range(3, 6))
        temp = _to_int16((self.temperature_C - TEMP_OFFSET_C) * TEMP_LSB_PER_C)
        return ax, ay, az, temp, gx, gy, gz

    @property
    def gyro_bias_dps(self) -> np.ndarray:
        """The gyro biases now (deg/s, x y z): drawn at start-up, then random-walking."""
        return np.array(self._bias)

    def sample_bicycle(self, bicycle, dt_s: float) -> tuple[int, int, int, int, int, int, int]:
        """sample() from a hil_sim.plant.Bicycle's current state (IMU at the bike's imu_height_m)."""
        return self.sample(bicycle.phi_rad, bicycle.phi_dot_rad_s, bicycle.yaw_rate_rad_s,
                           bicycle.lateral_accel_mps2(), dt_s=dt_s)


# --- quadrature encoder ------------------------------------------------------------------------------
ENCODER_PPR = 200
ENCODER_COUNTS_PER_REV = 4 * ENCODER_PPR            # x4 decoding: every edge of A and B
ENCODER_COUNTS_PER_RAD = ENCODER_COUNTS_PER_REV / (2 * math.pi)
_GRAY = ((0, 0), (1, 0), (1, 1), (0, 1))            # count mod 4 -> (A, B); A leads B when counting up


@dataclass
class QuadratureEncoder:
    """A 200-pulse incremental encoder on the steering shaft (1:1), decoded x4: 800 counts/rev.

    count(delta) quantizes the steer angle: edges sit at fixed shaft positions; zero_phase (in counts,
    [0, 1)) is where delta = 0 falls between two edges. 0.5 (default) puts it mid-way, so the error is
    +-half a count either side. Positive (right) steer counts up with A leading B.
    """
    ppr: int = ENCODER_PPR
    zero_phase: float = 0.5

    def __post_init__(self):
        if not (isinstance(self.ppr, int) and self.ppr > 0):
            raise ValueError(f"encoder pulses per revolution must be a positive integer, got {self.ppr!r}")
        if not 0.0 <= self.zero_phase < 1.0:
            raise ValueError(f"zero_phase must be in [0, 1), got {self.zero_phase!r}")

    @property
    def counts_per_rev(self) -> int:
        return 4 * self.ppr

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev / (2 * math.pi)

    def count(self, delta_rad: float) -> int:
        if not math.isfinite(delta_rad):
            raise ValueError(f"steer angle must be finite, got {delta_rad!r}")
        return math.floor(delta_rad * self.counts_per_rad + self.zero_phase)

    def angle_rad(self, count: int) -> float:
        """The controller's reading of a count (the middle of its interval when zero_phase = 0.5)."""
        return count / self.counts_per_rad

    @staticmethod
    def phases(count: int) -> tuple[int, int]:
        """Levels (A, B) of the two channels at this count: the Gray sequence 00, 10, 11, 01, ..."""
        return _GRAY[count % 4]

    @staticmethod
    def decode(prev_ab: tuple[int, int], new_ab: tuple[int, int]) -> int:
        """Count change for one transition, as an x4 decoder sees it: +1, -1, 0 (no change); a double step
        (both channels changed) is a missed edge and raises ValueError."""
        i, j = _GRAY.index(tuple(prev_ab)), _GRAY.index(tuple(new_ab))
        d = (j - i) % 4
        if d == 2:
            raise ValueError(f"encoder jumped {prev_ab} -> {new_ab}: an edge was missed")
        return {0: 0, 1: 1, 3: -1}[d]
