"""Step-response and tracking metrics, defined once for the whole project.

Every command that prints metrics (`bikectl sim`, `bikectl hil`, `bikectl report`) calls `compute_metrics`, so a
figure means the same thing everywhere. All angles are in degrees, times in seconds.

Definitions (e(t) = phi_ref(t) - phi(t), e0 = e(0)):
- overshoot_deg: how far the roll goes past the reference, on the side opposite to the initial error:
  max(0, max_t(-sign(e0) * e(t))). With phi0 = -15 deg and phi_ref = 0 it is the largest positive roll.
  Zero when e0 == 0 (pure tracking runs have no overshoot to speak of).
- settling_time_s: the earliest time after which |e(t)| stays inside the band for the rest of the run.
  Band: `band_deg` if given (a scenario may state it), else 2 % of |e0|. None when the run ends outside the band
  (it did not settle), 0.0 when it never leaves the band.
- rise_time_s: time from |e| first falling to 90 % of |e0| until it first falls to 10 % of |e0| (None if it never
  does, or e0 == 0).
- rms_error_deg: root mean square of e(t) over the whole run (uniform samples).
- control_effort_Nm2s: integral of torque^2 dt (rectangle rule on the samples), peak_torque_Nm: max |torque|.
- max_abs_roll_deg: max |phi| over the run.
- end_abs_error_deg: max |e(t)| over the last UPRIGHT_WINDOW_S (1 s) of the run (the whole run if shorter).
- balanced: the bike ENDS upright. All three of:
  1. |phi| never exceeded the fall limit (`fall_limit_deg`, default FALL_LIMIT_DEG);
  2. |e| stayed within UPRIGHT_BAND_DEG (10 deg) over the last second (e, not phi, so that a run tracking a
     lean reference counts as upright on the reference; with phi_ref = 0 it is the roll);
  3. it is not diverging: the peak |e| over the last W is at most DIVERGENCE_RATIO (1.5) times the peak over
     the W before it, or below DIVERGENCE_FLOOR_DEG (1 deg). W = DIVERGENCE_WINDOW_S (3 s), or half the
     reference's period when that is longer, or half the run when the run is shorter than 2 W.
  Why these numbers (docs/envelope.md, "balanced"): a run that ends at 32 deg and falling used to count
  as balanced because only the fall limit was checked. 10 deg is wider than the worst error of any run that
  holds the bike up (the fixed FIS tracking the bench-2 sine: 6.3 deg over the last second) and far below the
  arming limit (25 deg) and the firmware's fall limit (35 deg). The growth test compares windows longer than
  half the slowest closed-loop oscillation (|e| of a 6 s oscillation peaks every 3 s, so each window holds a
  peak: a steady or decaying oscillation, or a tracked sine, gives a ratio near or below 1), and it catches
  a slow escape that is still inside the band: of the bench runs in docs/envelope.md, those that were up at
  8 s but fell within 20 s had ratios of 4.0 to 8.8 at 8 s; those still up at 20 s (above the floor) 1.15 or
  less.
- tracking_rms_deg: for a periodic reference (a sine: pass its period), the RMS of e(t) over the last
  `tracking_periods` whole periods of the run (default 1): how well the loop tracks once it has converged,
  without the start-up transient that rms_error_deg includes. None without a period, or when the run is
  shorter than those periods (a run that fell ends early: None too).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

DEFAULT_BAND_FRACTION = 0.02
"""Settling band as a fraction of the initial error, unless a scenario states its own band."""

FALL_LIMIT_DEG = 45.0
"""Beyond this roll the bike is considered fallen (the linear model is meaningless there anyway)."""

UPRIGHT_BAND_DEG = 10.0
"""balanced: |e| must stay within this over the last UPRIGHT_WINDOW_S of the run."""

UPRIGHT_WINDOW_S = 1.0
"""balanced: the final stretch of the run that must be upright."""

DIVERGENCE_WINDOW_S = 3.0
"""balanced: the windows of the growth test (at least half the reference's period)."""

DIVERGENCE_RATIO = 1.5
"""balanced: growth of the peak |e| from one window to the next that counts as diverging (above
DIVERGENCE_FLOOR_DEG)."""

DIVERGENCE_FLOOR_DEG = 1.0
"""balanced: below this peak |e| in the last window no growth counts (sensor-noise-level wobble)."""


@dataclass
class Metrics:
    overshoot_deg: float
    settling_time_s: Optional[float]
    settling_band_deg: float
    rise_time_s: Optional[float]
    rms_error_deg: float
    control_effort_Nm2s: float
    peak_torque_Nm: float
    max_abs_roll_deg: float
    balanced: bool
    tracking_rms_deg: Optional[float] = None
    end_abs_error_deg: Optional[float] = None

    def as_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in asdict(self).items()}


def settling_time(t: np.ndarray, err: np.ndarray, band: float) -> Optional[float]:
    """Earliest time after which |err| stays within band; None if the last sample is outside."""
    outside = np.flatnonzero(np.abs(err) > band)
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == len(t) - 1:
        return None
    return float(t[last + 1])


def rise_time(t: np.ndarray, err: np.ndarray, e0: float) -> Optional[float]:
    if e0 == 0.0:
        return None
    a = np.abs(err)
    i90 = np.flatnonzero(a <= 0.9 * abs(e0))
    i10 = np.flatnonzero(a <= 0.1 * abs(e0))
    if i90.size == 0 or i10.size == 0:
        return None
    return float(t[i10[0]] - t[i90[0]])


def tracking_rms(t: np.ndarray, err: np.ndarray, period_s: float, periods: int = 1,
                 duration_s: Optional[float] = None) -> Optional[float]:
    """RMS of err over the last `periods` periods before duration_s (default: the last sample's time);
    None when the samples do not cover that window (the run ended early)."""
    if not (period_s > 0) or periods < 1:
        raise ValueError(f"tracking needs a period > 0 s and >= 1 period, got {period_s} s, {periods}")
    end = float(t[-1]) if duration_s is None else float(duration_s)
    start = end - periods * period_s
    if start < float(t[0]) - 1e-9 or float(t[-1]) < end - 1e-9:
        return None
    window = (t >= start - 1e-9) & (t <= end + 1e-9)
    return float(np.sqrt(np.mean(err[window] ** 2)))


def ends_upright(t: np.ndarray, err: np.ndarray, band_deg: float = UPRIGHT_BAND_DEG,
                 window_s: float = UPRIGHT_WINDOW_S, period_s: Optional[float] = None) -> tuple[bool, float]:
    """(upright, peak |err| over the last window_s): conditions 2 and 3 of `balanced` (module docstring).

    The band applies to the samples with t > t_end - window_s (all of them for a shorter run); the growth
    test compares the peaks over the last W and the W before it."""
    t = np.asarray(t, dtype=float)
    a = np.abs(np.asarray(err, dtype=float))
    start, end = float(t[0]), float(t[-1])
    eps = 1e-9 * max(1.0, abs(end))
    last = t > end - window_s + eps
    if not last.any():
        last[-1] = True
    peak = float(np.max(a[last]))
    w = max(DIVERGENCE_WINDOW_S, 0.5 * period_s if period_s else 0.0)
    w = min(w, 0.5 * (end - start))
    late = t > end - w + eps
    early = (t > end - 2 * w + eps) & ~late
    diverging = False
    if late.any() and early.any():
        late_peak, early_peak = float(np.max(a[late])), float(np.max(a[early]))
        diverging = late_peak > DIVERGENCE_FLOOR_DEG and late_peak > DIVERGENCE_RATIO * early_peak
    return (peak <= band_deg and not diverging), peak


def compute_metrics(t_s, phi_deg, phi_ref_deg, torque_Nm=None, band_deg: Optional[float] = None,
                    fall_limit_deg: float = FALL_LIMIT_DEG, period_s: Optional[float] = None,
                    tracking_periods: int = 1, duration_s: Optional[float] = None) -> Metrics:
    t = np.asarray(t_s, dtype=float)
    phi = np.asarray(phi_deg, dtype=float)
    ref = np.asarray(phi_ref_deg, dtype=float)
    if t.ndim != 1 or t.size < 2 or phi.shape != t.shape or ref.shape != t.shape:
        raise ValueError("metrics need equal-length 1-D arrays of at least 2 samples (t, phi, phi_ref)")
    err = ref - phi
    e0 = float(err[0])
    if band_deg is None:
        if e0 == 0.0:
            raise ValueError("the initial error is zero: state a settling band (settling_band_deg)")
        band_deg = DEFAULT_BAND_FRACTION * abs(e0)
    if not (band_deg > 0):
        raise ValueError(f"settling band must be > 0 deg, got {band_deg}")
    overshoot = 0.0 if e0 == 0.0 else max(0.0, float(np.max(-math.copysign(1.0, e0) * err)))
    if torque_Nm is None:
        effort, peak = 0.0, 0.0
    else:
        tau = np.asarray(torque_Nm, dtype=float)
        dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
        effort = float(np.sum(tau ** 2 * dt))
        peak = float(np.max(np.abs(tau)))
    max_roll = float(np.max(np.abs(phi)))
    upright, end_error = ends_upright(t, err, period_s=period_s)
    return Metrics(
        overshoot_deg=overshoot,
        settling_time_s=settling_time(t, err, band_deg),
        settling_band_deg=float(band_deg),
        rise_time_s=rise_time(t, err, e0),
        rms_error_deg=float(np.sqrt(np.mean(err ** 2))),
        control_effort_Nm2s=effort,
        peak_torque_Nm=peak,
        max_abs_roll_deg=max_roll,
        balanced=bool(max_roll <= fall_limit_deg and upright),
        tracking_rms_deg=(None if period_s is None or max_roll > fall_limit_deg
                          else tracking_rms(t, err, period_s, tracking_periods, duration_s)),
        end_abs_error_deg=end_error,
    )
