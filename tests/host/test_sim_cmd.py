"""`bikectl sim` and `bikectl sweep` end to end: the JSON keys scripts rely on, CSV columns, figures, errors."""
import csv
import json
import subprocess
import sys

import pytest

BIKECTL = [sys.executable, "-m", "bikectl.cli"]


def bikectl(*args):
    return subprocess.run(BIKECTL + list(args), capture_output=True, text=True, timeout=300)


def test_sim_json_csv_and_plot(tmp_path):
    csv_path, png = tmp_path / "c1.csv", tmp_path / "c1.png"
    out = bikectl("sim", "case1", "--json", "--csv", str(csv_path), "--plot", str(png))
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout)
    for key in ("overshoot_deg", "settling_time_s", "rms_error_deg", "rise_time_s", "peak_torque_Nm",
                "control_effort_Nm2s"):
        assert key in m
    assert m["scenario"] == "case1" and m["controller"] == "critic"
    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    for col in ("t_s", "phi_deg", "phi_ref_deg", "delta_deg", "delta_ref_deg", "torque_Nm"):
        assert col in rows[0]
    assert float(rows[0]["phi_deg"]) == pytest.approx(-15.0)
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"


def test_sim_scenario_file_and_controller_flag(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('name = "mine"\nphi0_deg = -5\nduration_s = 2\nspeed_kmh = 12\n')
    out = bikectl("sim", str(f), "--controller", "lqr", "--json")
    assert out.returncode == 0, out.stderr
    m = json.loads(out.stdout)
    assert m["scenario"] == "mine" and m["controller"] == "lqr"


def test_sim_errors_are_one_clear_line(tmp_path):
    out = bikectl("sim", "case9")
    assert out.returncode == 2 and "unknown scenario 'case9'" in out.stderr and "Traceback" not in out.stderr
    f = tmp_path / "bad.toml"
    f.write_text('name = "bad"\nspeed_kmh = "fast"\n')
    out = bikectl("sim", str(f))
    assert out.returncode == 2 and "speed_kmh" in out.stderr and "Traceback" not in out.stderr


def test_sweep_grid_runs_on_workers_and_draws_a_map(tmp_path):
    png = tmp_path / "map.png"
    out = bikectl("sweep", "--grid", "speed_kmh=8:14:2", "--grid", "phi0_deg=-10,-5", "--controllers", "critic,lqr",
                  "--jobs", "2", "--json", "--plot", str(png))
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert len(res["runs"]) == 8
    assert set(res["summary"]) == {"critic", "lqr"}
    assert res["summary"]["lqr"]["succeeded"] == 4  # LQR balances every one of these
    assert png.read_bytes()[:4] == b"\x89PNG"
    bad = bikectl("sweep", "--grid", "colour=1:2:3")
    assert bad.returncode == 2 and "colour" in bad.stderr
