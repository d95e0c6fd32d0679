"""PidQ against hil_sim.control.pid.PID, step by step."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil_sim import fixed_core as fc
from hil_sim.control.pid import PID


@pytest.mark.parametrize("gains,lim", [((300, 100, 200), 2.5), ((40, 1, 0.01), 800.0), ((40, 0.001, 1), 800.0)])
def test_pid_tracks_reference(fxlib, gains, lim):
    rng = np.random.default_rng(7)
    r, f = PID(*gains, -lim, lim), fc.FixedPID(*gains, -lim, lim, lib=fxlib)
    meas = 0.0
    for k in range(3000):
        sp = 0.2 * math.sin(k * 0.003)
        meas += 0.05 * (sp - meas) + rng.normal(0, 0.002)
        if k == 1500:
            r.set_manual(0.3 * lim); f.set_manual(0.3 * lim)
        if k == 1600:
            r.set_auto(); f.set_auto()
        a, b = r.update(sp, meas, 0.001), f.update(sp, meas, 0.001)
        assert abs(a - b) <= 0.001 * lim, (k, a, b)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.floats(-3.9, 3.9), st.floats(-3.9, 3.9)), min_size=1, max_size=30),
       st.floats(2e-4, 0.02))
def test_random_and_saturating(fxlib, seq, dt):
    r, f = PID(300, 100, 200, -2.5, 2.5), fc.FixedPID(300, 100, 200, -2.5, 2.5, lib=fxlib)
    for sp, m in seq:
        a, b = r.update(sp, m, dt), f.update(sp, m, dt)
        assert abs(a - b) <= 0.001 * 2.5 or (abs(a) == 2.5 and abs(b - a) < 0.01)


def test_setters_reject(fxlib):
    f = fc.FixedPID(lib=fxlib)
    for call in [lambda: f.set_gains(math.nan, 1, 1), lambda: f.set_gains(1, -1, 1), lambda: f.set_limits(1, -1),
                 lambda: f.set_limits(-math.inf, 1)]:
        with pytest.raises(fc.FixedCoreError):
            call()


def test_error_beyond_q28_saturates_on_the_right_side(fxlib):
    # sp - meas = 15 rad is beyond FXQ_RAD's +-8: the error saturates, the output keeps its sign
    f = fc.FixedPID(300, 100, 0, -2.5, 2.5, lib=fxlib)
    assert f.update(7.5, -7.5, 0.001) == 2.5
    assert f.update(-7.5, 7.5, 0.001) == -2.5
