"""Cycle budget of one whole fixed-point control step on the simulated ATmega328P (deterministic)."""
import pytest

from bikectl import bench_cycles


@pytest.fixture(scope="module")
def cycles():
    return bench_cycles.measure_cycles()


@pytest.mark.vuno
def test_every_stage_reported_for_fixed_and_float(cycles):
    for stage in ("kalman", "membership_inference", "critic_update", "pid", "control_step"):
        assert cycles[stage]["fixed"] > 0 and cycles[stage]["float"] > 0


@pytest.mark.vuno
@pytest.mark.xfail(strict=True, reason="not met yet: the fixed step measures ~32,600 cycles (see docs/fixed_point.md)")
def test_control_step_within_budget(cycles):
    assert cycles["control_step"]["fixed"] <= bench_cycles.BUDGET_CYCLES
