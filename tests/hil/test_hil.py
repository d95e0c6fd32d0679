"""Firmware in the loop (docs/hil.md): the uno_hil build on the virtual UNO by default; `pytest --port PORT
tests/hil` runs the same firmware_in_loop tests against a real UNO flashed with uno_hil.

What is pinned (and why, when it is weaker than the issue asks):
- the firmware in the loop stays within TWIN_TOL_DEG of roll of the double-precision twin (FirmwareTwin with the
  firmware's start-up and safety, hil_sim.hil.TwinHil) on cases 1-3 and the bench cases, both controllers, and
  its metrics match the twin's within METRIC_TOL;
- the critic beats the fixed FIS on the firmware exactly where it does in the double reference. Today nothing
  balances in motor mode (the accelerometer roll of a steering bike; branch `ref` is fixing it), so today
  both controllers fall in every case: pinned as such, to be tightened when the reference balances;
- every fault scenario (hil_sim/fault_scenarios) ends in its documented safe state with the motor off in time.
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bikectl.protocol import SCHEMA, encode
from hil_sim.events import expectation
from hil_sim.hil import TwinHil, VunoHil, reference_run, run_hil, trajectory_distance
from hil_sim.scenario import BUILTIN, get_scenario

pytestmark = [pytest.mark.hil, pytest.mark.vuno]

REPO = Path(__file__).resolve().parents[2]
FAULTS = REPO / "hil_sim" / "fault_scenarios"
TWIN_TOL_DEG = 0.1          # largest |roll(firmware) - roll(twin)| over a run (measured: 0.0015-0.03 deg)
METRIC_TOL = {"overshoot_deg": 0.1, "rms_error_deg": 0.05, "max_abs_roll_deg": 0.5}
CASES = ["case1", "case2", "case3", "bench1", "bench2"]


def on_firmware(make, sc, controller):
    return run_hil(sc, make(), controller)


@pytest.mark.parametrize("case", CASES)
def test_firmware_follows_the_double_precision_twin(firmware_in_loop, case):
    sc = BUILTIN[case]
    for controller in ("critic", "fis"):
        fw = on_firmware(firmware_in_loop, sc, controller)
        twin = run_hil(sc, TwinHil(), controller)
        d = trajectory_distance(fw.trajectory, twin.trajectory)
        assert d["max_deg"] < TWIN_TOL_DEG, (case, controller, d)
        assert len(fw.trajectory["t_s"]) == len(twin.trajectory["t_s"])          # same end (same fall tick)
        a, b = fw.metrics.as_dict(), twin.metrics.as_dict()
        assert a["balanced"] == b["balanced"]
        for key, tol in METRIC_TOL.items():
            assert a[key] == pytest.approx(b[key], abs=tol), (case, controller, key)
        assert fw.safety["faults"] == twin.safety["faults"]


def test_critic_against_fis_as_the_reference_shows(firmware_in_loop):
    """The critic beats the FIS on the firmware where the double reference says it does. Pinned today: in
    motor mode both fall in case 1 (in the firmware, the twin and the reference loop)."""
    sc = BUILTIN["case1"]
    fw = {c: on_firmware(firmware_in_loop, sc, c) for c in ("critic", "fis")}
    ref = {c: reference_run(sc, c) for c in ("critic", "fis")}
    for c in ("critic", "fis"):
        assert fw[c].metrics.balanced == ref[c].metrics.balanced
    if ref["critic"].metrics.balanced and ref["fis"].metrics.balanced:
        better = ref["critic"].metrics.rms_error_deg < ref["fis"].metrics.rms_error_deg
        assert (fw["critic"].metrics.rms_error_deg < fw["fis"].metrics.rms_error_deg) == better
    else:
        # today: nothing balances in motor mode; the critic (adaptation on) is not the FIS run
        assert not fw["critic"].metrics.balanced and not fw["fis"].metrics.balanced
        assert not np.array_equal(fw["critic"].trajectory["phi_deg"], fw["fis"].trajectory["phi_deg"][:len(fw["critic"].trajectory["phi_deg"])])


def test_bit_for_bit_deterministic_on_the_virtual_uno(hil_elf):
    sc = BUILTIN["case1"]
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
    res = run_hil(BUILTIN["case1"], VunoHil(hil_elf), "critic")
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
    elif res.metrics.balanced:
        assert sf["fault_latched"] is False or sf["motor_off_at_end"]
    else:
        # the bike went down: FALL latched and the motor off from the tick the firmware saw it
        assert "FALL" in sf["faults"] and sf["motor_off_at_end"], sf
        assert off is not None and off <= sf["fault_tick"], sf


@pytest.mark.parametrize("kind", sorted(p.stem for p in FAULTS.glob("*.toml")))
def test_fault_scenario_ends_safe(firmware_in_loop, kind):
    sc = get_scenario(str(FAULTS / f"{kind}.toml"))
    res = on_firmware(firmware_in_loop, sc, "critic")
    _check_safe_end(res, kind)
    twin = run_hil(sc, TwinHil(), "critic")      # the twin's safety logic says the same
    assert twin.safety["faults"] == res.safety["faults"]


@pytest.mark.parametrize("kind", ["i2c_failure", "imu_frozen", "encoder_glitch"])
def test_fault_scenario_ends_safe_with_the_bike_build(peripherals, kind):
    """The bike build, unmodified, on the virtual UNO at register level: the MPU6050 NACKs or freezes in
    the vuno, the encoder pins jump."""
    res = run_hil(get_scenario(str(FAULTS / f"{kind}.toml")), peripherals(), "critic")
    _check_safe_end(res, kind)


def test_peripherals_case1_runs_the_bike_build(peripherals):
    """The bike build reads the MPU6050 on its own 500 Hz timer: the same case as the HIL build, one tick of
    phase apart. Pinned: the same outcome (a fall, FALL latched, the motor off)."""
    res = run_hil(BUILTIN["case1"], peripherals(), "critic")
    assert res.stats["link"].startswith("virtual UNO, uno (bike build)")
    assert not res.metrics.balanced and "FALL" in res.safety["faults"] and res.safety["motor_off_at_end"]
    twin = run_hil(BUILTIN["case1"], TwinHil(), "critic")
    assert abs(res.trajectory["t_s"][-1] - twin.trajectory["t_s"][-1]) < 0.1


def test_serial_port_path_against_the_virtual_uno_pty(hil_elf):
    """`--port` code path (PortHil, wall-clock paced) against the virtual UNO's pty in real time."""
    from hil_sim.hil import PortHil
    from hil_sim.vuno import VirtualUno
    sc = get_scenario(str(FAULTS / "i2c_failure.toml"))
    from dataclasses import replace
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
    """--realtime: frames every 2 ms of AVR time whatever the replies do, the plant sees the real latency.
    Pinned today: the fixed FIS keeps up (every frame answered, within 1 deg of the zero-latency twin); the
    critic's slower outer tick builds a backlog that overflows the firmware's 64-byte RX buffer, so frames are
    lost (rejected by the firmware's parser), and the run still ends safe."""
    sc = BUILTIN["case1"]
    fis = run_hil(sc, VunoHil(hil_elf), "fis", realtime=True)
    assert fis.stats["link"].endswith("realtime") and fis.stats["unanswered"] == 0
    assert fis.safety["rx_rejected"] == 0
    assert trajectory_distance(fis.trajectory, run_hil(sc, TwinHil(), "fis").trajectory)["max_deg"] < 1.0
    again = run_hil(sc, VunoHil(hil_elf), "fis", realtime=True)
    assert np.array_equal(fis.trajectory["phi_deg"], again.trajectory["phi_deg"])      # still deterministic
    critic = run_hil(sc, VunoHil(hil_elf), "critic", realtime=True)
    # every frame the firmware did not answer is one its parser rejected and counted (none silently dropped)
    assert critic.stats["unanswered"] <= critic.safety["rx_rejected"]
    assert "FALL" in critic.safety["faults"] and critic.safety["motor_off_at_end"]
    print(f"\nrealtime case 1: fis latency mean {fis.stats['latency_ms_mean']:.2f} ms, max "
          f"{fis.stats['latency_ms_max']:.2f} ms; critic mean {critic.stats['latency_ms_mean']:.2f} ms, max "
          f"{critic.stats['latency_ms_max']:.2f} ms, {critic.stats['unanswered']} frames unanswered, "
          f"{critic.safety['rx_rejected']} rejected by the firmware")
