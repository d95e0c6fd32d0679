"""The recoverable envelope of the bench hardware: the largest initial roll a bike can be brought back from.

For a speed and a mass, the bike starts at roll phi0 with the steer centred and every rate zero (the held
start), and the only input is the steering motor's average voltage, |V| <= supply (hil_sim.motor.DCMotor: the
torque-speed line T = k_v V - b delta', the gear folded in, the reflected inertia on the fork). The
envelope is the largest phi0 from which SOME admissible voltage sequence brings the bike upright and holds it,
with the steer within +-delta_max and the roll within the fall limit all the way. No controller can do
better on this hardware; every controller here is judged against it.

Method (`optimal_recovery`): a linear program. The plant is linear and the voltage is held over each loop
period dt (the firmware's PID updates the PWM once a tick), so over the plant's own exact zero-order-hold step
(`Bicycle.step_motor`, read off it by `motor_step_matrices`) every state x_k is linear in (phi0, V_0..V_k-1),
the constraints are linear inequalities, and phi0 itself is the objective: one LP (scipy's HiGHS, dual
simplex) maximizes it directly, no bisection needed. Variables phi0, x_1..x_N, V_0..V_N-1; equalities
x_k+1 = Ad x_k + Bd V_k with x_0 = (phi0, 0, 0, 0); bounds |V_k| <= supply, |delta_k| <= delta_max,
|phi_k| <= fall limit.

Terminal condition: x_N = 0, the bike upright with the steer centred and at rest. Why this one: it is an
equilibrium with zero input, so "and holds it" is proven by the plant alone (V = 0 keeps x = 0 for ever),
without trusting any controller or any invariant set. The price is that a finite horizon gives a lower
bound that grows with the horizon T; the bike's escape rate (about 3 1/s at 5 km/h) makes the gap shrink
like e^(-3 T): the default T = 3 s is within 1e-4 deg of T = 4 s (docs/envelope.md has the table). A terminal
set an LQR provably holds (its maximal admissible set) would converge at a shorter T to the same limit.
The constraints hold at the sample instants (every dt = 2 ms); between them the steer moves by less than
5e-5 rad past a sampled peak.

Second method beside it (`lqr_recovery`): a discrete LQR on the same model, its voltage clipped to the
supply, run through `Bicycle.step_motor` with the true state (no estimator), bisection on phi0; a run counts
only if it keeps |delta| <= delta_max and ends balanced (hil_sim.metrics). It is a lower bound on the
envelope, and what a plain linear state feedback gets out of the same motor. Where only the supply binds
(no steer or fall limit) `null_controllable_roll` gives the continuous-time limit in closed form (the support
function of the unstable part's null-controllable region), which the LP must approach from below.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from .bikes import BikeParams, get_bike, scale_mass
from .metrics import compute_metrics
from .motor import DCMotor
from .plant import Bicycle, state_space

DEG = math.pi / 180.0
KMH = 1.0 / 3.6

DEFAULT_DT_S = 0.002         # the bench loop period (500 Hz): the PWM changes once a tick
DEFAULT_HORIZON_S = 3.0      # converged to 1e-4 deg (docs/envelope.md)
DEFAULT_DELTA_MAX_RAD = 0.6  # the controllers' steer limit (hil_sim.loop.ControllerConfig.delta_max_rad)
DEFAULT_SPEEDS = "3:12:1"    # km/h
LQR_DURATION_S = 5.0
LQR_TOLERANCE_DEG = 0.01
# LQR weights (Bryson's rule): Q = diag(1/x_max^2), R = 1/V_max^2. Roll 10 deg, steer delta_max, roll rate
# 1 rad/s, steer rate the motor's no-load speed at the supply; V_max the supply. The envelope hardly depends
# on them (case 3: 10.72 to 11.13 deg over roll weights from 5 to 45 deg, docs/envelope.md).
LQR_ROLL_MAX_RAD = 10 * DEG
LQR_ROLL_RATE_MAX_RAD_S = 1.0


def firmware_fall_limit_deg() -> float:
    """The firmware's fall limit (parameter fall_limit_deg, 35 deg): past it the bench disarms, so a
    recovery that goes further down does not count."""
    from bikectl.protocol import SCHEMA
    return float(SCHEMA.param("fall_limit_deg").default)


def firmware_arm_limit_deg() -> float:
    """The firmware's arming limit (parameter arm_roll_limit_deg, 25 deg): it refuses ARM beyond it, so no
    controller on the bench is ever started from a larger roll."""
    from bikectl.protocol import SCHEMA
    return float(SCHEMA.param("arm_roll_limit_deg").default)


class EnvelopeError(ValueError):
    """Bad input to the envelope computation, or a solver that did not finish; the message says which."""


@dataclass(frozen=True)
class Limits:
    """The bench actuator's limits: the motor (supply voltage, torque-speed line, gear), the steer limit,
    the fall limit."""
    motor: DCMotor
    delta_max_rad: float = DEFAULT_DELTA_MAX_RAD
    fall_limit_deg: float = 35.0

    def __post_init__(self):
        for name in ("delta_max_rad", "fall_limit_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise EnvelopeError(f"{name} must be a positive number, got {v!r}")

    @classmethod
    def bench(cls, supply_V: float = 24.0, delta_max_rad: float = DEFAULT_DELTA_MAX_RAD,
              fall_limit_deg: Optional[float] = None) -> "Limits":
        """The paper's bench motor (2.5 N m, 130 rpm at 24 V) on `supply_V`; the firmware's fall limit."""
        try:
            motor = DCMotor(supply_V=supply_V)
        except ValueError as exc:
            raise EnvelopeError(f"supply voltage: {exc}") from None
        return cls(motor, delta_max_rad, firmware_fall_limit_deg() if fall_limit_deg is None else fall_limit_deg)


# ------------------------------------------------------------------------------------------- the model
def motor_step_matrices(bike: BikeParams, speed_mps: float, motor: DCMotor, dt_s: float):
    """(Ad 4x4, Bd 4) with x_k+1 = Ad x_k + Bd V_k, x = [phi, delta, phi', delta'], V the held voltage:
    read off `Bicycle.step_motor` itself (unit states and a unit voltage, one step each), so the LP runs on
    exactly the discretization the simulator steps (the plant's other states, the PID integral and yaw, do
    not feed back into these four in motor mode)."""
    Ad = np.zeros((4, 4))
    for i in range(4):
        x = np.zeros(4)
        x[i] = 1.0
        p = Bicycle(bike, speed_mps, *x)
        p.step_motor(dt_s, 0.0, motor)
        Ad[:, i] = p.state
    p = Bicycle(bike, speed_mps)
    p.step_motor(dt_s, 1.0, motor)
    return Ad, p.state


def motor_state_space(bike: BikeParams, speed_mps: float, motor: DCMotor):
    """Continuous (A 4x4, b 4) of the bike driven by the motor's voltage: steer torque k_v V - b delta',
    the reflected inertia added to M_dd (what Bicycle.step_motor integrates)."""
    M = np.array(bike.M, dtype=float)
    M[1, 1] += motor.reflected_inertia_kgm2
    A, B = state_space(replace(bike, M=M), speed_mps)
    steer = B[:, 1]
    A = A - motor.damping_Nms * np.outer(steer, [0.0, 0.0, 0.0, 1.0])
    return A, motor.torque_per_volt_NmV * steer


def paper_bike(mass_scale: float = 1.0, bike: str = "paper") -> BikeParams:
    try:
        return scale_mass(get_bike(bike), mass_scale)
    except ValueError as exc:
        raise EnvelopeError(str(exc)) from None


# ------------------------------------------------------------------------------------ the optimal input
@dataclass
class Recovery:
    """The optimal recovery from the largest roll: phi0, the voltage per step, the trajectory it gives."""
    phi0_rad: float
    dt_s: float
    horizon_s: float
    voltages_V: np.ndarray          # (N,) held over step k
    states: np.ndarray              # (N+1, 4): x_0 .. x_N as the LP has them
    solver_cpu_s: float
    solver_message: str

    @property
    def phi0_deg(self) -> float:
        return self.phi0_rad / DEG


def optimal_recovery(bike: BikeParams, speed_mps: float, limits: Limits, horizon_s: float = DEFAULT_HORIZON_S,
                     dt_s: float = DEFAULT_DT_S) -> Recovery:
    """The LP of the module docstring: the largest phi0 >= 0 that some |V| <= supply brings to x_N = 0
    within `horizon_s`, keeping |delta| <= delta_max and |phi| <= the fall limit. The problem is symmetric,
    so -phi0 is recovered by -V."""
    from scipy import sparse
    from scipy.optimize import linprog

    for name, v in (("horizon_s", horizon_s), ("dt_s", dt_s)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise EnvelopeError(f"{name} must be a positive number, got {v!r}")
    n = int(round(horizon_s / dt_s))
    if n < 2 or n > 20000:
        raise EnvelopeError(f"the horizon {horizon_s} s at {dt_s} s per step is {n} steps; 2 to 20000 are allowed")
    Ad, Bd = motor_step_matrices(bike, speed_mps, limits.motor, dt_s)
    # z = [phi0, x_1 .. x_N (4 each), V_0 .. V_N-1];  x_k+1 - Ad x_k - Bd V_k = 0
    sub = sparse.diags([np.ones(n - 1)], [-1], shape=(n, n))
    ax = sparse.identity(4 * n) - sparse.kron(sub, Ad)
    av = sparse.kron(sparse.identity(n), -Bd[:, None])
    col0 = np.zeros((4 * n, 1))
    col0[:4, 0] = -Ad[:, 0]                 # x_0 = phi0 e_phi
    a_eq = sparse.hstack([sparse.csr_matrix(col0), ax, av]).tocsr()
    nz = 1 + 5 * n
    fall = limits.fall_limit_deg * DEG
    lo, hi = np.empty(nz), np.empty(nz)
    lo[0], hi[0] = 0.0, fall
    xhi = np.tile([fall, limits.delta_max_rad, np.inf, np.inf], n)
    xhi[-4:] = 0.0                           # terminal: upright, steer centred, at rest
    lo[1:1 + 4 * n], hi[1:1 + 4 * n] = -xhi, xhi
    vs = limits.motor.supply_V
    lo[1 + 4 * n:], hi[1 + 4 * n:] = -vs, vs
    c = np.zeros(nz)
    c[0] = -1.0
    t0 = time.process_time()
    # tight tolerances: the replay through the plant must agree with the LP's states to ~1e-9
    res = linprog(c, A_eq=a_eq, b_eq=np.zeros(4 * n), bounds=np.column_stack([lo, hi]), method="highs-ds",
                  options={"primal_feasibility_tolerance": 1e-10, "dual_feasibility_tolerance": 1e-10})
    cpu = time.process_time() - t0
    if res.status != 0 or res.x is None:
        raise EnvelopeError(f"the LP did not solve at {speed_mps * 3.6:.2f} km/h: {res.message}")
    z = res.x
    states = np.vstack([[z[0], 0.0, 0.0, 0.0], z[1:1 + 4 * n].reshape(n, 4)])
    return Recovery(float(z[0]), dt_s, n * dt_s, z[1 + 4 * n:].copy(), states, cpu, res.message)


@dataclass
class Replay:
    """An input sequence run through hil_sim's plant (Bicycle.step_motor)."""
    states: np.ndarray       # (N+1, 4)
    torque_start_Nm: np.ndarray
    torque_mean_Nm: np.ndarray
    torque_end_Nm: np.ndarray

    @property
    def peak_torque_Nm(self) -> float:
        """Largest |steer torque| at the start or end of a step (the torque is linear in the state inside a
        step, and the steer rate inside a 2 ms step moves by far less than between steps)."""
        return float(np.max(np.abs(np.concatenate([self.torque_start_Nm, self.torque_end_Nm]))))


def replay(bike: BikeParams, speed_mps: float, motor: DCMotor, phi0_rad: float, voltages_V, dt_s: float) -> Replay:
    """Run the held voltages through Bicycle.step_motor from the held start at phi0."""
    p = Bicycle(bike, speed_mps, phi_rad=phi0_rad)
    states = [p.state]
    t_start, t_mean, t_end = [], [], []
    kv, b = motor.torque_per_volt_NmV, motor.damping_Nms
    for v in np.asarray(voltages_V, dtype=float):
        t_start.append(kv * v - b * p.delta_dot_rad_s)
        st = p.step_motor(dt_s, float(v), motor)
        t_mean.append(st.mean_Nm)
        t_end.append(st.end_Nm)
        states.append(p.state)
    return Replay(np.array(states), np.array(t_start), np.array(t_mean), np.array(t_end))


# -------------------------------------------------------------------------- the LQR with saturation
@dataclass
class LqrRecovery:
    phi0_rad: float
    gain: np.ndarray          # V = -K x, clipped to the supply
    runs: int                 # simulations the bisection took

    @property
    def phi0_deg(self) -> float:
        return self.phi0_rad / DEG


def lqr_gain(bike: BikeParams, speed_mps: float, limits: Limits, dt_s: float = DEFAULT_DT_S) -> np.ndarray:
    """The discrete LQR gain on the voltage (hil_sim.control.lqr.design_lqr on the motor-driven model)."""
    from .control.lqr import design_lqr
    A, b = motor_state_space(bike, speed_mps, limits.motor)
    m = limits.motor
    x_max = np.array([LQR_ROLL_MAX_RAD, limits.delta_max_rad, LQR_ROLL_RATE_MAX_RAD_S,
                      m.free_speed_rad_s(m.supply_V)])
    return design_lqr(A, b, dt_s, np.diag(1.0 / x_max ** 2), 1.0 / m.supply_V ** 2)[0]


def lqr_recovers(bike: BikeParams, speed_mps: float, limits: Limits, gain: np.ndarray, phi0_rad: float,
                 dt_s: float = DEFAULT_DT_S, duration_s: float = LQR_DURATION_S) -> bool:
    """One run of the saturated LQR from the held start at phi0 through Bicycle.step_motor: True when the
    steer never passed delta_max and the run is balanced (hil_sim.metrics: never past the fall limit, ends
    upright)."""
    m = limits.motor
    p = Bicycle(bike, speed_mps, phi_rad=phi0_rad)
    n = int(round(duration_s / dt_s))
    phi = np.empty(n + 1)
    phi[0] = p.phi_rad
    for k in range(n):
        x = p.state
        if abs(x[1]) > limits.delta_max_rad or abs(x[0]) > limits.fall_limit_deg * DEG:
            return False
        v = min(max(-float(gain @ x), -m.supply_V), m.supply_V)
        p.step_motor(dt_s, v, m)
        phi[k + 1] = p.phi_rad
    if abs(p.delta_rad) > limits.delta_max_rad:
        return False
    t = np.arange(n + 1) * dt_s
    return compute_metrics(t, phi / DEG, np.zeros_like(phi), band_deg=1.0,
                           fall_limit_deg=limits.fall_limit_deg).balanced


def lqr_recovery(bike: BikeParams, speed_mps: float, limits: Limits, dt_s: float = DEFAULT_DT_S,
                 duration_s: float = LQR_DURATION_S, hi_deg: Optional[float] = None,
                 tol_deg: float = LQR_TOLERANCE_DEG) -> LqrRecovery:
    """Bisection on phi0 for the saturated LQR, between 0 and hi_deg (default: the fall limit)."""
    gain = lqr_gain(bike, speed_mps, limits, dt_s)
    lo, hi = 0.0, (limits.fall_limit_deg if hi_deg is None else hi_deg) * DEG
    runs = 1
    if lqr_recovers(bike, speed_mps, limits, gain, hi, dt_s, duration_s):
        return LqrRecovery(hi, gain, runs)
    while hi - lo > tol_deg * DEG:
        mid = 0.5 * (lo + hi)
        runs += 1
        if lqr_recovers(bike, speed_mps, limits, gain, mid, dt_s, duration_s):
            lo = mid
        else:
            hi = mid
    return LqrRecovery(lo, gain, runs)


# ------------------------------------------------------------- the closed-form check (supply only)
def null_controllable_roll(bike: BikeParams, speed_mps: float, motor: DCMotor, grid: int = 720) -> float:
    """The largest phi0 (rad) from which the supply alone (no steer or fall limit) can bring the bike to
    rest, with the voltage free to switch at any instant: the held start x0 = phi0 e_phi must lie in the
    null-controllable region of the unstable part. With z = L'x the unstable modal coordinates
    (z' = J z + beta V, J anti-stable, from the real Schur form of A'), that region is
    C = { -int_0^inf e^(-J t) beta V(t) dt : |V| <= supply }, whose support function is
    h(c) = supply int_0^inf |c' e^(-J t) beta| dt; so phi0_max = min over c of h(c) / (c' L' e_phi).
    A second method for the LP (which must approach it from below as dt -> 0 and the horizon grows)."""
    import scipy.linalg
    from scipy.integrate import trapezoid
    from scipy.optimize import minimize_scalar

    A, b = motor_state_space(bike, speed_mps, motor)
    T, U, k = scipy.linalg.schur(A.T, output="real", sort="rhp")
    if k == 0:
        return math.inf
    if k > 2:
        raise EnvelopeError(f"{k} unstable modes at {speed_mps} m/s: the closed form handles at most 2")
    L = U[:, :k]
    J = T[:k, :k].T                 # A' L = L T11  =>  z' = T11' z + L'b V
    beta = L.T @ b
    p = L.T @ np.array([1.0, 0.0, 0.0, 0.0])
    rate = float(np.min(np.linalg.eigvals(J).real))
    ts = np.linspace(0.0, 40.0 / rate, 40001)
    # e^(-J t) beta on the grid, by the eigen-decomposition of the 2x2 (or 1x1) J
    w, V = np.linalg.eig(J)
    coef = np.linalg.solve(V, beta.astype(complex))
    traj = np.real((V[None, :, :] * (np.exp(-np.outer(ts, w)) * coef)[:, None, :]).sum(axis=2))   # (t, k)

    def ratio(theta):
        c = np.array([math.cos(theta), math.sin(theta)])[:k]
        cp = float(c @ p)
        if cp <= 1e-12 * np.linalg.norm(p):
            return math.inf
        return motor.supply_V * float(trapezoid(np.abs(traj @ c), ts)) / cp

    if k == 1:
        return ratio(0.0) if p[0] > 0 else ratio(math.pi)
    thetas = np.linspace(-math.pi, math.pi, grid, endpoint=False)
    vals = [ratio(th) for th in thetas]
    i = int(np.argmin(vals))
    step = 2 * math.pi / grid
    best = minimize_scalar(ratio, bounds=(thetas[i] - step, thetas[i] + step), method="bounded",
                           options={"xatol": 1e-10})
    return float(min(best.fun, vals[i]))


# ------------------------------------------------------------------------------------ the envelope
def parse_speeds_kmh(text: str) -> list:
    """'LO:HI:STEP' (HI included when on the grid) or a list 'a,b,c', in km/h, each > 0."""
    from .modelplot import parse_speeds
    try:
        speeds = parse_speeds(text)
    except ValueError as exc:
        raise EnvelopeError(str(exc).replace("(m/s)", "(km/h)").replace(" m/s", " km/h")) from None
    if any(v <= 0 for v in speeds):
        raise EnvelopeError(f"speeds {text!r}: every speed must be > 0 km/h")
    if len(speeds) > 200:
        raise EnvelopeError(f"speeds {text!r}: {len(speeds)} speeds; at most 200")
    return speeds


def envelope_row(speed_kmh: float, mass_scale: float = 1.0, limits: Optional[Limits] = None, bike: str = "paper",
                 horizon_s: float = DEFAULT_HORIZON_S, dt_s: float = DEFAULT_DT_S, lqr: bool = True) -> dict:
    """One row of the envelope: the optimal and the LQR's largest recoverable |phi0| at this speed and mass,
    and the peak voltage and torque of the optimal recovery (replayed through the plant)."""
    limits = limits or Limits.bench()
    b = paper_bike(mass_scale, bike)
    v = speed_kmh * KMH
    rec = optimal_recovery(b, v, limits, horizon_s, dt_s)
    rep = replay(b, v, limits.motor, rec.phi0_rad, rec.voltages_V, dt_s)
    row = {"speed_kmh": float(speed_kmh), "mass_scale": float(mass_scale),
           "max_phi0_deg_optimal": rec.phi0_deg,
           "max_phi0_deg_lqr": None,
           "peak_voltage_V": float(np.max(np.abs(rec.voltages_V))),
           "peak_torque_Nm": rep.peak_torque_Nm,
           "peak_steer_rad": float(np.max(np.abs(rep.states[:, 1]))),
           "peak_roll_deg": float(np.max(np.abs(rep.states[:, 0]))) / DEG,
           "replay_error": float(np.max(np.abs(rep.states - rec.states))),
           "lp_cpu_s": rec.solver_cpu_s}
    if lqr:
        row["max_phi0_deg_lqr"] = lqr_recovery(b, v, limits, dt_s, hi_deg=min(limits.fall_limit_deg,
                                                                                rec.phi0_deg + 1.0)).phi0_deg
    return row


def envelope(speeds_kmh, mass_scales=(1.0,), limits: Optional[Limits] = None, bike: str = "paper",
             horizon_s: float = DEFAULT_HORIZON_S, dt_s: float = DEFAULT_DT_S, lqr: bool = True,
             progress=None) -> dict:
    """The envelope over speeds x mass scales: {"bike", "supply_V", "delta_max_rad", "fall_limit_deg",
    "horizon_s", "dt_s", "terminal", "rows": [envelope_row ...]}."""
    limits = limits or Limits.bench()
    rows = []
    for m in mass_scales:
        for s in speeds_kmh:
            rows.append(envelope_row(s, m, limits, bike, horizon_s, dt_s, lqr))
            if progress:
                progress(rows[-1])
    return {"bike": bike, "supply_V": limits.motor.supply_V, "delta_max_rad": limits.delta_max_rad,
            "fall_limit_deg": limits.fall_limit_deg, "stall_torque_Nm": limits.motor.stall_torque_Nm
            * limits.motor.supply_V / limits.motor.rated_voltage_V, "horizon_s": horizon_s, "dt_s": dt_s,
            "terminal": "upright at rest (x_N = 0), held with zero input", "rows": rows}


def _smallest(reach, target_rad: float, lo: float, hi: float, tol: float) -> Optional[float]:
    """Bisection for the smallest x in (lo, hi] with reach(x) >= target (reach grows with x); None when
    not even hi is enough."""
    if reach(hi) < target_rad:
        return None
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if reach(mid) >= target_rad:
            hi = mid
        else:
            lo = mid
    return hi


def required_delta_max(phi0_deg: float, speed_kmh: float, mass_scale: float = 1.0, supply_V: float = 24.0,
                       bike: str = "paper", horizon_s: float = DEFAULT_HORIZON_S, dt_s: float = DEFAULT_DT_S,
                       tol_rad: float = 1e-3, hi_rad: float = 2.0) -> Optional[float]:
    """The smallest steer limit (rad) at which the envelope reaches |phi0_deg|; None when not even hi_rad
    does (the supply binds)."""
    b, v = paper_bike(mass_scale, bike), speed_kmh * KMH
    return _smallest(lambda d: optimal_recovery(b, v, Limits.bench(supply_V, d), horizon_s, dt_s).phi0_rad,
                     abs(phi0_deg) * DEG, 0.0, hi_rad, tol_rad)


def required_supply_V(phi0_deg: float, speed_kmh: float, mass_scale: float = 1.0,
                      delta_max_rad: float = DEFAULT_DELTA_MAX_RAD, bike: str = "paper",
                      horizon_s: float = DEFAULT_HORIZON_S, dt_s: float = DEFAULT_DT_S, tol_V: float = 0.05,
                      hi_V: float = 200.0) -> Optional[float]:
    """The smallest supply voltage for the bench motor (stall torque and no-load speed both grow as V/24 V)
    at which the envelope reaches |phi0_deg|; None when not even hi_V does (the steer limit binds)."""
    b, v = paper_bike(mass_scale, bike), speed_kmh * KMH
    return _smallest(lambda vs: optimal_recovery(b, v, Limits.bench(vs, delta_max_rad), horizon_s, dt_s).phi0_rad,
                     abs(phi0_deg) * DEG, 0.0, hi_V, tol_V)


def required_stall_torque_Nm(phi0_deg: float, speed_kmh: float, mass_scale: float = 1.0,
                             delta_max_rad: float = DEFAULT_DELTA_MAX_RAD, bike: str = "paper",
                             horizon_s: float = DEFAULT_HORIZON_S, dt_s: float = DEFAULT_DT_S,
                             tol_Nm: float = 0.01, hi_Nm: float = 50.0) -> Optional[float]:
    """The smallest stall torque of a motor with the bench motor's 130 rpm no-load speed at 24 V (a
    stronger motor of the same speed, so its back-EMF damping grows with it) at which the envelope reaches
    |phi0_deg|; None when not even hi_Nm does."""
    b, v = paper_bike(mass_scale, bike), speed_kmh * KMH
    fall = firmware_fall_limit_deg()
    return _smallest(lambda tq: optimal_recovery(b, v, Limits(DCMotor(stall_torque_Nm=tq), delta_max_rad, fall),
                                                 horizon_s, dt_s).phi0_rad,
                     abs(phi0_deg) * DEG, 1e-3, hi_Nm, tol_Nm)


# ------------------------------------------------------------------------------------- table, figure
def format_table(env: dict) -> str:
    head = (f"recoverable envelope: bike {env['bike']}, supply {env['supply_V']:g} V (stall "
            f"{env['stall_torque_Nm']:.2f} N m), steer limit {env['delta_max_rad']:g} rad, fall limit "
            f"{env['fall_limit_deg']:g} deg; LP over {env['horizon_s']:g} s at {env['dt_s'] * 1e3:g} ms, "
            f"terminal: {env['terminal']}")
    lines = [head, "speed_kmh  mass  optimal_deg  lqr_deg  peak_V  peak_torque_Nm  peak_steer_rad"]
    for r in env["rows"]:
        lqr = "-" if r["max_phi0_deg_lqr"] is None else f"{r['max_phi0_deg_lqr']:7.2f}"
        lines.append(f"{r['speed_kmh']:9.2f}  {r['mass_scale']:4.2f}  {r['max_phi0_deg_optimal']:11.2f}  {lqr:>7}  "
                     f"{r['peak_voltage_V']:6.2f}  {r['peak_torque_Nm']:14.3f}  {r['peak_steer_rad']:14.3f}")
    return "\n".join(lines)


def plot_envelope(env: dict, path, arm_limit_deg: Optional[float] = None) -> None:
    """Max recoverable |phi0| against speed, one panel per mass scale: one line per method (optimal, LQR)
    and, when the rows carry them (hil_sim.controller_limits), one line per controller measured in the
    reference loop, its firmware-in-the-loop runs as markers (filled: balanced, x: fell), and the target
    (80 % of the optimum, capped at the arming limit)."""
    from .figures import STYLE, pyplot
    plt = pyplot()
    masses = list(dict.fromkeys(r["mass_scale"] for r in env["rows"]))
    fig, axs = plt.subplots(1, len(masses), figsize=(7.5 * len(masses), 5), squeeze=False, sharey=True,
                            constrained_layout=True)
    for ax, m in zip(axs[0], masses):
        rs = [r for r in env["rows"] if r["mass_scale"] == m]
        s = [r["speed_kmh"] for r in rs]
        ax.plot(s, [r["max_phi0_deg_optimal"] for r in rs], "-", color="k", lw=2.2, label="envelope (optimal)")
        if any(r["max_phi0_deg_lqr"] is not None for r in rs):
            ax.plot(s, [r["max_phi0_deg_lqr"] for r in rs], ":", color="k", lw=1.5, label="LQR with saturation")
        if any("target_phi0_deg" in r for r in rs):
            ax.plot(s, [r["target_phi0_deg"] for r in rs], "--", color="tab:green", lw=1.0,
                    label="target: 80 % of the envelope (capped)")
        ctrls = env.get("controllers", [])
        for j, c in enumerate(ctrls):
            style = STYLE.get(c, {})
            col = style.get("color")
            ax.plot(s, [r["controllers"][c]["reference"]["max_phi0_deg"] for r in rs], ls=style.get("ls", "-"),
                    marker=".", color=col, lw=1.3, label=f"{style.get('label', c)}: reference loop (0: falls from "
                                                          "every start)")
            dx = 0.12 * (j - (len(ctrls) - 1) / 2)      # side by side, so that both controllers' markers show
            runs = [(r["speed_kmh"] + dx, -f["phi0_deg"], f["balanced"]) for r in rs
                    for f in r["controllers"][c]["firmware"]]
            ok = [(x, y) for x, y, b in runs if b]
            bad = [(x, y) for x, y, b in runs if not b]
            if ok:
                ax.plot(*zip(*ok), "o", color=col, ms=5, label=f"{c}: firmware in the loop balanced")
            if bad:
                ax.plot(*zip(*bad), "x", color=col, ms=6, mew=1.5, label=f"{c}: firmware in the loop fell")
        for level, what in ((arm_limit_deg, "arming limit"), (env["fall_limit_deg"], "fall limit")):
            if level and level < 60:
                ax.axhline(level, color="0.5", lw=0.8, ls="--")
                ax.text(min(s), level, f" {what} {level:g} deg", va="bottom", fontsize=8, color="0.4")
        ax.set_xlabel("speed (km/h)")
        ax.set_title(f"mass x{m:g}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axs[0][0].set_ylabel("largest recoverable |initial roll| (deg)")
    fig.suptitle(f"bike {env['bike']}: {env['supply_V']:g} V motor, steer limit {env['delta_max_rad']:g} rad")
    fig.savefig(path, dpi=110)
    plt.close(fig)
