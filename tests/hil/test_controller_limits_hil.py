"""The controllers' limits with the firmware in the loop (hil_sim.controller_limits.firmware_outcome): a
pass and a fall on the virtual UNO, on the envelope's axes. The whole grid is a command (docs/envelope.md)."""
from dataclasses import replace

import pytest

from hil_sim.controller_limits import firmware_outcome
from hil_sim.scenario import BUILTIN

pytestmark = [pytest.mark.hil, pytest.mark.vuno]


PAPER = replace(BUILTIN["bench1"], controller_params={"controller_form": "paper"})
LOWSPEED = replace(BUILTIN["bench1"], controller_params={"controller_form": "lowspeed"})


def test_firmware_balances_from_the_arming_limit_at_10_kmh_and_falls_at_5_kmh(hil_elf):
    ok = firmware_outcome(PAPER, "critic", 10.0, 1.0, 25.0, elf=hil_elf)
    assert ok["balanced"] and ok["phi0_deg"] == -25.0 and ok["end_s"] == pytest.approx(8.0)
    # 80 % of the 5 km/h envelope (13.8 deg): the paper's form falls, and the firmware latches FALL
    fell = firmware_outcome(PAPER, "critic", 5.0, 1.0, 0.8 * 13.81, elf=hil_elf)
    assert not fell["balanced"] and "FALL" in fell["faults"] and fell["end_s"] < 3.0


@pytest.mark.parametrize("kmh, mass, envelope_deg", [(3.0, 1.2, 6.63), (5.0, 1.0, 13.81)])
def test_the_lowspeed_form_on_the_firmware_balances_from_90_percent_of_the_envelope(hil_elf, kmh, mass, envelope_deg):
    # a few points of the grid (docs/controllers.md, section 9: all 20 points balance from 80 % and 90 %)
    ok = firmware_outcome(LOWSPEED, "critic", kmh, mass, 0.9 * envelope_deg, elf=hil_elf)
    assert ok["balanced"] and ok["end_s"] == pytest.approx(8.0) and not ok["faults"], ok
