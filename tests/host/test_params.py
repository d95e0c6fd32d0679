"""bikectl.params and `bikectl params`: host checks from the schema, TOML files, and the real firmware on
the virtual UNO (its values, its own refusals, its EEPROM across resets)."""
import json
import math
import subprocess
import sys

import pytest

from bikectl import params
from bikectl.connection import connect
from bikectl.params import FirmwareRefused, ParamError
from bikectl.protocol import SCHEMA

from board_helpers import TickedUno, free_running, uno_build


def bikectl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "bikectl.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def default_text(name):
    """A default as the commands print it (the schema's defaults change as the controller is tuned)."""
    pd = SCHEMA.param(name)
    return params.format_value(pd, params.f32(pd.default))


# ------------------------------------------------------------------ host checks (nothing sent)
@pytest.mark.parametrize("name,value,code", [
    ("pid_kp", 2000.5, "OUT_OF_RANGE"), ("pid_kp", -1, "OUT_OF_RANGE"), ("mf_e_centre", 0.0, "OUT_OF_RANGE"),
    ("adaptation", 0.5, "NOT_INTEGER"), ("loop_rate_hz", 300, "OUT_OF_RANGE"), ("eta", math.nan, "NOT_FINITE"),
    ("eta", math.inf, "NOT_FINITE"), ("eta", "abc", None),
])
def test_host_refuses_what_the_firmware_would(name, value, code):
    with pytest.raises(ParamError) as e:
        params.check(name, value)
    if code:
        assert f"({code};" in str(e.value) and SCHEMA.param(name).description in str(e.value)
    else:
        assert "'abc' is not a number" in str(e.value)


def test_host_accepts_edges_and_text():
    assert params.check("loop_rate_hz", "1000")[1] == 1000.0
    assert params.check("mf_e_centre", 0.0001)[1] == 0.0001      # the float32 bound itself
    assert params.check("adaptation", "0")[1] == 0.0
    with pytest.raises(ParamError, match="unknown parameter 'nope'; known: pid_kp"):
        params.check("nope", 1)
    with pytest.raises(ParamError, match="is a boolean"):
        params.check("adaptation", True)


def test_check_all_lists_every_problem():
    with pytest.raises(ParamError) as e:
        params.check_all({"pid_kp": 1e9, "adaptation": 0.5, "pid_ki": 1.0, "x": 1})
    text = str(e.value)
    assert "pid_kp" in text and "adaptation is an integer" in text and "unknown parameter 'x'" in text
    assert "pid_ki" not in text.split("known:")[0]


def test_format_value_is_the_shortest_float32_text():
    for p in SCHEMA.params:
        v = params.f32(p.default)
        text = params.format_value(p, v)
        assert params.f32(float(text)) == v
        assert isinstance(text, int) == (p.type == "int")
    assert params.format_value(SCHEMA.param("pid_ki"), params.f32(0.001)) == 0.001


def test_toml_round_trip_and_diff(tmp_path):
    values = params.defaults()
    values["pid_kp"] = params.f32(55.5)
    values["telemetry_divider"] = 20.0
    f = params.write_toml(tmp_path / "p.toml", values, header=["test"])
    text = f.read_text()
    kp, kr = SCHEMA.param("pid_kp"), SCHEMA.param("kalman_r")
    assert text.startswith("# test\n")
    assert f"pid_kp = 55.5  # 1/rad, [{float(kp.min)}, {float(kp.max)}], default {default_text('pid_kp')}\n" in text
    assert f"kalman_r = {default_text('kalman_r')}  # deg^2, [{kr.min}, {float(kr.max)}], default " \
           f"{default_text('kalman_r')}, not while armed\n" in text and "telemetry_divider = 20  #" in text
    back = params.read_toml(f)
    assert list(back) == [p.name for p in SCHEMA.params]
    assert params.diff(back, values) == []
    assert params.diff(back, params.defaults()) == [("pid_kp", 55.5, params.defaults()["pid_kp"]),
                                                    ("telemetry_divider", 20.0, params.defaults()["telemetry_divider"])]
    assert params.diff({"pid_kp": 1.0}, {}) == [("pid_kp", 1.0, None)]


@pytest.mark.parametrize("content,match", [
    (None, "parameter file .* not found"),
    ("pid_kp = = 3", "is not valid TOML"),
    ("[params]\npid_kp = 3", r"tables are not used in a parameter file \(found \[params\]\)"),
    ("pid_kp = 3000\nadaptation = 2\nbogus = 1", r"pid_kp = 3000 is outside .*adaptation = 2 is outside.*unknown parameter 'bogus'"),
])
def test_bad_files_are_named_and_send_nothing(tmp_path, content, match):
    f = tmp_path / "p.toml"
    if content is not None:
        f.write_text(content)
    with pytest.raises(ParamError, match=match):
        params.read_toml(f)


def test_firmware_refusals_are_named_with_a_hint():
    for code in SCHEMA.enums["error"]:
        e = params._refused("PARAM_SET", SCHEMA.enums["error"][code], SCHEMA.param("mf_e_centre").id)
        assert str(e).startswith(f"the firmware refused PARAM_SET mf_e_centre: {code}") and e.code == code
    assert "disarm first" in str(params._refused("PARAM_SAVE", SCHEMA.enums["error"]["BAD_STATE"], 0))


def test_cli_checks_before_connecting(tmp_path):
    # the port does not exist: a value error must come first, so nothing would have been sent
    r = bikectl("params", "set", "pid_kp=5000", "--port", str(tmp_path / "none"))
    assert r.returncode == 2 and "pid_kp = 5000.0 is outside [0, 2000] 1/rad" in r.stderr and "Traceback" not in r.stderr
    r = bikectl("params", "set", "pid_kp", "--port", str(tmp_path / "none"))
    assert r.returncode == 2 and "expected NAME=VALUE" in r.stderr
    r = bikectl("params", "load", str(tmp_path / "missing.toml"), "--port", str(tmp_path / "none"))
    assert r.returncode == 2 and "missing.toml not found" in r.stderr
    r = bikectl("params", "get", "nope", "--port", str(tmp_path / "none"))
    assert r.returncode == 2 and "unknown parameter 'nope'" in r.stderr


# ------------------------------------------------------------------ the firmware on the virtual UNO
@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    return uno_build(tmp_path_factory.getbasetemp())


@pytest.mark.vuno
def test_params_commands_on_the_virtual_uno(fw, tmp_path):
    # the values this test sets must differ from the defaults
    assert (default_text("pid_kp"), default_text("telemetry_divider")) != (55.5, 20)
    assert default_text("critic_k1") != 0.5 and default_text("adaptation") == 1
    ee = tmp_path / "eeprom.bin"
    with free_running(fw.elf, eeprom_file=ee) as uno:
        port = ["--port", uno.port]
        r = bikectl("params", "get", "--json", *port)
        assert r.returncode == 0, r.stderr
        board = json.loads(r.stdout)
        assert list(board) == [p.name for p in SCHEMA.params]
        assert board == {p.name: params.format_value(p, params.f32(p.default)) for p in SCHEMA.params}

        # values inside the schema that the firmware itself refuses together (TELEMETRY at 1 kHz): its ERROR
        # is shown, named, with the hint
        r = bikectl("params", "set", "loop_rate_hz=1000", "telemetry_divider=1", *port)
        assert r.returncode == 2
        assert "the firmware refused PARAM_SET telemetry_divider: OUT_OF_RANGE — the firmware's own limit" in r.stderr

        # opening the port leaves the board running (DTR kept asserted across bikectl's closes): a value set
        # without --save is still there for the next command, in a new process; --reset boots the board
        # again, and only what was saved to EEPROM survives that
        r = bikectl("params", "set", "pid_kp", "55.5", *port)
        assert r.returncode == 0 and r.stdout == "pid_kp = 55.5\n"
        assert bikectl("params", "get", "pid_kp", *port).stdout.split()[:2] == ["pid_kp", "55.5"]
        r = bikectl("params", "get", "pid_kp", "--reset", *port)
        assert r.returncode == 0 and r.stdout.split()[:2] == ["pid_kp", str(default_text("pid_kp"))]
        r = bikectl("params", "set", "pid_kp=55.5", "telemetry_divider=20", "--save", *port)
        assert r.returncode == 0 and r.stdout == "pid_kp = 55.5\ntelemetry_divider = 20\nsaved to EEPROM\n"

        f = tmp_path / "board.toml"
        r = bikectl("params", "get", "--toml", str(f), *port)
        assert r.returncode == 0 and f"wrote {len(SCHEMA.params)} parameters to {f}" in r.stdout
        assert params.read_toml(f)["pid_kp"] == 55.5

        r = bikectl("params", "diff", *port)
        assert r.returncode == 1
        assert [ln.split() for ln in r.stdout.splitlines()] == [
            ["parameter", "board", "defaults"], ["pid_kp", "55.5", str(default_text("pid_kp"))],
            ["telemetry_divider", "20", str(default_text("telemetry_divider"))]]

        edited = tmp_path / "edited.toml"
        edited.write_text("pid_kp = 55.5\ncritic_k1 = 0.5\nadaptation = 0\n")
        r = bikectl("params", "diff", str(edited), "--json", *port)
        assert r.returncode == 1 and json.loads(r.stdout) == [
            {"name": "critic_k1", "board": default_text("critic_k1"), "other": 0.5},
            {"name": "adaptation", "board": 1, "other": 0}]
        r = bikectl("params", "load", str(edited), "--save", *port)
        assert r.returncode == 0, r.stderr
        assert r.stdout == (f"critic_k1: {default_text('critic_k1')} -> 0.5\nadaptation: 1 -> 0\n2 changed, 1 already as in {edited}\n"
                            "saved to EEPROM\n")

        r = bikectl("params", "defaults", *port)
        assert r.returncode == 0 and "back to its default" in r.stdout
        assert bikectl("params", "diff", *port).stdout.startswith("the board matches defaults")
        # defaults are RAM only: after a reset the board boots with its EEPROM again, which holds the loaded file
        r = bikectl("params", "diff", str(edited), "--reset", *port)
        assert r.returncode == 0 and f"the board matches {edited} (3 parameters)" in r.stdout
    assert ee.stat().st_size == 1024


@pytest.mark.vuno
def test_library_on_one_connection(fw):
    with free_running(fw.elf) as uno, connect(uno.port) as link:
        slope, kd = params.f32(SCHEMA.param("mf_e_slope").default + 5), params.f32(SCHEMA.param("pid_kd").default + 1)
        assert params.set_param(link, "mf_e_slope", slope) == slope
        assert params.get(link, "mf_e_slope") == slope
        changes, same = params.apply(link, {"mf_e_slope": slope, "pid_kd": kd})
        assert [(c.name, c.old, c.new) for c in changes] == [("pid_kd", params.f32(SCHEMA.param("pid_kd").default), kd)]
        assert same == ["mf_e_slope"]
        params.load_defaults(link)
        assert params.get_all(link) == params.defaults()
        with pytest.raises(params.PartialApply) as e:
            # TELEMETRY at 1 kHz (the default loop rate, divider 1): inside its range, refused by the firmware's
            # limit of the two together
            assert SCHEMA.param("loop_rate_hz").default == 1000
            params.apply(link, {"pid_kp": SCHEMA.param("pid_kp").default + 1, "outer_decimation": 5,
                                "telemetry_divider": 1, "pid_ki": SCHEMA.param("pid_ki").default + 0.5})
        assert [c.name for c in e.value.done] == ["pid_kp", "outer_decimation"]
        assert "set before it: pid_kp, outer_decimation; not set: telemetry_divider and the 1 after it" in str(e.value)
        assert params.get(link, "pid_ki") == params.f32(SCHEMA.param("pid_ki").default)


@pytest.mark.vuno
def test_armed_firmware_refuses_non_live_parameters_and_save(fw):
    """BAD_STATE comes from the firmware only (the host does not know it is armed): the firmware is ticked
    in lockstep with a live IMU until it calibrates, then armed."""
    with TickedUno(fw.elf) as bike, connect(bike.port) as link:
        deadline = 200
        for _ in range(deadline):
            t = link.recv(1.0, name="TELEMETRY")
            if t is not None and t.status & SCHEMA.enums["status"]["CALIBRATED"]:
                break
        else:
            pytest.fail("the firmware never calibrated")
        link.request("COMMAND", "ACK", command="ARM")
        with pytest.raises(FirmwareRefused, match=r"refused PARAM_SET mf_e_centre: BAD_STATE — disarm first"):
            params.set_param(link, "mf_e_centre", 0.3)
        with pytest.raises(FirmwareRefused, match=r"refused PARAM_SAVE: BAD_STATE — disarm first"):
            params.save(link)
        kp = params.f32(SCHEMA.param("pid_kp").default + 1)
        assert params.set_param(link, "pid_kp", kp) == kp              # a live parameter changes while armed
        link.request("COMMAND", "ACK", command="DISARM")
        params.save(link)


@pytest.mark.board
def test_params_on_a_real_uno(request):
    """pytest --port /dev/ttyACM0 tests/host -m board: a real UNO running this checkout's `uno` firmware."""
    with connect(request.config.getoption("--port")) as link:
        before = params.get_all(link)
        assert list(before) == [p.name for p in SCHEMA.params]
        new = params.f32(before["pid_kp"] + 1.0 if before["pid_kp"] < 1999 else before["pid_kp"] - 1.0)
        assert params.set_param(link, "pid_kp", new) == new
        assert params.set_param(link, "pid_kp", before["pid_kp"]) == before["pid_kp"]   # RAM only, restored
        with pytest.raises(FirmwareRefused, match="OUT_OF_RANGE"):
            params.set_param(link, "steer_counts_per_rev", 8)
