"""The stack's worst case on both builds, through every message handler and every fault path, armed with
telemetry (tests/firmware/firmware_stack.py): at least 400 B stay free between the static RAM and the
deepest stack byte, also in the bound "deepest main line + deepest interrupt", and the painted scan (the
second method) never sees more stack than SP tracking."""
import pytest

from firmware_stack import measure

pytestmark = pytest.mark.vuno

STACK_FLOOR = 400   # bytes free in the worst case (issue 15: the compass's goal)


@pytest.fixture(scope="module")
def tour(tmp_path_factory):
    return measure(tmp_path_factory.mktemp("stack"))


@pytest.mark.parametrize("env", ["uno", "uno_hil"])
def test_worst_case_stack_leaves_the_floor_free(tour, env):
    w = tour["worst"][env]
    assert w["free"] >= STACK_FLOOR, w
    assert w["bound_free"] >= STACK_FLOOR, w
    assert w["painted_used"] <= w["used"], w      # paint sees only bytes written; SP tracking sees all


def test_every_phase_is_measured(tour):
    phases = {label for label, _, _ in tour["log"]}
    assert {"uno, blank EEPROM", "uno, refused EEPROM value", "uno, other schema's EEPROM", "uno_hil"} <= phases
    for _, _, s in tour["log"]:
        # a real measurement: boot alone reaches about 200 B (282 B before setup() went out of line and the
        # EEPROM image stopped being copied through a stack buffer)
        assert s["used"] >= 150 and s["bound_used"] >= s["used"]
