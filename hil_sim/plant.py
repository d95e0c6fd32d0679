"""The linear bicycle of eq 1-3: state space, exact zero-order-hold stepping, eigenvalues, critical speeds.

    M q'' + v C1 q' + (K1 + v^2 K2) q = f          (eq 1, q = (phi, delta), f = (roll torque, steer torque))
    psi_dot = (v delta + c delta_dot) cos(lambda) / w   (eq 2; lambda from the vertical, see docs/plant.md)
    x_dot = v cos(psi), y_dot = v sin(psi)          (eq 3, rear contact; x forward, y right, psi right-positive)

Between control ticks every input is held, and everything but eq 3 is linear, so one matrix exponential
per (speed, tick) gives the exact step (no stiffness limit). The actuators that close a loop inside the
tick are folded into that linear system:

* `Bicycle.step`: a steer torque held over the step (optionally with a viscous steer damping).
* `Bicycle.step_pid`: the paper's continuous PID on the steer angle driving an ideal torque actuator,
  torque = kp (delta_ref - delta) + ki * integral(delta_ref - delta) - kd delta_dot (derivative on the
  measurement), the integral being a plant-side state.
* `Bicycle.step_motor`: the bench's DC motor, torque = k_v V - b delta_dot, with its reflected inertia.

Each returns the steer torque actually applied, its mean over the step and its value at the end (the
integral of the torque is one more linear state, so the mean is exact too).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

from .bikes import BikeParams

# Augmented state: phi, delta, phi_dot, delta_dot, pid integral, psi, torque integral over the step.
_PHI, _DELTA, _PHID, _DELTAD, _INT, _PSI, _TINT = range(7)
_NS = 7
# Path quadrature (eq 3): composite Gauss-Legendre, _PATH_SUB sub-intervals of _PATH_GL nodes each. A stiff
# inner loop puts a sub-millisecond transient in delta_dot (hence psi_dot) at the start of every step, which
# one high-order rule over the whole step would not resolve.
_PATH_SUB = 16
_PATH_GL = 3
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(_PATH_GL)
_GL_NODES = 0.5 * (_GL_NODES + 1.0)   # on [0, 1]
_GL_WEIGHTS = 0.5 * _GL_WEIGHTS
_PATH_WEIGHTS = np.tile(_GL_WEIGHTS, _PATH_SUB) / _PATH_SUB
_CACHE_SIZE = 256


def _check_speed(speed_mps) -> float:
    try:
        v = float(speed_mps)
    except (TypeError, ValueError):
        raise ValueError(f"speed must be a number in m/s, got {speed_mps!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"speed must be finite and >= 0 m/s, got {speed_mps!r}")
    return v


def _check_dt(dt_s) -> float:
    try:
        dt = float(dt_s)
    except (TypeError, ValueError):
        raise ValueError(f"time step must be a number in s, got {dt_s!r}") from None
    if not math.isfinite(dt) or dt <= 0:
        raise ValueError(f"time step must be finite and > 0 s, got {dt_s!r}")
    return dt


def _finite(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def state_space(bike: BikeParams, speed_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """A (4x4), B (4x2) for x = [phi, delta, phi_dot, delta_dot], u = [roll_torque_Nm, steer_torque_Nm]."""
    v = _check_speed(speed_mps)
    Minv = np.linalg.inv(bike.M)
    A = np.zeros((4, 4))
    A[0:2, 2:4] = np.eye(2)
    A[2:4, 0:2] = -Minv @ (bike.K1 + v * v * bike.K2)
    A[2:4, 2:4] = -v * (Minv @ bike.C1)
    B = np.zeros((4, 2))
    B[2:4, :] = Minv
    return A, B


def zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization: x+ = Ad x + Bd u with u held for dt_s.

    expm of the augmented matrix [[A, B], [0, 0]] dt gives Ad = e^{A dt} and Bd = int_0^dt e^{A s} ds B
    in one go, also when A is singular (where the textbook A^-1 (Ad - I) B fails)."""
    dt = _check_dt(dt_s)
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    if B.ndim == 1:
        B = B[:, None]
    n, m = A.shape[0], B.shape[1]
    if A.shape != (n, n) or B.shape[0] != n:
        raise ValueError(f"zoh: A must be square and B have as many rows, got {A.shape} and {B.shape}")
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = expm(aug * dt)
    return E[:n, :n], E[:n, n:]


def eigenvalues(bike: BikeParams, speed_mps: float) -> np.ndarray:
    """The four eigenvalues of the free bicycle at this speed, complex, sorted (real part, then imag)."""
    A, _ = state_space(bike, speed_mps)
    return np.sort_complex(np.linalg.eigvals(A).astype(complex))


def _max_real(bike: BikeParams, v: float, oscillatory: bool) -> float:
    ev = np.linalg.eigvals(state_space(bike, v)[0])
    tol = 1e-9 * max(1.0, float(np.max(np.abs(ev))))
    sel = ev[np.abs(ev.imag) > tol] if oscillatory else ev[np.abs(ev.imag) <= tol]
    return float(np.max(sel.real)) if sel.size else float("nan")


def _first_crossing(bike, oscillatory: bool, rising: bool, v_max: float, dv: float) -> float | None:
    speeds = np.arange(0.0, v_max + dv / 2, dv)
    vals = [_max_real(bike, v, oscillatory) for v in speeds]
    for i in range(len(speeds) - 1):
        a, b = vals[i], vals[i + 1]
        if not (math.isfinite(a) and math.isfinite(b)):
            continue
        if (rising and a < 0 <= b) or (not rising and a > 0 >= b):
            if b == 0:
                return float(speeds[i + 1])
            return float(brentq(lambda v: _max_real(bike, v, oscillatory), speeds[i], speeds[i + 1],
                                xtol=1e-13, rtol=1e-14))
    return None


def weave_speed(bike: BikeParams, v_max: float = 30.0, dv: float = 0.05) -> float | None:
    """Lowest speed where the oscillatory (weave) pair's real part falls through zero; None if it never does
    below v_max."""
    return _first_crossing(bike, oscillatory=True, rising=False, v_max=v_max, dv=dv)


def capsize_speed(bike: BikeParams, v_max: float = 30.0, dv: float = 0.05) -> float | None:
    """Lowest speed where the largest real (non-oscillatory) eigenvalue rises through zero, i.e. where
    capsize turns unstable; None if it never does below v_max."""
    return _first_crossing(bike, oscillatory=False, rising=True, v_max=v_max, dv=dv)


class SteerTorque(NamedTuple):
    """The steer torque the actuator applied during a step."""
    mean_Nm: float
    end_Nm: float


class _Discrete(NamedTuple):
    F: np.ndarray         # continuous augmented system s' = F s + G u
    G: np.ndarray
    Phi: np.ndarray       # exact step over dt
    Gam: np.ndarray
    psi_Phi: np.ndarray   # rows of psi at the Gauss nodes: psi(t_i) = psi_Phi[i] @ s0 + psi_Gam[i] @ u
    psi_Gam: np.ndarray
    t_s: np.ndarray       # steer torque = t_s @ s + t_u @ u
    t_u: np.ndarray


class Bicycle:
    """Plant state and exact stepping at a (piecewise) constant speed.

    State: phi_rad, delta_rad, phi_dot_rad_s, delta_dot_rad_s, psi_rad (yaw, right positive), x_m, y_m
    (rear contact; x forward, y to the right at psi = 0), and pid_integral_rad_s for step_pid.
    """

    def __init__(self, bike: BikeParams, speed_mps: float, phi_rad: float = 0.0, delta_rad: float = 0.0,
                 phi_dot_rad_s: float = 0.0, delta_dot_rad_s: float = 0.0, psi_rad: float = 0.0,
                 x_m: float = 0.0, y_m: float = 0.0):
        if not isinstance(bike, BikeParams):
            raise TypeError(f"Bicycle needs a BikeParams, got {type(bike).__name__}")
        self.bike = bike
        self.speed_mps = _check_speed(speed_mps)
        self._s = np.zeros(_NS)
        for idx, name, val in ((_PHI, "phi_rad", phi_rad), (_DELTA, "delta_rad", delta_rad),
                               (_PHID, "phi_dot_rad_s", phi_dot_rad_s),
                               (_DELTAD, "delta_dot_rad_s", delta_dot_rad_s), (_PSI, "psi_rad", psi_rad)):
            self._s[idx] = _finite(name, val)
        self.x_m = _finite("x_m", x_m)
        self.y_m = _finite("y_m", y_m)
        self.time_s = 0.0
        self._cache: OrderedDict = OrderedDict()
        self._last: _Discrete | None = None   # the last step's system; its input is in self._u
        # Work buffers: a step allocates no array (it runs every tick of every run). _u holds the last
        # step's input until the next step (the accelerations use it).
        self._u = np.zeros(2)
        self._s_next = np.zeros(_NS)
        self._s_in = np.zeros(_NS)
        self._tmp = np.zeros(_NS)
        self._psi = np.zeros(_PATH_SUB * _PATH_GL)
        self._psi_tmp = np.zeros(_PATH_SUB * _PATH_GL)
        self._acc = np.zeros(_NS)
        self._acc_tmp = np.zeros(_NS)
        self.steer_torque_mean_Nm = 0.0
        self.steer_torque_end_Nm = 0.0

    # --- state access ---------------------------------------------------------------------------
    phi_rad = property(lambda self: float(self._s[_PHI]))
    delta_rad = property(lambda self: float(self._s[_DELTA]))
    phi_dot_rad_s = property(lambda self: float(self._s[_PHID]))
    delta_dot_rad_s = property(lambda self: float(self._s[_DELTAD]))
    psi_rad = property(lambda self: float(self._s[_PSI]))
    pid_integral_rad_s = property(lambda self: float(self._s[_INT]),
                                  doc="integral of (delta_ref - delta) kept by step_pid, rad s")

    @property
    def state(self) -> np.ndarray:
        """[phi_rad, delta_rad, phi_dot_rad_s, delta_dot_rad_s] (a copy)."""
        return self._s[:4].copy()

    def set_state(self, phi_rad=None, delta_rad=None, phi_dot_rad_s=None, delta_dot_rad_s=None):
        for idx, name, val in ((_PHI, "phi_rad", phi_rad), (_DELTA, "delta_rad", delta_rad),
                               (_PHID, "phi_dot_rad_s", phi_dot_rad_s),
                               (_DELTAD, "delta_dot_rad_s", delta_dot_rad_s)):
            if val is not None:
                self._s[idx] = _finite(name, val)
        self._last = None

    def reset_pid(self, integral_rad_s: float = 0.0):
        self._s[_INT] = _finite("integral_rad_s", integral_rad_s)

    def set_speed(self, speed_mps: float):
        """Change the forward speed (from the next step on); discretizations are cached per speed and dt."""
        self.speed_mps = _check_speed(speed_mps)
        self._last = None

    @property
    def yaw_rate_rad_s(self) -> float:
        """psi_dot from eq 2."""
        return self.bike.yaw_gain * (self.speed_mps * self._s[_DELTA] + self.bike.trail_m * self._s[_DELTAD])

    def _accelerations(self) -> np.ndarray:
        if self._last is None:  # before any step, or after a change: free bicycle with no input
            A, _ = state_space(self.bike, self.speed_mps)
            return A[2:4] @ self._s[:4]
        d = self._last
        np.matmul(d.F, self._s, out=self._acc)          # F s + G u, as (d.F @ s + d.G @ u), into buffers
        np.matmul(d.G, self._u, out=self._acc_tmp)
        np.add(self._acc, self._acc_tmp, out=self._acc)
        return self._acc[2:4]

    @property
    def phi_ddot_rad_s2(self) -> float:
        """Roll acceleration at the end of the last step, with the inputs of that step."""
        return float(self._accelerations()[0])

    @property
    def delta_ddot_rad_s2(self) -> float:
        return float(self._accelerations()[1])

    def lateral_accel_mps2(self, height_m: float | None = None) -> float:
        """Lateral acceleration (to the right, linearized) of a frame point at height_m above the ground
        (default: the IMU's), straight above the rear contact line: turning v psi_dot plus h phi_ddot."""
        h = self.bike.imu_height_m if height_m is None else height_m
        return self.speed_mps * self.yaw_rate_rad_s + h * self.phi_ddot_rad_s2

    # --- stepping -------------------------------------------------------------------------------
    def _discrete(self, key: tuple, dt: float, build, *args) -> _Discrete:
        """The exact step of the system build(*args) over dt at this speed (cached per key, speed and dt)."""
        full = key + (self.speed_mps, dt)
        d = self._cache.get(full)
        if d is not None:
            self._cache.move_to_end(full)
            return d
        F, G, t_s, t_u = build(*args)
        n, m = F.shape[0], G.shape[1]
        aug = np.zeros((n + m, n + m))
        aug[:n, :n], aug[:n, n:] = F, G
        h = dt / _PATH_SUB
        # Transition of the input-augmented state [s; u] over one sub-interval and to each node inside it;
        # node (k, i) = E(tau_i h) E(h)^k. Products of small-norm exponentials are what expm's own scaling
        # and squaring does, and far cheaper than one expm per node for a stiff F.
        E_h = expm(aug * h)
        E_nodes = [expm(aug * (tau * h)) for tau in _GL_NODES]
        psi_rows = np.empty((_PATH_SUB * _PATH_GL, n + m))
        P = np.eye(n + m)
        for k in range(_PATH_SUB):
            for i, En in enumerate(E_nodes):
                psi_rows[k * _PATH_GL + i] = En[_PSI] @ P
            P = E_h @ P
        d = _Discrete(F, G, P[:n, :n], P[:n, n:], psi_rows[:, :n], psi_rows[:, n:], t_s, t_u)
        self._cache[full] = d
        if len(self._cache) > _CACHE_SIZE:
            self._cache.popitem(last=False)
        return d

    def _system(self, t_s: np.ndarray, t_u: np.ndarray, extra_inertia: float, pid: bool):
        """Continuous augmented system for a steer torque T = t_s @ s + t_u @ u, u = [command, roll]."""
        b, v = self.bike, self.speed_mps
        M = np.array(b.M, dtype=float)
        M[1, 1] += extra_inertia
        Minv = np.linalg.inv(M)
        F = np.zeros((_NS, _NS))
        G = np.zeros((_NS, 2))
        F[_PHI, _PHID] = 1.0
        F[_DELTA, _DELTAD] = 1.0
        # q'' = M^-1 ([roll, T] - v C1 q' - K q), T expanded into state and input terms.
        F[2:4, 0:2] = -Minv @ (b.K1 + v * v * b.K2)
        F[2:4, 2:4] = -v * (Minv @ b.C1)
        F[2:4, :] += np.outer(Minv[:, 1], t_s)
        G[2:4, :] = np.outer(Minv[:, 1], t_u)
        G[2:4, 1] += Minv[:, 0]
        if pid:
            F[_INT, _DELTA] = -1.0
            G[_INT, 0] = 1.0
        F[_PSI, _DELTA] = b.yaw_gain * v
        F[_PSI, _DELTAD] = b.yaw_gain * b.trail_m
        F[_TINT, :] = t_s
        G[_TINT, :] = t_u
        return F, G, t_s, t_u

    def _advance(self, d: _Discrete, u: np.ndarray, dt: float) -> SteerTorque:
        """One exact step with input u (self._u). The arithmetic of s1 = Phi s0 + Gam u and the path nodes,
        done into the work buffers (np.matmul with out= is the @ of the same arrays, bit for bit)."""
        s0 = self._s_in
        s0[:] = self._s
        s0[_TINT] = 0.0
        # Rear-contact path (eq 3): composite Gauss-Legendre over the exact psi(t) inside the step.
        psi = self._psi
        np.matmul(d.psi_Phi, s0, out=psi)
        np.matmul(d.psi_Gam, u, out=self._psi_tmp)
        np.add(psi, self._psi_tmp, out=psi)
        v = self.speed_mps
        trig = self._psi_tmp
        self.x_m += dt * v * float(_PATH_WEIGHTS @ np.cos(psi, out=trig))
        self.y_m += dt * v * float(_PATH_WEIGHTS @ np.sin(psi, out=trig))
        s1 = self._s_next
        np.matmul(d.Phi, s0, out=s1)
        np.matmul(d.Gam, u, out=self._tmp)
        np.add(s1, self._tmp, out=s1)
        mean = float(s1[_TINT]) / dt
        s1[_TINT] = 0.0
        self._s, self._s_next = s1, self._s
        self.time_s += dt
        self._last = d
        end = float(d.t_s @ s1 + d.t_u @ u)
        self.steer_torque_mean_Nm, self.steer_torque_end_Nm = mean, end
        return SteerTorque(mean, end)

    def _input(self, command: float, roll_torque_Nm: float) -> np.ndarray:
        """The step's input u = [command, roll torque], in the buffer the next step overwrites."""
        u = self._u
        u[0], u[1] = command, roll_torque_Nm
        return u

    def _torque_system(self, c: float, j: float):
        t_s = np.zeros(_NS)
        t_s[_DELTAD] = -c
        return self._system(t_s, np.array([1.0, 0.0]), j, pid=False)

    def _pid_system(self, kp: float, ki: float, kd: float):
        t_s = np.zeros(_NS)
        t_s[_DELTA], t_s[_DELTAD], t_s[_INT] = -kp, -kd, ki
        return self._system(t_s, np.array([kp, 0.0]), 0.0, pid=True)

    def _motor_system(self, kv: float, b: float, j: float):
        t_s = np.zeros(_NS)
        t_s[_DELTAD] = -b
        return self._system(t_s, np.array([kv, 0.0]), j, pid=False)

    def step(self, dt_s: float, steer_torque_Nm: float = 0.0, roll_torque_Nm: float = 0.0,
             steer_damping_Nms: float = 0.0, extra_steer_inertia_kgm2: float = 0.0) -> SteerTorque:
        """Advance dt_s with a held steer torque and roll (lateral disturbance) torque. Optional viscous
        steer damping (the applied torque is then steer_torque - damping * delta_dot) and extra steer
        inertia (an actuator's reflected inertia)."""
        dt = _check_dt(dt_s)
        c = _finite("steer_damping_Nms", steer_damping_Nms)
        j = _finite("extra_steer_inertia_kgm2", extra_steer_inertia_kgm2)
        if c < 0 or j < 0:
            raise ValueError("steer damping and extra steer inertia must be >= 0")
        u = self._input(_finite("steer_torque_Nm", steer_torque_Nm), _finite("roll_torque_Nm", roll_torque_Nm))
        return self._advance(self._discrete(("torque", c, j), dt, self._torque_system, c, j), u, dt)

    def step_pid(self, dt_s: float, delta_ref_rad: float, kp: float, ki: float, kd: float,
                 roll_torque_Nm: float = 0.0) -> SteerTorque:
        """Advance dt_s under the paper's continuous steer PID with an ideal torque actuator:
        torque = kp (delta_ref - delta) + ki * integral - kd delta_dot, delta_ref held over the step.
        No output limit (the paper's simulation has none; a limit would make the step non-linear)."""
        dt = _check_dt(dt_s)
        kp, ki, kd = (_finite(n, x) for n, x in (("kp", kp), ("ki", ki), ("kd", kd)))
        u = self._input(_finite("delta_ref_rad", delta_ref_rad), _finite("roll_torque_Nm", roll_torque_Nm))
        return self._advance(self._discrete(("pid", kp, ki, kd), dt, self._pid_system, kp, ki, kd), u, dt)

    def step_motor(self, dt_s: float, voltage_V: float, motor, roll_torque_Nm: float = 0.0) -> SteerTorque:
        """Advance dt_s with the DC motor (hil_sim.motor.DCMotor) at a held average voltage:
        torque = k_v V - b delta_dot, the motor's reflected inertia added to the steer inertia."""
        dt = _check_dt(dt_s)
        kv, b, j = motor.torque_per_volt_NmV, motor.damping_Nms, motor.reflected_inertia_kgm2
        u = self._input(_finite("voltage_V", voltage_V), _finite("roll_torque_Nm", roll_torque_Nm))
        return self._advance(self._discrete(("motor", kv, b, j), dt, self._motor_system, kv, b, j), u, dt)
