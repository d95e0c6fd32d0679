"""Firmware in the loop (docs/hil.md): the uno_hil build on the virtual UNO by default; `pytest --port PORT
tests/hil` runs the tests that use `case_runs` or `firmware_in_loop` against a real UNO flashed with uno_hil.

What is pinned (and why, when it is weaker than the issue asks), on cases 1-3 and the bench cases, both
controllers; the yardstick is the double-precision twin (FirmwareTwin with the firmware's start-up and
safety, hil_sim.hil.TwinHil) started from the table the firmware boots:
- closed loop: within CLOSED_LOOP_DEG of the twin's roll over the whole run;
- open loop (the twin's sensor words fed to the firmware): the firmware's duty is the twin's, tick for tick;
- the reference loop's metrics (motor mode) within METRIC_TOL, and the critic beating the FIS on the firmware
  exactly where the reference says it does (needs the firmware to boot the reference's motor-mode table);
- every fault scenario (hil_sim/fault_scenarios) ends in its documented safe state with the motor off in time.
"""
import json
from dataclasses import replace
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bikectl.protocol import SCHEMA, encode
from hil_sim.events import expectation
from hil_sim.hil import PortHil, TwinHil, VunoHil, open_loop_compare, reference_run, run_hil, trajectory_distance
from hil_sim.scenario import BUILTIN, get_scenario

pytestmark = [pytest.mark.hil, pytest.mark.vuno]

REPO = Path(__file__).resolve().parents[2]
FAULTS = REPO / "hil_sim" / "fault_scenarios"
OPEN_LOOP_MAX_COUNTS = 10    # open loop: every tick within 10 Timer1 counts (of 799) of the twin's duty
OPEN_LOOP_P90_COUNTS = 5     # and 90 % of the ticks within 5 (measured: max 2 balancing, 7 tracking the sine)
CLOSED_LOOP_DEG = 0.5        # closed loop: largest roll gap to the twin over a run (measured <= 0.30 deg)
# overshoot: 0.2 deg, the sensor-noise spread of the figure itself (bench 1 FIS in the reference loop over
# seeds 1-5: 0.146-0.315 deg, fuzzy tick in halves); 0.1 held while the outer tick applied at once
METRIC_TOL = {"overshoot_deg": 0.2, "settling_time_s": 0.2, "rms_error_deg": 0.15, "max_abs_roll_deg": 0.5}
SHORT = replace(BUILTIN["case1"], duration_s=2.0)   # case 1's first 2 s: release, recovery, settling
CASES = ["case1", "case2", "case3", "bench1", "bench2"]


def on_firmware(make, sc, controller):
    return run_hil(sc, make(), controller)


def motor_table():
    from hil_sim.loop import ControllerConfig
    return [list(r) for r in ControllerConfig().resolved("motor").consequents]


def same_table(a, b):
    return np.allclose(np.array(a, dtype=float), np.array(b, dtype=float), atol=1e-5)


@pytest.fixture(scope="module")
def case_runs(request):
    """Per (case, controller), computed once for the module: the firmware's closed-loop run, the double twin's
    closed-loop run (from the table the firmware boots) and the firmware fed the twin's sensor words (open
    loop); the virtual UNO by default, the board with --port."""
    port = request.config.getoption("--port")
    memo = {}

    def make():
        return PortHil(port) if port else VunoHil(request.getfixturevalue("hil_elf"))

    def get(case, controller):
        if (case, controller) not in memo:
            fw = make()
            try:
                closed = run_hil(BUILTIN[case], fw, controller)
            finally:
                fw.close()
            fw = make()
            try:
                opened = open_loop_compare(BUILTIN[case], fw, controller, TwinHil(consequents=closed.config.consequents))
            finally:
                fw.close()
            memo[case, controller] = (closed, opened["twin_run"], opened)
        return memo[case, controller]
    return get


@pytest.mark.parametrize("case", CASES)
def test_firmware_follows_the_double_twin(case_runs, case):
    """Closed loop: within CLOSED_LOOP_DEG of the twin's roll over the whole run (measured: at most 0.09 deg
    while balanced, 0.30 deg in case 3 where both fall). Open loop (the twin's sensor words fed to the
    firmware through the same boot, parameters, hold and commands): the firmware's duty is the twin's within
    OPEN_LOOP_MAX_COUNTS on every tick (measured: at most 2 counts balancing, 7 tracking the sine)."""
    for controller in ("critic", "fis"):
        fw, twin, opened = case_runs(case, controller)
        d = trajectory_distance(fw.trajectory, twin.trajectory)
        assert d["max_deg"] < CLOSED_LOOP_DEG, (case, controller, d)
        assert fw.metrics.balanced == twin.metrics.balanced
        counts = np.abs(opened["twin"] - opened["firmware"]) * 799
        counts = counts[~np.isnan(counts)]
        assert opened["ticks"] > 400
        assert counts.max() <= OPEN_LOOP_MAX_COUNTS, (case, controller, np.percentile(counts, [50, 90, 99, 100]))
        assert np.percentile(counts, 90) <= OPEN_LOOP_P90_COUNTS, (case, controller, np.percentile(counts, [50, 90]))
        for r in (fw, twin):      # a fall is detected and ends safe, in both
            assert r.metrics.balanced or ("FALL" in r.safety["faults"] and r.safety["motor_off_at_end"])


@pytest.mark.parametrize("case", CASES)
def test_every_reply_comes_within_the_period(case_runs, case):
    """At 500 Hz no HIL_ACTUATOR comes later than the 2 ms period after its HIL_SENSOR, on any tick, for both
    controllers (`hil.stats.late_ticks`). The outer tick's fuzzy work is split over two steps (ControlStep:
    half the slices on the outer tick, the rest on the next); measured on the virtual UNO: longest reply
    28.7k of 32k cycles (1.80 ms; 32.8k when the outer tick carried the whole fuzzy tick). A board on --port
    adds its USB latency, which the firmware does not control: checked on the virtual UNO only."""
    for controller in ("critic", "fis"):
        st = case_runs(case, controller)[0].stats
        if not st["link"].startswith("virtual UNO"):
            pytest.skip("late replies are judged on the virtual UNO (a board's USB adds its own latency)")
        assert st["late_ticks"] == 0, (case, controller, st)
        assert st["latency_ms_max"] < 2.0, (case, controller, st)


def fell_at(run, limit_deg=35.0):
    """The first time |roll| passes the fall limit (the firmware's fall_limit_deg), or None."""
    phi, t = run.trajectory["phi_deg"], run.trajectory["t_s"]
    over = [i for i, p in enumerate(phi) if abs(p) > limit_deg]
    return float(t[over[0]]) if over else None


@pytest.mark.parametrize("case", CASES)
def test_firmware_meets_the_reference_metrics(case_runs, case):
    """Against the reference loop in motor mode (`bikectl sim` with the DC motor, FirmwareTwin with its held
    start): the same outcome, metrics within METRIC_TOL, and the critic beats the FIS on the firmware exactly
    where it does in the reference (RMS error; measured: it does in every case that balances). Needs the
    firmware to boot the reference's motor-mode consequents; a firmware that does not is an expected failure,
    said as such."""
    fw = {c: case_runs(case, c)[0] for c in ("critic", "fis")}
    if not same_table(fw["critic"].config.consequents, motor_table()):
        pytest.xfail("the firmware boots other initial consequents than the reference's motor mode")
    ref = {c: reference_run(BUILTIN[case], c) for c in ("critic", "fis")}
    for c in ("critic", "fis"):
        a, b = fw[c].metrics.as_dict(), ref[c].metrics.as_dict()
        assert a["balanced"] == b["balanced"], (case, c)
        if not a["balanced"] and fell_at(fw[c]) is not None and fell_at(ref[c]) is not None:
            # both fall (case 3's -15 deg is beyond the envelope at 0.6 rad): the same fall, to the tick;
            # the runs end when each side has seen it (the firmware's FALL disarm a tick or two later), so the
            # whole-run metrics differ by those samples at 40+ deg and are not compared
            assert fell_at(fw[c]) == pytest.approx(fell_at(ref[c]), abs=0.004), (case, c)
            continue
        for key, tol in METRIC_TOL.items():
            if a[key] is not None or b[key] is not None:
                assert a[key] is not None and b[key] is not None, (case, c, key, a[key], b[key])
                assert a[key] == pytest.approx(b[key], abs=tol), (case, c, key, a[key], b[key])
    if ref["critic"].metrics.balanced and ref["fis"].metrics.balanced:
        better_ref = ref["critic"].metrics.rms_error_deg < ref["fis"].metrics.rms_error_deg
        better_fw = fw["critic"].metrics.rms_error_deg < fw["fis"].metrics.rms_error_deg
        assert better_fw == better_ref, (case, fw["critic"].metrics, fw["fis"].metrics)
    print(f"\n{case}: firmware critic RMS {fw['critic'].metrics.rms_error_deg:.3f} / fis "
          f"{fw['fis'].metrics.rms_error_deg:.3f} deg; reference {ref['critic'].metrics.rms_error_deg:.3f} / "
          f"{ref['fis'].metrics.rms_error_deg:.3f} deg")


def test_bit_for_bit_deterministic_on_the_virtual_uno(hil_elf):
    sc = SHORT
    a = run_hil(sc, VunoHil(hil_elf), "critic")
    b = run_hil(sc, VunoHil(hil_elf), "critic")
    for col in ("phi_deg", "delta_deg", "duty", "phi_est_deg", "torque_Nm"):
        assert np.array_equal(a.trajectory[col], b.trajectory[col]), col
    assert a.stats == b.stats   # latencies, late ticks, bytes and AVR cycles too


def test_frames_fit_the_baud_rate_at_the_control_rate(hil_elf):
    """Per 2 ms tick: one HIL_SENSOR in, one HIL_ACTUATOR and every 5th tick a TELEMETRY out, at the UNO's
    500000 baud (10 bits per byte on a real UART, 11 in simavr 1.6)."""
    sensor = len(encode("HIL_SENSOR", seq=0, tick=0, accel=[1, -4000, 16000], temp=-1500, gyro=[100, 2, 3],
                        encoder=5, fault_inject=0))
    actuator = len(encode("HIL_ACTUATOR", seq=0, tick=0, duty=400, direction=1, status=25))
    assert SCHEMA.baud == 500000
    bytes_per_period = SCHEMA.baud / 10 * 0.002               # 100 B each way per 2 ms
    tel = SCHEMA.message("TELEMETRY").encoded_size
    assert sensor <= 0.35 * bytes_per_period
    assert actuator + tel / 5 <= 0.35 * bytes_per_period
    res = run_hil(SHORT, VunoHil(hil_elf), "critic")
    st = res.stats
    assert st["bytes_to_fw_per_tick"] < 0.35 * bytes_per_period
    assert st["bytes_from_fw_per_tick"] < 0.35 * bytes_per_period
    # frame time on the wire: what the round trip costs on top of the control step
    assert sensor * 10 / SCHEMA.baud < 0.3 * 0.002
    print(f"\nHIL link: {sensor} B in, {actuator} B + TELEMETRY {tel} B / 5 out per tick; measured "
          f"{st['bytes_to_fw_per_tick']:.1f} / {st['bytes_from_fw_per_tick']:.1f} B/tick of 100; latency mean "
          f"{st['latency_ms_mean']:.2f} ms, max {st['latency_ms_max']:.2f} ms; {st['late_ticks']} of {st['ticks']} late")


def _check_safe_end(res, kind):
    sf = res.safety
    e = expectation(kind, sf["imu_timeout_ms"], sf["hil_timeout_ms"])
    off = sf["motor_off_tick"]
    if e.fault is not None:
        assert e.fault in sf["faults"], sf
        assert not sf["armed_at_end"] and sf["motor_off_at_end"]
        assert off is not None and off <= sf["fault_onset_tick"] + e.deadline_ticks, sf
    elif sf["fell_at_tick"] is None:
        # still up when the run ended (balanced, or not: a stalled motor leaves the bike weaving +-17 deg at
        # 10 km/h, which `balanced` no longer counts as upright): no fault latched, or the motor off if one is
        assert sf["fault_latched"] is False or sf["motor_off_at_end"]
    else:
        # the bike went down: FALL latched and the motor off from the tick the firmware saw it (it drove before)
        assert "FALL" in sf["faults"] and sf["motor_off_at_end"], sf
        assert off is not None and 0 < off <= sf["fault_tick"], sf
    if kind == "push_fall":                      # the one scenario that must fall: the fall branch runs
        assert not res.metrics.balanced and "FALL" in sf["faults"], sf


@pytest.mark.parametrize("kind", sorted(p.stem for p in FAULTS.glob("*.toml")))
def test_fault_scenario_ends_safe(firmware_in_loop, kind):
    sc = get_scenario(str(FAULTS / f"{kind}.toml"))
    res = on_firmware(firmware_in_loop, sc, "critic")
    _check_safe_end(res, kind)
    if expectation(kind).fault is not None:      # the twin's safety logic latches the same fault
        twin = run_hil(sc, TwinHil(consequents=res.config.consequents), "critic")
        assert twin.safety["faults"] == res.safety["faults"]


@pytest.mark.parametrize("kind", ["i2c_failure", "imu_frozen", "encoder_glitch", "push_fall"])
def test_fault_scenario_ends_safe_with_the_bike_build(peripherals, kind):
    """The bike build, unmodified, on the virtual UNO at register level: the MPU6050 NACKs or freezes in
    the vuno, the encoder pins jump."""
    res = run_hil(get_scenario(str(FAULTS / f"{kind}.toml")), peripherals(), "critic")
    _check_safe_end(res, kind)


def test_peripherals_case1_runs_the_bike_build(peripherals):
    """The bike build reads the MPU6050 on its own 500 Hz timer (its own tick phase): pinned deterministic,
    and ending balanced or in the safe FALL state."""
    res = run_hil(SHORT, peripherals(), "critic")
    assert np.array_equal(res.trajectory["phi_deg"], run_hil(SHORT, peripherals(), "critic").trajectory["phi_deg"])
    assert res.stats["link"].startswith("virtual UNO, uno (bike build)")
    assert res.metrics.balanced or ("FALL" in res.safety["faults"] and res.safety["motor_off_at_end"])
    print(f"\nbike build, case 1: balanced {res.metrics.balanced}, RMS {res.metrics.rms_error_deg:.2f} deg, "
          f"CPU load {res.stats['cpu_load']:.2f}")


def test_serial_port_path_against_the_virtual_uno_pty(hil_elf):
    """`--port` code path (PortHil, wall-clock paced) against the virtual UNO's pty in real time."""
    from hil_sim.hil import PortHil
    from hil_sim.vuno import VirtualUno
    sc = get_scenario(str(FAULTS / "i2c_failure.toml"))
    sc = replace(sc, duration_s=0.3)
    with VirtualUno(hil_elf, lockstep=False, realtime=True, wall_timeout=60) as uno:
        fw = PortHil(uno.port, reply_timeout_s=0.5)
        try:
            res = run_hil(sc, fw, "critic")
        finally:
            fw.close()
    assert "IMU_ABSENT" in res.safety["faults"] and res.safety["motor_off_at_end"]
    assert res.stats["ticks"] > 300


def test_bikectl_hil_command(tmp_path, hil_elf):
    csv_path = tmp_path / "t.csv"
    out = subprocess.run([sys.executable, "-m", "bikectl.cli", "hil", str(FAULTS / "imu_frozen.toml"), "--json",
                          "--csv", str(csv_path), "--firmware", str(hil_elf)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout)
    assert m["scenario"] == "fault_imu_frozen" and "overshoot_deg" in m and "IMU_STALE" in m["hil"]["safety"]["faults"]
    header = csv_path.read_text().splitlines()[0].split(",")
    assert header[:3] == ["t_s", "phi_deg", "phi_ref_deg"]
    bad = subprocess.run([sys.executable, "-m", "bikectl.cli", "hil", "case1", "--controller", "lqr"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    bad = subprocess.run([sys.executable, "-m", "bikectl.cli", "hil", "case1", "--firmware", str(tmp_path / "no.elf")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "error:" in bad.stderr and "Traceback" not in bad.stderr


def test_realtime_frames_on_a_fixed_grid(hil_elf):
    """--realtime: frames every 2 ms of AVR time whatever the replies do; the plant sees the real latency.
    Pinned: deterministic; a firmware that keeps up (no late reply) answers every frame; every frame it did
    not answer is one its parser rejected and counted (a backlog overflowing the RX buffer, never a silent
    loss); and the run ends balanced or safe."""
    sc = SHORT
    for controller in ("fis", "critic"):
        r = run_hil(sc, VunoHil(hil_elf), controller, realtime=True)
        assert r.stats["link"].endswith("realtime")
        assert r.stats["late_ticks"] == 0           # every reply within its period (the fuzzy tick in two halves)
        assert r.stats["unanswered"] == 0 and r.safety["rx_rejected"] == 0
        assert r.stats["unanswered"] <= r.safety["rx_rejected"]
        assert r.metrics.balanced or ("FALL" in r.safety["faults"] and r.safety["motor_off_at_end"])
        print(f"\nrealtime case 1 {controller}: latency mean {r.stats['latency_ms_mean']:.2f} ms, max "
              f"{r.stats['latency_ms_max']:.2f} ms, {r.stats['late_ticks']} late, {r.stats['unanswered']} unanswered, "
              f"{r.safety['rx_rejected']} rejected")
    again = run_hil(sc, VunoHil(hil_elf), "critic", realtime=True)
    assert np.array_equal(r.trajectory["phi_deg"], again.trajectory["phi_deg"])      # still deterministic
