"""Cycle counts of the fixed-point control step on the simulated ATmega328P (deterministic)."""
import re

import pytest

from bikectl import bench_cycles
from bikectl.errors import BikectlError

# Issue 3's budget holds for every step of the 400-step runs (bench_cycles.BUDGET_CYCLES = 4,000 cycles,
# 250 us at 16 MHz): outer tick or not, the first one (the bench prepares the loop period as the firmware
# does: ControlStep::set_loop_period), and the fuzzy tick's worst case (all 9 rules firing). The step with
# the compensated accelerometer roll (speed and IMU height set) is over it (docs/fixed_point.md): its
# ceiling is measured + ~15 %, within 375 us, so that a 1 kHz loop keeps 60 % of its period.
# The same budget holds for our low-speed extension (FX_FORM_LOWSPEED at 5 km/h, its own bench program), with the
# default memberships and with all 9 rules firing; with the compensated roll it is under the same ceiling.
BUDGET_STAGES = bench_cycles.BUDGET_STAGES
COMPENSATED_STEP_CYCLES_MAX = 6000
# per-stage ceilings, measured + about 20 %: a slow path taken by mistake shows here (a negative Kalman
# gain once went to the 32x32 fallback because -0xFFFF is an unsigned 1 with the AVR's 16-bit int)
STAGE_CYCLES_MAX = {"accel_roll": 520, "kalman": 1500, "pid": 650, "kalman_steady": 480}


@pytest.fixture(scope="module")
def cycles():
    return bench_cycles.measure_cycles()


@pytest.mark.vuno
def test_every_stage_reported_for_fixed_and_float(cycles):
    for stage in ("kalman", "membership_inference", "critic_update", "pid", "control_step", "control_step_inner",
                  "control_step_first", "control_step_compensated", "control_step_all_rules"):
        assert cycles[stage]["fixed"] > 0 and cycles[stage]["float"] > 0


@pytest.mark.vuno
def test_compensated_step_within_its_ceiling_and_far_below_float(cycles):
    for stage in ("control_step_compensated", "control_step_lowspeed_compensated"):
        assert cycles[stage]["fixed"] <= COMPENSATED_STEP_CYCLES_MAX, (stage, cycles[stage])
    # and well below the float build of the same step
    assert cycles["control_step"]["fixed"] * 10 < cycles["control_step"]["float"]


@pytest.mark.vuno
def test_stages_within_their_ceilings(cycles):
    for stage, limit in STAGE_CYCLES_MAX.items():
        assert cycles[stage]["fixed"] <= limit, (stage, cycles[stage])


@pytest.mark.vuno
def test_control_step_within_budget(cycles):
    # issue 3's budget, for every step: the outer tick's work is spread over the steps that follow it
    for stage in BUDGET_STAGES:
        assert cycles[stage]["fixed"] <= bench_cycles.BUDGET_CYCLES, (stage, cycles[stage])


def test_a_run_whose_stack_reached_its_data_is_rejected():
    # the benchmark's figures are only worth something if its stack stayed clear of .bss (it once
    # overwrote the ControlStep's scales on every step)
    assert bench_cycles.check_stack_margin(["cycles x 1 2", "stack_margin 600", "done"]) == 600
    with pytest.raises(BikectlError, match="stack came within 4 B"):
        bench_cycles.check_stack_margin(["stack_margin 4", "done"])
    with pytest.raises(BikectlError, match="no stack_margin"):
        bench_cycles.check_stack_margin(["cycles x 1 2", "done"])


@pytest.mark.vuno
def test_step_phases_reported_and_consistent_with_the_worst_steps(cycles):
    phases = bench_cycles.measure_step_phases()
    assert len(phases) == 10  # the bench's decimation
    assert phases[0] == cycles["control_step"]["fixed"]  # the outer tick
    assert max(phases[1:]) == cycles["control_step_inner"]["fixed"]
    # steps past the fuzzy tick's slices carry none: the per-step base, below every step with a slice
    header = (bench_cycles.FIRMWARE / "core" / "fuzzy_q.h").read_text()
    slices = int(re.search(r"#define FX_FUZZY_SLICES (\d+)", header).group(1))
    if slices < len(phases):
        assert max(phases[slices:]) < min(phases[:slices])


@pytest.mark.vuno
def test_lowspeed_step_phases_within_budget(cycles):
    # the extension's tick with all 9 rules firing, step by step of the outer period: every step in the budget,
    # and the worst of them is the row's figure
    phases = bench_cycles.measure_step_phases(row="phase_lowspeed_all_rules")
    assert len(phases) == 10
    assert max(phases) == cycles["control_step_lowspeed_all_rules"]["fixed"]
    assert max(phases) <= bench_cycles.BUDGET_CYCLES
    # the extension's parts cost something (it is not silently off): its step against the paper's
    assert cycles["control_step_lowspeed"]["fixed"] > cycles["control_step"]["fixed"]


@pytest.mark.vuno
def test_kalman_skips_its_steady_covariance(cycles):
    # after ~2,600 steps P is at its fixed point: the update is the state part only (measured ~520)
    assert cycles["kalman_steady"]["fixed"] * 3 < cycles["kalman"]["fixed"], cycles["kalman_steady"]
