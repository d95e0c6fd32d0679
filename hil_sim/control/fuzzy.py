"""The paper's 9-rule TSK fuzzy balance controller: fixed (the "Fuzzy FIS" baseline) and critic-tuned.

Inputs per outer tick k: the roll error ``e = phi_ref - phi`` (rad) and its difference
``de = e(k) - e(k-1)`` (rad per outer tick; 0 on the first tick after a reset). Output: the steering
angle reference ``delta_ref`` (rad) for the inner PID. The full contract (shared with the fixed-point
C++ core) and the reasons behind every choice are in ``docs/controllers.md``.

Rule j = 3*i_e + i_de with i in (N=0, Z=1, P=2); product t-norm (eq 8, 10); normalized weights
(eq 9, layer 3 of Fig 2); consequents c_j = a0j + a1j e + a2j de (eq 11); u = sum wn_j c_j (eq 19).
The critic (eq 15) r = k1 e + k2 de tunes all 27 consequents by eq 20-24, with the plant-gradient
sign ``PLANT_GRADIENT_SIGN`` (eq 17) that the paper leaves at +1 but is -1 for this plant.

Two forms (``form``): ``"paper"`` is the paper's controller exactly (the default). ``"lowspeed"`` is OUR
EXTENSION for the bench at low speed (docs/controllers.md, section 9): the same 9 rules, Table I
memberships on the same (e, de) and the same critic update (eq 20-24), plus a speed schedule
(``lowspeed_schedule``) that (1) adds the measured steering angle to the output,
``delta_ref = k_delta(v) delta + u`` (the fuzzy output becomes the steering *change* it asks for), (2)
scales the consequents' inputs, ``c_j = a0j + a1j g_e(v) e + a2j g_de(v) de``, and (3) below the last
knot takes de from the gyro, ``de = (phi_ref(k) - phi_ref(k-1)) - T phi'``, instead of the difference of
two filtered rolls, and (4) there leaves a0 where it is (the critic tunes a1, a2: with the steering angle
fed back the steer integrates u, so a0 would be integral action on a steering *rate*). At and above the
last knot (10 km/h) the schedule is (0, 1, 1, inactive): the paper's controller, bit for bit.
"""
import math
from dataclasses import dataclass

import numpy as np

from hil_sim.control import ParameterError, _finite, _non_negative, _positive

N, Z, P = 0, 1, 2
LABELS = ("N", "Z", "P")
RULE_NAMES = tuple(f"e={LABELS[i]},de={LABELS[k]}" for i in range(3) for k in range(3))

# Sign of the long-term plant gradient d(phi)/d(delta_ref) in eq 17. With Meijaard's convention
# (roll and steer positive to the right) steering right makes the upright bike fall left, so the
# gradient is negative. Derived from the paper's K1 + v^2 K2 in docs/controllers.md, section "Sign".
PLANT_GRADIENT_SIGN = -1

# Below this total firing strength the normalization w/sum(w) is meaningless (0/0 in the limit, and
# in fixed point a division by ~0): every rule then gets the same weight 1/9 instead. With Table I's
# memberships the sum never gets near it (its minimum is about 0.1); only much narrower, user-set
# membership functions can reach it.
WEIGHT_SUM_EPS = 1e-9

# The outer-loop period the default consequents' de gains were designed for. de is "per tick", so the
# a2 column is a derivative gain divided by the period: for another period T scale column 2 by
# DESIGN_OUTER_PERIOD_S / T (see docs/controllers.md, "Default consequents").
DESIGN_OUTER_PERIOD_S = 0.01

# Default steering-reference limit (rad): 0.6 rad = 34 deg, inside a bicycle's fork stops and far
# above what balancing from -15 deg needs.
DEFAULT_DELTA_MAX_RAD = 0.6

# The two forms of the controller. "paper": the paper's, exactly. "lowspeed": our extension (module
# docstring; docs/controllers.md, section 9).
CONTROLLER_FORMS = ("paper", "lowspeed")


@dataclass(frozen=True)
class ScheduleKnot:
    """One operating point of the low-speed extension's speed schedule (ours, not the paper's).

    steer_feedback: k_delta of delta_ref = k_delta delta + u (0: the paper's position output; 1: u is the
    steering change the fuzzy output asks for; > 1 below about 4 km/h, where steering into the lean no
    longer holds the bike up statically). e_gain, de_gain: g_e, g_de, the factors on the consequents'
    inputs (1, 1: the table as it is). The table is the bench table (BENCH_CONSEQUENTS: kp 2 rad/rad,
    kd 0.08 s), so at a knot the proportional gain is 2 g_e and the derivative time 0.08 g_de s."""

    speed_kmh: float
    steer_feedback: float
    e_gain: float
    de_gain: float


# Knots of the schedule (every 1 km/h: the firmware stores them so, in Q12: every value a multiple of 1/4096),
# measured on the bench model (DC motor, MPU6050 + Kalman, held start): at each
# speed the gains that balance from the largest start against the recoverable envelope with a quiet motor
# at rest (docs/controllers.md, section 9, "The schedule"). Linear in speed between knots, the end knots'
# values outside. The last knot is the paper's controller: at and above LOWSPEED_PAPER_FROM_KMH the
# extension changes nothing.
LOWSPEED_SCHEDULE = (
    #            km/h  k_delta  g_e     g_de       kp (rad/rad)  kd (s)  = 2 g_e, 0.08 g_de
    ScheduleKnot(3.0, 1.25, 2.25, 5.625),     # 4.5         0.45
    ScheduleKnot(4.0, 1.0, 1.375, 5.0),       # 2.75        0.4
    ScheduleKnot(5.0, 1.0, 0.875, 5.0),       # 1.75        0.4
    ScheduleKnot(6.0, 1.0, 0.6875, 5.0),      # 1.375       0.4
    ScheduleKnot(7.0, 1.0, 0.5, 5.0),         # 1.0         0.4
    ScheduleKnot(8.0, 1.0, 0.375, 5.0),       # 0.75        0.4
    ScheduleKnot(9.0, 1.0, 0.375, 3.125),     # 0.75        0.25
    ScheduleKnot(10.0, 0.0, 1.0, 1.0),        # 2.0         0.08: the paper's bench controller
)
LOWSPEED_PAPER_FROM_KMH = LOWSPEED_SCHEDULE[-1].speed_kmh


def lowspeed_schedule(speed_mps, knots=None):
    """(k_delta, g_e, g_de, active) of the low-speed extension at ``speed_mps``: linear interpolation
    between knots (speed in km/h; default LOWSPEED_SCHEDULE), the end knots' values outside; ``active``
    (de from the gyro, a0 not tuned) below the last knot."""
    knots = knots or LOWSPEED_SCHEDULE
    v = _non_negative("speed_mps", speed_mps) * 3.6
    if v <= knots[0].speed_kmh:
        k = knots[0]
        return k.steer_feedback, k.e_gain, k.de_gain, len(knots) > 1
    if v >= knots[-1].speed_kmh:
        k = knots[-1]
        return k.steer_feedback, k.e_gain, k.de_gain, False
    for lo, hi in zip(knots, knots[1:]):
        if v <= hi.speed_kmh:
            f = (v - lo.speed_kmh) / (hi.speed_kmh - lo.speed_kmh)
            mix = lambda a, b: a + f * (b - a)
            return (mix(lo.steer_feedback, hi.steer_feedback), mix(lo.e_gain, hi.e_gain),
                    mix(lo.de_gain, hi.de_gain), True)
    raise AssertionError("unreachable")


@dataclass(frozen=True)
class MembershipParams:
    """Table I's three membership functions of one input.

    N(x) = 1 / (1 + exp(slope (x + centre)))      falling sigmoid at -centre
    Z(x) = exp(-x^2 / (2 sigma^2))                 Gaussian at 0
    P(x) = 1 / (1 + exp(-slope (x - centre)))     rising sigmoid at +centre
    """

    slope: float
    centre: float
    sigma: float

    def __post_init__(self):
        # Validate here so that no object with a bad width can exist (the firmware's setters reject
        # the same values with an error code and never store them).
        object.__setattr__(self, "slope", _positive("membership slope", self.slope))
        object.__setattr__(self, "centre", _positive("membership centre", self.centre))
        object.__setattr__(self, "sigma", _positive("membership sigma", self.sigma))


DEFAULT_E_MEMBERSHIP = MembershipParams(slope=35.0, centre=0.2, sigma=0.05)    # Table I, e (rad)
DEFAULT_DE_MEMBERSHIP = MembershipParams(slope=35.0, centre=0.35, sigma=0.15)  # Table I, de (rad/tick)


def _sigmoid(z):
    # Written so that exp never overflows: 1/(1+exp(-z)) for z >= 0, exp(z)/(1+exp(z)) otherwise.
    if z >= 0.0:
        return 1.0 / (1.0 + math.exp(-z))
    ez = math.exp(z)
    return ez / (1.0 + ez)


def memberships(x, params):
    """(mu_N, mu_Z, mu_P) of ``x`` under ``params`` (a :class:`MembershipParams`)."""
    x = _finite("membership input", x)
    mu_n = _sigmoid(-params.slope * (x + params.centre))
    mu_z = math.exp(-x * x / (2.0 * params.sigma * params.sigma))
    mu_p = _sigmoid(params.slope * (x - params.centre))
    return np.array([mu_n, mu_z, mu_p])


def rule_weights(e, de, e_params=DEFAULT_E_MEMBERSHIP, de_params=DEFAULT_DE_MEMBERSHIP):
    """Firing strengths w_j = mu_e[j // 3] * mu_de[j % 3] (product t-norm, eq 10), shape (9,)."""
    return np.outer(memberships(e, e_params), memberships(de, de_params)).reshape(9)


def normalize(w):
    """wn = w / sum(w); uniform 1/9 when sum(w) < WEIGHT_SUM_EPS (see WEIGHT_SUM_EPS)."""
    s = float(np.sum(w))
    if s < WEIGHT_SUM_EPS:
        return np.full(9, 1.0 / 9.0)
    return np.asarray(w, dtype=float) / s


def infer(e, de, consequents, e_params=DEFAULT_E_MEMBERSHIP, de_params=DEFAULT_DE_MEMBERSHIP,
          e_gain=1.0, de_gain=1.0):
    """TSK output (eq 19) before any clamp: returns ``(u, wn)``. The memberships see (e, de); the
    consequents see (e_gain e, de_gain de) (both gains 1 in the paper's form; the low-speed extension's
    schedule sets them)."""
    wn = normalize(rule_weights(e, de, e_params, de_params))
    a = np.asarray(consequents, dtype=float)
    c = a[:, 0] + a[:, 1] * (e_gain * e) + a[:, 2] * (de_gain * de)
    return float(wn @ c), wn


# Default (initial) consequents (a0j, a1j, a2j), rule j = 3*i_e + i_de, i in (N, Z, P).
# A proportional-dominant "steer into the lean" law delta_ref = -(kp e + kd de / T): e = phi_ref - phi,
# so a left lean (phi < 0, e > 0) asks for a left steer (delta_ref < 0). Units: a0 rad, a1 rad/rad,
# a2 rad/(rad/tick) at DESIGN_OUTER_PERIOD_S. a0 = 0 keeps the law odd-symmetric (u(-e, -de) = -u(e, de)).
# Chosen by a closed-loop search on case 1 (subject to case 3 balancing with the same table) with the
# paper's inner PID 300/100/200, derivative on the error, 10 ms tick: docs/controllers.md, "Tuning in
# closed loop". Why kd is small and NEGATIVE (a2 > 0): with the error-derivative PID the steer reaches
# each new reference within a millisecond, and that steer jump throws the roll the other way at once
# (Delta phi = -(M01/M00) Delta delta, 0.13 rad/rad); a conventional de gain feeds that reaction back
# and a 50 Hz limit cycle sets in for kd >= +0.01 s at kp = 5 (measured, see the doc).
_KP_SMALL, _KP_LARGE = 10.0, 13.5     # rad of steer per rad of roll error (e = Z / e = N or P)
_KD_SMALL = _KD_LARGE = -0.03          # derivative time (s); a2 = -kd / DESIGN_OUTER_PERIOD_S = +3.0
_A2_SMALL = -_KD_SMALL / DESIGN_OUTER_PERIOD_S
_A2_LARGE = -_KD_LARGE / DESIGN_OUTER_PERIOD_S
DEFAULT_CONSEQUENTS = (
    # (a0,   a1,          a2)             e    de
    (0.0, -_KP_LARGE, _A2_LARGE),       # N    N
    (0.0, -_KP_LARGE, _A2_SMALL),       # N    Z
    (0.0, -_KP_LARGE, _A2_LARGE),       # N    P
    (0.0, -_KP_SMALL, _A2_LARGE),       # Z    N
    (0.0, -_KP_SMALL, _A2_SMALL),       # Z    Z
    (0.0, -_KP_SMALL, _A2_LARGE),       # Z    P
    (0.0, -_KP_LARGE, _A2_LARGE),       # P    N
    (0.0, -_KP_LARGE, _A2_SMALL),       # P    Z
    (0.0, -_KP_LARGE, _A2_LARGE),       # P    P
)


# Bench (motor-mode) initial consequents: kp 2 rad/rad, kd +0.08 s (a2 = -8 rad/(rad/tick)) on every rule.
# The DC motor lags the reference by tens of ms, so the ideal-mode table's kp 10 with negative kd
# oscillates; with the compensated accelerometer roll this table balances bench1 and tracks bench2.
# Chosen by the closed-loop search in docs/controllers.md ("Bench cases").
_BENCH_KP, _BENCH_KD = 2.0, 0.08
BENCH_CONSEQUENTS = tuple((0.0, -_BENCH_KP, -_BENCH_KD / DESIGN_OUTER_PERIOD_S) for _ in range(9))


def _check_consequents(consequents):
    try:
        a = np.array(consequents, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError("consequents must be a 9x3 table of numbers") from None
    if a.shape != (9, 3):
        raise ParameterError(f"consequents must be a 9x3 table (a0j, a1j, a2j), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParameterError("consequents must be finite")
    return a


def _check_membership(name, params):
    if not isinstance(params, MembershipParams):
        raise ParameterError(f"{name} must be a MembershipParams(slope, centre, sigma)")
    return params


class FixedFIS:
    """The paper's baseline "Fuzzy FIS": the 9-rule TSK controller with fixed consequents."""

    def __init__(self, consequents=DEFAULT_CONSEQUENTS, e_membership=DEFAULT_E_MEMBERSHIP,
                 de_membership=DEFAULT_DE_MEMBERSHIP, delta_max_rad=DEFAULT_DELTA_MAX_RAD, form="paper",
                 speed_mps=10 / 3.6, outer_period_s=DESIGN_OUTER_PERIOD_S):
        if form not in CONTROLLER_FORMS:
            raise ParameterError(f"form must be one of {', '.join(CONTROLLER_FORMS)}, got {form!r}")
        self._initial = _check_consequents(consequents)
        self._e_params = _check_membership("e_membership", e_membership)
        self._de_params = _check_membership("de_membership", de_membership)
        self._delta_max = _positive("delta_max_rad", delta_max_rad)
        self._period = _positive("outer_period_s", outer_period_s)
        self._form = form
        self.speed_mps = speed_mps
        self.reset()

    # --- state --------------------------------------------------------------------------------
    def reset(self):
        """Back to the initial consequents and a fresh error history (no reboot needed)."""
        self._a = self._initial.copy()
        self._k = 0
        self._e = 0.0
        self._de = 0.0
        self._r = 0.0
        self._u = 0.0
        self._delta_ref = 0.0
        self._wn = np.full(9, 1.0 / 9.0)
        self._phi_ref_prev = 0.0

    @property
    def consequents(self):
        """Current (a0j, a1j, a2j) table, shape (9, 3); a read-only view."""
        v = self._a.view()
        v.flags.writeable = False
        return v

    @property
    def initial_consequents(self):
        v = self._initial.view()
        v.flags.writeable = False
        return v

    def set_consequent(self, j, m, value):
        """Initial consequent a_mj of rule j, also applied to the current table (the firmware's
        FuzzyQ::set_consequent, CONSEQUENTS_SET)."""
        if not (isinstance(j, int) and 0 <= j < 9 and isinstance(m, int) and 0 <= m < 3):
            raise ParameterError(f"consequent index must be rule 0..8, coefficient 0..2, got ({j!r}, {m!r})")
        v = _finite(f"consequent a{m}{j}", value)
        self._initial[j, m] = v
        self._a[j, m] = v

    @property
    def e(self):
        """Roll error of the last tick (rad)."""
        return self._e

    @property
    def de(self):
        """Roll error difference of the last tick (rad per outer tick)."""
        return self._de

    @property
    def wn(self):
        """Normalized rule weights of the last tick, shape (9,); a read-only view."""
        v = self._wn.view()
        v.flags.writeable = False
        return v

    @property
    def r(self):
        """Critic signal k1 e + k2 de of the last tick (0 for the fixed FIS, which has no critic)."""
        return self._r

    @property
    def u(self):
        """TSK output of the last tick before the +-delta_max clamp (rad)."""
        return self._u

    @property
    def delta_ref_rad(self):
        return self._delta_ref

    @property
    def ticks(self):
        """Outer ticks since the last reset."""
        return self._k

    # --- parameters (validated before anything is stored) ------------------------------------
    @property
    def form(self):
        """"paper" (the paper's controller) or "lowspeed" (our extension, module docstring)."""
        return self._form

    @property
    def speed_mps(self):
        """The forward speed the low-speed extension's schedule uses (the firmware's speed_mps)."""
        return self._speed

    @speed_mps.setter
    def speed_mps(self, value):
        v = _non_negative("speed_mps", value)
        sched = lowspeed_schedule(v) if self._form == "lowspeed" else (0.0, 1.0, 1.0, False)
        self._speed = v
        self._k_delta, self._e_gain, self._de_gain, self._active = sched

    @property
    def schedule(self):
        """(k_delta, g_e, g_de, active) in force: (0, 1, 1, False) in the paper's form."""
        return self._k_delta, self._e_gain, self._de_gain, self._active

    @property
    def delta_max_rad(self):
        return self._delta_max

    @delta_max_rad.setter
    def delta_max_rad(self, value):
        self._delta_max = _positive("delta_max_rad", value)

    @property
    def e_membership(self):
        return self._e_params

    @e_membership.setter
    def e_membership(self, params):
        self._e_params = _check_membership("e_membership", params)

    @property
    def de_membership(self):
        return self._de_params

    @de_membership.setter
    def de_membership(self, params):
        self._de_params = _check_membership("de_membership", params)

    # --- one outer tick -----------------------------------------------------------------------
    def _errors(self, phi_ref_rad, phi_rad, roll_rate_rad_s):
        phi_ref = _finite("phi_ref_rad", phi_ref_rad)
        phi = _finite("phi_rad", phi_rad)
        e = phi_ref - phi
        if self._active:
            # the extension below its last knot: the error's change over the tick from the reference's
            # change and the gyro's roll rate (quiet), not from two filtered rolls (their accelerometer
            # noise, differenced, made the motor chatter at the extension's derivative gains)
            rate = _finite("roll_rate_rad_s", roll_rate_rad_s)
            de = (phi_ref - self._phi_ref_prev) - self._period * rate if self._k > 0 else 0.0
        else:
            de = e - self._e if self._k > 0 else 0.0
        self._phi_ref_prev = phi_ref
        return e, de

    def _adapt(self, e, de):
        """Hook for the critic; the fixed FIS does not learn."""

    def step(self, phi_ref_rad, phi_rad, roll_rate_rad_s=None, delta_rad=None):
        """One outer tick: returns delta_ref (rad), clamped to +-delta_max_rad.

        The low-speed extension also needs the roll rate (rad/s, bias removed: the Kalman filter's
        rate) and the measured steering angle (rad) of the tick; the paper's form ignores them."""
        if self._form == "lowspeed" and (roll_rate_rad_s is None or delta_rad is None):
            raise ParameterError("the low-speed form needs roll_rate_rad_s and delta_rad on every tick")
        delta = _finite("delta_rad", delta_rad) if self._k_delta else 0.0
        e, de = self._errors(phi_ref_rad, phi_rad, roll_rate_rad_s)
        self._adapt(e, de)
        u, wn = infer(e, de, self._a, self._e_params, self._de_params, self._e_gain, self._de_gain)
        self._e, self._de, self._wn, self._u = e, de, wn, u
        out = self._k_delta * delta + u if self._k_delta else u
        self._delta_ref = min(max(out, -self._delta_max), self._delta_max)
        self._k += 1
        return self._delta_ref


class CriticNeuroFuzzy(FixedFIS):
    """The paper's adaptive critic-based neuro-fuzzy controller (eq 15, 20-24).

    Per outer tick k (after computing e and de):

        r = k1 e + k2 de                                                   (eq 15)
        if k > 0:  a[j] += s * eta * r * (1, e_prev, de_prev) * wn_prev[j]  (eq 20-24)

    then wn and u are computed with the updated a. The critic judges the *last* action: r at tick k
    is the plant's answer to u(k-1), which was taken in the previous state (e_prev, de_prev) with the
    weights wn_prev, so the gradient du/da is evaluated there. ``s`` is the plant-gradient sign of
    eq 17 (``PLANT_GRADIENT_SIGN``). ``a_max`` optionally clamps every consequent to +-a_max after
    each update (None: no clamp, as in the paper).

    In the low-speed form the update is the same (x_prev = (1, e_prev, de_prev), not the scaled inputs
    the consequents see): the schedule's gains g stand for 1 / |dy/du| at that speed, which eq 17 leaves
    to eta, so r * (dy/du) * (du/da) = r * (1/g) * (g x) = r x: eq 20-24 as they are
    (docs/controllers.md, section 9).
    """

    # The paper's two parameter sets (section 5 and section 6.B).
    SIMULATION_PARAMS = {"k1": 0.05, "k2": 0.01, "eta": 0.5}
    BENCH_PARAMS = {"k1": 0.4, "k2": 0.3, "eta": 1.0}

    def __init__(self, consequents=DEFAULT_CONSEQUENTS, k1=0.05, k2=0.01, eta=0.5, a_max=None,
                 e_membership=DEFAULT_E_MEMBERSHIP, de_membership=DEFAULT_DE_MEMBERSHIP,
                 delta_max_rad=DEFAULT_DELTA_MAX_RAD, plant_gradient_sign=PLANT_GRADIENT_SIGN, form="paper",
                 speed_mps=10 / 3.6, outer_period_s=DESIGN_OUTER_PERIOD_S):
        # Validate everything before FixedFIS.__init__ stores anything.
        self._k1 = _non_negative("k1", k1)
        self._k2 = _non_negative("k2", k2)
        self._eta = _non_negative("learning rate eta", eta)
        self._a_max = None if a_max is None else _positive("a_max", a_max)
        if plant_gradient_sign not in (-1, 1):
            raise ParameterError(f"plant_gradient_sign must be -1 or +1, got {plant_gradient_sign!r}")
        self._s = int(plant_gradient_sign)
        super().__init__(consequents, e_membership, de_membership, delta_max_rad, form, speed_mps, outer_period_s)
        if self._a_max is not None and np.any(np.abs(self._initial) > self._a_max):
            raise ParameterError("a_max is smaller than an initial consequent's magnitude")

    @property
    def k1(self):
        return self._k1

    @k1.setter
    def k1(self, value):
        self._k1 = _non_negative("k1", value)

    @property
    def k2(self):
        return self._k2

    @k2.setter
    def k2(self, value):
        self._k2 = _non_negative("k2", value)

    @property
    def eta(self):
        """Learning rate (eq 20-24)."""
        return self._eta

    @eta.setter
    def eta(self, value):
        self._eta = _non_negative("learning rate eta", value)

    @property
    def a_max(self):
        return self._a_max

    @a_max.setter
    def a_max(self, value):
        self._a_max = None if value is None else _positive("a_max", value)

    @property
    def plant_gradient_sign(self):
        return self._s

    def _adapt(self, e, de):
        r = self._k1 * e + self._k2 * de
        self._r = r
        if self._k == 0:
            return  # no previous action to judge yet
        # the low-speed extension below its last knot leaves a0 alone (module docstring, point 4)
        x_prev = np.array([0.0 if self._active else 1.0, self._e, self._de])
        self._a += (self._s * self._eta * r) * np.outer(self._wn, x_prev)
        if self._a_max is not None:
            np.clip(self._a, -self._a_max, self._a_max, out=self._a)


__all__ = [
    "PLANT_GRADIENT_SIGN", "WEIGHT_SUM_EPS", "DESIGN_OUTER_PERIOD_S", "DEFAULT_DELTA_MAX_RAD",
    "DEFAULT_CONSEQUENTS", "DEFAULT_E_MEMBERSHIP", "DEFAULT_DE_MEMBERSHIP", "MembershipParams",
    "memberships", "rule_weights", "normalize", "infer", "FixedFIS", "CriticNeuroFuzzy", "RULE_NAMES",
    "CONTROLLER_FORMS", "ScheduleKnot", "LOWSPEED_SCHEDULE", "LOWSPEED_PAPER_FROM_KMH", "lowspeed_schedule",
    "BENCH_CONSEQUENTS",
]
