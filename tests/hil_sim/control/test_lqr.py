"""LQR on the paper's bike: exact ZOH, stabilizing gains, steady-turn feed-forward, validation."""
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from hil_sim.control import LQRBalance, ParameterError, design_lqr, steady_state, zoh

from paper_bike import K1, K2, V_10KMH, state_space

SPEEDS = [5 / 3.6, V_10KMH, 20 / 3.6]


def test_zoh_matches_scipy_cont2discrete():
    A, B = state_space(V_10KMH)
    Ad, Bd = zoh(A, B, 0.01)
    Ad2, Bd2, *_ = scipy.signal.cont2discrete((A, B, np.eye(4), np.zeros((4, 2))), 0.01, method="zoh")
    np.testing.assert_allclose(Ad, Ad2, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(Bd, Bd2, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("v", SPEEDS)
@pytest.mark.parametrize("dt", [0.001, 0.01, 0.02])
def test_closed_loop_eigenvalues_inside_unit_circle(v, dt):
    A, B = state_space(v)
    ctrl = LQRBalance(A, B[:, 1], dt)
    assert ctrl.K.shape == (1, 4)
    assert np.max(np.abs(ctrl.closed_loop_eigenvalues())) < 1.0
    if v < 2.0:  # 5 km/h: the open loop is unstable (weave pole in the right half plane)
        assert np.max(np.abs(np.linalg.eigvals(ctrl.Ad))) > 1.0


def test_gain_satisfies_the_riccati_equation():
    A, B = state_space(V_10KMH)
    Q, R = np.diag([10.0, 1.0, 0.5, 0.1]), 2.0
    K = design_lqr(A, B[:, 1], 0.01, Q, R)
    Ad, Bd = zoh(A, B[:, 1], 0.01)
    X = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    residual = Ad.T @ X @ Ad - X - Ad.T @ X @ Bd @ K + Q
    assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(X))


def test_steady_state_is_the_steady_turn():
    A, B = state_space(V_10KMH)
    x_ss, u_ss = steady_state(A, B[:, 1], 0.1)
    np.testing.assert_allclose(A @ x_ss + B[:, 1] * u_ss, 0.0, atol=1e-12)
    K = K1 + V_10KMH ** 2 * K2
    delta_ss = -K[0, 0] / K[0, 1] * 0.1          # roll row of eq 1 in a steady turn
    np.testing.assert_allclose(x_ss, [0.1, delta_ss, 0.0, 0.0], atol=1e-12)
    assert u_ss == pytest.approx(K[1, 0] * 0.1 + K[1, 1] * delta_ss)


def simulate(ctrl, A, B, phi0, phi_ref, t_end):
    Ad, Bd = zoh(A, B, ctrl.dt_s)
    x = np.array([phi0, 0.0, 0.0, 0.0])
    us = []
    for _ in range(int(round(t_end / ctrl.dt_s))):
        u = ctrl.step(x, phi_ref)
        us.append(u)
        x = Ad @ x + Bd[:, 1] * u
    return x, np.array(us)


def test_balances_from_minus_15_deg_and_tracks_a_roll_reference():
    A, B = state_space(V_10KMH)
    ctrl = LQRBalance(A, B[:, 1], 0.01, torque_limit_Nm=2.5)
    x, us = simulate(ctrl, A, B, np.radians(-15), 0.0, 5.0)
    assert np.max(np.abs(x)) < 1e-4 and np.max(np.abs(us)) <= 2.5
    x, _ = simulate(ctrl, A, B, 0.0, np.radians(5), 6.0)
    assert x[0] == pytest.approx(np.radians(5), abs=1e-5)
    x_ss, u_ss = ctrl.feedforward(np.radians(5))
    np.testing.assert_allclose(x, x_ss, atol=1e-5)
    assert ctrl.step(x_ss, np.radians(5)) == pytest.approx(u_ss)


def test_without_feedforward_a_roll_reference_is_missed():
    # The feed-forward matters: regulating to [phi_ref, 0, 0, 0] with no u_ss settles elsewhere.
    A, B = state_space(V_10KMH)
    ctrl = LQRBalance(A, B[:, 1], 0.01)
    Ad, Bd = zoh(A, B, 0.01)
    x = np.zeros(4)
    target = np.array([np.radians(5), 0, 0, 0])
    for _ in range(600):
        x = Ad @ x + Bd[:, 1] * float(-(ctrl.K @ (x - target))[0])
    assert abs(x[0] - np.radians(5)) > np.radians(0.5)


@pytest.mark.parametrize("kwargs, name", [
    ({"dt_s": 0.0}, "dt_s"), ({"Q": np.eye(3)}, "Q"), ({"Q": -np.eye(4)}, "Q"), ({"R": 0.0}, "R"),
    ({"R": float("nan")}, "R"), ({"torque_limit_Nm": -1.0}, "torque_limit_Nm"),
])
def test_bad_parameters(kwargs, name):
    A, B = state_space(V_10KMH)
    args = {"dt_s": 0.01, **kwargs}
    with pytest.raises(ParameterError, match=name):
        LQRBalance(A, B[:, 1], **args)


def test_bad_inputs():
    A, B = state_space(V_10KMH)
    with pytest.raises(ParameterError, match="B_steer"):
        design_lqr(A, np.ones(3), 0.01, np.eye(4), 1.0)
    with pytest.raises(ParameterError, match="A"):
        design_lqr(np.full((4, 4), np.nan), B[:, 1], 0.01, np.eye(4), 1.0)
    ctrl = LQRBalance(A, B[:, 1], 0.01)
    with pytest.raises(ParameterError, match="x_hat"):
        ctrl.step([0.0, 0.0, 0.0])
    with pytest.raises(ParameterError, match="x_hat"):
        ctrl.step([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(ParameterError, match="phi_ref_rad"):
        ctrl.step([0.0] * 4, np.inf)


@pytest.mark.parametrize("name", ["paper", "benchmark"])
def test_for_bike_uses_the_project_plant(name):
    from hil_sim.bikes import get_bike
    from hil_sim.plant import state_space as plant_state_space

    ctrl = LQRBalance.for_bike(get_bike(name), 10 / 3.6, 0.01)
    assert np.max(np.abs(ctrl.closed_loop_eigenvalues())) < 1.0
    if name == "paper":  # the project's plant is eq 1 with the paper's matrices: same design as here
        A, B = state_space(V_10KMH)
        np.testing.assert_allclose(plant_state_space(get_bike(name), V_10KMH)[0], A, rtol=1e-12)
        np.testing.assert_allclose(ctrl.K, LQRBalance(A, B[:, 1], 0.01).K, rtol=1e-9)
