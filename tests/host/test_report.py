"""bikectl report: the figures and the metrics of a log are hil_sim.metrics.compute_metrics (the definition
`bikectl sim` uses) on each armed stretch; every error message."""
import json
from dataclasses import fields

import numpy as np
import pytest

from bikectl import cli
from bikectl.logs import LogReader, LogWriter
from bikectl.protocol import encode
from bikectl.report import make_report
from hil_sim.metrics import Metrics, compute_metrics
from test_export import write_step_log


def test_metrics_are_the_sims_on_the_armed_stretch(tmp_path, capsys):
    log = tmp_path / "step.bikelog"
    write_step_log(log, seconds=4.0)
    out = tmp_path / "fig"
    assert cli.main(["report", str(log), "--out", str(out), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["telemetry_frames"] == 400 and r["counters"]["seq_gaps"] == 0 and r["firmware"]["fw_minor"] == 1
    (seg,) = r["segments"]
    assert seg["armed"] and seg["mode"] == "BALANCE" and seg["samples"] == 300
    # the same numbers as compute_metrics on the decoded armed samples, t = 0 at the arm
    tel = [rec.message for rec in LogReader(log).messages("TELEMETRY") if rec.message.status & 1]
    t = np.array([m.time_ms for m in tel]) / 1000.0
    want = compute_metrics(t - t[0], [m.phi_deg for m in tel], [m.phi_ref_deg for m in tel],
                           fall_limit_deg=35.0).as_dict()
    got = seg["metrics"]
    assert set(got) == {f.name for f in fields(Metrics)}          # the sim's metric names, all of them
    for k in ("overshoot_deg", "settling_time_s", "settling_band_deg", "rise_time_s", "rms_error_deg",
              "max_abs_roll_deg", "balanced"):
        assert got[k] == pytest.approx(want[k]), k
    assert got["overshoot_deg"] > 0.5 and got["settling_time_s"] is not None and got["balanced"]
    assert got["peak_torque_Nm"] is None and got["control_effort_Nm2s"] is None   # no torque in TELEMETRY
    assert seg["peak_motor_cmd"] == pytest.approx(max(abs(m.motor_cmd) for m in tel))
    assert sorted(p.split("/")[-1] for p in r["figures"]) == ["critic.png", "motor.png", "roll.png", "steer.png"]
    for p in r["figures"]:
        assert (out / p.split("/")[-1]).stat().st_size > 10_000


def test_text_report_band_and_default_directory(tmp_path, capsys):
    log = tmp_path / "step.bikelog"
    write_step_log(log, seconds=3.0)
    assert cli.main(["report", str(log), "--band", "0.3"]) == 0
    text = capsys.readouterr().out
    assert "segment 1: armed, mode BALANCE" in text and "(band 0.300 deg)" in text
    assert "torque: not in TELEMETRY" in text and "lost 0, CRC errors 0" in text
    assert (tmp_path / "step_report" / "roll.png").exists()


def test_log_never_armed_is_one_whole_segment(tmp_path):
    log = tmp_path / "held.bikelog"
    with LogWriter(log) as w:
        for k in range(50):
            w.rx(encode("TELEMETRY", seq=k, time_ms=10 * k, phi_deg=-5.0 + 0.01 * k, phi_ref_deg=0, gyro_rate_dps=0,
                        gyro_bias_dps=0, delta_deg=0, delta_ref_deg=0, motor_cmd=0, critic_r=0, loop_load_pct=10,
                        status=8, mode=0, faults=4, rx_rejected=0, overruns=0)[:-1], t_host=100 + 0.01 * k)
    r = make_report(log, with_figures=False)
    (seg,) = r["segments"]
    assert not seg["armed"] and seg["samples"] == 50 and seg["faults_at_end"] == ["IMU_STALE"]
    assert seg["metrics"]["overshoot_deg"] == 0.0 and r["figures"] == []


def test_report_errors(tmp_path, capsys):
    empty = tmp_path / "empty.bikelog"
    LogWriter(empty).close()
    assert cli.main(["report", str(empty)]) == 2
    assert "holds 0 TELEMETRY frame(s): nothing to report" in capsys.readouterr().err
    log = tmp_path / "step.bikelog"
    write_step_log(log, seconds=1.2)
    assert cli.main(["report", str(log), "--band", "0"]) == 2
    assert "--band must be > 0 deg" in capsys.readouterr().err
    (tmp_path / "file").write_text("x")
    assert cli.main(["report", str(log), "--out", str(tmp_path / "file" / "sub")]) == 2
    assert "cannot create" in capsys.readouterr().err
    assert cli.main(["report", str(tmp_path / "nope.bikelog")]) == 2
    assert "no such log" in capsys.readouterr().err
    # zero initial error without a band: reported per segment, not a crash
    flat = tmp_path / "flat.bikelog"
    with LogWriter(flat) as w:
        for k in range(20):
            w.rx(encode("TELEMETRY", seq=k, time_ms=10 * k, phi_deg=0, phi_ref_deg=0, gyro_rate_dps=0, gyro_bias_dps=0,
                        delta_deg=0, delta_ref_deg=0, motor_cmd=0, critic_r=0, loop_load_pct=10, status=9, mode=1,
                        faults=0, rx_rejected=0, overruns=0)[:-1])
    r = make_report(flat, with_figures=False)
    assert r["segments"][0]["metrics"] is None and "give --band DEG" in r["segments"][0]["note"]


def write_sine_log(path, seconds=6.0, rate_hz=100, refused_too=True):
    """TRACK of a 4 deg, 0.5 Hz sine set by an ACKed SET_MODE (and a later SET_MODE the firmware refused)."""
    import math
    with LogWriter(path) as w:
        t0 = w.t_start
        w.tx(encode("COMMAND", seq=3, command="SET_MODE", mode="TRACK", shape="SINE", amplitude_deg=4.0, freq_hz=0.5),
             t_host=t0 + 0.01)
        w.rx(encode("ACK", seq=9, request_id=13, request_seq=3)[:-1], t_host=t0 + 0.02)
        if refused_too:
            w.tx(encode("COMMAND", seq=4, command="SET_MODE", mode="TRACK", shape="SINE", amplitude_deg=40.0,
                        freq_hz=2.0), t_host=t0 + 0.03)
            w.rx(encode("ERROR", seq=10, request_id=13, request_seq=4, code="BAD_ARGUMENT", detail=3)[:-1],
                 t_host=t0 + 0.04)
        for k in range(int(seconds * rate_hz)):
            t = k / rate_hz
            ref = 4.0 * math.sin(math.pi * t)
            phi = 4.0 * math.sin(math.pi * (t - 0.1)) * (1 - math.exp(-t))
            w.rx(encode("TELEMETRY", seq=(11 + k) & 255, time_ms=10 * k, phi_deg=phi, phi_ref_deg=ref, gyro_rate_dps=0,
                        gyro_bias_dps=0, delta_deg=0, delta_ref_deg=0, motor_cmd=0, critic_r=0, loop_load_pct=10,
                        status=1 | 8 | 16, mode="TRACK", faults=0, rx_rejected=0, overruns=0)[:-1],
                 t_host=t0 + 0.05 + t)


def test_sine_tracking_uses_the_logged_reference(tmp_path, capsys):
    log = tmp_path / "sine.bikelog"
    write_sine_log(log)
    r = make_report(log, with_figures=False, band_deg=0.5)
    (seg,) = r["segments"]
    assert seg["reference"] == {"mode": "TRACK", "shape": "SINE", "ref_deg": 0.0, "amplitude_deg": 4.0, "freq_hz": 0.5}
    tel = [rec.message for rec in LogReader(log).messages("TELEMETRY")]
    t = np.array([m.time_ms for m in tel]) / 1000.0
    want = compute_metrics(t, [m.phi_deg for m in tel], [m.phi_ref_deg for m in tel], band_deg=0.5,
                           fall_limit_deg=35.0, period_s=2.0)
    assert seg["metrics"]["tracking_rms_deg"] == pytest.approx(want.tracking_rms_deg) and want.tracking_rms_deg > 0
    # --period overrides (a reference set outside the log); and its error
    r2 = make_report(log, with_figures=False, band_deg=0.5, period_s=1.0)
    assert r2["segments"][0]["metrics"]["tracking_rms_deg"] == pytest.approx(
        compute_metrics(t, [m.phi_deg for m in tel], [m.phi_ref_deg for m in tel], band_deg=0.5, fall_limit_deg=35.0,
                        period_s=1.0).tracking_rms_deg)
    assert cli.main(["report", str(log), "--no-figures", "--band", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "sine 4 deg at 0.5 Hz around 0 deg" in out and "tracking RMS" in out
    assert cli.main(["report", str(log), "--period", "0"]) == 2
    assert "--period must be > 0 s" in capsys.readouterr().err
