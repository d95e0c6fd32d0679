"""Discrete PID with the Arduino PID library's behaviour, time passed in (the inner steering loop).

    err = sp - meas
    integral += ki * err * dt;  integral = clamp(integral, out_min, out_max)   anti-windup
    d = -(meas - meas_w) / (w * dt)       derivative on measurement: no kick on setpoint steps;
                                          meas_w the measurement w updates ago; the history starts
                                          filled with the first update's after reset() / set_auto(),
                                          so that update's d is 0
    out = clamp(kp * err + integral + kd * d, out_min, out_max)

The derivative's window w is the most periods, up to two, that fit in 2 ms (at least one): two at
1 kHz, one at 500 Hz and slower (``derivative_window``). At 500 Hz and slower this is the Arduino PID
library's one-period derivative. Why two at 1 kHz: on the bench's 800-count encoder one count in 1 ms
is a derivative kick twice that of 2 ms, and with the gains tuned at 500 Hz the 1 kHz loop chattered
at full duty (docs/controllers.md, "The steering PID's derivative window"). The loop period is
constant in practice; with a varying dt the window is w times the current dt, as in the firmware.

``set_manual(output)`` freezes the controller at ``output`` (update() returns it, the state stays
as it is); ``set_auto()`` resumes with integral = clamp(last manual output) and the derivative
history restarted, so the first automatic output equals the manual one plus kp*err: bumpless, as
Arduino PID's ``Initialize()`` does.
"""
from hil_sim.control import ParameterError, _finite, _non_negative, _positive

D_WINDOW_S = 0.002     # the derivative's window: as many periods as fit, up to two
D_WINDOW_PERIODS_MAX = 2


def derivative_window(dt_s):
    """Periods the derivative spans at period dt_s: the most, up to two, that fit in 2 ms, at least one."""
    return max(1, min(D_WINDOW_PERIODS_MAX, int(D_WINDOW_S / dt_s + 1e-9)))


class PID:
    def __init__(self, kp, ki, kd, out_min, out_max):
        self._set_gains(kp, ki, kd)
        self.set_output_limits(out_min, out_max)
        self.reset()

    # --- parameters ---------------------------------------------------------------------------
    def _set_gains(self, kp, ki, kd):
        # Negative gains are refused as Arduino PID's SetTunings does: the loop's direction belongs
        # in the plant's sign, not in a gain that silently flips feedback into positive feedback.
        kp = _non_negative("kp", kp)
        ki = _non_negative("ki", ki)
        kd = _non_negative("kd", kd)
        self.kp, self.ki, self.kd = kp, ki, kd

    def set_gains(self, kp, ki, kd):
        """New gains; the integral term is kept (it already holds ki*err*dt, so no bump)."""
        self._set_gains(kp, ki, kd)

    def set_output_limits(self, out_min, out_max):
        lo = _finite("out_min", out_min)
        hi = _finite("out_max", out_max)
        if not lo < hi:
            raise ParameterError(f"out_min must be < out_max, got {out_min!r} >= {out_max!r}")
        self.out_min, self.out_max = lo, hi
        if hasattr(self, "integral"):
            self.integral = self._clamp(self.integral)
            self.output = self._clamp(self.output)

    # --- state --------------------------------------------------------------------------------
    def reset(self):
        """Integral to 0, derivative history cleared, automatic mode, output 0 (clamped)."""
        self.integral = self._clamp(0.0)
        self.output = self._clamp(0.0)
        self.past_meas = None   # the measurements of the last updates, newest first
        self.manual = False

    def set_manual(self, output):
        """Manual mode: update() returns ``output`` (clamped) until set_auto()."""
        self.output = self._clamp(_finite("output", output))
        self.manual = True

    def set_auto(self):
        """Back to automatic with a bumpless transfer from the last manual output."""
        if self.manual:
            self.integral = self._clamp(self.output)
            self.past_meas = None  # the next update fills the history with its meas: d = 0, no kick
        self.manual = False

    def _clamp(self, x):
        return min(max(x, self.out_min), self.out_max)

    # --- one update ---------------------------------------------------------------------------
    def update(self, setpoint, measurement, dt_s):
        sp = _finite("setpoint", setpoint)
        meas = _finite("measurement", measurement)
        dt = _positive("dt_s", dt_s)
        if self.manual:  # the history restarts at set_auto(): nothing to track
            return self.output
        past = self.past_meas or (meas,) * D_WINDOW_PERIODS_MAX
        self.past_meas = (meas,) + past[:-1]
        err = sp - meas
        self.integral = self._clamp(self.integral + self.ki * err * dt)
        w = derivative_window(dt)
        d = -(meas - past[w - 1]) / (w * dt)
        self.output = self._clamp(self.kp * err + self.integral + self.kd * d)
        return self.output


__all__ = ["PID"]
