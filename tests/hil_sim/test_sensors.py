import math

import numpy as np
import pytest

from hil_sim.bikes import get_bike
from hil_sim.plant import Bicycle
from hil_sim.sensors import (ENCODER_COUNTS_PER_RAD, ENCODER_COUNTS_PER_REV, MPU6050Model, QuadratureEncoder,
                             accel_counts_to_mps2, accel_roll_rad, gyro_counts_to_dps, gyro_counts_to_rad_s,
                             temp_counts_to_C)


def ideal():
    return MPU6050Model(np.random.default_rng(0), noise_scale=0.0)


def test_scales_at_rest_and_mounting_signs():
    imu = ideal()
    ax, ay, az, temp, gx, gy, gz = imu.sample(0.0, 0.0, dt_s=0.01)
    assert (ax, ay, az) == (0, 0, 16384)
    assert (gx, gy, gz) == (0, 0, 0)
    assert temp_counts_to_C(temp) == pytest.approx(25.0, abs=0.01)
    phi = math.radians(10)
    imu = ideal()
    ax, ay, az, temp, gx, gy, gz = imu.sample(phi, math.radians(20), dt_s=0.01)
    assert ay == round(16384 * math.sin(phi)) and az == round(16384 * math.cos(phi))
    assert gx == round(131 * 20)
    assert accel_roll_rad(ay, az) == pytest.approx(phi, abs=1e-4)
    assert gyro_counts_to_dps(gx) == pytest.approx(20.0)
    assert gyro_counts_to_rad_s(gx) == pytest.approx(math.radians(20))
    assert accel_counts_to_mps2(az) == pytest.approx(9.80665 * math.cos(phi), abs=1e-3)


def test_coordinated_turn_hides_the_lean_from_the_accelerometer():
    phi = math.radians(15)
    a = 9.80665 * math.tan(phi)  # steady turn: lateral acceleration balancing the lean
    _, ay, az, _, _, _, _ = ideal().sample(phi, 0.0, 0.5, a, dt_s=0.01)
    assert ay == 0
    assert az == round(16384 / math.cos(phi))
    # turning right (psi_dot > 0, z down) is a negative rate about chip Z (up)
    *_, gz = ideal().sample(0.0, 0.0, math.radians(30), 0.0, dt_s=0.01)
    assert gz == -round(131 * 30)


def test_saturation_not_wrap():
    imu = ideal()
    out = imu.sample(0.0, math.radians(1000), 0.0, 50.0, dt_s=0.01)
    ax, ay, az, temp, gx, gy, gz = out
    assert gx == 32767
    assert ay == -32768
    out = ideal().sample(0.0, math.radians(-1000), dt_s=0.01)
    assert out[4] == -32768
    assert all(isinstance(v, int) for v in out)


def test_determinism_with_seed():
    def run(seed):
        imu = MPU6050Model(np.random.default_rng(seed))
        return [imu.sample(0.1 * math.sin(k / 10), 0.2, dt_s=0.01) for k in range(200)]
    assert run(5) == run(5)
    assert run(5) != run(6)


def test_noise_level_matches_datasheet_density():
    imu = MPU6050Model(np.random.default_rng(3), dlpf_cfg=0, gyro_bias_dps=(0, 0, 0), gyro_bias_walk_dps_rt_s=0.0)
    s = np.array([imu.sample(0.0, 0.0, dt_s=0.01) for _ in range(4000)], dtype=float)
    # 400 ug/rtHz over (pi/2) 260 Hz: 8.1 mg = 132 LSB; 0.005 dps/rtHz over (pi/2) 256 Hz: 0.1 dps = 13 LSB
    assert np.std(s[:, 1]) == pytest.approx(400e-6 * math.sqrt(math.pi / 2 * 260) * 16384, rel=0.05)
    assert np.std(s[:, 4]) == pytest.approx(0.005 * math.sqrt(math.pi / 2 * 256) * 131, rel=0.05)
    # a narrower DLPF lowers the noise
    imu6 = MPU6050Model(np.random.default_rng(3), dlpf_cfg=6, gyro_bias_dps=(0, 0, 0), gyro_bias_walk_dps_rt_s=0.0)
    s6 = np.array([imu6.sample(0.0, 0.0, dt_s=0.01) for _ in range(4000)], dtype=float)
    assert np.std(s6[:, 4]) < 0.3 * np.std(s[:, 4])


def test_gyro_bias_and_drift():
    imu = MPU6050Model(np.random.default_rng(1), gyro_bias_dps=(1.5, 0, 0), gyro_bias_walk_dps_rt_s=0.0)
    gx = np.mean([imu.sample(0.0, 0.0, dt_s=0.01)[4] for _ in range(2000)])
    assert gx / 131 == pytest.approx(1.5, abs=0.02)
    imu = MPU6050Model(np.random.default_rng(2), gyro_bias_dps=(0, 0, 0), gyro_bias_walk_dps_rt_s=0.5)
    for _ in range(1000):
        imu.sample(0.0, 0.0, dt_s=0.01)
    assert np.any(np.abs(imu.gyro_bias_dps) > 0.1)   # wandered (sigma 0.5 dps after 10 s)


def test_dlpf_lag():
    imu = MPU6050Model(np.random.default_rng(0), dlpf_cfg=6, noise_scale=0.0)
    imu.sample(0.0, 0.0, dt_s=0.001)
    gx = imu.sample(0.0, math.radians(100), dt_s=0.001)[4]
    expected = 100 * (1 - math.exp(-0.001 * 2 * math.pi * 5))
    assert gx == round(131 * expected)


def test_bad_arguments():
    with pytest.raises(ValueError, match="DLPF"):
        MPU6050Model(np.random.default_rng(0), dlpf_cfg=7)
    with pytest.raises(TypeError, match="Generator"):
        MPU6050Model(42)
    with pytest.raises(ValueError, match="dt_s"):
        ideal().sample(0.0, 0.0, dt_s=0.0)


def test_sample_from_bicycle():
    bk = Bicycle(get_bike("paper"), 2.8, phi_rad=math.radians(5))
    bk.step(0.01)
    out = ideal().sample_bicycle(bk, 0.01)
    truth = MPU6050Model.true_signals(bk.phi_rad, bk.phi_dot_rad_s, bk.yaw_rate_rad_s, bk.lateral_accel_mps2())
    assert out[1] == round(truth[1] * 16384) and out[4] == round(truth[3] * 131)


def test_encoder_counts_and_quantization():
    enc = QuadratureEncoder()
    assert ENCODER_COUNTS_PER_REV == 800 and enc.counts_per_rev == 800
    assert ENCODER_COUNTS_PER_RAD == pytest.approx(800 / (2 * math.pi))
    assert enc.count(0.0) == 0
    assert enc.count(2 * math.pi) == 800
    assert enc.count(-2 * math.pi) == -800
    step = 2 * math.pi / 800
    assert enc.count(0.49 * step) == 0 and enc.count(0.51 * step) == 1
    assert enc.count(-0.51 * step) == -1
    for d in np.linspace(-0.5, 0.5, 101):
        assert abs(enc.angle_rad(enc.count(d)) - d) <= step / 2 + 1e-15


def test_encoder_phases_decode_round_trip():
    enc = QuadratureEncoder()
    deltas = 0.2 * np.sin(np.linspace(0, 6, 3000))
    counts = [enc.count(d) for d in deltas]
    total, prev = counts[0], enc.phases(counts[0])
    for c in counts[1:]:
        ab = enc.phases(c)
        total += enc.decode(prev, ab)
        prev = ab
    assert total == counts[-1]
    # counting up: A leads B
    assert [enc.phases(c) for c in range(5)] == [(0, 0), (1, 0), (1, 1), (0, 1), (0, 0)]
    with pytest.raises(ValueError, match="missed"):
        enc.decode((0, 0), (1, 1))
