"""`bikectl envelope`: the command line over hil_sim.envelope and hil_sim.controller_limits (JSON keys, the figure,
bad input as clear errors)."""
import json

import pytest

from bikectl.cli import main


def test_cli_json_and_plot(tmp_path, capsys):
    png = tmp_path / "env.png"
    rc = main(["envelope", "--speeds", "5:5.5:1", "--mass-scale", "1.2", "--dt", "0.01", "--horizon", "2",
               "--json", "--plot", str(png)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["speed_kmh"] for r in out["rows"]] == [5.0]
    assert out["delta_max_rad"] == 0.6 and out["supply_V"] == 24.0 and out["fall_limit_deg"] == 35.0
    assert out["rows"][0]["max_phi0_deg_optimal"] == pytest.approx(12.82, abs=0.05)
    assert out["rows"][0]["max_phi0_deg_lqr"] < out["rows"][0]["max_phi0_deg_optimal"]
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("argv, message", [
    (["--speeds", "fast"], "not a number"),
    (["--mass-scale", "heavy"], "--mass-scale"),
    (["--delta-max", "-1"], "--delta-max"),
    (["--supply-V", "nan"], "--supply-V"),
    (["--bike", "unicycle"], "unknown bike"),
])
def test_cli_bad_input(argv, message, capsys):
    assert main(["envelope", "--dt", "0.01", "--horizon", "1", "--speeds", "5"] + argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_cli_controllers_on_one_point(capsys):
    # 10 km/h: both controllers balance from the arming limit (one reference run each)
    rc = main(["envelope", "--speeds", "10", "--dt", "0.01", "--horizon", "2", "--controllers", "critic,fis", "--json"])
    assert rc == 0
    env = json.loads(capsys.readouterr().out)
    row = env["rows"][0]
    assert row["target_phi0_deg"] == 25.0 and env["arm_limit_deg"] == 25.0 and env["base_scenario"] == "bench1"
    for c in ("critic", "fis"):
        ref = row["controllers"][c]["reference"]
        assert ref["capped"] and ref["max_phi0_deg"] == 25.0 and ref["runs"][0]["balanced"]
        assert row["controllers"][c]["firmware"] == []


@pytest.mark.parametrize("argv, message", [
    (["--controllers", "lqr"], "ideal actuator only"),
    (["--controllers", "pid"], "unknown controller"),
    (["--hil"], "go with --controllers"),
    (["--controllers", "fis", "--fractions", "2"], "--fractions"),
    (["--controllers", "fis", "--base", "nosuch"], "unknown scenario"),
])
def test_cli_controllers_bad_input(argv, message, capsys):
    assert main(["envelope", "--dt", "0.01", "--horizon", "1", "--speeds", "5"] + argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
