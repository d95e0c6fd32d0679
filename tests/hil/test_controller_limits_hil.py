"""The controllers' limits with the firmware in the loop (hil_sim.controller_limits.firmware_outcome): a
pass and a fall on the virtual UNO, on the envelope's axes. The whole grid is a command (docs/envelope.md)."""
import pytest

from hil_sim.controller_limits import firmware_outcome
from hil_sim.scenario import BUILTIN

pytestmark = [pytest.mark.hil, pytest.mark.vuno]


def test_firmware_balances_from_the_arming_limit_at_10_kmh_and_falls_at_5_kmh(hil_elf):
    ok = firmware_outcome(BUILTIN["bench1"], "critic", 10.0, 1.0, 25.0, elf=hil_elf)
    assert ok["balanced"] and ok["phi0_deg"] == -25.0 and ok["end_s"] == pytest.approx(8.0)
    # 80 % of the 5 km/h envelope (13.8 deg): today's table falls, and the firmware latches FALL
    fell = firmware_outcome(BUILTIN["bench1"], "critic", 5.0, 1.0, 0.8 * 13.81, elf=hil_elf)
    assert not fell["balanced"] and "FALL" in fell["faults"] and fell["end_s"] < 3.0
