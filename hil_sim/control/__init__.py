"""Double-precision reference controllers: the yardstick for the fixed-point firmware core.

Everything here is pure Python + numpy, never reads a clock (time is passed in) and follows the
specification written out in ``docs/controllers.md`` (the same contract the C++ core follows).

- :class:`KalmanRoll` / :class:`KalmanRollMatrix` -- the two-state roll/gyro-bias filter of eq 25-36.
- :class:`FixedFIS` / :class:`CriticNeuroFuzzy` -- the 9-rule TSK controller of Table I and eq 8-24.
- :class:`PID` -- the inner steering loop (Arduino-PID behaviour, dt passed in).
- :func:`design_lqr` / :class:`LQRBalance` -- the yardstick a control engineer would pick.
"""
from bikectl.errors import BikectlError


class ParameterError(BikectlError, ValueError):
    """A controller parameter or input is non-finite or out of range.

    It is a ``ValueError`` (what the specification asks for) and a ``BikectlError`` (so the command
    line prints ``error: ...`` instead of a traceback). The message always names the parameter.
    """


def _finite(name, value):
    """Return ``value`` as a float, or raise ParameterError naming ``name`` if it is not a finite number."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a number, got {value!r}") from None
    if x != x or x in (float("inf"), float("-inf")):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return x


def _positive(name, value):
    x = _finite(name, value)
    if x <= 0.0:
        raise ParameterError(f"{name} must be > 0, got {value!r}")
    return x


def _non_negative(name, value):
    x = _finite(name, value)
    if x < 0.0:
        raise ParameterError(f"{name} must be >= 0, got {value!r}")
    return x


# Submodules import ParameterError from here, so it must be defined before they are imported.
from hil_sim.control.kalman import KalmanRoll, KalmanRollMatrix, roll_from_accel  # noqa: E402
from hil_sim.control.fuzzy import (  # noqa: E402
    DEFAULT_CONSEQUENTS,
    DEFAULT_DE_MEMBERSHIP,
    DEFAULT_E_MEMBERSHIP,
    DESIGN_OUTER_PERIOD_S,
    PLANT_GRADIENT_SIGN,
    CriticNeuroFuzzy,
    FixedFIS,
    MembershipParams,
    infer,
    memberships,
    rule_weights,
)
from hil_sim.control.pid import PID  # noqa: E402
from hil_sim.control.lqr import LQRBalance, design_lqr, steady_state, zoh  # noqa: E402

__all__ = [
    "ParameterError",
    "KalmanRoll",
    "KalmanRollMatrix",
    "roll_from_accel",
    "DEFAULT_CONSEQUENTS",
    "DEFAULT_DE_MEMBERSHIP",
    "DEFAULT_E_MEMBERSHIP",
    "DESIGN_OUTER_PERIOD_S",
    "PLANT_GRADIENT_SIGN",
    "CriticNeuroFuzzy",
    "FixedFIS",
    "MembershipParams",
    "infer",
    "memberships",
    "rule_weights",
    "PID",
    "LQRBalance",
    "design_lqr",
    "steady_state",
    "zoh",
]
