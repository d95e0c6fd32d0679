"""Learning across episodes in the reference loop (hil_sim.learn; issue 12, part 3): the mis-tuned scenario
(hil_sim/scenarios/mistuned.toml), the stop rule, the table words CONSEQUENTS_SET carries."""
import math
from pathlib import Path

import pytest

from hil_sim.hil import HilError, motor_scenario
from hil_sim.hil.interface import table_words
from hil_sim.learn import IMPROVE_REL, Episode, LearningCurve, learn_reference
from hil_sim.loop import run_scenario
from hil_sim.scenario import get_scenario

MISTUNED = Path(__file__).resolve().parents[2] / "hil_sim" / "scenarios" / "mistuned.toml"


def test_the_mistuned_table_falls_with_the_fixed_fis():
    res = run_scenario(motor_scenario(get_scenario(str(MISTUNED)).with_controller("fis")))
    assert not res.metrics.balanced


def test_the_critic_fixes_it_across_episodes():
    curve = learn_reference(get_scenario(str(MISTUNED)), 8)
    rms = curve.rms
    assert curve.episodes[0].balanced                      # the critic balances where the FIS falls
    # every episode up to the best improves on the one before by at least IMPROVE_REL, then one did not and
    # learning stopped with the best episode's table
    assert curve.best >= 4 and curve.stopped_at == curve.best + 1
    for k in range(1, curve.best):
        assert rms[k] <= rms[k - 1] * (1 - IMPROVE_REL), rms
    assert rms[curve.best - 1] < 0.75 * rms[0], rms        # measured: 2.15 -> 1.41 deg
    assert curve.kept_table() == curve.episodes[curve.best - 1].initial
    assert curve.episodes[curve.best - 1].settling_time_s < curve.episodes[0].settling_time_s


def ep(k, rms, balanced=True):
    return Episode(k, balanced, rms, 1.0, 0.0, [[0, 0, 0]] * 9, [[0, 0, k]] * 9)


def test_stop_rule():
    c = LearningCurve("x", "here")
    assert c.advance(ep(1, 3.0, balanced=False))           # the start is always taken (it may fall)
    assert c.advance(ep(2, 2.0))
    assert not c.advance(ep(3, 2.0 * (1 - IMPROVE_REL / 2)))  # less than 1 % better: stop, keep episode 2's
    assert (c.best, c.stopped_at) == (2, 3)
    c = LearningCurve("x", "here")
    c.advance(ep(1, 2.0))
    assert not c.advance(ep(2, 1.0, balanced=False))       # a fall never improves
    assert (c.best, c.stopped_at) == (1, 2)


def test_table_words_are_the_firmwares_rounding_and_bad_values_are_named():
    table = [[0.0, -2.0, -8.0]] * 8 + [[1e-7, -1.5, 500.0]]
    w = table_words(table)
    assert w[:3] == [0, -2 << 22, -8 << 22] and w[24:] == [0, math.floor(-1.5 * 2**22 + 0.5), 500 << 22]
    for bad, what in ((math.nan, "nan"), (500.001, "500.001"), (-math.inf, "-inf")):
        with pytest.raises(HilError, match=f"a2 of rule 8 is {what}"):
            table_words(table[:8] + [[0.0, 0.0, bad]])
    with pytest.raises(HilError, match="9 rules"):
        table_words(table[:8])
