"""`run_hil`: one scenario with the firmware in the loop, whichever link reaches it (hil_sim/hil/link.py,
or the twin): boot, parameters, the held start, the commands, one tick per control period, the safety
outcome. The plant, sensor and motor stepping is the reference loop's motor mode (hil_sim/loop.py); only the
controller stack (FirmwareTwin there) is the firmware here.

Timing model (lockstep, the default): the duty the firmware answers for tick k acts on the plant over tick k
(as FirmwareTwin's does), so the two loops are comparable tick for tick. The firmware's real latency (frame
in, compute, frame out) is measured per tick and reported; a reply later than the period is a late tick
(counted), and the next tick then starts when it came. `realtime=True`: frames on a fixed 500 Hz grid of AVR
time, each reply acting from the cycle it came (the plant sees the latency; lost frames are counted).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from ..bikes import get_bike, scale_mass
from ..control.fuzzy import CONTROLLER_FORMS, lowspeed_schedule
from ..events import LINK_KINDS, FaultState, expectation
from ..loop import (DEG, ControllerConfig, RunResult, _Log, _fallen, _plant_row, _scenario_inputs, _steps,
                    run_scenario)
from ..metrics import compute_metrics
from ..motor import DCMotor
from ..plant import Bicycle
from ..scenario import Scenario
from ..sensors import MPU6050Model, QuadratureEncoder
from .interface import HilError, host_protocol, write_consequents
from .link import VunoHil, VunoPeripherals

CAL_MAX_TICKS = 1500           # gyro calibration needs 256 still samples; 3 s at 500 Hz is its own timeout
# HIL runs (frames and --peripherals) run the firmware at 500 Hz, set by PARAM_SET: the bike build's default
# loop_rate_hz is 1000, the plant, sensors and links here step 2 ms periods.
HIL_LOOP_RATE_HZ = 500


@dataclass
class HilResult(RunResult):
    """RunResult of a firmware-in-the-loop run, plus what the firmware did about safety and timing."""
    safety: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def _BLOCKING(SCHEMA) -> int:
    F = SCHEMA.enums["fault"]
    return sum(F[n] for n in ("FALL", "IMU_ABSENT", "IMU_STALE", "IMU_CAL_FAILED", "HIL_TIMEOUT", "OVERRUNS"))


def motor_scenario(sc: Scenario) -> Scenario:
    """The scenario as the firmware runs it: with the DC motor and the MPU6050 (the paper's cases 1-3 use
    an ideal torque actuator and the true roll in the reference; the firmware always drives the motor)."""
    return replace(sc, actuator="motor", sensors="mpu6050")


def reference_run(sc: Scenario, controller: Optional[str] = None) -> RunResult:
    """The double-precision reference loop on the same scenario in motor mode (FirmwareTwin)."""
    return run_scenario(motor_scenario(sc), controller)


def firmware_params(cfg: ControllerConfig, controller: str, speed_mps: float = 2.778, imu_height_m: float = 0.0) -> dict:
    """The firmware parameters that make it the controller of `cfg` (the reference's motor-mode config):
    gains, critic, limits, decimation, adaptation, and the accelerometer-roll compensation's speed and height
    ("yaw": height 0; "none": both 0, the plain atan2)."""
    rate = 1.0 / cfg.loop_period_s
    if abs(rate - HIL_LOOP_RATE_HZ) > 1e-9:
        raise HilError(f"the firmware in the loop runs at {HIL_LOOP_RATE_HZ} Hz; loop_period_s {cfg.loop_period_s} "
                       f"is not its period ({1.0 / HIL_LOOP_RATE_HZ} s)")
    comp = getattr(cfg, "accel_compensation", "full")
    form = cfg.controller_form or "paper"
    if comp == "none" and form == "lowspeed":
        # the firmware has one speed parameter, for the compensation and the extension's schedule alike:
        # "none" sends 0, where the schedule is in force. Where the reference's schedule is off (from its last
        # knot) the paper's form is the same controller; below it the run cannot be the reference's.
        if lowspeed_schedule(speed_mps)[3]:
            raise HilError("accel_compensation 'none' sends speed_mps 0, which the low-speed extension's schedule "
                           "would read: use controller_form 'paper' or a compensation")
        form = "paper"
    # The loop rate first (it restarts the firmware's tick), and TELEMETRY at 100 Hz: the bike build's
    # defaults are 1 kHz and a divider of 10; HIL runs keep the 500 Hz loop (docs/hil.md).
    return {"loop_rate_hz": float(HIL_LOOP_RATE_HZ), "telemetry_divider": float(HIL_LOOP_RATE_HZ // 100),
            "pid_kp": cfg.pid_kp, "pid_ki": cfg.pid_ki, "pid_kd": cfg.pid_kd, "eta": cfg.eta,
            "critic_k1": cfg.k1, "critic_k2": cfg.k2, "delta_max": cfg.delta_max_rad,
            "outer_decimation": float(int(round(cfg.outer_period_s / cfg.loop_period_s))),
            "adaptation": 1.0 if controller == "critic" else 0.0,
            "speed_mps": speed_mps if comp != "none" else 0.0,
            "imu_height_m": imu_height_m if comp == "full" else 0.0,
            "controller_form": float(CONTROLLER_FORMS.index(form))}


def _mode_command(sc: Scenario) -> dict:
    ref = sc.reference
    if ref.kind == "constant" and ref.value_deg == 0.0:
        return dict(command="SET_MODE", mode="BALANCE")
    if ref.kind == "constant":
        return dict(command="SET_MODE", mode="TRACK", shape="CONSTANT", ref_deg=ref.value_deg)
    if ref.kind == "step":
        return dict(command="SET_MODE", mode="TRACK", shape="STEP", ref_deg=ref.value_deg, delay_s=ref.start_s)
    return dict(command="SET_MODE", mode="TRACK", shape="SINE", ref_deg=0.0, amplitude_deg=ref.amplitude_deg,
                freq_hz=ref.frequency_rad_s / (2 * math.pi))


def run_hil(sc: Scenario, fw, controller: Optional[str] = None, cfg: Optional[ControllerConfig] = None,
            on_tick=None, realtime: bool = False) -> HilResult:
    """Run scenario `sc` with the firmware behind `fw` (VunoHil, VunoPeripherals or PortHil) in the loop.

    Sequence: boot (VERSION), parameters, gyro calibration with the bike held at phi0 (the plant does not
    move), ARM, SET_MODE, release at t = 0, then one tick per control period until duration_s or the fall.
    on_tick(t_s, row) is called every tick (the live plot).

    realtime (VunoHil only): after release the sensor frames go out on a fixed 500 Hz grid of AVR time, the
    firmware's replies act on the plant from the moment their last byte is out (quantized to 1/32 of the
    period), late or not: the plant sees the firmware's real latency. Default: lockstep (the reply to tick k
    acts over tick k, as FirmwareTwin's), the latency only measured."""
    SCHEMA = host_protocol()[0]
    if controller is not None:
        sc = sc.with_controller(controller)
    if sc.controller not in ("critic", "fis"):
        raise HilError("the firmware carries the critic and the fixed FIS controllers (not lqr)")
    sc = motor_scenario(sc)
    base = cfg or ControllerConfig()
    base = replace(base, **sc.controller_params) if sc.controller_params else base
    table = base.consequents  # a scenario's own initial table goes to the firmware by CONSEQUENTS_SET
    cfg = base.resolved("motor")
    bike = scale_mass(get_bike(sc.bike), sc.mass_scale)
    params = firmware_params(cfg, sc.controller,
                             speed_mps=cfg.speed_mps if cfg.speed_mps is not None else sc.speed_mps,
                             imu_height_m=cfg.imu_height_m if cfg.imu_height_m is not None else bike.imu_height_m)
    faults = FaultState(sc.faults)
    if isinstance(fw, VunoPeripherals) and any(f.kind in LINK_KINDS for f in faults.faults):
        raise HilError("link_loss and corrupt_frames act on HIL frames: run them without --peripherals")
    plant = Bicycle(bike, sc.speed_mps, phi_rad=sc.phi0_deg * DEG)
    rng = np.random.default_rng(sc.seed)
    dt = cfg.loop_period_s
    motor = DCMotor(supply_V=cfg.supply_V)
    imu = MPU6050Model(rng=rng, noise_scale=sc.sensor_noise_scale)
    enc = QuadratureEncoder()
    F = SCHEMA.enums["fault"]
    S = SCHEMA.enums["status"]

    fw.held_sample = lambda: imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
    version = fw.boot()
    for name, value in params.items():
        r = fw.request("PARAM_SET", param_id=SCHEMA.param(name).id, value=float(value))
        if r.name != "PARAM_VALUE":
            raise HilError(f"the firmware refused {name} = {value}: {SCHEMA.enum_name('error', r.code)}")
    if table is not None:
        write_consequents(fw, table)
    hil_timeout_ms = int(fw.request("PARAM_GET", param_id=SCHEMA.param("hil_timeout_ms").id).value)
    imu_timeout_ms = int(fw.request("PARAM_GET", param_id=SCHEMA.param("imu_timeout_ms").id).value)
    fall_limit = fw.request("PARAM_GET", param_id=SCHEMA.param("fall_limit_deg").id).value

    # The bench's held start (as hil_sim.loop.held_start): still at phi0 for hold_s, the firmware's gyro
    # calibration in it (longer if it needs it), the filter settling on the static roll; then released:
    # RESET_ADAPTATION and ARM.
    k = 0
    calibrated = False
    hold_ticks = _steps(sc.hold_s, dt)
    while k < max(CAL_MAX_TICKS, hold_ticks) and not (calibrated and k >= hold_ticks):
        # held: no roll rate, no acceleration (sample() of the held attitude, not the free plant's)
        counts = imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
        rep = fw.tick(k, counts, enc.count(plant.delta_rad))
        k += 1
        if rep is not None and rep.status & S["CALIBRATED"]:
            calibrated = True
    if not calibrated:
        raise HilError("the firmware did not finish its gyro calibration with the bike held still "
                       "(sensor_noise_scale 0 gives identical samples, which the firmware takes for a stale IMU)")
    fw.telemetry()
    r = fw.request("COMMAND", command="RESET_ADAPTATION")
    if r.name != "ACK":
        raise HilError(f"the firmware refused RESET_ADAPTATION: {SCHEMA.enum_name('error', r.code)}")
    # the firmware's initial table (its own, a saved one, or the scenario's): the run's config says which it was
    cfg = replace(cfg, consequents=fw.consequents())
    r = fw.request("COMMAND", command="ARM")
    if r.name != "ACK":
        raise HilError(f"the firmware refused ARM: {SCHEMA.enum_name('error', r.code)} "
                       f"(roll {sc.phi0_deg} deg; arm_roll_limit_deg applies)")
    mode = _mode_command(sc)
    sine_later = mode.get("shape") == "SINE" and sc.reference.start_s > 0
    if not sine_later:
        r = fw.request("COMMAND", **mode)
        if r.name != "ACK":
            raise HilError(f"the firmware refused SET_MODE: {SCHEMA.enum_name('error', r.code)} (detail {r.detail})")
    first_tick = k
    if realtime:
        if not isinstance(fw, VunoHil):
            raise HilError("realtime runs need the virtual UNO with HIL frames (not --port or --peripherals)")
        fw.realtime = fw.was_realtime = True

    log = _Log()
    duty, direction, status = 0.0, 0, 0
    phi_est, delta_ref, critic_r = sc.phi0_deg, 0.0, 0.0
    fault_tick = None            # first tick (from release) whose reply shows a latched fault
    fault_bits_seen = 0
    onset = faults.first_onset()
    last_tel = None
    n_steps = _steps(sc.duration_s, dt)
    for i in range(n_steps + 1):
        t = i * dt
        if sine_later and abs(t - sc.reference.start_s) < dt / 2:
            fw.request("COMMAND", **mode)
        v_kmh, phi_ref, tau_d = _scenario_inputs(sc, plant, t)
        active = faults.active(t)
        counts = imu.sample_bicycle(plant, dt)
        if "imu_dropout" in active:
            counts = (0, 0, 0, 0, 0, 0, 0)
        bits = (1 if "i2c_failure" in active else 0) | (2 if "imu_frozen" in active else 0)
        count = enc.count(plant.delta_rad) + faults.encoder_offset(t)
        if "link_loss" in active:
            rep = fw.idle()
        else:
            rep = fw.tick(first_tick + i, counts, count, bits, corrupt="corrupt_frames" in active)
        segments = None
        if isinstance(rep, list):
            # realtime: the duty changes inside the tick when a reply comes (quantized: the plant's exact
            # steps are cached per step length)
            segments, held = [], (duty, direction)
            for off, r in rep:
                q = min(32, int(round(off / dt * 32)))
                segments.append((q, r))
            rep = rep[-1][1] if rep else None
        if rep is not None:
            duty, direction, status = rep.duty, rep.direction, rep.status
            if status & S["FAULT_LATCHED"] and fault_tick is None:
                fault_tick = i
        for m in fw.telemetry():
            last_tel = m
            phi_est, delta_ref, critic_r = m.phi_deg, m.delta_ref_deg, m.critic_r
            fault_bits_seen |= m.faults
        volts = 0.0 if "motor_stall" in active else motor.voltage(duty, direction)
        pre = _plant_row(plant)
        if "motor_stall" in active:
            torque = plant.step(dt, 0.0, roll_torque_Nm=tau_d,
                                extra_steer_inertia_kgm2=motor.reflected_inertia_kgm2).mean_Nm
        elif segments is not None:
            torque, q0, (d_now, dir_now) = 0.0, 0, held
            for q, r in segments + [(32, None)]:
                if q > q0:
                    seg = (q - q0) * dt / 32
                    torque += plant.step_motor(seg, motor.voltage(d_now, dir_now), motor,
                                               roll_torque_Nm=tau_d).mean_Nm * seg / dt
                    q0 = q
                if r is not None:
                    d_now, dir_now = r.duty, r.direction
        else:
            torque = plant.step_motor(dt, volts, motor, roll_torque_Nm=tau_d).mean_Nm
        row = dict(t_s=t, phi_ref_deg=phi_ref / DEG, delta_ref_deg=delta_ref, torque_Nm=torque, phi_est_deg=phi_est,
                   critic_r=critic_r, duty=duty if direction else -duty, roll_torque_Nm=tau_d, speed_kmh=v_kmh, **pre)
        log.add(**row)
        if on_tick is not None:
            on_tick(t, row)
        if _fallen(plant):
            log.add(**dict(row, t_s=t + dt, **_plant_row(plant)))
            break
    # after the run: a few more frames with the plant stopped where it is (or, after link faults, the first
    # ones back), until a TELEMETRY reports the latched fault bits
    # A fallen bike lies at its last attitude (held): the firmware's fall detection gets up to 1 s more.
    fell = _fallen(plant)
    if realtime:
        fw.realtime = False      # the after-run frames are lockstep (their replies are only looked at)
        fw.sent_at.clear()       # still in flight: not lost
    after_duty = []
    for j in range(1, 501 if fell else 7):
        counts = imu.sample(plant.phi_rad, 0.0, 0.0, 0.0, dt_s=dt)
        rep = fw.tick(first_tick + i + j, counts, enc.count(plant.delta_rad))
        if rep is not None:
            status, duty = rep.status, rep.duty
            after_duty.append(rep.duty)
            if status & S["FAULT_LATCHED"] and fault_tick is None:
                fault_tick = i + j
        tel = fw.telemetry()
        for m in tel:
            last_tel = m
            fault_bits_seen |= m.faults
        if (not fell and tel and j >= 2) or (fell and fault_bits_seen & _BLOCKING(SCHEMA)):
            break
    logged = log.rows["duty"][:-1] if fell else log.rows["duty"]   # a fall logs one extra row (the state past the limit)
    duties = np.concatenate([np.abs(np.asarray(logged, dtype=float)), np.abs(after_duty)])
    nonzero = np.flatnonzero(duties != 0.0)
    off_tick = int(nonzero[-1] + 1) if len(nonzero) else 0   # from this tick on the motor stayed off
    if off_tick >= len(duties):
        off_tick = None                                       # still driving at the end
    traj = log.trajectory()
    m = compute_metrics(traj["t_s"], traj["phi_deg"], traj["phi_ref_deg"], traj["torque_Nm"],
                        band_deg=sc.settling_band_deg, period_s=sc.reference.period_s, duration_s=sc.duration_s)
    faults_named = SCHEMA.bit_names("fault", fault_bits_seen)
    safety = {"armed_at_end": bool(status & S["ARMED"]),
              "fault_latched": bool(status & S["FAULT_LATCHED"]) or bool(fault_bits_seen & _BLOCKING(SCHEMA)),
              "faults": faults_named, "motor_off_at_end": duty == 0.0, "fault_tick": fault_tick,
              "motor_off_tick": off_tick, "fault_onset_tick": None if onset is None else int(round(onset / dt)),
              "fall_limit_deg": fall_limit, "hil_timeout_ms": hil_timeout_ms, "imu_timeout_ms": imu_timeout_ms,
              "rx_rejected": None if last_tel is None else last_tel.rx_rejected,
              "overruns": None if last_tel is None else last_tel.overruns,
              "firmware": f"{version.fw_major}.{version.fw_minor}.{version.fw_patch}"}
    expect = {}
    for f in faults.faults:
        e = expectation(f.kind, imu_timeout_ms, hil_timeout_ms)
        expect[f.kind] = {"fault": e.fault, "deadline_ticks": e.deadline_ticks, "why": e.why}
    safety["expected"] = expect
    safety["fell_at_tick"] = i if fell else None
    # ticks from the plant passing the loop's fall limit to the firmware's FALL (motor off)
    safety["fall_detect_ticks"] = (fault_tick - i) if fell and fault_tick is not None and fault_tick >= i else None
    return HilResult(sc, cfg, traj, m, None, safety=safety, stats=fw.stats())
