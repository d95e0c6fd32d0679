"""The closed loop in double precision: plant + actuator + sensors + the controller stack.

Two actuator modes (the scenario says which):
- "ideal" (the paper's simulations): the outer controller sees the roll at every outer tick and its steering
  reference is held until the next one; the inner loop is the paper's CONTINUOUS PID (300/100/200) on an ideal
  torque actuator. PID and plant together are linear, so `Bicycle.step_pid` integrates them exactly (ZOH) over a
  whole outer tick, however stiff Kd = 200 makes them.
- "motor" (the paper's bench and our firmware): everything runs at the firmware's loop rate (`loop_period_s`,
  500 Hz): the sensors give raw counts, the Kalman filter estimates roll, the outer controller runs every
  `outer_period_s`, the discrete PID turns the encoder angle error into a PWM duty and direction, the H-bridge and
  the DC motor turn that into steering torque. `FirmwareTwin` is exactly what the firmware's control step does, in
  double precision, so the fixed-point core and the real firmware can be swapped in for it.

The outer period (10 ms) is ours: the paper gives no sample time, and de = e(k) - e(k-1) depends on it. See
docs/controllers.md for why 10 ms.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Optional

import numpy as np

from .bikes import get_bike, scale_mass
from .control.fuzzy import BENCH_CONSEQUENTS, DEFAULT_CONSEQUENTS, CriticNeuroFuzzy, FixedFIS
from .control.accel_roll import AccelRoll
from .control.kalman import KalmanRoll, roll_from_accel
from .control.lqr import LQRBalance
from .control.pid import PID
from .metrics import FALL_LIMIT_DEG, Metrics, compute_metrics
from .plant import Bicycle
from .scenario import Scenario
from .sensors import MPU6050Model, QuadratureEncoder, gyro_counts_to_dps

DEG = math.pi / 180.0


@dataclass(frozen=True)
class ControllerConfig:
    """Every tunable of the controller stack; a scenario's [controller_params] overrides any of them.

    None means "the default for this actuator mode" (the paper's simulation or bench values)."""
    outer_period_s: float = 0.01      # outer (fuzzy / LQR) period; de is per this period
    loop_period_s: float = 0.002      # firmware loop (sensors, Kalman, PID) in "motor" mode: 500 Hz
    # critic r = k1 e + k2 de (eq 15) and learning rate eta. Paper: 0.05/0.01/0.5 (sim), 0.4/0.3/1.0 (bench);
    # ours, tuned for a 10 ms tick (docs/controllers.md "Tuning in closed loop"): 0.002/0.02/1.0 (ideal),
    # 0.02/0.3/1.0 (motor)
    k1: Optional[float] = None
    k2: Optional[float] = None
    eta: Optional[float] = None
    delta_max_rad: float = 0.6        # steering reference limit (about 34 deg)
    pid_kp: Optional[float] = None    # inner PID; paper: 300/100/200 (sim, N m per rad), 40/0.001/1 (bench)
    pid_ki: Optional[float] = None
    pid_kd: Optional[float] = None
    consequents: Optional[list] = None  # 9x3 initial consequents; default: DEFAULT_CONSEQUENTS (ideal),
                                        # BENCH_CONSEQUENTS (motor)
    # Ideal mode only: where the continuous PID takes its derivative. "error" (Simulink's PID block, which
    # the paper's MATLAB simulation most likely used) follows the reference closely; "measurement" (no kick,
    # the firmware's choice) lags it by about Kp/Kd = 0.67 s with the paper's gains. See docs/controllers.md.
    pid_derivative: str = "error"
    supply_V: float = 24.0            # bench motor supply
    # Motor mode: the accelerometer roll's lateral-acceleration compensation (hil_sim.control.accel_roll).
    # "full": v psi' + h phi''; "yaw": v psi' only; "none": the paper's plain atan2(ay, az).
    accel_compensation: str = "full"
    speed_mps: Optional[float] = None     # the firmware's speed parameter; None: the scenario's speed
    imu_height_m: Optional[float] = None  # the firmware's IMU height parameter; None: the bike's
    # "paper": the paper's controller exactly; "lowspeed": our low-speed extension (hil_sim.control.fuzzy,
    # docs/controllers.md section 9; the same as "paper" at and above 10 km/h). None: "paper" with the
    # ideal actuator (the paper's simulations), "lowspeed" in motor mode (the bench and the firmware).
    controller_form: Optional[str] = None

    def resolved(self, actuator: str) -> "ControllerConfig":
        sim = actuator == "ideal"
        defaults = dict(k1=0.002 if sim else 0.02, k2=0.02 if sim else 0.3, eta=1.0,
                        pid_kp=300.0 if sim else 40.0, pid_ki=100.0 if sim else 0.001,
                        pid_kd=200.0 if sim else 1.0,
                        consequents=[list(r) for r in (DEFAULT_CONSEQUENTS if sim else BENCH_CONSEQUENTS)],
                        controller_form="paper" if sim else "lowspeed")
        return replace(self, **{k: (getattr(self, k) if getattr(self, k) is not None else v)
                                for k, v in defaults.items()})


@dataclass
class Trajectory:
    """One run, sampled at the outer period (ideal) or the loop period (motor). Columns carry their units."""
    columns: dict = field(default_factory=dict)

    CSV_COLUMNS = ("t_s", "phi_deg", "phi_ref_deg", "delta_deg", "delta_ref_deg", "torque_Nm",
                   "phi_est_deg", "critic_r", "duty", "psi_deg", "x_m", "y_m", "roll_torque_Nm", "speed_kmh")

    def __getitem__(self, key) -> np.ndarray:
        return self.columns[key]

    def write_csv(self, path) -> None:
        data = np.column_stack([self.columns[c] for c in self.CSV_COLUMNS])
        np.savetxt(path, data, delimiter=",", header=",".join(self.CSV_COLUMNS), comments="", fmt="%.9g")


@dataclass
class RunResult:
    scenario: Scenario
    config: ControllerConfig
    trajectory: Trajectory
    metrics: Metrics
    final_consequents: Optional[np.ndarray] = None


def make_outer_controller(name: str, cfg: ControllerConfig, speed_mps: float = 10 / 3.6):
    """The critic or the fixed FIS of `cfg` (same table, form and schedule for both: a fair comparison);
    `speed_mps` is the speed the low-speed form's schedule uses (the firmware's speed_mps)."""
    cons = np.array(cfg.consequents if cfg.consequents is not None else DEFAULT_CONSEQUENTS, dtype=float)
    form = dict(form=cfg.controller_form or "paper", speed_mps=speed_mps, outer_period_s=cfg.outer_period_s)
    if name == "critic":
        return CriticNeuroFuzzy(consequents=cons, k1=cfg.k1, k2=cfg.k2, eta=cfg.eta, delta_max_rad=cfg.delta_max_rad,
                                **form)
    if name == "fis":
        return FixedFIS(consequents=cons, delta_max_rad=cfg.delta_max_rad, **form)
    raise ValueError(f"not a fuzzy controller: {name}")


def schedule_speed_mps(cfg: ControllerConfig, sc: Scenario) -> float:
    """The speed the firmware is told (speed_mps): the config's, else the scenario's initial speed."""
    return cfg.speed_mps if cfg.speed_mps is not None else sc.speed_mps


def run_scenario(sc: Scenario, controller: Optional[str] = None, cfg: Optional[ControllerConfig] = None,
                 outer_factory=None, twin_factory=None) -> RunResult:
    """Run one scenario; `outer_factory(cfg)` may supply another outer controller with the same step()
    interface (the fixed-point core, for example); in motor mode `twin_factory(cfg, outer, counts_per_rad,
    speed_mps=, imu_height_m=)` another whole control step with FirmwareTwin's interface."""
    if controller is not None:
        sc = sc.with_controller(controller)
    base = cfg or ControllerConfig()
    base = replace(base, **sc.controller_params) if sc.controller_params else base
    cfg = base.resolved(sc.actuator)
    bike = scale_mass(get_bike(sc.bike), sc.mass_scale)
    plant = Bicycle(bike, sc.speed_mps, phi_rad=sc.phi0_deg * DEG)
    rng = np.random.default_rng(sc.seed)
    if sc.actuator == "ideal":
        traj, outer = _run_ideal(sc, cfg, bike, plant, rng, outer_factory)
    else:
        traj, outer = _run_motor(sc, cfg, bike, plant, rng, outer_factory, twin_factory)
    m = compute_metrics(traj["t_s"], traj["phi_deg"], traj["phi_ref_deg"], traj["torque_Nm"],
                        band_deg=sc.settling_band_deg, period_s=sc.reference.period_s, duration_s=sc.duration_s)
    cons = np.array(outer.consequents, dtype=float) if hasattr(outer, "consequents") else None
    return RunResult(sc, cfg, traj, m, cons)


class _Log:
    def __init__(self):
        self.rows = {c: [] for c in Trajectory.CSV_COLUMNS}

    def add(self, **kw):
        for c in Trajectory.CSV_COLUMNS:
            self.rows[c].append(kw.get(c, 0.0))

    def trajectory(self) -> Trajectory:
        return Trajectory({c: np.asarray(v, dtype=float) for c, v in self.rows.items()})


def _steps(duration_s: float, dt: float) -> int:
    return int(round(duration_s / dt))


def _lqr_for(bike, speed_mps, dt):
    return LQRBalance.for_bike(bike, speed_mps, dt)


def _run_ideal(sc, cfg, bike, plant, rng, outer_factory):
    T = cfg.outer_period_s
    outer = None
    if sc.controller == "lqr":
        lqr = _lqr_for(bike, sc.speed_mps, T)
        lqr_speed = sc.speed_mps
    else:
        outer = outer_factory(cfg) if outer_factory else make_outer_controller(sc.controller, cfg,
                                                                               schedule_speed_mps(cfg, sc))
    log = _Log()
    delta_ref = 0.0
    torque = 0.0
    r = 0.0
    if cfg.pid_derivative not in ("error", "measurement"):
        raise ValueError(f"pid_derivative must be 'error' or 'measurement', got {cfg.pid_derivative!r}")
    m_inv = np.linalg.inv(bike.M)
    for k in range(_steps(sc.duration_s, T) + 1):
        t = k * T
        v_kmh, phi_ref, tau_d = _scenario_inputs(sc, plant, t)
        if sc.controller == "lqr":
            if abs(plant.speed_mps - lqr_speed) > 1e-12:
                lqr, lqr_speed = _lqr_for(bike, plant.speed_mps, T), plant.speed_mps
            state = np.array([plant.phi_rad, plant.delta_rad, plant.phi_dot_rad_s, plant.delta_dot_rad_s])
            torque_cmd = lqr.step(state, phi_ref)
        else:
            new_ref = outer.step(phi_ref, plant.phi_rad, plant.phi_dot_rad_s, plant.delta_rad)
            r = getattr(outer, "r", 0.0)
            if cfg.pid_derivative == "error" and new_ref != delta_ref:
                # Derivative on the error of a reference held between ticks: each jump of delta_ref is an
                # impulse Kd * jump (N m s) on the steering, which changes the velocities by M^-1 [0, impulse].
                # Exact, and the rest of the PID stays linear (derivative on measurement) inside step_pid.
                dq = m_inv @ np.array([0.0, cfg.pid_kd * (new_ref - delta_ref)])
                plant.set_state(phi_dot_rad_s=plant.phi_dot_rad_s + dq[0],
                                delta_dot_rad_s=plant.delta_dot_rad_s + dq[1])
            impulse_Nms = cfg.pid_kd * (new_ref - delta_ref) if cfg.pid_derivative == "error" else 0.0
            delta_ref = new_ref
        pre = _plant_row(plant)
        if sc.controller == "lqr":
            torque = plant.step(T, steer_torque_Nm=torque_cmd, roll_torque_Nm=tau_d).mean_Nm
        else:
            # mean PID torque over the tick, the derivative kick included (impulse / T)
            torque = plant.step_pid(T, delta_ref, cfg.pid_kp, cfg.pid_ki, cfg.pid_kd,
                                    roll_torque_Nm=tau_d).mean_Nm + impulse_Nms / T
        log.add(t_s=t, phi_ref_deg=phi_ref / DEG, delta_ref_deg=delta_ref / DEG, torque_Nm=torque,
                phi_est_deg=pre["phi_deg"], critic_r=r, roll_torque_Nm=tau_d, speed_kmh=v_kmh, **pre)
        if _fallen(plant):
            log.add(t_s=t + T, phi_ref_deg=phi_ref / DEG, delta_ref_deg=delta_ref / DEG, torque_Nm=torque,
                    critic_r=r, roll_torque_Nm=tau_d, speed_kmh=v_kmh, phi_est_deg=plant.phi_rad / DEG,
                    **_plant_row(plant))
            break
    return log.trajectory(), outer


def _scenario_inputs(sc, plant, t):
    """What the scenario imposes at time t: the speed (applied to the plant), the roll reference (rad) and
    the lateral disturbance (roll torque, N m)."""
    v_kmh = sc.speed_kmh_at(t)
    if abs(v_kmh / 3.6 - plant.speed_mps) > 1e-12:
        plant.set_speed(v_kmh / 3.6)
    return v_kmh, sc.reference.at(t) * DEG, sc.roll_torque_at(t)


def _fallen(plant) -> bool:
    """The run ends once the bike is down: past FALL_LIMIT_DEG the linear model means nothing, and an
    uncontrolled linear bike grows without bound (one more sample past the limit is logged)."""
    return abs(plant.phi_rad) > FALL_LIMIT_DEG * DEG


def _plant_row(plant) -> dict:
    return dict(phi_deg=plant.phi_rad / DEG, delta_deg=plant.delta_rad / DEG, psi_deg=plant.psi_rad / DEG,
                x_m=plant.x_m, y_m=plant.y_m)


ACCEL_COMPENSATIONS = ("full", "yaw", "none")
GYRO_CAL_SAMPLES = 256   # firmware/src/calibration.cpp CAL_SAMPLES: the still samples averaged for the gyro biases


def mean_counts(values) -> int:
    """calibration.cpp's bias average (mean256): floor(sum / n + 1/2), an arithmetic shift for n = 256."""
    n, s = len(values), int(sum(values))
    return (s + n // 2) // n


class FirmwareTwin:
    """The firmware's control step in double precision: raw sensor counts in, PWM duty and direction out.

    Compensated accelerometer roll + Kalman roll filter -> outer controller every `decimation` ticks ->
    steering PID on the encoder angle. The fixed-point core (firmware/core) and the firmware in HIL mode do
    exactly this, tick for tick. Around it, the firmware's start procedure (the bench's held start):
    `calibrate()` takes the gyro biases from still samples and restarts the filter, the filter then runs while
    the bike is held, and `release()` (RESET_ADAPTATION + ARM) clears the controller and PID history.

    The firmware spreads each outer tick over the steps after it (docs/fixed_point.md, "The outer tick in
    slices"): its delta_ref applies `outer_latency_steps(decimation)` steps after the outer tick."""

    FUZZY_SLICES = 10  # firmware/core/fuzzy_q.h FX_FUZZY_SLICES (a test checks they agree)

    @classmethod
    def outer_latency_steps(cls, decimation: int) -> int:
        """Steps from an outer tick to the step its delta_ref applies on (ControlStep::run_step): one slice
        per step when the outer period has room for all (FUZZY_SLICES - 1), half of them on the outer tick
        and the rest on the next step when it is shorter (1: the 500 Hz firmware, so that its reply is in
        time), the whole tick at once at decimation 1."""
        if decimation >= cls.FUZZY_SLICES:
            return cls.FUZZY_SLICES - 1
        return 0 if decimation == 1 else 1

    def __init__(self, cfg: ControllerConfig, outer, counts_per_rad: float, speed_mps: float = 0.0,
                 imu_height_m: float = 0.0):
        if cfg.accel_compensation not in ACCEL_COMPENSATIONS:
            raise ValueError(f"accel_compensation must be one of {', '.join(ACCEL_COMPENSATIONS)}, "
                             f"got {cfg.accel_compensation!r}")
        self.cfg = cfg
        self.outer = outer
        self.dt = cfg.loop_period_s
        self.decimation = max(1, int(round(cfg.outer_period_s / cfg.loop_period_s)))
        self.outer_latency = self.outer_latency_steps(self.decimation)
        self.kalman = KalmanRoll()
        self.pid = PID(cfg.pid_kp, cfg.pid_ki, cfg.pid_kd, -1.0, 1.0)
        comp = cfg.accel_compensation
        self.accel_roll = AccelRoll(speed_mps if comp != "none" else 0.0,
                                    imu_height_m if comp == "full" else 0.0)
        self.counts_per_rad = counts_per_rad
        self.gyro_bias_lsb = (0, 0)   # X, Z
        # The firmware's critic learns only while armed in BALANCE or TRACK (app::adapting()); disarmed
        # (the held start) its outer loop still runs, without the update. held_start and TwinHil set this.
        self.adapting = True
        self.reset()

    def reset(self):
        """ControlStep::reset(): the filter restarts from the next accelerometer roll."""
        self.kalman = KalmanRoll()
        self.accel_roll.reset()
        self.pid.reset()
        self.outer.reset()
        self.tick = 0
        self.delta_ref = 0.0
        self._pending_delta_ref = None
        self.phi_est_rad = 0.0

    def calibrate(self, samples) -> None:
        """Gyro X and Z biases from still samples (the firmware's start calibration), then reset()."""
        self.gyro_bias_lsb = (mean_counts([c[4] for c in samples]), mean_counts([c[6] for c in samples]))
        self.reset()

    def _outer_step(self, phi_ref_rad: float, phi_rad: float, rate_rad_s: float, delta_rad: float) -> float:
        """One outer tick; while not adapting the same tick without the critic's update (FuzzyQ with the
        critic off). Its delta_ref is what the firmware holds over into the first step after release."""
        args = (phi_ref_rad, phi_rad, rate_rad_s, delta_rad)
        if self.adapting or type(self.outer)._adapt is FixedFIS._adapt:
            return self.outer.step(*args)
        self.outer._adapt = lambda e, de: None
        try:
            return self.outer.step(*args)
        finally:
            del self.outer._adapt

    def reset_adaptation(self) -> None:
        """RESET_ADAPTATION: the outer controller restarts from its initial table; like the firmware's fuzzy
        reset it drops an outer tick in progress (its delta_ref never applies; the last one stays)."""
        self.outer.reset()
        self._pending_delta_ref = None

    def release(self) -> None:
        """The bike is let go: RESET_ADAPTATION and ARM (the PID restarts; the filter keeps running, the
        critic learns from here)."""
        self.reset_adaptation()
        self.pid.reset()
        self.adapting = True

    def step(self, counts, encoder_count: int, phi_ref_rad: float):
        ax, ay, az, _temp, gx, _gy, gz = counts
        rate_dps = float(gyro_counts_to_dps(gx - self.gyro_bias_lsb[0]))
        gz_dps = float(gyro_counts_to_dps(gz - self.gyro_bias_lsb[1]))
        acc_roll_deg = self.accel_roll.update(ay, az, rate_dps, gz_dps, self.phi_est_rad, self.dt)
        if self.tick == 0:
            self.kalman.set_angle(acc_roll_deg)
        phi_deg = self.kalman.step(acc_roll_deg, rate_dps, self.dt)
        self.phi_est_rad = phi_deg * DEG
        delta = encoder_count / self.counts_per_rad
        phase = self.tick % self.decimation
        if phase == 0:
            # the outer tick samples roll, roll rate (the filter's, bias removed) and steering angle together
            self._pending_delta_ref = self._outer_step(phi_ref_rad, self.phi_est_rad, self.kalman.rate_dps * DEG,
                                                       delta)
        if self._pending_delta_ref is not None and phase == self.outer_latency:
            self.delta_ref, self._pending_delta_ref = self._pending_delta_ref, None
        self.tick += 1
        u = self.pid.update(self.delta_ref, delta, self.dt)
        return abs(u), (1 if u >= 0 else 0)


def held_start(twin, imu, plant, enc, sc, dt) -> None:
    """The bench's start: the bike held still at phi0 for sc.hold_s (gyro calibration, then the filter
    settles on the static roll), then released. Nothing of the hold is logged; t = 0 is the release."""
    n = _steps(sc.hold_s, dt)
    if n == 0:
        return
    still = lambda: imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
    n_cal = min(GYRO_CAL_SAMPLES, n)
    twin.adapting = False    # held: disarmed, as the firmware (release() turns it on)
    twin.calibrate([still() for _ in range(n_cal)])
    for _ in range(n - n_cal):
        twin.step(still(), enc.count(plant.delta_rad), sc.reference.at(0.0) * DEG)
    twin.release()


def _run_motor(sc, cfg, bike, plant, rng, outer_factory, twin_factory=None):
    from .motor import DCMotor
    if sc.controller == "lqr":
        raise ValueError("the LQR yardstick runs with the ideal actuator only (actuator = \"ideal\")")
    dt = cfg.loop_period_s
    motor = DCMotor(supply_V=cfg.supply_V)
    imu = MPU6050Model(rng=rng, noise_scale=sc.sensor_noise_scale)
    enc = QuadratureEncoder()
    outer = outer_factory(cfg) if outer_factory else make_outer_controller(sc.controller, cfg,
                                                                           schedule_speed_mps(cfg, sc))
    twin = (twin_factory or FirmwareTwin)(cfg, outer, enc.counts_per_rad,
                                          speed_mps=schedule_speed_mps(cfg, sc),
                                          imu_height_m=(cfg.imu_height_m if cfg.imu_height_m is not None
                                                        else bike.imu_height_m))
    held_start(twin, imu, plant, enc, sc, dt)
    log = _Log()
    for k in range(_steps(sc.duration_s, dt) + 1):
        t = k * dt
        v_kmh, phi_ref, tau_d = _scenario_inputs(sc, plant, t)
        counts = imu.sample_bicycle(plant, dt)
        duty, direction = twin.step(counts, enc.count(plant.delta_rad), phi_ref)
        volts = motor.voltage(duty, direction)
        pre = _plant_row(plant)
        torque = plant.step_motor(dt, volts, motor, roll_torque_Nm=tau_d).mean_Nm
        log.add(t_s=t, phi_ref_deg=phi_ref / DEG, delta_ref_deg=twin.delta_ref / DEG, torque_Nm=torque,
                phi_est_deg=twin.phi_est_rad / DEG, critic_r=getattr(outer, "r", 0.0),
                duty=duty if direction else -duty, roll_torque_Nm=tau_d, speed_kmh=v_kmh, **pre)
        if _fallen(plant):
            log.add(t_s=t + dt, phi_ref_deg=phi_ref / DEG, delta_ref_deg=twin.delta_ref / DEG, torque_Nm=torque,
                    phi_est_deg=twin.phi_est_rad / DEG, roll_torque_Nm=tau_d, speed_kmh=v_kmh, **_plant_row(plant))
            break
    return log.trajectory(), twin.outer
