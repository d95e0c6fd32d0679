import json
import subprocess
import sys

import pytest

from bikectl.cli import main
from hil_sim.modelplot import parse_speeds


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "bikectl.cli", "model", *args], capture_output=True, text=True)


def test_json_keys_and_published_speeds(capsys):
    assert main(["model", "--bike", "benchmark", "--speeds", "0,4,5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"weave_speed_mps", "capsize_speed_mps", "eigenvalues"} <= set(out)
    assert out["weave_speed_mps"] == pytest.approx(4.292382536, abs=1e-9)
    assert out["capsize_speed_mps"] == pytest.approx(6.024262015, abs=1e-9)
    assert [row["speed_mps"] for row in out["eigenvalues"]] == [0.0, 4.0, 5.0]
    five = out["eigenvalues"][2]["eigenvalues"]
    assert len(five) == 4 and all(len(pair) == 2 for pair in five)
    assert any(abs(re + 0.77534188219585) < 1e-9 and abs(im - 4.46486771378823) < 1e-9 for re, im in five)


def test_range_and_table(capsys):
    assert main(["model", "--bike", "paper", "--speeds", "0:10:2.5"]) == 0
    out = capsys.readouterr().out
    assert "weave speed" in out and "capsize speed" in out
    for v in ("0.000", "2.500", "5.000", "7.500", "10.000"):
        assert v in out


def test_plot_file(tmp_path):
    f = tmp_path / "eig.png"
    r = run_cli("--bike", "benchmark", "--speeds", "0:10:0.1", "--plot", str(f), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["weave_speed_mps"] == pytest.approx(4.2924, abs=1e-4)
    assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize("args,msg", [
    (["--bike", "tricycle"], "unknown bike 'tricycle'; known bikes: paper, benchmark"),
    (["--speeds", "0:a:1"], "not a number"),
    (["--speeds", "1,x"], "'x'"),
    (["--speeds=-1"], ">= 0"),
    (["--speeds", "0:10:0"], "step must be > 0"),
    (["--speeds", "0:10"], "start:stop:step"),
    (["--speeds", "5:1:1"], "stop is below start"),
])
def test_errors_are_clear_and_without_traceback(args, msg):
    r = run_cli(*args)
    assert r.returncode == 2
    assert r.stderr.startswith("bikectl model: error:")
    assert msg in r.stderr
    assert "Traceback" not in r.stderr


def test_parse_speeds():
    assert parse_speeds("0:1:0.25") == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert parse_speeds("0:10:0.1")[-1] == 10.0 and len(parse_speeds("0:10:0.1")) == 101
    assert parse_speeds(" 2.5 ") == [2.5]
    with pytest.raises(ValueError, match="at most"):
        parse_speeds("0:1000:0.001")
