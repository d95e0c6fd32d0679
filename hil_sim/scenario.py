"""Scenarios: what a run simulates. Built-in ones reproduce the paper; users write their own in TOML.

A scenario file is a flat TOML table plus a few sub-tables; every key is checked, and a bad one gives a
`ScenarioError` that names the field (file, key, what was expected). Example (all keys optional but `name`):

    name = "push at 5 km/h"
    bike = "paper"             # a name from hil_sim.bikes.BIKE_NAMES
    speed_kmh = 5.0            # or speed_mps
    mass_scale = 1.2           # case 3: +20 %
    phi0_deg = -15.0           # initial roll
    duration_s = 6.0
    seed = 1
    controller = "critic"      # critic | fis | lqr
    actuator = "ideal"         # ideal: the paper's simulation (continuous PID, ideal torque) | motor: bench DC motor
    sensors = "ideal"          # ideal: the controller sees the true roll | mpu6050: raw counts -> Kalman filter
    sensor_noise_scale = 1.0
    settling_band_deg = 0.5    # default: 2 % of the initial error
    hold_s = 1.0               # motor: held still at phi0 before release (gyro calibration, filter settles)

    [reference]                # the roll reference
    kind = "sine"              # constant | step | sine
    amplitude_deg = 5.0
    frequency_rad_s = 1.0472   # pi/3, the paper's case 2
    start_s = 0.0

    [controller_params]        # overrides of the controller's parameters (see hil_sim.loop.ControllerConfig)
    eta = 0.5

    [[disturbance]]            # a push: a roll torque pulse
    start_s = 2.0
    duration_s = 0.1
    roll_torque_Nm = 5.0

    [[speed_change]]
    at_s = 3.0
    speed_kmh = 8.0

    [[fault]]                  # firmware-in-the-loop events (hil_sim/events.py, docs/hil.md)
    kind = "imu_frozen"
    start_s = 0.2
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Optional

try:
    import tomllib  # Python 3.11+
except ModuleNotFoundError:  # pragma: no cover - older Pythons
    import tomli as tomllib

KMH = 1.0 / 3.6
CONTROLLERS = ("critic", "fis", "lqr")
ACTUATORS = ("ideal", "motor")
SENSORS = ("ideal", "mpu6050")
REFERENCE_KINDS = ("constant", "step", "sine")


class ScenarioError(ValueError):
    """A scenario that cannot run; the message names the field and what was expected."""


@dataclass(frozen=True)
class Reference:
    kind: str = "constant"
    value_deg: float = 0.0        # constant value, or the value after the step
    amplitude_deg: float = 0.0    # sine
    frequency_rad_s: float = 0.0  # sine
    start_s: float = 0.0          # step time, or sine start

    @property
    def period_s(self):
        """The period of a sine reference (s); None for the others (tracking_rms_deg needs it)."""
        if self.kind == "sine" and self.frequency_rad_s > 0:
            return 2 * math.pi / self.frequency_rad_s
        return None

    def at(self, t_s: float) -> float:
        """Reference roll in degrees at time t."""
        if self.kind == "constant":
            return self.value_deg
        if t_s < self.start_s:
            return 0.0
        if self.kind == "step":
            return self.value_deg
        return self.amplitude_deg * math.sin(self.frequency_rad_s * (t_s - self.start_s))


@dataclass(frozen=True)
class Disturbance:
    start_s: float
    duration_s: float
    roll_torque_Nm: float


@dataclass(frozen=True)
class SpeedChange:
    at_s: float
    speed_kmh: float


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    bike: str = "paper"
    speed_kmh: float = 10.0
    mass_scale: float = 1.0
    phi0_deg: float = 0.0
    duration_s: float = 6.0
    seed: int = 0
    controller: str = "critic"
    actuator: str = "ideal"
    sensors: str = "ideal"
    sensor_noise_scale: float = 1.0
    settling_band_deg: Optional[float] = None
    hold_s: float = 1.0        # motor mode: the bike is held still at phi0 this long before release (bench)
    reference: Reference = field(default_factory=Reference)
    controller_params: dict = field(default_factory=dict)
    disturbance: tuple = ()
    speed_change: tuple = ()
    paper: dict = field(default_factory=dict)  # the paper's published figures for this case (built-ins only)
    faults: tuple = ()  # hil_sim.events.Fault: firmware-side faults, run by `bikectl hil` only

    @property
    def speed_mps(self) -> float:
        return self.speed_kmh * KMH

    def with_controller(self, controller: str) -> "Scenario":
        if controller not in CONTROLLERS:
            raise ScenarioError(f"controller must be one of {', '.join(CONTROLLERS)}, got {controller!r}")
        return replace(self, controller=controller)

    def roll_torque_at(self, t_s: float) -> float:
        return sum(d.roll_torque_Nm for d in self.disturbance if d.start_s <= t_s < d.start_s + d.duration_s)

    def speed_kmh_at(self, t_s: float) -> float:
        v = self.speed_kmh
        for c in sorted(self.speed_change, key=lambda c: c.at_s):
            if t_s >= c.at_s:
                v = c.speed_kmh
        return v


PI_3 = math.pi / 3.0

BUILTIN = {
    "case1": Scenario(
        name="case1", description="Paper case 1 (simulation): 10 km/h, phi0 = -15 deg, phi_ref = 0",
        speed_kmh=10.0, phi0_deg=-15.0, duration_s=6.0,
        paper={"critic": {"overshoot_deg": 1.1, "settling_time_s": 1.0},
               "fis": {"overshoot_deg": 5.9, "settling_time_s": 3.1}}),
    "case2": Scenario(
        name="case2", description="Paper case 2 (simulation): 10 km/h, sine reference 5 deg at pi/3 rad/s",
        speed_kmh=10.0, phi0_deg=0.0, duration_s=12.0, settling_band_deg=0.5,
        reference=Reference(kind="sine", amplitude_deg=5.0, frequency_rad_s=PI_3)),
    "case3": Scenario(
        name="case3", description="Paper case 3 (simulation): mass +20 %, 5 km/h, phi0 = -15 deg",
        speed_kmh=5.0, mass_scale=1.2, phi0_deg=-15.0, duration_s=8.0,
        paper={"critic": {"overshoot_deg": 0.0, "settling_time_s": 2.9},
               "fis": {"overshoot_deg": 12.3, "settling_time_s": 4.2}}),
    "case3_sine": Scenario(
        name="case3_sine", description="Paper case 3, tracking: mass +20 %, 5 km/h, sine reference 5 deg at pi/3 rad/s",
        speed_kmh=5.0, mass_scale=1.2, phi0_deg=0.0, duration_s=12.0, settling_band_deg=0.5,
        reference=Reference(kind="sine", amplitude_deg=5.0, frequency_rad_s=PI_3),
        # Holding 5 deg of lean at 5 km/h with +20 % mass needs a steady steer of -K00/K01 * 5 = 43 deg:
        # the steer limit is raised to 0.8 rad (46 deg) and the critic learns at the paper's bench rates,
        # since the table holds no steady-turn steer and only the adapted a0 can supply it
        # (docs/controllers.md, "case3_sine").
        controller_params={"delta_max_rad": 0.8, "k1": 0.4, "k2": 0.3, "eta": 1.0},
        paper={"critic": {"settling_time_s": 3.2}}),
    "bench1": Scenario(
        name="bench1", description="Paper bench case 1: 10 km/h, phi0 = -18 deg, DC motor, MPU6050 + Kalman",
        speed_kmh=10.0, phi0_deg=-18.0, duration_s=8.0, actuator="motor", sensors="mpu6050",
        settling_band_deg=1.0, seed=1,
        paper={"critic": {"overshoot_deg": 5.8}, "fis": {"overshoot_deg": 12.2}}),
    "bench2": Scenario(
        name="bench2", description="Paper bench case 2: 10 km/h, sine reference 5 deg at pi/3 rad/s, DC motor, MPU6050",
        speed_kmh=10.0, phi0_deg=0.0, duration_s=12.0, actuator="motor", sensors="mpu6050",
        settling_band_deg=1.0, seed=2,
        reference=Reference(kind="sine", amplitude_deg=5.0, frequency_rad_s=PI_3)),
}


def _expect(where: str, key: str, value, kind, choices=None, positive=False, nonneg=False):
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ScenarioError(f"{where}: '{key}' must be a finite number, got {value!r}")
        value = float(value)
        if positive and value <= 0:
            raise ScenarioError(f"{where}: '{key}' must be > 0, got {value}")
        if nonneg and value < 0:
            raise ScenarioError(f"{where}: '{key}' must be >= 0, got {value}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: '{key}' must be an integer, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: '{key}' must be a string, got {value!r}")
        if choices and value not in choices:
            raise ScenarioError(f"{where}: '{key}' must be one of {', '.join(choices)}, got {value!r}")
        return value
    raise AssertionError(kind)


def _tables(where: str, data: dict, key: str):
    """The tables of an array of tables [[key]] (one [key] table is accepted as one), each with the place
    that error messages name: [(where [[key]] #n, table), ...]."""
    items = data[key]
    if isinstance(items, dict):
        items = [items]
    if not isinstance(items, list):
        raise ScenarioError(f"{where}: '{key}' must be an array of tables ([[{key}]])")
    out = []
    for i, item in enumerate(items):
        w = f"{where} [[{key}]] #{i + 1}"
        if not isinstance(item, dict):
            raise ScenarioError(f"{w}: must be a table")
        out.append((w, item))
    return out


def _check_keys(where: str, table: dict, allowed) -> None:
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ScenarioError(f"{where}: unknown field(s) {', '.join(repr(u) for u in unknown)}; "
                            f"allowed: {', '.join(sorted(allowed))}")


_TOP_FLOATS = {"speed_kmh": {"nonneg": True}, "speed_mps": {"nonneg": True}, "mass_scale": {"positive": True},
               "phi0_deg": {}, "duration_s": {"positive": True}, "sensor_noise_scale": {"nonneg": True},
               "settling_band_deg": {"positive": True}, "hold_s": {"nonneg": True}}
_TOP_STRS = {"name": None, "description": None, "bike": None, "controller": CONTROLLERS,
             "actuator": ACTUATORS, "sensors": SENSORS}
_TABLES = ("reference", "controller_params", "disturbance", "speed_change", "fault")


def scenario_from_dict(data: dict, where: str = "scenario") -> Scenario:
    """Validate a parsed scenario table and build the Scenario (errors name the field)."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{where}: a scenario must be a table of fields")
    _check_keys(where, data, set(_TOP_FLOATS) | set(_TOP_STRS) | {"seed"} | set(_TABLES))
    if "name" not in data:
        raise ScenarioError(f"{where}: missing required field 'name'")
    if "speed_kmh" in data and "speed_mps" in data:
        raise ScenarioError(f"{where}: give either 'speed_kmh' or 'speed_mps', not both")
    kw = {}
    for key, opts in _TOP_FLOATS.items():
        if key in data:
            kw[key] = _expect(where, key, data[key], float, **opts)
    if "speed_mps" in kw:
        kw["speed_kmh"] = kw.pop("speed_mps") / KMH
    for key, choices in _TOP_STRS.items():
        if key in data:
            kw[key] = _expect(where, key, data[key], str, choices=choices)
    if "bike" in kw:
        from .bikes import BIKE_NAMES
        if kw["bike"] not in BIKE_NAMES:
            raise ScenarioError(f"{where}: 'bike' must be one of {', '.join(BIKE_NAMES)}, got {kw['bike']!r}")
    if "seed" in data:
        kw["seed"] = _expect(where, "seed", data["seed"], int)
    if "reference" in data:
        ref = data["reference"]
        w = f"{where} [reference]"
        if not isinstance(ref, dict):
            raise ScenarioError(f"{w}: must be a table")
        _check_keys(w, ref, {f.name for f in fields(Reference)})
        rk = {"kind": _expect(w, "kind", ref.get("kind", "constant"), str, choices=REFERENCE_KINDS)}
        for key in ("value_deg", "amplitude_deg", "frequency_rad_s", "start_s"):
            if key in ref:
                rk[key] = _expect(w, key, ref[key], float, nonneg=key in ("frequency_rad_s", "start_s"))
        kw["reference"] = Reference(**rk)
    if "controller_params" in data:
        cp = data["controller_params"]
        w = f"{where} [controller_params]"
        if not isinstance(cp, dict):
            raise ScenarioError(f"{w}: must be a table")
        from .loop import ControllerConfig
        allowed = {f.name for f in fields(ControllerConfig)}
        _check_keys(w, cp, allowed)
        params = {}
        for key, value in cp.items():
            if key == "consequents":
                params[key] = _consequents(w, value)
            elif key == "pid_derivative":
                params[key] = _expect(w, key, value, str, choices=("error", "measurement"))
            elif key == "accel_compensation":
                params[key] = _expect(w, key, value, str, choices=("full", "yaw", "none"))
            elif key == "controller_form":
                from .control.fuzzy import CONTROLLER_FORMS
                params[key] = _expect(w, key, value, str, choices=CONTROLLER_FORMS)
            else:
                params[key] = _expect(w, key, value, float)
        kw["controller_params"] = params
    for key, cls in (("disturbance", Disturbance), ("speed_change", SpeedChange)):
        if key in data:
            out = []
            for w, item in _tables(where, data, key):
                names = [f.name for f in fields(cls)]
                _check_keys(w, item, names)
                missing = [n for n in names if n not in item]
                if missing:
                    raise ScenarioError(f"{w}: missing field(s) {', '.join(missing)}")
                out.append(cls(**{n: _expect(w, n, item[n], float, nonneg=n != "roll_torque_Nm") for n in names}))
            kw[key] = tuple(out)
    if "fault" in data:
        # [[fault]]: timed events for firmware-in-the-loop runs (hil_sim/events.py); a push and a speed change
        # are physics, so they join the disturbances and speed changes that the reference loop runs too.
        from .events import fault_from_dict
        faults = [fault_from_dict(item, w, _expect) for w, item in _tables(where, data, "fault")]
        for f in faults:
            if f.kind == "push":
                kw["disturbance"] = kw.get("disturbance", ()) + (Disturbance(f.start_s, f.duration_s, f.roll_torque_Nm),)
            elif f.kind == "speed_change":
                kw["speed_change"] = kw.get("speed_change", ()) + (SpeedChange(f.start_s, f.speed_kmh),)
        kw["faults"] = tuple(faults)
    return Scenario(**kw)


def _consequents(where, value):
    ok = (isinstance(value, list) and len(value) == 9
          and all(isinstance(r, list) and len(r) == 3 for r in value))
    if not ok:
        raise ScenarioError(f"{where}: 'consequents' must be 9 rows of 3 numbers [a0, a1, a2]")
    return [[_expect(where, f"consequents[{i}][{j}]", x, float) for j, x in enumerate(r)] for i, r in enumerate(value)]


def load_scenario_file(path) -> Scenario:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ScenarioError(f"{p}: no such scenario file (built-in scenarios: {', '.join(BUILTIN)})") from None
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not valid TOML: {exc}") from None
    return scenario_from_dict(data, where=str(p))


def get_scenario(name_or_path: str) -> Scenario:
    """A built-in scenario by name, or a scenario file by path."""
    if name_or_path in BUILTIN:
        return BUILTIN[name_or_path]
    if name_or_path.endswith(".toml") or Path(name_or_path).exists():
        return load_scenario_file(name_or_path)
    raise ScenarioError(f"unknown scenario {name_or_path!r}: use one of {', '.join(BUILTIN)} or a .toml file")
