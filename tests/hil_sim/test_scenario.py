"""Scenario files: built-ins are complete, and every bad field gives an error that names it."""
import math

import pytest

from hil_sim.scenario import BUILTIN, ScenarioError, get_scenario, load_scenario_file, scenario_from_dict


def test_builtins_reproduce_the_papers_cases():
    c1, c3 = BUILTIN["case1"], BUILTIN["case3"]
    assert (c1.speed_kmh, c1.phi0_deg, c1.actuator) == (10.0, -15.0, "ideal")
    assert (c3.speed_kmh, c3.mass_scale) == (5.0, 1.2)
    b1 = BUILTIN["bench1"]
    assert (b1.phi0_deg, b1.actuator, b1.sensors) == (-18.0, "motor", "mpu6050")
    c2 = BUILTIN["case2"]
    assert c2.reference.kind == "sine"
    assert c2.reference.at(1.5) == pytest.approx(5.0 * math.sin(math.pi / 2))
    for name in ("case1", "case2", "case3", "bench1", "bench2"):
        assert get_scenario(name) is BUILTIN[name]


def test_file_round_trip(tmp_path):
    f = tmp_path / "push.toml"
    f.write_text('''
name = "push"
speed_mps = 2.0
mass_scale = 1.1
phi0_deg = -5
seed = 7
controller = "fis"
[reference]
kind = "step"
value_deg = 3
start_s = 1.0
[controller_params]
eta = 0.2
[[disturbance]]
start_s = 2.0
duration_s = 0.1
roll_torque_Nm = 5.0
[[speed_change]]
at_s = 3
speed_kmh = 12
''')
    sc = load_scenario_file(f)
    assert sc.speed_kmh == pytest.approx(7.2)
    assert sc.controller == "fis" and sc.seed == 7
    assert sc.reference.at(0.5) == 0.0 and sc.reference.at(1.5) == 3.0
    assert sc.controller_params == {"eta": 0.2}
    assert sc.roll_torque_at(2.05) == 5.0 and sc.roll_torque_at(2.2) == 0.0
    assert sc.speed_kmh_at(2.9) == pytest.approx(7.2) and sc.speed_kmh_at(3.0) == 12


@pytest.mark.parametrize("body, field", [
    ('speed_kmh = "fast"', "speed_kmh"),
    ('mass_scale = -1', "mass_scale"),
    ('controller = "pid"', "controller"),
    ('actuator = "hydraulic"', "actuator"),
    ('bike = "penny-farthing"', "bike"),
    ('colour = "red"', "colour"),
    ('seed = 1.5', "seed"),
    ('[reference]\nkind = "square"', "kind"),
    ('[reference]\nperiod = 2', "period"),
    ('[controller_params]\nlearning = 0.1', "learning"),
    ('[controller_params]\neta = "x"', "eta"),
    ('[[disturbance]]\nstart_s = 1', "duration_s"),
])
def test_bad_fields_are_named(tmp_path, body, field):
    f = tmp_path / "bad.toml"
    f.write_text('name = "bad"\n' + body + "\n")
    with pytest.raises(ScenarioError, match=field) as exc:
        load_scenario_file(f)
    assert str(f) in str(exc.value)


def test_missing_name_bad_toml_and_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="'name'"):
        scenario_from_dict({"speed_kmh": 3})
    f = tmp_path / "broken.toml"
    f.write_text("name = \n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario_file(f)
    with pytest.raises(ScenarioError, match="no such scenario file"):
        get_scenario(str(tmp_path / "nope.toml"))
    with pytest.raises(ScenarioError, match="unknown scenario"):
        get_scenario("case9")


def test_held_start_and_compensation_fields():
    sc = scenario_from_dict({"name": "held", "actuator": "motor", "hold_s": 0.5,
                             "controller_params": {"accel_compensation": "yaw", "speed_mps": 2.0,
                                                   "imu_height_m": 0.3}})
    assert sc.hold_s == 0.5 and sc.controller_params["accel_compensation"] == "yaw"
    assert BUILTIN["bench1"].hold_s == 1.0
    with pytest.raises(ScenarioError, match="'hold_s' must be >= 0"):
        scenario_from_dict({"name": "x", "hold_s": -1})
    with pytest.raises(ScenarioError, match="'accel_compensation' must be one of full, yaw, none"):
        scenario_from_dict({"name": "x", "controller_params": {"accel_compensation": "exact"}})


def test_sine_reference_period():
    assert BUILTIN["case2"].reference.period_s == pytest.approx(6.0)
    assert BUILTIN["case1"].reference.period_s is None
