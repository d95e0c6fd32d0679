"""The virtual bike end to end (docs/vbike.md): `bikectl vbike` processes with the bike build, and the
other bikectl commands on their pty as on a UNO's port. Headless, paced to the wall clock: each test takes
some seconds of real time (CI's machine; on a loaded one the bike runs slower than real time, which changes
how much bike time a wall-clock recording holds, never the physics: the bike is in lockstep with the AVR).

No wall-clock assertion: what is asserted is in the logs (the firmware's TELEMETRY) and the bike's own
true-state CSV."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bikectl.logs import LogReader
from bikectl.protocol import SCHEMA
from bikectl.vbike_control import find_vbike
from hil_sim.metrics import compute_metrics

pytestmark = [pytest.mark.vuno, pytest.mark.hil, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO / "host"), str(REPO)]), MPLBACKEND="Agg")
ARMED = SCHEMA.enums["status"]["ARMED"]

# 10 km/h from -10 deg (the scenario); band 0.5 deg: 2 % of 10 deg (0.2 deg) is the estimate's noise
TILT10 = """name = "tilt10"
description = "10 km/h from -10 deg"
speed_kmh = 10.0
phi0_deg = -10.0
duration_s = 6.0
settling_band_deg = 0.5
"""


def bikectl(*args, timeout=120, check=True):
    r = subprocess.run([sys.executable, "-m", "bikectl.cli", *map(str, args)], env=ENV, capture_output=True,
                       text=True, timeout=timeout)
    if check:
        assert r.returncode == 0, f"bikectl {' '.join(map(str, args))}: exit {r.returncode}\n{r.stderr[-3000:]}"
    return r


class Vbike:
    """A `bikectl vbike` process: started, its port path read from its first stdout line, stopped by SIGTERM."""

    def __init__(self, tmp_path: Path, *args, name="bike"):
        self.pty = tmp_path / name
        self.csv = tmp_path / f"{name}.truth.csv"
        if self.csv.exists():
            self.csv.unlink()
        self.proc = subprocess.Popen([sys.executable, "-m", "bikectl.cli", "vbike", *map(str, args), "--pty", str(self.pty),
                                      "--csv", str(self.csv), "--duration", "300"], env=ENV, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if line.strip() != str(self.pty):
            self.proc.kill()
            raise AssertionError(f"vbike did not start: {line!r} {self.proc.stderr.read()[-2000:]}")
        self.client = find_vbike(str(self.pty))
        assert self.client is not None
        self.err = ""

    def status(self) -> dict:
        return self.client.status()

    def wait(self, pred, timeout=90.0, what="the vbike's state"):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            st = self.status()
            if pred(st):
                return st
            time.sleep(0.05)
        raise AssertionError(f"{what} not reached within {timeout} s: {self.status()}")

    def stop(self, sig=signal.SIGTERM) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        out, err = self.proc.communicate(timeout=30)
        self.err = err
        assert self.proc.returncode == 0, err[-3000:]
        return err

    def truth(self) -> dict:
        with open(self.csv) as f:
            rows = list(csv.DictReader(f))
        return {k: [r[k] for r in rows] for k in rows[0]}


@pytest.fixture
def vbike(tmp_path, bike_elf):
    started = []

    def start(*args, name="bike", firmware=bike_elf):
        fw = ["--firmware", firmware] if firmware else []
        v = Vbike(tmp_path, *args, *fw, name=name)
        started.append(v)
        return v
    yield start
    for v in started:
        if v.proc.poll() is None:
            v.proc.kill()
            v.proc.communicate()


def record(bike: Vbike, log, ride_s: float, during=None, linger_s: float = 0.0):
    """`bikectl monitor --port PTY --arm --headless --record LOG` until the bike has ridden ride_s seconds of
    bike time (then Ctrl-C, the monitor's normal end: the log is complete). Stopped by bike time rather than
    by --duration (wall time): on a loaded machine the bike runs slower than real time. during(bike) runs
    once the bike rides (it may return a new ride_s). linger_s: bike time recorded after the ride ends (a fall:
    the firmware's estimate reaches fall_limit_deg some ticks after the plant lies down)."""
    mon = subprocess.Popen([sys.executable, "-m", "bikectl.cli", "monitor", "--port", str(bike.pty), "--arm",
                            "--headless", "--duration", "120", "--record", str(log)], env=ENV,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        bike.wait(lambda s: s["state"] == "riding", what="the release at the monitor's ARM")
        if during is not None:
            ride_s = during(bike) or ride_s
        bike.wait(lambda s: s["state"] != "riding" or s["ride_s"] >= ride_s, timeout=120, what=f"{ride_s} s of ride")
        if linger_s:
            t0 = bike.status()["t_s"]
            bike.wait(lambda s: s["t_s"] >= t0 + linger_s, timeout=120, what=f"{linger_s} s more")
        mon.send_signal(signal.SIGINT)
        out, err = mon.communicate(timeout=30)
    finally:
        if mon.poll() is None:
            mon.kill()
            mon.communicate()
    assert mon.returncode == 0, err[-3000:]
    return out


def armed_stretches(log) -> list[dict]:
    """The TELEMETRY of each armed stretch of a log: t (s from its first sample, firmware time), phi, delta,
    delta_ref, motor_cmd, faults (the union over the stretch)."""
    out, cur = [], None
    for rec in LogReader(log).messages("TELEMETRY"):
        m = rec.message
        if m.status & ARMED:
            if cur is None:
                cur = {"t0": m.time_ms, "t": [], "phi": [], "delta": [], "delta_ref": [], "motor": [], "faults": 0}
                out.append(cur)
            cur["t"].append((m.time_ms - cur["t0"]) / 1000.0)
            cur["phi"].append(m.phi_deg)
            cur["delta"].append(m.delta_deg)
            cur["delta_ref"].append(m.delta_ref_deg)
            cur["motor"].append(m.motor_cmd)
        elif out:                                      # until the next stretch: what ended it (FALL, ...)
            out[-1]["faults"] |= m.faults
            cur = None
    for s in out:
        for k in ("t", "phi", "delta", "delta_ref", "motor"):
            s[k] = np.array(s[k])
    return out


def report_segments(log, band=0.5):
    r = json.loads(bikectl("report", log, "--json", "--no-figures", "--band", band).stdout)
    return [s for s in r["segments"] if s["armed"]]


def truncated_metrics(t, phi, span_s, band):
    keep = np.asarray(t) <= span_s + 1e-9
    t, phi = np.asarray(t)[keep], np.asarray(phi)[keep]
    return compute_metrics(t, phi, np.zeros_like(phi), np.zeros_like(phi), band_deg=band).as_dict()


# ------------------------------------------------------------------------------------------- acceptance
# The vbike against `bikectl hil --peripherals` on the same scenario (same build, same physics; the vbike
# paced and behind a real pty, its metrics from the firmware's telemetry via `bikectl report`, the hil's
# from the plant). What differs, and why the tolerances: the hold (hil: 1 s; the vbike: until the monitor's
# ARM, right after the gyro calibration, so the Kalman starts from fewer samples), the noise draws, the
# motor's and the encoder's timing (the vbike: the pins' mean duty over each 1 ms step, the encoder's edges
# toward the fork's extrapolated position, docs/vbike.md "Timing"; the hil: the duty the 2 ms tick left, over
# that tick, the edges toward the position at the tick's start) and the estimate's 100 Hz telemetry against the plant's 500 Hz truth. Measured (docs/vbike.md): overshoot
# within 0.2 deg, settling (0.5 deg band) within 0.25 s, rise time within 0.1 s, RMS error within 0.35 deg.
HIL_TOL = {"overshoot_deg": 0.4, "settling_time_s": 0.4, "rise_time_s": 0.15, "rms_error_deg": 0.5}
TRUTH_TOL = {"overshoot_deg": 0.4, "settling_time_s": 0.3, "rise_time_s": 0.1, "rms_error_deg": 0.3}


# `bikectl hil --peripherals` runs the bike build at 500 Hz (hil_sim/hil/runner.py firmware_params); its default
# is 1 kHz. A comparison with it boots the vbike's firmware at the same rate first (saved, then a reset): at 1 kHz
# the same ride settles as fast but runs the motor harder (test_the_1_khz_default_rides_as_well_as_500_hz); with
# the rate changed live (no reset), 1 run in 3 settled in 1.3 s (docs/vbike.md, "Known limits").
HIL_RATE = ("loop_rate_hz=500", "telemetry_divider=5", "outer_decimation=5")


def test_monitor_record_report_agrees_with_hil(tmp_path, vbike, bike_elf):
    sc = tmp_path / "tilt10.toml"
    sc.write_text(TILT10)
    bike = vbike(sc)
    bikectl("params", "set", *HIL_RATE, "--save", "--reset", "--port", bike.pty)
    log = tmp_path / "run.bikelog"
    record(bike, log, 6.0)
    bike.stop()
    assert "the firmware armed: released at -10 deg, 10 km/h" in bike.err
    seg, = report_segments(log)
    m = seg["metrics"]
    assert m["balanced"] and m["settling_time_s"] is not None and seg["faults_at_end"] == [], seg
    span = seg["duration_s"]
    assert span > 5.0, seg
    # the same scenario with the firmware in the loop, lockstep (`bikectl hil --peripherals`)
    hil_csv = tmp_path / "hil.csv"
    hil = json.loads(bikectl("hil", sc, "--peripherals", "--firmware", bike_elf, "--json", "--csv", hil_csv).stdout)
    assert hil["balanced"]
    h = np.genfromtxt(hil_csv, delimiter=",", names=True)
    ref = truncated_metrics(h["t_s"], h["phi_deg"], span, 0.5)
    # the bike's own truth over the same ride (a second measurement of the same run: plant, not estimate)
    tr = bike.truth()
    ride = np.array([r != "" for r in tr["ride_s"]])
    truth = truncated_metrics(np.array(tr["ride_s"])[ride].astype(float), np.array(tr["phi_deg"])[ride].astype(float),
                              span, 0.5)
    print(f"\nvbike report {m}\nvbike truth {truth}\nhil {ref}")
    for key, tol in HIL_TOL.items():
        assert m[key] == pytest.approx(ref[key], abs=tol), (key, m[key], ref[key])
    for key, tol in TRUTH_TOL.items():
        assert m[key] == pytest.approx(truth[key], abs=tol), (key, m[key], truth[key])


def test_params_change_the_next_arm_and_survive_a_restart(tmp_path, vbike):
    """pid_kp 1000 (default 40): the steering PID saturates at every encoder count, the motor runs bang-bang
    (measured: RMS motor command 0.53 -> 1.00 of full duty, after the first second at full duty 0-5 % of the
    time -> 97-100 %); the saved value is there after a restart of the vbike with the same --eeprom-file."""
    sc = tmp_path / "tilt10.toml"
    sc.write_text(TILT10)
    eeprom = tmp_path / "bike.eeprom"
    bike = vbike(sc, "--eeprom-file", eeprom)
    # at the HIL rate, saved (the --reset below boots from the EEPROM): at the 1 kHz default pid_kp 40 runs the
    # motor at 0.68-0.77 RMS duty, 30 % of the time at full duty after the first second (docs/vbike.md, "Measured")
    bikectl("params", "set", *HIL_RATE, "--save", "--port", bike.pty)
    a, b = tmp_path / "a.bikelog", tmp_path / "b.bikelog"
    record(bike, a, 3.0)
    assert "picked up" in bikectl("vbike", "--pty", bike.pty, "--pick-up").stdout
    # opening the port leaves the board running (armed by the recording's monitor): `--reset` boots it
    # again, disarmed, so that PARAM_SAVE is allowed; `--save` keeps the value across the restart below
    bikectl("params", "set", "pid_kp", "1000", "--save", "--reset", "--port", bike.pty)
    record(bike, b, 3.0)
    bike.stop()
    sa, = report_segments(a)
    sb, = report_segments(b)
    print(f"\npid_kp 40: {sa['rms_motor_cmd']:.3f} rms motor, {sa['metrics']}\n"
          f"pid_kp 1000: {sb['rms_motor_cmd']:.3f} rms motor, {sb['metrics']}")
    assert sa["metrics"]["balanced"] and sb["metrics"]["balanced"]
    assert sb["rms_motor_cmd"] > sa["rms_motor_cmd"] + 0.2
    assert sb["rms_motor_cmd"] > 0.9
    # after the first second (the recovery from -10 deg saturates the motor either way): how often at full duty
    full = [float(np.mean(np.abs(st["motor"][st["t"] > 1.0]) > 0.99)) for st in (armed_stretches(a)[0], armed_stretches(b)[0])]
    print(f"share of telemetry at full duty after 1 s: {full}")
    assert full[0] < 0.2 and full[1] > 0.8
    again = vbike(sc, "--eeprom-file", eeprom, name="bike2")
    got = bikectl("params", "get", "pid_kp", "--json", "--port", again.pty).stdout
    assert json.loads(got) == {"pid_kp": 1000.0}
    again.stop()


def test_the_1_khz_default_rides_as_well_as_500_hz(tmp_path, vbike):
    """The bike build's default loop rate (1 kHz) against the HIL's 500 Hz on the same ride, with the firmware's
    telemetry: the steering PID's derivative spans 2 ms at both (pid_q.h). Measured over 11 runs (the vbike's
    timing of 22 Dec, docs/vbike.md "Timing"): at 1 kHz RMS motor command 0.60-0.70 of full duty (500 Hz:
    0.46-0.50), settling 0.40-0.50 s in 10 runs and 1.26 s in 1 (a late excursion out of the 0.5 deg band; 500 Hz:
    0.46-0.51 s), the same RMS roll error. With a one-period derivative (3 runs, the vbike's earlier timing): motor
    0.89-0.90, settling 1.69-2.0 s. The motor's bound sits between the two (docs/controllers.md, "The steering PID's
    derivative window", also for the motor's remaining gap)."""
    sc = tmp_path / "tilt10.toml"
    sc.write_text(TILT10)
    bike = vbike(sc)
    got = {}
    for rate in (1000, 500):
        if rate == 500:
            assert "picked up" in bikectl("vbike", "--pty", bike.pty, "--pick-up").stdout
            bikectl("params", "set", *HIL_RATE, "--save", "--reset", "--port", bike.pty)
        assert json.loads(bikectl("params", "get", "loop_rate_hz", "--json", "--port", bike.pty).stdout) == \
            {"loop_rate_hz": float(rate)}
        log = tmp_path / f"{rate}.bikelog"
        record(bike, log, 4.0)
        got[rate], = report_segments(log)
        st = armed_stretches(log)[0]
        late = st["t"] > 1.0  # after the recovery, which saturates the motor at either rate
        got[rate]["late"] = (float(np.sqrt(np.mean(st["motor"][late] ** 2))), float(np.mean(np.abs(st["motor"][late]) > 0.99)))
    bike.stop()
    for rate, seg in got.items():
        print(f"\n{rate} Hz: RMS motor {seg['rms_motor_cmd']:.3f} (after 1 s {seg['late'][0]:.3f}, at full duty "
              f"{seg['late'][1]:.0%}), {seg['metrics']}")
    fast, slow = got[1000]["metrics"], got[500]["metrics"]
    assert fast["balanced"] and slow["balanced"]
    # the motor's bound tells the two apart; settling is ill-conditioned on this ride (a slow second undershoot
    # near the 0.5 deg band: docs/vbike.md, "Known limits"), so its bound only catches the gross failure
    assert got[1000]["rms_motor_cmd"] <= 0.8
    assert fast["settling_time_s"] <= 1.8
    assert fast["rms_error_deg"] <= slow["rms_error_deg"] + 0.2


def test_flash_onto_a_bootloader_vbike_then_it_balances(tmp_path, vbike, bike_elf, hil_elf):
    """A --bootloader vbike running the HIL build (not a bike firmware: it never reads its MPU6050); `bikectl
    flash --port` writes the bike build through optiboot; the new build balances it."""
    flash_file = tmp_path / "bike.flash"
    sc = tmp_path / "tilt10.toml"
    sc.write_text(TILT10)
    bike = vbike(sc, "--bootloader", "--flash-file", flash_file, firmware=hil_elf)
    hex_path = Path(bike_elf).with_suffix(".hex")
    assert hex_path.is_file()
    out = bikectl("flash", "--port", bike.pty, "--hex", hex_path, timeout=180)
    assert "firmware answers: " in out.stdout and "BIKE" in out.stdout, out.stdout
    log = tmp_path / "run.bikelog"
    record(bike, log, 3.0)
    bike.stop()
    reader = LogReader(log)
    list(reader)
    assert reader.firmware["variant"] == SCHEMA.enums["variant"]["BIKE"]
    seg, = report_segments(log)
    assert seg["metrics"]["balanced"] and seg["metrics"]["settling_time_s"] is not None, seg


def test_a_command_line_push_is_a_rejected_roll_disturbance(tmp_path, vbike):
    """Upright at 10 km/h; `bikectl vbike --pty P --push 10` from another shell while the monitor records: the
    roll (the firmware's estimate) swings out about 5.5 deg and is back within 0.75 deg 2.5 s later (as
    `bikectl hil --peripherals` with the same push in a scenario: 5.5 deg, under 0.5 deg 2.25 s after); the
    bike stays armed."""
    bike = vbike()
    log = tmp_path / "push.bikelog"
    pushed = {}

    def push(bike):
        bike.wait(lambda s: s["ride_s"] is not None and s["ride_s"] > 1.0, what="riding for 1 s")
        pushed["reply"] = bikectl("vbike", "--pty", bike.pty, "--push", "10").stdout
        return bike.status()["ride_s"] + 3.6       # record 3.6 s of ride after it
    record(bike, log, 4.0, during=push)
    bike.stop()
    assert pushed["reply"].startswith("push +10 N m for 0.2 s"), pushed
    push_t = float(pushed["reply"].split("at t ")[1].split(" s")[0])
    seg, = armed_stretches(log)
    tr = bike.truth()
    t = np.array(tr["t_s"], dtype=float)
    torque = np.array(tr["roll_torque_Nm"], dtype=float)
    assert torque.max() == 10.0 and 0.15 < np.ptp(t[torque > 0]) < 0.25       # the push, in the truth
    release_t = t[np.array(tr["ride_s"]) != ""][0]
    at = push_t - release_t                  # the push in the stretch's time (both from the release)
    before = np.abs(seg["phi"][(seg["t"] > at - 0.8) & (seg["t"] < at)])
    swing = np.abs(seg["phi"][(seg["t"] > at) & (seg["t"] < at + 1.0)])
    after = np.abs(seg["phi"][seg["t"] > at + 2.5])
    print(f"\n|roll| before {before.max():.2f} deg, swing {swing.max():.2f} deg, 2.5 s after {after.max():.2f} deg")
    assert before.max() < 1.0 and swing.max() > 4.0 and after.max() < 0.75
    assert seg["t"][-1] > at + 3.0 and not seg["faults"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_signal_stops_the_virtual_uno_and_removes_the_sockets(tmp_path, vbike, sig):
    """`bikectl vbike` ends on a signal as on Ctrl-C, a normal stop (exit 0, as `bikectl vuno`): no child left
    (bikectl.children), the control sockets and the --pty symlink gone, its summary printed."""
    bike = vbike()
    kids = children(bike.proc.pid)
    assert any("vuno" in name for _, name in kids), kids
    sockets = [bike.client.path, Path(str(bike.pty) + ".ctl")]
    bike.stop(sig)
    assert not any(Path(f"/proc/{pid}").exists() for pid, _ in kids)
    assert not bike.pty.exists() and not any(p.exists() for p in sockets)
    assert "s of bike time in" in bike.err


def children(pid) -> list[tuple[int, str]]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name = text[text.index("(") + 1:text.rindex(")")]
        ppid = int(text[text.rindex(")") + 2:].split()[1])
        if ppid == pid:
            out.append((int(stat.parent.name), name))
    return out


def test_client_errors_name_the_problem(tmp_path, vbike):
    r = bikectl("vbike", "--pty", tmp_path / "nothing", "--push", "10", check=False)
    assert r.returncode == 2 and "no virtual bike serves" in r.stderr and "bikectl vbike --pty" in r.stderr
    bike = vbike()
    r = bikectl("vbike", "--pty", bike.pty, "--push", "10", check=False)
    assert r.returncode == 2 and "held" in r.stderr and "Traceback" not in r.stderr
    r = bikectl("vbike", "--pty", bike.pty, "--set-speed", "99", check=False)
    assert r.returncode == 2 and "speed must be 0 to 40 km/h" in r.stderr
    r = bikectl("vbike", "--pty", bike.pty, check=False)    # a second vbike on the same path
    assert r.returncode == 2 and "another virtual bike serves" in r.stderr
    assert bike.status()["state"] == "held"
    bike.stop()


def test_monitor_keys_reach_the_virtual_bike(tmp_path, vbike):
    """The monitor's vbike keys, as its window's key handler calls on_key, go over the side channel: push,
    speed, pick-up; the status line shows the bike's state."""
    from bikectl.connection import connect
    from bikectl.monitor import Monitor
    bike = vbike()
    link = connect(str(bike.pty), handshake=False)

    def until(pred, mon, what):
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            mon.poll(0.05)
            st = bike.status()
            if pred(st):
                return st
        raise AssertionError(f"{what}: {bike.status()}, reply {mon.reply_text!r}")
    try:
        with Monitor(link, ["phi_deg"], vbike=find_vbike(str(bike.pty))) as mon:
            mon.handshake()
            mon.wait_ready(30)
            mon.command("ARM")
            until(lambda s: s["state"] == "riding", mon, "released")
            mon.on_key("]")
            until(lambda s: s["pushes"] == 1, mon, "pushed")
            mon.on_key("+")
            until(lambda s: s["speed_kmh"] == 11.0, mon, "faster")
            mon.on_key("u")
            until(lambda s: s["state"] == "held", mon, "picked up")
            mon.start_vbike_status()
            deadline = time.monotonic() + 30
            while "vbike held, 11 km/h" not in mon.status() and time.monotonic() < deadline:
                mon.poll(0.1)
            assert "vbike held, 11 km/h, true roll +0.0 deg" in mon.status()
            assert mon.reply_text.startswith("vbike: picked up")
    finally:
        link.close()
    err = bike.stop()
    assert "push +10 N m for 0.2 s" in err and "speed 11 km/h" in err and "picked up (riding)" in err


# ------------------------------------------------------------------------------------------- bring-up
def bringup(bike: Vbike, tmp_path, name: str) -> tuple[dict, str]:
    report = tmp_path / f"{name}.bringup.json"
    r = bikectl("bringup", "--port", bike.pty, "--save", "--report", report, timeout=300, check=False)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    return json.loads(report.read_text()), r.stdout


def step(report, name):
    return next(s for s in report["steps"] if s["name"] == name)


def rides_balanced(bike, tmp_path, name, seconds=2.5):
    log = tmp_path / f"{name}.bikelog"
    record(bike, log, seconds)
    seg, = armed_stretches(log)
    assert not seg["faults"] and seg["t"][-1] > seconds - 0.5, seg["faults"]
    assert np.abs(seg["phi"][seg["t"] > seconds - 1.0]).max() < 1.5, "not balanced after the fix"
    return seg


def test_bringup_passes_a_bike_without_mistakes(tmp_path, vbike):
    bike = vbike()
    report, out = bringup(bike, tmp_path, "clean")
    assert report["ok"] and report["virtual_bike"] and report["params"] == {}, out
    assert [s["name"] for s in report["steps"]] == ["firmware", "IMU answers", "IMU axes", "gyro noise and bias",
                                                    "steering encoder", "steer limit", "motor direction", "loop load"]
    assert all(s["result"] == "pass" for s in report["steps"]), out
    m = step(report, "motor direction")["measured"]
    assert 2.0 < m["right_moved_deg"] < 4.5 and -4.5 < m["left_moved_deg"] < -2.0      # 3 deg each way asked
    enc = step(report, "steering encoder")["measured"]
    assert enc["counts_per_rev"] == pytest.approx(800, rel=0.02)
    noise = step(report, "gyro noise and bias")["measured"]
    assert 0.05 < noise["x_noise_dps"] < 0.2            # the sensor model's 0.1 deg/s rms at DLPF 0
    bike.stop()


MISTAKES = {
    # option: (step that names it, words it uses, the parameter it sets)
    "--swap-encoder": ("steering encoder", "counts backwards", {"encoder_reverse": 1}),
    "--reverse-motor": ("motor direction", "leads are swapped", {"motor_reverse": 1}),
    "--imu-yaw-deg=180": ("IMU axes", "rotated 180 deg about Z", {"imu_yaw_deg": 180}),
    "--imu-address=0x69": ("IMU answers", "answers at 0x69", {"imu_address": 105}),
}


@pytest.mark.parametrize("option", list(MISTAKES))
def test_bringup_names_the_mistake_and_after_its_fix_the_vbike_balances(tmp_path, vbike, option):
    name, words, fix = MISTAKES[option]
    bike = vbike(option, "--eeprom-file", tmp_path / "bike.eeprom")
    report, out = bringup(bike, tmp_path, option.strip("-").split("=")[0])
    s = step(report, name)
    assert s["result"] == "fixed" and words in s["text"], out
    for k, v in fix.items():
        assert s["params"][k] == v and report["params"][k] == v
    assert report["ok"] and report["saved"]
    assert all(x["result"] == "pass" for x in report["steps"] if x["name"] != name), out
    rides_balanced(bike, tmp_path, "after")      # the firmware boots with the saved fix
    bike.stop()


def test_bringup_names_a_clone_imu_and_it_balances(tmp_path, vbike):
    bike = vbike("--who-am-i", "0x98")
    report, out = bringup(bike, tmp_path, "clone")
    s = step(report, "IMU answers")
    assert s["result"] == "pass" and "clone" in s["text"] and "0x98" in s["text"] and s["measured"]["who_am_i"] == 0x98
    assert report["ok"] and report["params"] == {}
    rides_balanced(bike, tmp_path, "clone")
    bike.stop()


def test_with_the_motor_leads_swapped_the_vbike_falls(tmp_path, vbike):
    """Why the motor step matters: unfixed, the first ARM steers away from the lean and the bike goes down."""
    bike = vbike("--reverse-motor")
    log = tmp_path / "fall.bikelog"
    record(bike, log, 3.0, linger_s=1.0)
    st = bike.status()
    bike.stop()
    assert st["falls"] == 1 and st["state"] == "fallen"
    seg, = armed_stretches(log)
    assert seg["faults"] & SCHEMA.enums["fault"]["FALL"]


def test_a_client_at_the_wrong_baud_rate_is_told(tmp_path, vbike):
    """The UNO's baud check as the vuno makes it (the client's termios against UBRR0), passed on by the vbike."""
    import serial
    bike = vbike()
    with serial.Serial(str(bike.pty), 115200, timeout=0.1):
        t0 = bike.status()["t_s"]
        bike.wait(lambda s: s["t_s"] > t0 + 1.5, what="1.5 s of bike time with the port open at 115200")
    err = bike.stop()
    assert "at 115200 baud but the firmware runs UART0 at 500000 baud" in err, err[-2000:]
