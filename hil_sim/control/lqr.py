"""Discrete LQR balance controller: the yardstick a control engineer would pick instead of fuzzy logic.

Plant: x' = A x + B_steer u, x = [phi, delta, phi_dot, delta_dot] (rad, rad/s), u = steer torque (N m),
from eq 1 (``hil_sim.plant.state_space(bike, v)`` gives A and B). The controller runs at a fixed
period dt and holds its torque between ticks, so it is designed on the exact zero-order-hold model
Ad = e^(A dt), Bd = int_0^dt e^(A s) ds B_steer (computed with one matrix exponential of the
augmented matrix [[A, B], [0, 0]]), with ``scipy.linalg.solve_discrete_are``.
"""
import numpy as np
import scipy.linalg

from hil_sim.control import ParameterError, _finite, _positive

STATE_NAMES = ("phi_rad", "delta_rad", "phi_dot_rad_s", "delta_dot_rad_s")

# Bryson's rule defaults: Q = diag(1/x_max^2), R = 1/u_max^2, with the largest roll, steer, roll rate
# and steer rate deviations and the torque we are prepared to accept (u_max = the bench motor's 2.5 N m
# stall torque).
DEFAULT_X_MAX = (np.radians(5.0), np.radians(20.0), np.radians(60.0), np.radians(200.0))
DEFAULT_U_MAX_NM = 2.5


def _matrix(name, value, shape):
    try:
        m = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a numeric matrix") from None
    if m.shape != shape:
        raise ParameterError(f"{name} must have shape {shape}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ParameterError(f"{name} must be finite")
    return m


def _plant(A, B_steer):
    A = np.array(A, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ParameterError(f"A must be a square matrix, got shape {A.shape}")
    n = A.shape[0]
    A = _matrix("A", A, (n, n))
    B = _matrix("B_steer", np.reshape(np.asarray(B_steer, dtype=float), (-1, 1)), (n, 1))
    return A, B


def zoh(A, B, dt_s):
    """Exact zero-order-hold discretization: returns (Ad, Bd)."""
    dt = _positive("dt_s", dt_s)
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = scipy.linalg.expm(aug * dt)
    return E[:n, :n], E[:n, n:]


def design_lqr(A, B_steer, dt_s, Q, R):
    """Discrete LQR gain K (shape (1, n)) for u = -K x on the ZOH of (A, B_steer) at period dt_s.

    Minimizes sum x'Qx + u'Ru over the ticks. Q must be symmetric positive semi-definite, R > 0.
    """
    A, B = _plant(A, B_steer)
    n = A.shape[0]
    Q = _matrix("Q", Q, (n, n))
    R = _matrix("R", np.reshape(np.asarray(R, dtype=float), (1, 1)), (1, 1))
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(Q)) < -1e-12:
        raise ParameterError("Q must be symmetric positive semi-definite")
    if R[0, 0] <= 0.0:
        raise ParameterError("R must be > 0")
    Ad, Bd = zoh(A, B, dt_s)
    try:
        X = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ParameterError(f"no stabilizing LQR solution for this A, B, Q, R: {exc}") from None
    return np.linalg.solve(R + Bd.T @ X @ Bd, Bd.T @ X @ Ad)


def steady_state(A, B_steer, phi_ref_rad):
    """Equilibrium (x_ss, u_ss) with roll = phi_ref and A x_ss + B u_ss = 0 (a steady turn).

    Unknowns: the other n-1 states and u (n equations, n unknowns). For the bicycle this gives zero
    rates, the steer angle that holds the lean (delta_ss = -K00/K01 phi_ref) and its holding torque.
    """
    A, B = _plant(A, B_steer)
    phi_ref = _finite("phi_ref_rad", phi_ref_rad)
    n = A.shape[0]
    # [A[:,1:] B] z = -A[:,0] phi_ref, z = [x_1..x_{n-1}, u]
    Mz = np.hstack([A[:, 1:], B])
    try:
        z = np.linalg.solve(Mz, -A[:, 0] * phi_ref)
    except np.linalg.LinAlgError:
        raise ParameterError("this plant has no steady turn at a nonzero roll (singular system)") from None
    x_ss = np.concatenate([[phi_ref], z[: n - 1]])
    return x_ss, float(z[n - 1])


class LQRBalance:
    """u = u_ss(phi_ref) - K (x_hat - x_ss(phi_ref)), clamped to +-torque_limit_Nm (None: no clamp).

    The feed-forward (x_ss, u_ss) makes a constant nonzero roll reference an equilibrium of the closed
    loop, so the roll converges to it without an integrator. Both are linear in phi_ref, so they are
    computed once for phi_ref = 1 rad and scaled.
    """

    def __init__(self, A, B_steer, dt_s, Q=None, R=None, torque_limit_Nm=None):
        A, B = _plant(A, B_steer)
        n = A.shape[0]
        if Q is None:
            if n != 4:
                raise ParameterError("Q must be given for a plant that is not the 4-state bicycle")
            Q = np.diag(1.0 / np.square(DEFAULT_X_MAX))
        if R is None:
            R = 1.0 / DEFAULT_U_MAX_NM ** 2
        self.dt_s = _positive("dt_s", dt_s)
        self.K = design_lqr(A, B, dt_s, Q, R)
        self.Ad, self.Bd = zoh(A, B, dt_s)
        self._x_ss_unit, self._u_ss_unit = steady_state(A, B, 1.0)
        self.torque_limit_Nm = None if torque_limit_Nm is None else _positive("torque_limit_Nm", torque_limit_Nm)

    @classmethod
    def for_bike(cls, bike, speed_mps, dt_s, **kwargs):
        """Build from ``hil_sim.plant.state_space(bike, speed_mps)`` (steer torque = input column 1)."""
        from hil_sim.plant import state_space  # the plant module is optional for this file

        A, B = state_space(bike, speed_mps)[:2]
        B = np.asarray(B, dtype=float)
        B_steer = B[:, 1] if B.ndim == 2 and B.shape[1] == 2 else B
        return cls(A, B_steer, dt_s, **kwargs)

    def closed_loop_eigenvalues(self):
        """Eigenvalues of Ad - Bd K (inside the unit circle when the design is stabilizing)."""
        return np.linalg.eigvals(self.Ad - self.Bd @ self.K)

    def feedforward(self, phi_ref_rad):
        """(x_ss, u_ss) for the roll reference ``phi_ref_rad``."""
        phi_ref = _finite("phi_ref_rad", phi_ref_rad)
        return self._x_ss_unit * phi_ref, self._u_ss_unit * phi_ref

    def step(self, x_hat, phi_ref_rad=0.0):
        """Steer torque (N m) for the state estimate [phi, delta, phi_dot, delta_dot]."""
        x = np.asarray(x_hat, dtype=float).reshape(-1)
        if x.shape != self._x_ss_unit.shape:
            raise ParameterError(f"x_hat must have {self._x_ss_unit.size} elements {STATE_NAMES}, got {x.size}")
        if not np.all(np.isfinite(x)):
            raise ParameterError("x_hat must be finite")
        x_ss, u_ss = self.feedforward(phi_ref_rad)
        u = u_ss - float((self.K @ (x - x_ss))[0])
        if self.torque_limit_Nm is not None:
            u = min(max(u, -self.torque_limit_Nm), self.torque_limit_Nm)
        return u


__all__ = ["design_lqr", "zoh", "steady_state", "LQRBalance", "STATE_NAMES"]
