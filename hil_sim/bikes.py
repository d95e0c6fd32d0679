"""Named bicycle parameter sets for the linear model of eq 1 (Meijaard et al. 2007 form).

    M q'' + v C1 q' + (K1 + v^2 K2) q = f,    q = (phi_rad, delta_rad),  f = (roll_torque_Nm, steer_torque_Nm)

K1 always includes gravity (the benchmark's g*K0). Signs follow Meijaard 2007: roll and steer positive to
the right. See docs/plant.md for where every number comes from.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

#: Gravity used by the benchmark bicycle (Meijaard 2007 uses 9.81, not 9.80665).
G_BENCHMARK_MPS2 = 9.81


def _frozen(a) -> np.ndarray:
    arr = np.array(a, dtype=float)
    if arr.shape != (2, 2) or not np.all(np.isfinite(arr)):
        raise ValueError(f"bike matrices must be finite 2x2, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class BikeParams:
    """One bicycle: canonical matrices plus the geometry eq 2 and the IMU model need.

    eq=False: identity comparison, because numpy arrays have no single truth value.
    """
    name: str
    M: np.ndarray
    C1: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    wheelbase_m: float
    trail_m: float
    steer_axis_tilt_rad: float  # Meijaard's lambda, measured from the vertical
    imu_height_m: float
    # Angular momentum per unit speed of the wheels (S_R + S_F = I_Ryy/r_R + I_Fyy/r_F, and S_F), kg m.
    # Only scale_mass needs them: the wheels' spin terms do not grow when a load is added to the bike.
    spin_ST_kgm: float = 0.0
    spin_SF_kgm: float = 0.0
    description: str = ""
    mass_scale: float = 1.0

    def __post_init__(self):
        for key in ("M", "C1", "K1", "K2"):
            object.__setattr__(self, key, _frozen(getattr(self, key)))
        for key in ("wheelbase_m", "imu_height_m"):
            val = getattr(self, key)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"{key} must be a positive number, got {val!r}")
        if not (math.isfinite(self.trail_m) and math.isfinite(self.steer_axis_tilt_rad)):
            raise ValueError("trail_m and steer_axis_tilt_rad must be finite")
        if np.linalg.det(self.M) <= 0 or self.M[0, 0] <= 0:
            raise ValueError(f"mass matrix of {self.name!r} is not positive definite")

    @property
    def yaw_gain(self) -> float:
        """cos(lambda)/w: psi_dot = (v delta + c delta_dot) * yaw_gain (eq 2, Meijaard's tilt from vertical)."""
        return math.cos(self.steer_axis_tilt_rad) / self.wheelbase_m


# --- Meijaard 2007 benchmark: physical parameters (their Table 1) ---------------------------------------
BENCHMARK_PARAMETERS: dict[str, float] = {
    "w": 1.02, "c": 0.08, "lam": math.pi / 10,
    "rR": 0.3, "mR": 2.0, "IRxx": 0.0603, "IRyy": 0.12,
    "xB": 0.3, "zB": -0.9, "mB": 85.0, "IBxx": 9.2, "IBxz": 2.4, "IByy": 11.0, "IBzz": 2.8,
    "xH": 0.9, "zH": -0.7, "mH": 4.0, "IHxx": 0.05892, "IHxz": -0.00756, "IHyy": 0.06, "IHzz": 0.00708,
    "rF": 0.35, "mF": 3.0, "IFxx": 0.1405, "IFyy": 0.28,
}

# Published canonical matrices (Meijaard 2007, section 4; also in DESIGN.md). K1 = g K0 below.
_BENCH_M = [[80.81722, 2.31941332208709], [2.31941332208709, 0.29784188199686]]
_BENCH_C1 = [[0.0, 33.86641391492494], [-0.85035641456978, 1.68540397397560]]
_BENCH_K0 = [[-80.95, -2.59951685249872], [-2.59951685249872, -0.80329488458618]]
_BENCH_K2 = [[0.0, 76.59734589573222], [0.0, 2.65431523794604]]

# --- The paper's small bike (eq 4-7) and the geometry chosen for it ----------------------------------
# The paper publishes only the matrices. Its K1 and K2 entries pin down the geometry through Meijaard's
# formulas (docs/plant.md, "The paper's small bike"):
#   K1_dd / K1_pd = sin(lambda)                      -> lambda = asin(1.6/4.3) = 21.8 deg from vertical
#   K1_pd = -g S_A                                   -> S_A = 0.438 kg m
#   K2_pd = (S_T - m_T z_T) cos(lambda) / w, K2_dd = (S_A + S_F sin(lambda)) cos(lambda) / w,
#   C1_dp = -(mu S_T + S_F cos(lambda)), mu = c cos(lambda) / w
# With equal wheels (S_R = S_F) these give S_F = 0.262 kg m, w = 0.829 m, c = 0.131 m.
PAPER_TILT_RAD = math.asin(1.6 / 4.3)
PAPER_WHEELBASE_M = 0.829
PAPER_TRAIL_M = 0.131
PAPER_SF_KGM = 0.262
PAPER_ST_KGM = 2 * PAPER_SF_KGM


def _benchmark() -> BikeParams:
    p = BENCHMARK_PARAMETERS
    return BikeParams(
        name="benchmark",
        M=_BENCH_M, C1=_BENCH_C1, K1=G_BENCHMARK_MPS2 * np.array(_BENCH_K0), K2=_BENCH_K2,
        wheelbase_m=p["w"], trail_m=p["c"], steer_axis_tilt_rad=p["lam"],
        imu_height_m=1.0,  # on the rear frame near the rider's mass centre (zB = -0.9 m)
        spin_ST_kgm=p["IRyy"] / p["rR"] + p["IFyy"] / p["rF"], spin_SF_kgm=p["IFyy"] / p["rF"],
        description="Meijaard et al. 2007 benchmark bicycle with rigid rider (Proc. R. Soc. A 463:1955-1982)",
    )


def _paper() -> BikeParams:
    return BikeParams(
        name="paper",
        M=[[1.43, 0.18], [0.18, 0.08]],
        C1=[[0.0, 2.34], [-0.32, 0.42]],
        K1=[[-32.53, -4.3], [-4.3, -1.6]],
        K2=[[0.0, 4.3], [0.0, 0.6]],
        wheelbase_m=PAPER_WHEELBASE_M, trail_m=PAPER_TRAIL_M, steer_axis_tilt_rad=PAPER_TILT_RAD,
        imu_height_m=0.40,  # a small bike's frame: the mass centre is about 0.33 m up (docs/plant.md)
        spin_ST_kgm=PAPER_ST_KGM, spin_SF_kgm=PAPER_SF_KGM,
        description="the paper's small unmanned bicycle, eq 4-7 (geometry derived, see docs/plant.md)",
    )


_FACTORIES = {"paper": _paper, "benchmark": _benchmark}
BIKE_NAMES: tuple[str, ...] = tuple(_FACTORIES)
# The speed range `bikectl model` scans by default (m/s, start:stop:step). Here rather than in modelplot
# so that the command line can show it without importing the plant (scipy) at start-up.
DEFAULT_SPEEDS = "0:10:0.5"


def get_bike(name: str) -> BikeParams:
    """A named parameter set: "paper" (eq 4-7) or "benchmark" (Meijaard 2007)."""
    try:
        factory = _FACTORIES[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown bike {name!r}; known bikes: {', '.join(BIKE_NAMES)}") from None
    return factory()


def from_physical(par: dict, name: str, imu_height_m: float | None = None,
                  g_mps2: float = G_BENCHMARK_MPS2) -> BikeParams:
    """Canonical matrices from the benchmark's 25 physical parameters (Meijaard 2007 Table 1 names:
    w, c, lam, rR, mR, IRxx, IRyy, xB, zB, mB, IBxx, IBxz, IByy, IBzz, xH, zH, mH, IHxx, IHxz, IHyy,
    IHzz, rF, mF, IFxx, IFyy), computed by bicycleparameters. The IMU defaults to the rear frame's
    mass-centre height."""
    from bicycleparameters.bicycle import benchmark_par_to_canonical

    needed = set(BENCHMARK_PARAMETERS)
    missing = sorted(needed - set(par))
    if missing:
        raise ValueError(f"physical parameters of {name!r} lack: {', '.join(missing)}")
    clean = {}
    for key in needed:
        try:
            clean[key] = float(par[key])
        except (TypeError, ValueError):
            raise ValueError(f"physical parameter {key!r} of {name!r} is not a number: {par[key]!r}") from None
        if not math.isfinite(clean[key]):
            raise ValueError(f"physical parameter {key!r} of {name!r} is not finite")
    # bicycleparameters adds keys to the dict it is given: pass a copy.
    M, C1, K0, K2 = benchmark_par_to_canonical(dict(clean))
    return BikeParams(
        name=name, M=M, C1=C1, K1=g_mps2 * np.asarray(K0, dtype=float), K2=K2,
        wheelbase_m=clean["w"], trail_m=clean["c"], steer_axis_tilt_rad=clean["lam"],
        imu_height_m=imu_height_m if imu_height_m is not None else -clean["zB"],
        spin_ST_kgm=clean["IRyy"] / clean["rR"] + clean["IFyy"] / clean["rF"],
        spin_SF_kgm=clean["IFyy"] / clean["rF"],
        description=f"from physical parameters ({name})",
    )


def spin_terms(bike: BikeParams) -> tuple[np.ndarray, np.ndarray]:
    """The parts of C1 and K2 due to the wheels' spin angular momentum (Meijaard 2007 eq A 21-A 24 terms
    in S_T, S_F), which depend on the wheels' polar inertias only."""
    lam, w, c = bike.steer_axis_tilt_rad, bike.wheelbase_m, bike.trail_m
    ST, SF = bike.spin_ST_kgm, bike.spin_SF_kgm
    mu = c / w * math.cos(lam)
    g_c = mu * ST + SF * math.cos(lam)
    C1s = np.array([[0.0, g_c], [-g_c, 0.0]])
    K2s = np.array([[0.0, ST * math.cos(lam) / w], [0.0, SF * math.sin(lam) * math.cos(lam) / w]])
    return C1s, K2s


def scale_mass(bike: BikeParams, factor: float, keep_wheel_spin: bool = True) -> BikeParams:
    """The bike made `factor` times heavier (case 3: factor 1.2), as a load added in proportion to the
    existing mass distribution: every mass and every inertia times `factor`, geometry unchanged.

    Every entry of M, K1 (gravity) and the non-gyroscopic parts of C1 and K2 is linear in the masses and
    inertias, so they scale by `factor`. The wheels' spin angular momentum terms (S_T, S_F: polar
    inertias over radii) stay as they are by default, because loading a bike does not change its wheels;
    this is what makes the heavier bike less self-stable. keep_wheel_spin=False scales everything, which
    leaves the eigenvalues unchanged and only divides the input gain by `factor`.
    """
    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
        raise ValueError(f"mass scale factor must be a positive number, got {factor!r}")
    if factor == 1:
        return bike
    C1s, K2s = spin_terms(bike) if keep_wheel_spin else (np.zeros((2, 2)), np.zeros((2, 2)))
    return replace(
        bike,
        name=f"{bike.name}*{factor:g}",
        M=factor * bike.M,
        C1=C1s + factor * (bike.C1 - C1s),
        K1=factor * bike.K1,
        K2=K2s + factor * (bike.K2 - K2s),
        spin_ST_kgm=bike.spin_ST_kgm if keep_wheel_spin else factor * bike.spin_ST_kgm,
        spin_SF_kgm=bike.spin_SF_kgm if keep_wheel_spin else factor * bike.spin_SF_kgm,
        mass_scale=bike.mass_scale * factor,
        description=f"{bike.description}; mass x{factor:g}" + ("" if keep_wheel_spin else " (wheels too)"),
    )
