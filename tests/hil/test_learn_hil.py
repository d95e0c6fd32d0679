"""Learning across episodes on the firmware (issue 12, part 3; hil_sim.learn.learn_firmware): the mis-tuned
scenario on the virtual UNO, each episode a fresh boot from the same EEPROM file, so that what carries the
learned table from one episode to the next is CONSEQUENTS_SET + PARAM_SAVE and the boot's load."""
import struct
from pathlib import Path

import pytest

from bikectl.protocol import SCHEMA
from hil_sim.hil import VunoHil, run_hil
from hil_sim.hil.interface import read_consequents, table_words
from hil_sim.learn import learn_firmware
from hil_sim.scenario import get_scenario

pytestmark = [pytest.mark.hil, pytest.mark.vuno]

MISTUNED = Path(__file__).resolve().parents[2] / "hil_sim" / "scenarios" / "mistuned.toml"


def saved_table_words(eeprom: Path):
    """The 27 consequents of the parameters' image in an EEPROM file (layout 2: header 8 B, the float32
    values, then the table)."""
    data = eeprom.read_bytes()
    magic, layout, count, _ = struct.unpack_from("<HBBI", data, 0)
    assert (magic, layout, count) == (0x4B42, 2, len(SCHEMA.params))
    return list(struct.unpack_from("<27i", data, 8 + 4 * count))


def test_the_fixed_fis_falls_with_the_mistuned_table_on_the_firmware(hil_elf):
    r = run_hil(get_scenario(str(MISTUNED)), VunoHil(hil_elf), "fis")
    assert not r.metrics.balanced


def test_the_critic_learns_across_episodes_on_the_firmware(hil_elf, tmp_path):
    ee = tmp_path / "ee.bin"
    curve = learn_firmware(get_scenario(str(MISTUNED)), 2, elf=hil_elf, eeprom_file=ee)
    e1, e2 = curve.episodes
    assert e1.balanced and e2.balanced
    assert e2.rms_error_deg < e1.rms_error_deg                  # measured on the reference: 2.15 -> 1.63 deg
    assert table_words(e2.initial) == table_words(e1.final)    # episode 2 booted episode 1's table from EEPROM
    assert e1.final != e1.initial                               # the critic moved it
    # what is saved now is episode 2's final table (still improving: learning goes on from it)
    assert curve.stopped_at is None and curve.best == 2
    assert saved_table_words(ee) == table_words(e2.final)
    fw = VunoHil(hil_elf, eeprom_file=ee)                       # and a fresh boot runs it
    try:
        fw.boot()
        assert table_words(read_consequents(fw)) == table_words(e2.final)
    finally:
        fw.close()
