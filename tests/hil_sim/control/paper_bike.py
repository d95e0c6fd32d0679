"""The paper's small bike (eq 4-7) and a crude closed loop for the controller tests.

Kept in the tests on purpose: the project's plant is hil_sim.plant (written separately); these tests
must not depend on it, and building A, B from eq 1 here is a few lines.
"""
import numpy as np
import scipy.linalg

M = np.array([[1.43, 0.18], [0.18, 0.08]])
C = np.array([[0.0, 2.34], [-0.32, 0.42]])
K1 = np.array([[-32.53, -4.3], [-4.3, -1.6]])
K2 = np.array([[0.0, 4.3], [0.0, 0.6]])
V_10KMH = 10.0 / 3.6


def state_space(v, mass_scale=1.0):
    """Continuous A (4x4), B (4x2) of eq 1 for x = [phi, delta, phi_dot, delta_dot], u = [T_phi, T_delta]."""
    Mi = np.linalg.inv(M * mass_scale)
    A = np.zeros((4, 4))
    A[:2, 2:] = np.eye(2)
    A[2:, :2] = -Mi @ (K1 + v * v * K2)
    A[2:, 2:] = -Mi @ (v * C)
    B = np.zeros((4, 2))
    B[2:, :] = Mi
    return A, B


def pid_loop_matrices(v, dt, kp=300.0, ki=100.0, kd=200.0):
    """Exact ZOH of the bike + a continuous steer PID (derivative on measurement), delta_ref held.

    Augmented state [phi, delta, phi_dot, delta_dot, integral of (delta_ref - delta)];
    torque = kp (dref - delta) + ki * integral - kd * delta_dot.
    """
    A, B = state_space(v)
    b = B[:, 1]
    Aa = np.zeros((5, 5))
    Aa[:4, :4] = A
    Aa[:4, 1] -= kp * b
    Aa[:4, 3] -= kd * b
    Aa[:4, 4] += ki * b
    Aa[4, 1] = -1.0
    Ba = np.zeros((5, 1))
    Ba[:4, 0] = kp * b
    Ba[4, 0] = 1.0
    aug = np.zeros((6, 6))
    aug[:5, :5] = Aa
    aug[:5, 5:] = Ba
    E = scipy.linalg.expm(aug * dt)
    return E[:5, :5], E[:5, 5]


def run_fuzzy(ctrl, phi0_deg=-15.0, v=V_10KMH, dt=0.01, t_end=5.0, phi_ref=lambda t: 0.0):
    """Outer fuzzy tick = dt; returns (t, phi, delta_ref) arrays. Stops early if |phi| > 60 deg."""
    Ad, Bd = pid_loop_matrices(v, dt)
    x = np.zeros(5)
    x[0] = np.radians(phi0_deg)
    ts, phis, drefs = [], [], []
    for k in range(int(round(t_end / dt))):
        t = k * dt
        dref = ctrl.step(phi_ref(t), x[0])
        ts.append(t)
        phis.append(x[0])
        drefs.append(dref)
        if abs(x[0]) > np.radians(60.0):
            break
        x = Ad @ x + Bd * dref
    return np.array(ts), np.array(phis), np.array(drefs)
