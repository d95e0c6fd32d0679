"""[[fault]] tables of a scenario file (hil_sim/events.py): parsed, checked, and push / speed_change turned
into the physics the reference loop runs too. No firmware needed."""
import pytest

from hil_sim.events import FAULT_KINDS, FaultState, expectation
from hil_sim.scenario import ScenarioError, scenario_from_dict

pytestmark = pytest.mark.hil


def sc(*faults):
    return scenario_from_dict({"name": "t", "fault": list(faults)})


def test_faults_parse_and_act_in_their_window():
    s = sc({"kind": "imu_frozen", "start_s": 0.2, "duration_s": 0.1},
           {"kind": "encoder_glitch", "start_s": 0.5, "counts": -40},
           {"kind": "push", "start_s": 1.0, "duration_s": 0.2, "roll_torque_Nm": 20.0},
           {"kind": "speed_change", "start_s": 2.0, "speed_kmh": 5.0})
    st = FaultState(s.faults)
    assert st.active(0.1) == set() and st.active(0.25) == {"imu_frozen"} and st.active(0.35) == set()
    assert st.encoder_offset(0.4) == 0 and st.encoder_offset(3.0) == -40
    assert s.roll_torque_at(1.1) == 20.0 and s.roll_torque_at(1.3) == 0.0      # the reference loop sees the push
    assert s.speed_kmh_at(2.5) == 5.0
    assert st.first_onset() == 0.2


@pytest.mark.parametrize("item, msg", [
    ({"kind": "meteor"}, "must be one of"),
    ({"start_s": 1.0}, "missing field 'kind'"),
    ({"kind": "encoder_glitch"}, "needs 'counts'"),
    ({"kind": "push", "roll_torque_Nm": 3.0}, "needs 'roll_torque_Nm' and 'duration_s'"),
    ({"kind": "speed_change"}, "needs 'speed_kmh'"),
    ({"kind": "imu_frozen", "counts": 3}, "does not apply"),
    ({"kind": "imu_frozen", "start_s": -1.0}, ">= 0"),
    ({"kind": "imu_frozen", "when": 1.0}, "unknown field"),
])
def test_bad_fault_tables_name_the_field(item, msg):
    with pytest.raises(ScenarioError, match=msg) as e:
        sc(item)
    assert "[[fault]] #1" in str(e.value)


def test_every_kind_has_a_documented_expectation():
    for kind in FAULT_KINDS:
        e = expectation(kind)
        assert e.why
        assert (e.fault is None) == (e.deadline_ticks is None)
    assert expectation("imu_frozen").deadline_ticks == 11          # 20 ms at 500 Hz + the tick it trips
    assert expectation("link_loss").deadline_ticks == 102          # 200 ms + 2 ticks
