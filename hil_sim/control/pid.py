"""Discrete PID with the Arduino PID library's behaviour, time passed in (the inner steering loop).

    err = sp - meas
    integral += ki * err * dt;  integral = clamp(integral, out_min, out_max)   anti-windup
    d = -(meas - prev_meas) / dt          derivative on measurement: no kick on setpoint steps;
                                          0 on the first update after reset() / set_auto()
    out = clamp(kp * err + integral + kd * d, out_min, out_max);  prev_meas = meas

``set_manual(output)`` freezes the controller at ``output`` (update() returns it and only tracks the
measurement); ``set_auto()`` resumes with integral = clamp(last manual output) and the derivative
history restarted, so the first automatic output equals the manual one plus kp*err: bumpless, as
Arduino PID's ``Initialize()`` does.
"""
from hil_sim.control import ParameterError, _finite, _non_negative, _positive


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
        self.prev_meas = None
        self.manual = False

    def set_manual(self, output):
        """Manual mode: update() returns ``output`` (clamped) until set_auto()."""
        self.output = self._clamp(_finite("output", output))
        self.manual = True

    def set_auto(self):
        """Back to automatic with a bumpless transfer from the last manual output."""
        if self.manual:
            self.integral = self._clamp(self.output)
            self.prev_meas = None  # the next update sets prev_meas = meas: d = 0, no kick
        self.manual = False

    def _clamp(self, x):
        return min(max(x, self.out_min), self.out_max)

    # --- one update ---------------------------------------------------------------------------
    def update(self, setpoint, measurement, dt_s):
        sp = _finite("setpoint", setpoint)
        meas = _finite("measurement", measurement)
        dt = _positive("dt_s", dt_s)
        if self.manual:
            self.prev_meas = meas
            return self.output
        err = sp - meas
        self.integral = self._clamp(self.integral + self.ki * err * dt)
        d = 0.0 if self.prev_meas is None else -(meas - self.prev_meas) / dt
        self.output = self._clamp(self.kp * err + self.integral + self.kd * d)
        self.prev_meas = meas
        return self.output


__all__ = ["PID"]
