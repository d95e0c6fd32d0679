import math

import numpy as np
import pytest

from hil_sim.bikes import get_bike
from hil_sim.motor import DCMotor
from hil_sim.plant import Bicycle, capsize_speed, eigenvalues, state_space, weave_speed, zoh

# Meijaard et al. 2007, Table 2: v -> eigenvalues (castering, capsize, weave pair).
TABLE2 = {
    0: [-5.53094371765393, -3.13164324790656, 3.13164324790656, 5.53094371765393],
    4: [-12.15861426576447, -1.42944427361326, 0.41325331521125 - 3.07910818603206j,
        0.41325331521125 + 3.07910818603206j],
    5: [-14.07838969279822, -0.32286642900409, -0.77534188219585 - 4.46486771378823j,
        -0.77534188219585 + 4.46486771378823j],
    10: [-24.62459635017404, 0.16105338653172, -3.72016840437287 - 10.90681139476287j,
         -3.72016840437287 + 10.90681139476287j],
}
# Table 2 weave pairs and capsize roots at further speeds.
TABLE2_WEAVE = {2: 2.68234517512745 + 1.68066296590675j, 3: 1.70675605663975 + 2.31582447384325j,
                6: -1.52644486584142 + 5.87673060598709j, 8: -2.69348683581097 + 8.46037971396931j}
TABLE2_CAPSIZE = {2: -3.07158645641514, 3: -2.63366137253667, 6: -0.00406690076970, 8: 0.14327879765713}


@pytest.mark.parametrize("v", sorted(TABLE2))
def test_benchmark_eigenvalues_table2(v):
    np.testing.assert_allclose(eigenvalues(get_bike("benchmark"), v), np.sort_complex(TABLE2[v]),
                               rtol=0, atol=1e-10)


@pytest.mark.parametrize("v", sorted(TABLE2_WEAVE))
def test_benchmark_weave_and_capsize_table2(v):
    ev = eigenvalues(get_bike("benchmark"), v)
    w = ev[np.argmax(ev.imag)]
    assert abs(w - TABLE2_WEAVE[v]) < 1e-10
    real = ev[np.abs(ev.imag) < 1e-12].real
    assert np.min(np.abs(real - TABLE2_CAPSIZE[v])) < 1e-10


def test_benchmark_critical_speeds():
    b = get_bike("benchmark")
    assert weave_speed(b) == pytest.approx(4.292382536, abs=1e-9)
    assert capsize_speed(b) == pytest.approx(6.024262015, abs=1e-9)


def test_paper_bike_eigenvalues_from_design_notes():
    p = get_bike("paper")
    ev10 = eigenvalues(p, 10 / 3.6)
    weave = ev10[np.argmax(ev10.imag)]
    assert weave.real == pytest.approx(-0.04, abs=0.005) and weave.imag == pytest.approx(4.9, abs=0.05)
    ev5 = eigenvalues(p, 5 / 3.6)
    unstable = ev5[np.argmax(ev5.real)]
    assert unstable.real == pytest.approx(3.1, abs=0.05) and abs(unstable.imag) == pytest.approx(2.0, abs=0.05)
    # stable window of the paper bike: 2.76 .. 5.71 m/s (10 km/h is only just inside)
    assert weave_speed(p) == pytest.approx(2.7629, abs=1e-3)
    assert capsize_speed(p) == pytest.approx(5.7135, abs=1e-3)


def test_absent_critical_speed_is_none():
    p = get_bike("paper")
    assert weave_speed(p, v_max=2.0) is None
    assert capsize_speed(p, v_max=5.0) is None


def test_state_space_shapes_and_input_matrix():
    b = get_bike("paper")
    A, B = state_space(b, 2.0)
    assert A.shape == (4, 4) and B.shape == (4, 2)
    np.testing.assert_allclose(B[2:], np.linalg.inv(b.M))
    with pytest.raises(ValueError, match="speed"):
        state_space(b, -1.0)
    with pytest.raises(ValueError, match="speed"):
        state_space(b, float("nan"))


def test_zoh_matches_closed_form_double_integrator():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    Ad, Bd = zoh(A, B, 0.1)
    np.testing.assert_allclose(Ad, [[1, 0.1], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(Bd, [[0.005], [0.1]], atol=1e-15)
    with pytest.raises(ValueError, match="time step"):
        zoh(A, B, 0.0)


# --- independent reference: the raw equations, fine explicit RK4 ----------------------------------------
def _rk4(f, y, t_end, h):
    n = int(round(t_end / h))
    for _ in range(n):
        k1 = f(y)
        k2 = f(y + 0.5 * h * k1)
        k3 = f(y + 0.5 * h * k2)
        k4 = f(y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def _reference(bike, v, y0, torque_of, ticks, dt, h, extra_inertia=0.0):
    """y = [phi, delta, phid, deltad, pid_int, psi, x, y, torque_int]; torque_of(y, cmd) -> steer torque;
    ticks: list of (cmd, roll) held per tick."""
    M = np.array(bike.M, dtype=float)
    M[1, 1] += extra_inertia
    K = bike.K1 + v * v * bike.K2
    C = v * bike.C1
    lam, w, c = bike.steer_axis_tilt_rad, bike.wheelbase_m, bike.trail_m
    y = np.array(y0, dtype=float)
    out = []
    for cmd, roll in ticks:
        def f(s, cmd=cmd, roll=roll):
            q, qd = s[0:2], s[2:4]
            T = torque_of(s, cmd)
            qdd = np.linalg.solve(M, np.array([roll, T]) - C @ qd - K @ q)
            psid = (v * s[1] + c * s[3]) * math.cos(lam) / w
            return np.array([qd[0], qd[1], qdd[0], qdd[1], cmd - s[1], psid,
                             v * math.cos(s[5]), v * math.sin(s[5]), T])
        y0_t = y[8]
        y = _rk4(f, y, dt, h)
        out.append((y.copy(), (y[8] - y0_t) / dt, torque_of(y, cmd)))
    return out


def _compare(bk, ref_rows, steps):
    for (y, mean_T, end_T), got in zip(ref_rows, steps):
        s, res = got
        np.testing.assert_allclose(s[:4], y[:4], rtol=1e-8, atol=1e-10)
        assert s[4] == pytest.approx(y[5], abs=1e-10)          # psi
        assert s[5] == pytest.approx(y[6], abs=1e-9)           # x
        assert s[6] == pytest.approx(y[7], abs=1e-9)           # y
        assert res.mean_Nm == pytest.approx(mean_T, rel=1e-7, abs=1e-8)
        assert res.end_Nm == pytest.approx(end_T, rel=1e-7, abs=1e-8)


def _snap(bk):
    return np.array([bk.phi_rad, bk.delta_rad, bk.phi_dot_rad_s, bk.delta_dot_rad_s, bk.psi_rad, bk.x_m, bk.y_m])


def test_step_pid_is_exact_against_fine_rk4():
    """The paper's PID 300/100/200 with a 10 ms hold: the exact step agrees with RK4 at h = 10 us."""
    bike, v, dt = get_bike("paper"), 10 / 3.6, 0.01
    rng = np.random.default_rng(1)
    ticks = [(0.05 * math.sin(0.7 * k) + 0.02 * rng.standard_normal(), 0.3 * rng.standard_normal())
             for k in range(20)]
    kp, ki, kd = 300.0, 100.0, 200.0
    y0 = [math.radians(-15), 0.01, 0.1, -0.2, 0.0, 0.05, 0.0, 0.0, 0.0]
    ref = _reference(bike, v, y0, lambda s, cmd: kp * (cmd - s[1]) + ki * s[4] - kd * s[3], ticks, dt, 1e-5)
    bk = Bicycle(bike, v, phi_rad=y0[0], delta_rad=y0[1], phi_dot_rad_s=y0[2], delta_dot_rad_s=y0[3], psi_rad=0.05)
    got = []
    for cmd, roll in ticks:
        r = bk.step_pid(dt, cmd, kp, ki, kd, roll_torque_Nm=roll)
        got.append((_snap(bk), r))
    _compare(bk, ref, got)
    assert bk.time_s == pytest.approx(0.2)


def test_paper_pid_step_is_stable_where_explicit_euler_is_not():
    """The stiff inner loop: its fast pole would need h < 2/|lambda| for explicit Euler, far below 10 ms;
    the exact step maps it inside the unit circle and tracks a held steer reference."""
    bike, v = get_bike("paper"), 10 / 3.6
    bk = Bicycle(bike, v)
    bk.step_pid(0.01, 0.0, 300, 100, 200)
    d = next(iter(bk._cache.values()))
    lam = np.linalg.eigvals(d.F[:5, :5])
    fast = lam[np.argmin(lam.real)]
    assert fast.real < -1000          # stiff: Euler needs h < 2 ms, RK4 h < 2.8 ms
    assert abs(1 + 0.001 * fast) > 1 or abs(1 + 0.01 * fast) > 1
    z = np.linalg.eigvals(d.Phi[:5, :5])
    np.testing.assert_allclose(np.sort(np.abs(z)), np.sort(np.abs(np.exp(lam * 0.01))), rtol=1e-9, atol=1e-12)
    # and nothing blows up over a long run at 10 ms (the free roll falls, but only at its slow rate)
    bk = Bicycle(bike, v)
    for _ in range(100):
        bk.step_pid(0.01, 0.05, 300, 100, 200)
    assert 0.0 < bk.delta_rad < 0.06 and abs(bk.steer_torque_end_Nm) < 100


def test_step_motor_is_exact_against_fine_rk4():
    bike, v, dt = get_bike("paper"), 10 / 3.6, 0.01
    motor = DCMotor(supply_V=12.0)
    volts = [motor.voltage(d, k % 2) for k, d in enumerate([0.2, 0.5, 1.0, 0.0, 0.8, 0.3, 0.6, 0.9, 0.1, 0.4])]
    ticks = [(V, 0.1) for V in volts]
    kv, b = motor.torque_per_volt_NmV, motor.damping_Nms
    y0 = [0.1, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0]
    ref = _reference(bike, v, y0, lambda s, V: kv * V - b * s[3], ticks, dt, 1e-5,
                     extra_inertia=motor.reflected_inertia_kgm2)
    bk = Bicycle(bike, v, phi_rad=0.1, delta_dot_rad_s=0.5)
    got = []
    for V, roll in ticks:
        r = bk.step_motor(dt, V, motor, roll_torque_Nm=roll)
        got.append((_snap(bk), r))
    _compare(bk, ref, got)


def test_step_torque_with_damping_against_fine_rk4_and_path():
    bike, v, dt = get_bike("benchmark"), 5.0, 0.02
    ticks = [(2.0 * math.cos(0.4 * k), 5.0 if k < 3 else 0.0) for k in range(25)]
    y0 = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    ref = _reference(bike, v, y0, lambda s, T: T - 3.0 * s[3], ticks, dt, 5e-5, extra_inertia=0.01)
    bk = Bicycle(bike, v)
    got = []
    for T, roll in ticks:
        r = bk.step(dt, steer_torque_Nm=T, roll_torque_Nm=roll, steer_damping_Nms=3.0,
                    extra_steer_inertia_kgm2=0.01)
        got.append((_snap(bk), r))
    _compare(bk, ref, got)
    assert bk.x_m == pytest.approx(v * bk.time_s, rel=1e-2)  # travelled forward about v t


def test_free_bike_within_stable_window_decays():
    bk = Bicycle(get_bike("benchmark"), 5.0, phi_dot_rad_s=0.5)
    for _ in range(2000):  # capsize decays at only 0.32 /s at 5 m/s
        bk.step(0.01)
    assert abs(bk.phi_rad) < 1e-3 and abs(bk.delta_rad) < 1e-3


def test_set_speed_and_cache():
    bk = Bicycle(get_bike("paper"), 2.0)
    bk.step(0.01)
    bk.set_speed(3.0)
    bk.step(0.01)
    bk.step(0.01)
    assert len(bk._cache) == 2
    with pytest.raises(ValueError, match="speed"):
        bk.set_speed(-2)
    with pytest.raises(ValueError, match="time step"):
        bk.step(0.0)
    with pytest.raises(ValueError, match="steer_torque_Nm"):
        bk.step(0.01, steer_torque_Nm=float("nan"))


def test_accelerations_and_lateral_accel():
    bike = get_bike("paper")
    bk = Bicycle(bike, 3.0, phi_rad=0.1, delta_rad=0.05)
    A, B = state_space(bike, 3.0)
    qdd = A[2:4] @ bk.state
    assert bk.phi_ddot_rad_s2 == pytest.approx(qdd[0])
    bk.step(0.01, steer_torque_Nm=0.4)
    A, B = state_space(bike, 3.0)
    qdd = A[2:4] @ bk.state + B[2:4] @ np.array([0.0, 0.4])
    assert bk.phi_ddot_rad_s2 == pytest.approx(qdd[0], rel=1e-12)
    assert bk.delta_ddot_rad_s2 == pytest.approx(qdd[1], rel=1e-12)
    psid = (3.0 * bk.delta_rad + bike.trail_m * bk.delta_dot_rad_s) * math.cos(bike.steer_axis_tilt_rad) / bike.wheelbase_m
    assert bk.yaw_rate_rad_s == pytest.approx(psid)
    assert bk.lateral_accel_mps2() == pytest.approx(3.0 * psid + bike.imu_height_m * qdd[0])
