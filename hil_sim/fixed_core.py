"""The fixed-point firmware core (firmware/core/*.cpp) built for the host and driven through ctypes.

``build_library()`` compiles the same sources the UNO runs with ``g++ -std=gnu++11 -O2`` into a shared
library (cached by a hash of the sources); the classes below wrap its extern "C" API (core_api.h) in
SI-ish units so that tests and the closed loop can use the fixed-point controller like the double
reference in hil_sim/control/:

    core = FixedCore()                      # one whole control step object
    out = core.step(ay, az, gx, enc, dt_us) # raw sensor words in, PID output (float) out
    fz = FixedFuzzy(critic=True); fz.step(phi_ref_rad, phi_rad) -> delta_ref_rad
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CORE_DIR = REPO / "firmware" / "core"

# Q formats (fraction bits): must match firmware/core/fixed.h (checked against fxc_qinfo on load).
Q = {"DEG": 22, "P": 30, "DT": 31, "RAD": 28, "A": 22, "K": 24, "Z": 16, "W": 16, "G": 20, "OUT": 16, "DRATE": 20}
_QORDER = ["DEG", "P", "DT", "RAD", "A", "K", "Z", "W", "G", "OUT", "DRATE"]

STATUS = {0: "ok", -1: "non-finite value", -2: "value out of range", -3: "index out of range"}


class FixedCoreError(ValueError):
    """A setter of the core refused a value (the core stored nothing)."""


def core_sources() -> list[Path]:
    return sorted(CORE_DIR.glob("*.cpp"))


def _hash(extra: str) -> str:
    h = hashlib.sha256(extra.encode())
    for p in sorted(CORE_DIR.glob("*.[ch]*")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:16]


def build_library(out_dir: str | os.PathLike | None = None, sanitize: bool = False) -> Path:
    """Compile the core as a host shared library; returns its path (reused while sources are unchanged)."""
    flags = ["-std=gnu++11", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC"]
    if sanitize:
        flags += ["-O1", "-g", "-fsanitize=undefined,address", "-fno-sanitize-recover=all",
                  "-fno-omit-frame-pointer"]
    out_dir = Path(out_dir or os.environ.get("BIKECTL_BUILD_DIR", Path(tempfile.gettempdir()) / "bikectl-build"))
    out_dir.mkdir(parents=True, exist_ok=True)
    lib = out_dir / f"libfxcore-{_hash(' '.join(flags))}{'-asan' if sanitize else ''}.so"
    if not lib.exists():
        tmp = lib.with_suffix(f".{os.getpid()}.tmp")
        cmd = ["g++", *flags, "-I", str(CORE_DIR), *map(str, core_sources()), "-o", str(tmp), "-lm"]
        res = subprocess.run(cmd, capture_output=True, text=True)
        if res.returncode != 0:
            raise RuntimeError(f"building the core failed:\n{' '.join(cmd)}\n{res.stderr}")
        os.replace(tmp, lib)
    return lib


_LIB = None


def load_library(path: str | os.PathLike | None = None):
    global _LIB
    if path is None and _LIB is not None:
        return _LIB
    lib = ctypes.CDLL(str(path or build_library()))
    i32, u16, d, vp = ctypes.c_int32, ctypes.c_uint16, ctypes.c_double, ctypes.c_void_p
    sigs = {
        "fxc_qinfo": (i32, [i32]), "fxc_atan2_deg": (i32, [i32, i32]), "fxc_sigmoid": (u16, [i32]),
        "fxc_gauss": (u16, [i32]), "fxc_mul": (i32, [i32, i32, i32]), "fxc_add": (i32, [i32, i32]),
        "fxc_sub": (i32, [i32, i32]), "fxc_mulw": (i32, [i32, u16]), "fxc_div_frac": (i32, [i32, i32, i32]),
        "fxc_kalman_size": (u16, []), "fxc_kalman_init": (None, [vp]),
        "fxc_kalman_set_params": (i32, [vp, d, d, d]), "fxc_kalman_set_angle": (None, [vp, i32]),
        "fxc_kalman_update": (i32, [vp, i32, i32, i32]), "fxc_kalman_state": (None, [vp, vp]),
        "fxc_fuzzy_size": (u16, []), "fxc_fuzzy_init": (None, [vp, i32]), "fxc_fuzzy_reset": (None, [vp]),
        "fxc_fuzzy_set_membership": (i32, [vp, i32, d, d, d]), "fxc_fuzzy_set_critic": (i32, [vp, d, d, d]),
        "fxc_fuzzy_set_delta_max": (i32, [vp, d]), "fxc_fuzzy_set_a_max": (i32, [vp, d]),
        "fxc_fuzzy_set_consequent": (i32, [vp, i32, i32, d]), "fxc_fuzzy_step": (i32, [vp, i32, i32]),
        "fxc_fuzzy_consequents": (None, [vp, vp]), "fxc_fuzzy_wn": (None, [vp, vp]),
        "fxc_fuzzy_state": (None, [vp, vp]),
        "fxc_fuzzy_step_ext": (i32, [vp, i32, i32, i32, i32]), "fxc_fuzzy_set_form": (i32, [vp, i32]),
        "fxc_fuzzy_set_speed": (i32, [vp, d]), "fxc_fuzzy_set_outer_period": (i32, [vp, i32, i32]),
        "fxc_fuzzy_schedule": (None, [vp, vp]),
        "fxc_pid_size": (u16, []), "fxc_pid_init": (None, [vp]), "fxc_pid_set_gains": (i32, [vp, d, d, d]),
        "fxc_pid_set_limits": (i32, [vp, d, d]), "fxc_pid_reset": (None, [vp]),
        "fxc_pid_set_manual": (None, [vp, i32]), "fxc_pid_set_auto": (None, [vp]),
        "fxc_pid_update": (i32, [vp, i32, i32, i32]), "fxc_pid_integral": (i32, [vp]),
        "fxc_step_size": (u16, []), "fxc_step_init": (None, [vp]), "fxc_step_reset": (None, [vp]),
        "fxc_step_kalman": (vp, [vp]), "fxc_step_fuzzy": (vp, [vp]), "fxc_step_pid": (vp, [vp]),
        "fxc_step_set_decimation": (i32, [vp, i32]), "fxc_step_set_phi_ref": (i32, [vp, d]),
        "fxc_step_set_gyro_scale": (i32, [vp, d]), "fxc_step_set_counts_per_rev": (i32, [vp, d]),
        "fxc_step": (i32, [vp, i32, i32, i32, i32, i32]), "fxc_step_state": (None, [vp, vp]),
        "fxc_step_set_speed": (i32, [vp, d]), "fxc_step_set_imu_height": (i32, [vp, d]),
        "fxc_step_gz": (i32, [vp, i32, i32, i32, i32, i32, i32]), "fxc_step_accel": (vp, [vp]),
        "fxc_accel_size": (u16, []), "fxc_accel_init": (None, [vp]), "fxc_accel_reset": (None, [vp]),
        "fxc_accel_set_params": (i32, [vp, d, d]),
        "fxc_accel_update": (i32, [vp, i32, i32, i32, i32, i32, i32]), "fxc_accel_a_over_g": (i32, [vp]),
    }
    for name, (res, args) in sigs.items():
        f = getattr(lib, name)
        f.restype, f.argtypes = res, args
    for i, name in enumerate(_QORDER):
        if lib.fxc_qinfo(i) != Q[name]:
            raise RuntimeError(f"Q format {name} of the library ({lib.fxc_qinfo(i)}) differs from fixed_core.Q")
    if path is None:
        _LIB = lib
    return lib


def to_q(x: float, name: str) -> int:
    """Round-to-nearest Q word of ``x`` (saturated to int32)."""
    v = int(round(x * (1 << Q[name])))  # ties: away from zero; setters use floor(x+0.5)
    return max(-(1 << 31), min((1 << 31) - 1, v))


def from_q(v: int, name: str) -> float:
    return v / float(1 << Q[name])


def _check(status: int, what: str):
    if status != 0:
        raise FixedCoreError(f"{what}: {STATUS.get(status, status)}")


class _Obj:
    _kind = ""

    def __init__(self, lib=None, mem=None, keep=None):
        self.lib = lib or load_library()
        if mem is None:
            self._buf = ctypes.create_string_buffer(getattr(self.lib, f"fxc_{self._kind}_size")())
            self.ptr = ctypes.cast(self._buf, ctypes.c_void_p)
        else:
            self._buf, self.ptr = keep, ctypes.c_void_p(mem)


class FixedKalman(_Obj):
    """KalmanQ: deg, deg/s, s like hil_sim.control.kalman.KalmanRoll."""
    _kind = "kalman"

    def __init__(self, lib=None, _mem=None, _keep=None):
        super().__init__(lib, _mem, _keep)
        if _mem is None:
            self.lib.fxc_kalman_init(self.ptr)

    def set_params(self, q_angle, q_bias, r_measure):
        _check(self.lib.fxc_kalman_set_params(self.ptr, q_angle, q_bias, r_measure), "kalman parameters")

    def set_angle(self, angle_deg):
        self.lib.fxc_kalman_set_angle(self.ptr, to_q(angle_deg, "DEG"))

    def step(self, new_angle_deg, new_rate_dps, dt_s):
        return from_q(self.lib.fxc_kalman_update(self.ptr, to_q(new_angle_deg, "DEG"), to_q(new_rate_dps, "DEG"),
                                                 to_q(dt_s, "DT")), "DEG")

    def state_q(self):
        out = (ctypes.c_int32 * 7)()
        self.lib.fxc_kalman_state(self.ptr, out)
        return list(out)

    @property
    def angle_deg(self):
        return from_q(self.state_q()[0], "DEG")

    @property
    def bias_dps(self):
        return from_q(self.state_q()[1], "DEG")

    @property
    def P(self):
        s = self.state_q()
        return [[from_q(s[3], "P"), from_q(s[4], "P")], [from_q(s[5], "P"), from_q(s[6], "P")]]


class FixedFuzzy(_Obj):
    """FuzzyQ: the critic neuro-fuzzy controller (critic=True) or the fixed FIS, in rad."""
    _kind = "fuzzy"

    def __init__(self, critic=True, lib=None, _mem=None, _keep=None):
        super().__init__(lib, _mem, _keep)
        if _mem is None:
            self.lib.fxc_fuzzy_init(self.ptr, 1 if critic else 0)

    def reset(self):
        self.lib.fxc_fuzzy_reset(self.ptr)

    def set_membership(self, input_index, slope, centre, sigma):
        _check(self.lib.fxc_fuzzy_set_membership(self.ptr, input_index, slope, centre, sigma), "membership")

    def set_critic(self, k1, k2, eta):
        _check(self.lib.fxc_fuzzy_set_critic(self.ptr, k1, k2, eta), "critic parameters")

    def set_delta_max(self, v):
        _check(self.lib.fxc_fuzzy_set_delta_max(self.ptr, v), "delta_max")

    def set_a_max(self, v):
        _check(self.lib.fxc_fuzzy_set_a_max(self.ptr, v), "a_max")

    def set_consequents(self, table):
        for j, row in enumerate(table):
            for m, v in enumerate(row):
                _check(self.lib.fxc_fuzzy_set_consequent(self.ptr, j, m, float(v)), f"consequent a{m}{j}")

    FORMS = {"paper": 0, "lowspeed": 1}  # fuzzy_q.h FX_FORM_*

    def set_form(self, form):
        """"paper" or "lowspeed" (hil_sim.control.fuzzy CONTROLLER_FORMS)."""
        if form not in self.FORMS:
            raise FixedCoreError(f"form must be one of {', '.join(self.FORMS)}, got {form!r}")
        _check(self.lib.fxc_fuzzy_set_form(self.ptr, self.FORMS[form]), "form")

    def set_speed(self, v_mps):
        _check(self.lib.fxc_fuzzy_set_speed(self.ptr, v_mps), "speed_mps")

    def set_outer_period(self, dt_us, decimation):
        _check(self.lib.fxc_fuzzy_set_outer_period(self.ptr, int(dt_us), int(decimation)), "outer period")

    @property
    def schedule(self):
        """(active, k_delta, g_e, g_de, T pi/180) in force, as floats."""
        out = (ctypes.c_int32 * 5)()
        self.lib.fxc_fuzzy_schedule(self.ptr, out)
        return (bool(out[0]), from_q(out[1], "K"), from_q(out[2], "K"), from_q(out[3], "K"), out[4] / float(1 << 30))

    def step(self, phi_ref_rad, phi_rad, roll_rate_rad_s=None, delta_rad=None):
        """One outer tick. The loops pass the roll rate (rad/s) and steering angle (rad) as they do to the
        reference's FixedFIS.step; the low-speed form uses them, the paper's does not."""
        if roll_rate_rad_s is None and delta_rad is None:
            return from_q(self.lib.fxc_fuzzy_step(self.ptr, to_q(phi_ref_rad, "RAD"), to_q(phi_rad, "RAD")), "RAD")
        rate_dps = (roll_rate_rad_s or 0.0) * 57.29577951308232
        return from_q(self.lib.fxc_fuzzy_step_ext(self.ptr, to_q(phi_ref_rad, "RAD"), to_q(phi_rad, "RAD"),
                                                  to_q(rate_dps, "DEG"), to_q(delta_rad or 0.0, "RAD")), "RAD")

    @property
    def consequents(self):
        out = (ctypes.c_int32 * 27)()
        self.lib.fxc_fuzzy_consequents(self.ptr, out)
        return [[from_q(out[3 * j + m], "A") for m in range(3)] for j in range(9)]

    @property
    def wn(self):
        out = (ctypes.c_uint16 * 9)()
        self.lib.fxc_fuzzy_wn(self.ptr, out)
        return [v / 65536.0 for v in out]

    @property
    def state(self):
        out = (ctypes.c_int32 * 4)()
        self.lib.fxc_fuzzy_state(self.ptr, out)
        return {k: from_q(v, "RAD") for k, v in zip(("e", "de", "r", "u"), out)}


class FixedPID(_Obj):
    """PidQ: setpoint/measurement in rad, output in the limits' unit, dt in s."""
    _kind = "pid"

    def __init__(self, kp=None, ki=None, kd=None, out_min=None, out_max=None, lib=None, _mem=None, _keep=None):
        super().__init__(lib, _mem, _keep)
        if _mem is None:
            self.lib.fxc_pid_init(self.ptr)
        if kp is not None:
            self.set_gains(kp, ki, kd)
        if out_min is not None:
            self.set_limits(out_min, out_max)

    def set_gains(self, kp, ki, kd):
        _check(self.lib.fxc_pid_set_gains(self.ptr, kp, ki, kd), "PID gains")

    def set_limits(self, out_min, out_max):
        _check(self.lib.fxc_pid_set_limits(self.ptr, out_min, out_max), "PID output limits")

    def reset(self):
        self.lib.fxc_pid_reset(self.ptr)

    def set_manual(self, output):
        self.lib.fxc_pid_set_manual(self.ptr, to_q(output, "OUT"))

    def set_auto(self):
        self.lib.fxc_pid_set_auto(self.ptr)

    def update(self, setpoint, measurement, dt_s):
        return from_q(self.lib.fxc_pid_update(self.ptr, to_q(setpoint, "RAD"), to_q(measurement, "RAD"),
                                              to_q(dt_s, "DT")), "OUT")

    @property
    def integral(self):
        return from_q(self.lib.fxc_pid_integral(self.ptr), "OUT")


class FixedAccelRoll(_Obj):
    """AccelRollQ: the compensated accelerometer roll (hil_sim.control.accel_roll.AccelRoll in fixed point)."""
    _kind = "accel"

    def __init__(self, speed_mps=0.0, imu_height_m=0.0, lib=None, _mem=None, _keep=None):
        super().__init__(lib, _mem, _keep)
        if _mem is None:
            self.lib.fxc_accel_init(self.ptr)
            self.set_params(speed_mps, imu_height_m)

    def set_params(self, speed_mps, imu_height_m):
        _check(self.lib.fxc_accel_set_params(self.ptr, speed_mps, imu_height_m), "accel roll parameters")

    def reset(self):
        self.lib.fxc_accel_reset(self.ptr)

    def update(self, ay, az, gx_dps, gz_dps, phi_prev_rad, dt_s):
        """Same arguments as AccelRoll.update (raw accel words, rates in deg/s); returns deg."""
        return from_q(self.lib.fxc_accel_update(self.ptr, int(ay), int(az), to_q(gx_dps, "DEG"), to_q(gz_dps, "DEG"),
                                                to_q(phi_prev_rad, "RAD"), int(round(dt_s * 1e6))), "DEG")

    @property
    def a_over_g(self):
        return from_q(self.lib.fxc_accel_a_over_g(self.ptr), "RAD")


class FixedCore(_Obj):
    """ControlStep: one whole control step (accelerometer roll, Kalman, outer fuzzy, PID)."""
    _kind = "step"

    def __init__(self, critic=True, decimation=10, lib=None):
        super().__init__(lib)
        self.lib.fxc_step_init(self.ptr)
        self.kalman = FixedKalman(self.lib, self.lib.fxc_step_kalman(self.ptr), self._buf)
        self.fuzzy = FixedFuzzy(critic, self.lib, self.lib.fxc_step_fuzzy(self.ptr), self._buf)
        self.pid = FixedPID(lib=self.lib, _mem=self.lib.fxc_step_pid(self.ptr), _keep=self._buf)
        if not critic:
            # the embedded controller is built with the critic on; FixedFIS = eta 0 and no critic signal
            self.lib.fxc_fuzzy_init(self.fuzzy.ptr, 0)
        self.set_decimation(decimation)

    def reset(self):
        self.lib.fxc_step_reset(self.ptr)

    def set_decimation(self, n):
        _check(self.lib.fxc_step_set_decimation(self.ptr, int(n)), "decimation")

    def set_phi_ref(self, phi_ref_rad):
        _check(self.lib.fxc_step_set_phi_ref(self.ptr, phi_ref_rad), "phi_ref")

    def set_gyro_scale(self, lsb_per_dps):
        _check(self.lib.fxc_step_set_gyro_scale(self.ptr, lsb_per_dps), "gyro scale")

    def set_counts_per_rev(self, counts):
        _check(self.lib.fxc_step_set_counts_per_rev(self.ptr, counts), "encoder counts per revolution")

    def set_speed(self, v_mps):
        _check(self.lib.fxc_step_set_speed(self.ptr, v_mps), "speed_mps")

    def set_imu_height(self, h_m):
        _check(self.lib.fxc_step_set_imu_height(self.ptr, h_m), "imu_height_m")

    def step(self, ay, az, gx, enc, dt_us, gz=None):
        """Raw MPU6050 words (accel Y, Z; gyro X, and Z for the compensation), encoder counts, dt in us
        -> PID output."""
        if gz is None:
            return from_q(self.lib.fxc_step(self.ptr, int(ay), int(az), int(gx), int(enc), int(dt_us)), "OUT")
        return from_q(self.lib.fxc_step_gz(self.ptr, int(ay), int(az), int(gx), int(gz), int(enc), int(dt_us)),
                      "OUT")

    @property
    def state(self):
        out = (ctypes.c_int32 * 6)()
        self.lib.fxc_step_state(self.ptr, out)
        return {"phi_acc_deg": from_q(out[0], "DEG"), "phi_rad": from_q(out[1], "RAD"),
                "delta_rad": from_q(out[2], "RAD"), "delta_ref_rad": from_q(out[3], "RAD"),
                "out": from_q(out[4], "OUT"), "outer_tick": bool(out[5])}


class FixedTwin:
    """hil_sim.loop.FirmwareTwin's interface around the fixed-point ControlStep: the closed loop with the
    firmware's own arithmetic (`run_scenario(..., twin_factory=FixedTwin.factory(critic, lib))`).
    The gyro-bias calibration and the release are the firmware's app-level steps (firmware/src/calibration.cpp, tick.cpp)."""

    def __init__(self, cfg, outer, counts_per_rad, speed_mps=0.0, imu_height_m=0.0, critic=True, lib=None):
        import math
        self.cfg = cfg
        self.core = FixedCore(critic=critic, decimation=max(1, int(round(cfg.outer_period_s / cfg.loop_period_s))),
                              lib=lib)
        self.dt_us = int(round(cfg.loop_period_s * 1e6))
        self.core.set_counts_per_rev(counts_per_rad * 2 * math.pi)
        self.core.pid.set_gains(cfg.pid_kp, cfg.pid_ki, cfg.pid_kd)
        self.core.pid.set_limits(-1.0, 1.0)
        if critic:
            self.core.fuzzy.set_critic(cfg.k1, cfg.k2, cfg.eta)
        self.core.fuzzy.set_delta_max(cfg.delta_max_rad)
        self.core.fuzzy.set_consequents(cfg.consequents)
        comp = cfg.accel_compensation
        self.core.set_speed(speed_mps if comp != "none" else 0.0)
        self.core.set_imu_height(imu_height_m if comp == "full" else 0.0)
        self.outer = self.core.fuzzy
        self.gyro_bias_lsb = (0, 0)
        self.reset()

    @classmethod
    def factory(cls, critic=True, lib=None):
        return lambda cfg, outer, counts_per_rad, **kw: cls(cfg, outer, counts_per_rad, critic=critic, lib=lib, **kw)

    def reset(self):
        self.core.reset()
        self.delta_ref = 0.0
        self.phi_est_rad = 0.0

    def calibrate(self, samples):
        from hil_sim.loop import mean_counts
        self.gyro_bias_lsb = (mean_counts([c[4] for c in samples]), mean_counts([c[6] for c in samples]))
        self.reset()

    def release(self):
        self.core.fuzzy.reset()
        self.core.pid.reset()

    def step(self, counts, encoder_count, phi_ref_rad):
        _ax, ay, az, _t, gx, _gy, gz = counts
        clip = lambda v: max(-32768, min(32767, v))
        self.core.set_phi_ref(phi_ref_rad)
        u = self.core.step(ay, az, clip(gx - self.gyro_bias_lsb[0]), encoder_count, self.dt_us,
                           gz=clip(gz - self.gyro_bias_lsb[1]))
        st = self.core.state
        self.delta_ref = st["delta_ref_rad"]
        self.phi_est_rad = st["phi_rad"]
        return abs(u), (1 if u >= 0 else 0)
