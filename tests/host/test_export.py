"""bikectl export: a log to CSV, one column per field with units in the header, host time column; every
error message. The logs here are written with the real LogWriter from real encoded frames."""
import csv
import io
import math

import pytest

from bikectl import cli
from bikectl.logs import LogError, LogWriter, csv_columns, export_csv
from bikectl.protocol import SCHEMA, encode

ARMED, IMU_OK, CALIBRATED = 1, 8, 16


def step_response(t):
    """A bench-like recovery from -18 deg, armed at t = 1 s (before: held still, disarmed)."""
    if t < 1.0:
        return -18.0, 0.0, 0
    s = t - 1.0
    phi = -18.0 * math.exp(-s / 0.25) * math.cos(5.0 * s)
    delta = 20.0 * math.exp(-s / 0.25) * math.sin(5.0 * s)
    return phi, delta, ARMED


def write_step_log(path, seconds=4.0, rate_hz=100):
    """A log of `seconds` of TELEMETRY at rate_hz (firmware time from 0), host times from the log's start;
    returns the list of TELEMETRY field dicts written (physical values, before the wire's rounding)."""
    written = []
    with LogWriter(path, port="/dev/ttyACM0") as log:
        t0 = log.t_start
        log.event("version", t_host=t0, firmware={"fw_major": 0, "fw_minor": 1, "fw_patch": 0, "variant": 0,
                                                  "loop_rate_hz": 500, "protocol_version": SCHEMA.version,
                                                  "schema_hash": SCHEMA.schema_hash, "param_count": 29})
        log.tx(encode("COMMAND", seq=0, command="ARM"), t_host=t0 + 1.0)
        for k in range(int(seconds * rate_hz)):
            t = k / rate_hz
            phi, delta, armed = step_response(t)
            f = dict(time_ms=int(round(1000 * t)), phi_deg=phi, phi_ref_deg=0.0, gyro_rate_dps=0.0,
                     gyro_bias_dps=0.1, delta_deg=delta, delta_ref_deg=delta * 1.05, motor_cmd=delta / 40.0,
                     critic_r=-0.4 * math.radians(phi), loop_load_pct=47.5, status=IMU_OK | CALIBRATED | armed,
                     mode=SCHEMA.enums["mode"]["BALANCE"], faults=0, rx_rejected=0, overruns=0)
            frame = encode("TELEMETRY", seq=k & 0xFF, **f)
            log.rx(frame[:-1], t_host=t0 + t + 0.0015)
            written.append(f)
    return written


def test_columns_name_every_field_with_its_unit():
    cols = csv_columns("TELEMETRY")
    assert cols[:2] == ["host_time_s", "seq"]
    assert cols[2:] == ["time_ms [ms]", "phi_deg [deg]", "phi_ref_deg [deg]", "gyro_rate_dps [deg/s]",
                        "gyro_bias_dps [deg/s]", "delta_deg [deg]", "delta_ref_deg [deg]", "motor_cmd",
                        "critic_r [rad]", "loop_load_pct [%]", "status", "mode", "faults", "rx_rejected",
                        "overruns"]
    assert csv_columns("CONSEQUENTS")[2:] == ["group"] + [f"a[{i}]" for i in range(9)]


def test_export_values_and_host_time(tmp_path):
    log = tmp_path / "run.bikelog"
    written = write_step_log(log, seconds=2.0)
    assert cli.main(["export", str(log)]) == 0
    rows = list(csv.reader(open(tmp_path / "run.csv")))
    assert rows[0] == csv_columns("TELEMETRY")
    body = rows[1:]
    assert len(body) == len(written) == 200
    cols = rows[0]
    for row, f in zip(body, written):
        assert float(row[cols.index("phi_deg [deg]")]) == pytest.approx(f["phi_deg"], abs=0.005 + 1e-9)
        assert float(row[cols.index("motor_cmd")]) == pytest.approx(f["motor_cmd"], abs=5e-5 + 1e-9)
        assert int(row[cols.index("time_ms [ms]")]) == f["time_ms"]
    # host time: seconds since the log's start, as received (firmware time + 1.5 ms here)
    host = [float(r[0]) for r in body]
    assert all(b > a for a, b in zip(host, host[1:]))
    assert [int(r[1]) for r in body[:3]] == [0, 1, 2]


def test_export_names_and_other_messages(tmp_path, capsys):
    log = tmp_path / "run.bikelog"
    write_step_log(log, seconds=1.5)
    out = tmp_path / "named.csv"
    assert cli.main(["export", str(log), "--csv", str(out), "--names"]) == 0
    rows = list(csv.DictReader(open(out)))
    assert rows[0]["status"] == "IMU_OK|CALIBRATED" and rows[-1]["status"] == "ARMED|IMU_OK|CALIBRATED"
    assert rows[0]["mode"] == "BALANCE" and rows[0]["faults"] == ""
    # host -> firmware messages come from the frames the host sent
    buf = io.StringIO()
    assert export_csv(log, buf, "COMMAND", names=True) == 1
    assert buf.getvalue().splitlines()[1].split(",")[2] == "ARM"
    capsys.readouterr()
    assert cli.main(["export", str(log), "--message", "ACK", "--csv", "-"]) == 0
    cap = capsys.readouterr()
    assert cap.out.splitlines() == [",".join(csv_columns("ACK"))] and "0 ACK rows" in cap.err


def test_export_errors(tmp_path, capsys):
    log = tmp_path / "run.bikelog"
    write_step_log(log, seconds=0.2)
    assert cli.main(["export", str(log), "--message", "NOPE"]) == 2
    assert "unknown message 'NOPE'; messages: HELLO, VERSION, TELEMETRY" in capsys.readouterr().err
    assert cli.main(["export", str(tmp_path / "missing.bikelog")]) == 2
    assert "no such log" in capsys.readouterr().err
    assert cli.main(["export", str(log), "--csv", str(log)]) == 2
    assert "is the log itself" in capsys.readouterr().err
    assert cli.main(["export", str(log), "--csv", str(tmp_path / "no-dir" / "x.csv")]) == 2
    assert "cannot write" in capsys.readouterr().err
    with pytest.raises(LogError, match="unknown message"):
        csv_columns("NOPE")
