"""hil_sim.sweep with the reference loop: axes, not-applicable runs, results written as they come, resume."""
from dataclasses import replace

import pytest

from hil_sim import sweep
from hil_sim.scenario import get_scenario

BASE = replace(get_scenario("case1"), duration_s=1.0)


def test_axes_parse_and_make_the_scenario():
    assert sweep.parse_axis("push_Nm=0:10:3") == ("push_Nm", [0.0, 5.0, 10.0])
    assert sweep.parse_axis("fault=none,imu_frozen") == ("fault", ["none", "imu_frozen"])
    assert sweep.parse_axis("seed=1,2") == ("seed", [1, 2])
    for bad, msg in (("fault=gremlins", "not a fault"), ("supply_V=0,12", "> 0 V"), ("colour=1", "must be one of"),
                     ("seed=1.5", "integers"), ("speed_kmh=1:2", "lo:hi:n")):
        with pytest.raises(ValueError, match=msg):
            sweep.parse_axis(bad)
    sc = sweep.point_scenario(BASE, {"push_Nm": 12.0, "supply_V": 30.0, "fault": "imu_frozen", "seed": 3}, "fis")
    (d,) = sc.disturbance
    assert (d.start_s, d.duration_s, d.roll_torque_Nm) == (2.0, 0.2, 12.0)
    assert sc.controller_params["supply_V"] == 30.0 and sc.seed == 3 and sc.controller == "fis"
    assert [f.kind for f in sc.faults] == ["imu_frozen"]


def test_a_controller_that_cannot_run_is_not_applicable_not_failed():
    """The LQR yardstick runs with the ideal actuator only: on a motor-mode scenario its rows are
    `not_applicable` (issue 12), and the summary's success rate counts only the runs that applied; a
    firmware-side fault is not applicable to the reference loop."""
    bench = replace(get_scenario("bench1"), duration_s=1.0)
    rows = sweep.run_sweep(bench, [{"speed_kmh": 10.0}], ["critic", "lqr"], jobs=1, progress=False)
    by = {r["controller"]: r for r in rows}
    assert by["lqr"]["outcome"] == "not_applicable" and by["lqr"]["success"] is False
    assert "ideal actuator" in by["lqr"]["error"]
    assert by["critic"]["outcome"] in ("success", "failed")
    s = sweep.summary(rows)["lqr"]
    assert s["not_applicable"] == 1 and s["success_rate"] is None
    row, = sweep.run_sweep(BASE, [{"fault": "i2c_failure"}], ["critic"], jobs=1, progress=False)
    assert row["outcome"] == "not_applicable" and "firmware" in row["error"]


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_rows_are_written_as_they_come_and_a_killed_sweep_resumes(tmp_path, suffix):
    out = tmp_path / f"r{suffix}"
    points = sweep.grid_points([sweep.parse_axis("speed_kmh=8,10,12"), sweep.parse_axis("phi0_deg=-10,-5")])
    clean = sweep.run_sweep(BASE, points, ["critic"], jobs=1, progress=False)

    class Killed(Exception):
        pass

    def kill_after_two(row, seen=[]):
        seen.append(row)
        if len(seen) == 2:
            raise Killed
    with pytest.raises(Killed):
        sweep.run_sweep(BASE, points, ["critic"], jobs=1, progress=False, out=out, on_row=kill_after_two)
    assert len(sweep.read_rows(out)) == 2                      # kept: the rows before the kill
    with pytest.raises(sweep.ResultsError, match="--resume"):
        sweep.run_sweep(BASE, points, ["critic"], jobs=1, progress=False, out=out)   # nothing overwritten
    again = []
    rows = sweep.run_sweep(BASE, points, ["critic"], jobs=1, progress=False, out=out, resume=True,
                           on_row=again.append)
    assert len(again) == 4                                      # only the runs not done yet
    assert rows == clean                                        # the same rows, bit for bit
    on_disk = sorted(sweep.read_rows(out), key=lambda r: r["run_key"])
    assert on_disk == sorted(clean, key=lambda r: r["run_key"])
    assert list(on_disk[0]) == list(sweep.COLUMNS)
    if suffix == ".parquet":
        assert not (tmp_path / "r.parquet.journal.jsonl").exists()   # folded into the file at the end


def test_results_file_errors_are_clear(tmp_path):
    with pytest.raises(sweep.ResultsError, match="suffix"):
        sweep.ResultsWriter(tmp_path / "r.txt")
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(sweep.ResultsError, match="not a sweep"):
        sweep.read_rows(bad)


def test_sigkilled_cli_sweep_resumes_from_its_journal(tmp_path):
    """A real kill (SIGKILL: no cleanup) mid-sweep: the Parquet journal keeps the finished rows, `--resume`
    runs the rest, and `bikectl sweep-report` reads the file."""
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "r.parquet"
    journal = tmp_path / "r.parquet.journal.jsonl"
    cmd = [sys.executable, "-m", "bikectl.cli", "sweep", "--grid", "speed_kmh=6:14:5", "--grid", "phi0_deg=-12,-6",
           "--controllers", "critic,lqr", "--workers", "1", "--out", str(out), "--quiet"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120 and (not journal.is_file() or len(journal.read_text().splitlines()) < 3):
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    kept = len(journal.read_text().splitlines())
    assert 3 <= kept < 20 and not out.exists()
    done = subprocess.run(cmd + ["--resume", "--json"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(json.loads(done.stdout)["runs"]) == 20
    assert len(sweep.read_rows(out)) == 20 and not journal.exists()
    rep = subprocess.run([sys.executable, "-m", "bikectl.cli", "sweep-report", str(out), "--json",
                          "--plot", str(tmp_path / "m.png")], capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr
    assert json.loads(rep.stdout)["summary"]["lqr"]["runs"] == 10
    assert (tmp_path / "m.png").read_bytes()[:4] == b"\x89PNG"
    bad = subprocess.run([sys.executable, "-m", "bikectl.cli", "sweep-report", str(tmp_path / "none.csv")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "no results" in bad.stderr and "Traceback" not in bad.stderr
