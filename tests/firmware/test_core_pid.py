"""PidQ against hil_sim.control.pid.PID, step by step."""
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil_sim import fixed_core as fc
from hil_sim.control.pid import PID

from avr_and_host import CORE, run_on_avr_and_host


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


@pytest.mark.vuno
def test_avr_update_matches_host_bit_for_bit(tmp_path):
    # the AVR's update is asm (pid_q.cpp), the host's C: the same vectors (edge values, every gain
    # extreme, dt 0 and 16 us..60 ms, manual/auto) must print the same outputs and integrals
    prog = Path(__file__).parent / "fixtures" / "pid_vectors.cpp"
    avr, host = run_on_avr_and_host(tmp_path, prog, [CORE / "pid_q.cpp", CORE / "fixed.cpp", CORE / "tables.cpp"],
                                    ("pid ",))
    assert len(host) == 6 * 5 * (11 * 11 + 40)
    assert avr == host
    # the vectors reach both saturations of the output
    outs = {int(s.split()[1]) for s in host}
    assert 1966080000 in outs and -1966080000 in outs


@pytest.mark.parametrize("kp", [300.0, 40.0, 2000.0, 0.37])
def test_proportional_product_is_within_3_lsb_below_round_to_nearest(fxlib, kp):
    # the proportional product leaves out columns 0..2 (pid_q.cpp): 0..3 LSB of FXQ_OUT below
    # round(kp err / 2^32), never above; ki = kd = 0 isolates it
    f = fc.FixedPID(kp, 0, 0, -30000, 30000, lib=fxlib)
    kp_q = int(math.floor(kp * 2**20 + 0.5))
    rng = np.random.default_rng(3)
    errs = [int(v) for v in rng.integers(-2**31, 2**31, 400)] + [2**31 - 1, -2**31, 1, -1, 0, 255, -256]
    below = set()
    for e in errs:
        out = fxlib.fxc_pid_update(f.ptr, e, 0, 2147484)
        exact = (kp_q * e + 2**31) >> 32
        exact = max(-30000 * 2**16, min(30000 * 2**16, exact))
        assert exact - 3 <= out <= exact, (e, out, exact)
        below.add(exact - out)
    # the left-out products involve kp's low 3 bytes: 2000 (0x7D000000 in Q20) has none, so it is exact
    assert below == {0} if kp_q & 0xFFFFFF == 0 else below >= {0, 1}
