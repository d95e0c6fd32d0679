"""`TwinHil`: the firmware's double-precision twin behind the interface of a firmware in the loop (no
firmware): hil_sim.loop.FirmwareTwin plus what app.cpp does around its control step. The yardstick of the
HIL tests and of `open_loop_compare`."""
from __future__ import annotations

import math
from typing import Optional

from ..control.fuzzy import CONTROLLER_FORMS
from ..loop import DEG, ControllerConfig
from ..sensors import QuadratureEncoder
from .interface import MOTOR_TOP, TABLE_LIMIT, TABLE_Q, TickReply, host_protocol


class _Reply:
    """A reply of the twin, shaped like the protocol's Message where run_hil reads it."""

    def __init__(self, name, **kw):
        self.name = name
        self.__dict__.update(kw)


class TwinHil:
    """The double-precision reference of the firmware in the same loop: hil_sim.loop.FirmwareTwin (Kalman,
    outer controller, PID in double) wrapped in what the firmware does around its control step (app.cpp):
    gyro bias calibration (256 still samples, rounded mean, Kalman reseeded), ARM resetting the PID, the
    reference of SET_MODE, duty quantized to Timer1 counts, and the safety latches (FALL, IMU_ABSENT,
    IMU_STALE, HIL_TIMEOUT). The yardstick for "the firmware in the loop stays within X of the reference"."""
    name = "double-precision twin (FirmwareTwin + the firmware's start-up and safety)"
    deterministic = True

    CAL_SAMPLES, CAL_SPREAD_LSB = 256, 262

    def __init__(self, loop_rate_hz: int = 500, consequents=None):
        """consequents: the initial table of the firmware it stands for (default: the reference's motor-mode
        table); give a firmware run's `config.consequents` to compare with that run."""
        SCHEMA = host_protocol()[0]
        self.schema = SCHEMA
        self.table = [list(r) for r in (consequents if consequents is not None
                                        else ControllerConfig().resolved("motor").consequents)]
        self.rate = loop_rate_hz
        self.params = {p.name: p.default for p in SCHEMA.params}
        self.F = SCHEMA.enums["fault"]
        self.S = SCHEMA.enums["status"]
        self.twin = None
        self.armed = False
        self.faults = 0
        self.calibrated = False
        self.cal = []
        self.bias = 0
        self.last = None
        self.same = 0
        self.idle_ms = 0.0
        self.tick_no = 0
        self.mode = ("BALANCE", None, 0)
        self.ticks = 0
        self._tel = []

    def close(self):
        pass

    def boot(self):
        return _Reply("VERSION", variant=1, fw_major=0, fw_minor=0, fw_patch=0)

    def _config(self):
        p = self.params
        return ControllerConfig(loop_period_s=1.0 / self.rate,
                                outer_period_s=p["outer_decimation"] / self.rate, k1=p["critic_k1"],
                                k2=p["critic_k2"], eta=p["eta"], delta_max_rad=p["delta_max"], pid_kp=p["pid_kp"],
                                pid_ki=p["pid_ki"], pid_kd=p["pid_kd"], consequents=self.table,
                                controller_form=CONTROLLER_FORMS[int(p["controller_form"])])

    def _new_twin(self):
        from ..loop import FirmwareTwin, make_outer_controller
        cfg = self._config()
        outer = make_outer_controller("critic" if self.params["adaptation"] else "fis", cfg,
                                      speed_mps=self.params["speed_mps"])
        self.twin = FirmwareTwin(cfg, outer, QuadratureEncoder().counts_per_rad,
                                 speed_mps=self.params["speed_mps"], imu_height_m=self.params["imu_height_m"])

    def consequents(self):
        """The current (adapted) table, as the firmware's CONSEQUENTS_GET; the initial one before a twin runs."""
        if self.twin is not None:
            return [list(map(float, r)) for r in self.twin.outer.consequents]
        return [list(r) for r in self.table]

    def _consequents_set(self, rule, a):
        """CONSEQUENTS_SET as the firmware's settings::set_consequents: disarmed, rule 0..8, its 3 FXQ_A words
        within +-500 2^22 before any is stored; the initial and the current table."""
        err = self.schema.enums["error"]
        if self.armed:
            return _Reply("ERROR", code=err["BAD_STATE"], detail=0)
        if not 0 <= rule <= 8:
            return _Reply("ERROR", code=err["BAD_ARGUMENT"], detail=0)
        limit = int(TABLE_LIMIT) << TABLE_Q
        for k, w in enumerate(a):
            if abs(w) > limit:
                return _Reply("ERROR", code=err["OUT_OF_RANGE"], detail=k)
        for m, w in enumerate(a):
            v = w / (1 << TABLE_Q)
            self.table[rule][m] = v
            if self.twin is not None:
                self.twin.outer.set_consequent(rule, m, v)
        return _Reply("ACK")

    def request(self, name, reply=None, max_periods=None, **fields):  # max_periods: as the links (no wait here)
        if name == "CONSEQUENTS_SET":
            return self._consequents_set(fields["rule"], list(fields["a"]))
        if name == "CONSEQUENTS_GET":
            g = fields.get("group", 255)
            return _Reply("CONSEQUENTS", group=g, a=[v for r in self.consequents()[3 * g:3 * g + 3] for v in r])
        if name == "PARAM_SET":
            pname = self.schema.param(fields["param_id"]).name
            self.params[pname] = fields["value"]
            return _Reply("PARAM_VALUE", value=fields["value"])
        if name == "PARAM_GET":
            return _Reply("PARAM_VALUE", value=self.params[self.schema.param(fields["param_id"]).name])
        if fields.get("command") == "ARM":
            blocking = self.F["FALL"] | self.F["IMU_ABSENT"] | self.F["IMU_STALE"] | self.F["HIL_TIMEOUT"]
            if not self.calibrated or self.faults & blocking:
                return _Reply("ERROR", code=self.schema.enums["error"]["BAD_STATE"], detail=0)
            self.armed = True
            self.twin.pid.reset()
            return _Reply("ACK")
        if fields.get("command") == "RESET_ADAPTATION":
            self.twin.reset_adaptation()
            return _Reply("ACK")
        if fields.get("command") == "SET_MODE":
            self.mode = (fields["mode"], dict(fields), self.tick_no)
            return _Reply("ACK")
        return _Reply("ACK")

    def _phi_ref_rad(self):
        mode, f, t0 = self.mode
        if mode != "TRACK":
            return 0.0
        t = (self.tick_no - t0 - 1) / self.rate   # app.cpp: the first tick after SET_MODE takes phase 0
        deg = f.get("ref_deg", 0.0)
        if f.get("shape") == "STEP" and t < f.get("delay_s", 0.0):
            deg = 0.0
        elif f.get("shape") == "SINE":
            deg += f.get("amplitude_deg", 0.0) * math.sin(2 * math.pi * f.get("freq_hz", 0.0) * t)
        return deg * DEG

    def _latch(self, bit):
        self.faults |= self.F[bit]
        self.armed = False

    def tick(self, k, counts, encoder, fault_bits=0, corrupt=False) -> Optional[TickReply]:
        if corrupt:
            self.idle()
            return None
        self.idle_ms = 0.0
        self.tick_no += 1
        self.ticks += 1
        ok = not fault_bits & 1
        s = self.last if (fault_bits & 2 or not ok) and self.last is not None else tuple(counts)
        imu_ok = True
        if not ok:
            imu_ok = False
            self._latch("IMU_ABSENT")
        else:
            if s == self.last:
                self.same += 1
                if self.same >= int(self.params["imu_timeout_ms"]) * self.rate // 1000:
                    self._latch("IMU_STALE")
            else:
                self.same = 0
            imu_ok = not self.faults & (self.F["IMU_STALE"] | self.F["IMU_ABSENT"])
            self.last = s
        if self.twin is None:
            self._new_twin()
        if imu_ok and not self.calibrated:
            self.cal.append(s)
            gxs = [c[4] for c in self.cal]
            if max(gxs) - min(gxs) > self.CAL_SPREAD_LSB:
                self.cal = []
            elif len(self.cal) >= self.CAL_SAMPLES:
                # app.cpp: biases from the 256 samples, ctl.reset(), then this tick's step on this sample
                self._new_twin()
                self.twin.calibrate(self.cal)
                self.calibrated = True
        self.twin.adapting = self.armed   # app::adapting(): the critic learns only while armed (BALANCE, TRACK)
        u_duty, direction = self.twin.step(tuple(s), encoder, self._phi_ref_rad())
        if self.armed and abs(self.twin.phi_est_rad) > self.params["fall_limit_deg"] * DEG:
            self._latch("FALL")
        run = self.armed and imu_ok
        d = min(int(math.floor(u_duty * MOTOR_TOP + 0.5)), int(self.params["motor_duty_limit"])) if run else 0
        status = ((self.S["ARMED"] if self.armed else 0) | (self.S["FAULT_LATCHED"] if self.faults else 0)
                  | (self.S["CALIBRATED"] if self.calibrated else 0) | (self.S["IMU_OK"] if imu_ok else 0))
        if self.ticks % int(self.params["telemetry_divider"] or 1) == 0:
            o = self.twin.outer
            self._tel.append(_Reply("TELEMETRY", phi_deg=self.twin.phi_est_rad / DEG, delta_ref_deg=self.twin.delta_ref / DEG,
                                    critic_r=getattr(o, "r", 0.0), faults=self.faults, rx_rejected=0, overruns=0,
                                    status=status))
        return TickReply(d / MOTOR_TOP, direction if run else 0, status, 0.0)

    def idle(self):
        self.idle_ms += 1000.0 / self.rate
        if self.armed and self.idle_ms > self.params["hil_timeout_ms"]:
            self._latch("HIL_TIMEOUT")

    def telemetry(self):
        tel, self._tel = self._tel, []
        return tel

    def stats(self) -> dict:
        return {"link": self.name, "ticks": self.ticks}
