"""The fixed-point outer controller in the loop: same plant, same scenario, same parameters as the double
reference. Issue 3's bound: closed-loop roll within 0.1 deg RMS of the double-precision loop, and the adapted
consequents tracking the double ones over the whole run."""
import numpy as np
import pytest

from hil_sim import fixed_core
from hil_sim.loop import run_scenario
from hil_sim.scenario import BUILTIN


def fixed_outer(lib, critic):
    def make(cfg):
        f = fixed_core.FixedFuzzy(critic=critic, lib=lib)
        if critic:
            f.set_critic(cfg.k1, cfg.k2, cfg.eta)
        f.set_delta_max(cfg.delta_max_rad)
        if cfg.consequents is not None:
            f.set_consequents(cfg.consequents)
        f.reset()
        return f
    return make


@pytest.mark.parametrize("case", ["case1", "case2", "case3"])
@pytest.mark.parametrize("controller", ["critic", "fis"])
def test_fixed_point_loop_tracks_the_double_loop(fxlib, case, controller):
    sc = BUILTIN[case]
    ref = run_scenario(sc, controller)
    fx = run_scenario(sc, controller, outer_factory=fixed_outer(fxlib, controller == "critic"))
    n = min(len(ref.trajectory["t_s"]), len(fx.trajectory["t_s"]))
    assert n == len(ref.trajectory["t_s"]), "the fixed-point loop ended early (fell?)"
    d_phi = ref.trajectory["phi_deg"][:n] - fx.trajectory["phi_deg"][:n]
    rms = float(np.sqrt(np.mean(d_phi ** 2)))
    print(f"{case}/{controller}: roll RMS difference {rms:.2e} deg, max {np.max(np.abs(d_phi)):.2e} deg")
    assert rms < 0.1
    if controller == "critic":
        a_ref = np.array(ref.final_consequents)
        a_fx = np.array(fx.final_consequents)
        # the 27 consequents after a whole run: within 0.1 % of the largest consequent
        assert np.max(np.abs(a_ref - a_fx)) < 1e-3 * np.max(np.abs(a_ref))


@pytest.mark.parametrize("case", ["bench1", "bench2"])
@pytest.mark.parametrize("controller", ["critic", "fis"])
def test_fixed_point_control_step_tracks_the_firmware_twin_on_the_bench(fxlib, case, controller):
    """The whole ControlStep (compensated accelerometer roll, Kalman, fuzzy, PID) in fixed point against
    FirmwareTwin, both with the held start, the DC motor and the MPU6050 model: same bound."""
    sc = BUILTIN[case]
    ref = run_scenario(sc, controller)
    fx = run_scenario(sc, controller, twin_factory=fixed_core.FixedTwin.factory(controller == "critic", fxlib))
    assert fx.metrics.balanced
    n = len(ref.trajectory["t_s"])
    assert len(fx.trajectory["t_s"]) == n
    d_phi = ref.trajectory["phi_deg"] - fx.trajectory["phi_deg"]
    rms = float(np.sqrt(np.mean(d_phi ** 2)))
    print(f"{case}/{controller}: roll RMS difference {rms:.2e} deg, max {np.max(np.abs(d_phi)):.2e} deg")
    assert rms < 0.1


@pytest.mark.parametrize("controller", ["critic", "fis"])
def test_fixed_point_control_step_tracks_the_firmware_twin_at_1_khz(fxlib, controller):
    """The bike build's default rate: the PID's derivative spans two periods there (pid_q.h, PID_Q_D_WINDOW_DT;
    hil_sim/control/pid.py), in both arithmetics. Same bound as at 500 Hz."""
    from hil_sim.loop import ControllerConfig
    sc = BUILTIN["bench1"]
    cfg = ControllerConfig(loop_period_s=0.001)
    ref = run_scenario(sc, controller, cfg)
    fx = run_scenario(sc, controller, cfg, twin_factory=fixed_core.FixedTwin.factory(controller == "critic", fxlib))
    assert ref.metrics.balanced and fx.metrics.balanced
    assert len(fx.trajectory["t_s"]) == len(ref.trajectory["t_s"])
    d_phi = ref.trajectory["phi_deg"] - fx.trajectory["phi_deg"]
    rms = float(np.sqrt(np.mean(d_phi ** 2)))
    print(f"bench1/{controller} at 1 kHz: roll RMS difference {rms:.2e} deg, max {np.max(np.abs(d_phi)):.2e} deg")
    assert rms < 0.1


def test_the_sliced_outer_tick_applies_when_the_twin_says(fxlib):
    """ControlStep spreads an outer tick over the steps after it; FirmwareTwin applies its delta_ref as many
    steps after the tick (FUZZY_SLICES - 1 when the outer period has room for one slice per step, 1 when it is
    shorter, 0 at decimation 1): the same constant, the same step, the same value as the whole tick computed at
    once (FuzzyQ::step)."""
    import math
    import re
    from hil_sim.loop import FirmwareTwin
    header = (fixed_core.CORE_DIR / "fuzzy_q.h").read_text()
    slices = int(re.search(r"#define FX_FUZZY_SLICES (\d+)", header).group(1))
    assert slices == FirmwareTwin.FUZZY_SLICES
    expected_latency = {20: slices - 1, slices: slices - 1, slices - 1: 1, 5: 1, 2: 1, 1: 0}
    for decimation, latency in expected_latency.items():
        assert FirmwareTwin.outer_latency_steps(decimation) == latency, decimation
        core = fixed_core.FixedCore(decimation=decimation, lib=fxlib)
        whole = fixed_core.FixedFuzzy(lib=fxlib)
        expect, pending = 0.0, None
        for k in range(60):
            phi = 0.2 * math.sin(k / 7.0)  # rad, through the accelerometer words
            core.step(int(16384 * math.sin(phi)), int(16384 * math.cos(phi)), 0, 0, 1000)
            st = core.state
            if k % decimation == 0:
                pending = whole.step(0.0, st["phi_rad"])
            if pending is not None and k % decimation == latency:
                expect, pending = pending, None
            assert st["delta_ref_rad"] == expect, (decimation, k)


def test_a_prepared_loop_period_gives_the_same_bits(fxlib):
    """ControlStep::set_loop_period computes the per-dt constants ahead (the first step then computes
    none): every step's result is the same as without it, through gain and height changes after it,
    steps at another dt and back, and reset(); 0 and beyond 16 bits are refused."""
    import ctypes
    import random

    fxlib.fxc_step_set_loop_period.restype = ctypes.c_int32
    fxlib.fxc_step_set_loop_period.argtypes = [ctypes.c_void_p, ctypes.c_int32]
    size = fxlib.fxc_step_size()
    bufs = [ctypes.create_string_buffer(size) for _ in range(2)]
    for b in bufs:
        fxlib.fxc_step_init(b)
        fxlib.fxc_step_set_decimation(b, 10)
        assert fxlib.fxc_step_set_speed(b, 2.778) == 0
        assert fxlib.fxc_step_set_imu_height(b, 0.4) == 0
    prepared = bufs[0]
    for bad in (0, -1, 65536):
        assert fxlib.fxc_step_set_loop_period(prepared, bad) == -2  # FX_ERR_RANGE
    assert fxlib.fxc_step_set_loop_period(prepared, 1000) == 0
    rng = random.Random(7)
    states = [(ctypes.c_int32 * 6)() for _ in range(2)]
    for k in range(600):
        if k == 150:
            for b in bufs:
                fxlib.fxc_pid_set_gains(fxlib.fxc_step_pid(b), 250.0, 80.0, 150.0)
                fxlib.fxc_step_set_imu_height(b, 0.7)
        if k == 400:
            for b in bufs:
                fxlib.fxc_step_reset(b)
        dt = 2000 if 250 <= k < 260 else 1000
        ay, az = rng.randint(-6000, 6000), rng.randint(14000, 17000)
        gx, gz, enc = rng.randint(-2000, 2000), rng.randint(-3000, 3000), rng.randint(-60, 60)
        outs = [fxlib.fxc_step_gz(b, ay, az, gx, gz, enc, dt) for b in bufs]
        for b, s in zip(bufs, states):
            fxlib.fxc_step_state(b, s)
        assert outs[0] == outs[1] and list(states[0]) == list(states[1]), f"step {k}"


@pytest.mark.parametrize("kind", ["fuzzy", "pid", "accel", "step"])
def test_constructed_objects_are_in_their_reset_state(fxlib, kind):
    """The constructors are constexpr (the firmware's static ControlStep is constant-initialized: no
    constructor code): a constructed object, on bytes that held garbage, is already in its reset() state
    (ControlStep's reset() resets its KalmanQ too)."""
    import ctypes
    size = getattr(fxlib, f"fxc_{kind}_size")()
    fresh, reset = (ctypes.create_string_buffer(b"\xa5" * size, size) for _ in range(2))
    init = getattr(fxlib, f"fxc_{kind}_init")
    for buf in (fresh, reset):
        init(buf, 1) if kind == "fuzzy" else init(buf)
    getattr(fxlib, f"fxc_{kind}_reset")(reset)
    assert fresh.raw == reset.raw


def test_default_memberships_are_the_setters_conversion(fxlib):
    """FuzzyQ's constant defaults (Table I memberships with zc = slope * centre, the paper's critic rates,
    delta_max, the low-speed extension's 10 ms gyro-de factor) are what the setters make of the same values."""
    a, b = fixed_core.FixedFuzzy(lib=fxlib), fixed_core.FixedFuzzy(lib=fxlib)
    b.set_membership(0, 35.0, 0.2, 0.05)
    b.set_membership(1, 35.0, 0.35, 0.15)
    b.set_critic(0.05, 0.01, 0.5)
    b.set_delta_max(0.6)
    b.set_outer_period(1000, 10)          # the extension's T factor: kt_of(10000) = set_outer_period's product
    assert a._buf.raw == b._buf.raw
