"""FuzzyQ (critic neuro-fuzzy and fixed FIS) against hil_sim.control.fuzzy, step by step."""
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from hil_sim import fixed_core as fc
from hil_sim.control import fuzzy as ref

from avr_and_host import CORE, run_on_avr_and_host


def test_default_consequents_match_reference(fxlib):
    np.testing.assert_allclose(np.array(fc.FixedFuzzy(lib=fxlib).consequents),
                               np.array(ref.DEFAULT_CONSEQUENTS), atol=1e-6)


@settings(max_examples=300, deadline=None)
@given(st.floats(-40.0, 40.0))
def test_membership_tables_within_stated_error(fxlib, z):
    s = fxlib.fxc_sigmoid(int(round(z * 65536))) / 65536.0
    g = fxlib.fxc_gauss(int(round(z * 65536))) / 65536.0
    assert abs(s - 1 / (1 + math.exp(-z))) < 5.8e-5 + 1e-5   # FX_SIG_MAX_ERR + argument rounding
    assert abs(g - math.exp(-z * z / 2)) < 1.38e-4 + 1e-5    # FX_GAU_MAX_ERR


def _run(critic, phis, fxlib, **kw):
    r = ref.CriticNeuroFuzzy(**kw) if critic else ref.FixedFIS()
    f = fc.FixedFuzzy(critic, lib=fxlib)
    if kw:
        f.set_critic(kw["k1"], kw["k2"], kw["eta"])
    worst_u = worst_a = 0.0
    for phi in phis:
        a = r.step(0.0, phi)
        b = f.step(0.0, phi)
        worst_u = max(worst_u, abs(a - b))
        worst_a = max(worst_a, float(np.max(np.abs(np.array(f.consequents) - r.consequents))))
    return worst_u, worst_a


def _decay(n=600, phi0=-math.radians(15)):
    t = np.arange(n) * 0.01
    return phi0 * np.exp(-t / 0.8) * np.cos(2.5 * t)


@pytest.mark.parametrize("params", [ref.CriticNeuroFuzzy.SIMULATION_PARAMS, ref.CriticNeuroFuzzy.BENCH_PARAMS])
def test_critic_tracks_reference_over_a_run(fxlib, params):
    wu, wa = _run(True, _decay(), fxlib, **params)
    assert wu < 0.001 * ref.DEFAULT_DELTA_MAX_RAD, wu  # 0.1 % of full scale
    assert wa < 1e-3, wa                                # consequents (a2 up to 150) tracked


def test_fixed_fis_matches(fxlib):
    rng = np.random.default_rng(1)
    wu, wa = _run(False, rng.uniform(-0.5, 0.5, 400), fxlib)
    assert wu < 0.001 * ref.DEFAULT_DELTA_MAX_RAD and wa == 0.0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-1.2, 1.2), min_size=2, max_size=40))
def test_random_inputs_step_by_step(fxlib, phis):
    wu, _ = _run(True, phis, fxlib, **ref.CriticNeuroFuzzy.SIMULATION_PARAMS)
    assert wu < 0.001 * ref.DEFAULT_DELTA_MAX_RAD


@settings(max_examples=50, deadline=None)
@given(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
def test_beyond_q_limits_saturates(fxlib, ref_rad, phi):
    f = fc.FixedFuzzy(True, lib=fxlib)
    for _ in range(3):
        d = f.step(ref_rad, phi)
        assert abs(d) <= ref.DEFAULT_DELTA_MAX_RAD + 1e-8
    assert all(abs(v) <= 512 for row in f.consequents for v in row)


def test_setters_reject_and_reset_restores(fxlib):
    f = fc.FixedFuzzy(True, lib=fxlib)
    for call in [lambda: f.set_critic(math.nan, 0.01, 0.5), lambda: f.set_critic(0.05, 0.01, -1),
                 lambda: f.set_critic(0.05, 0.01, 1e9), lambda: f.set_membership(0, 35, 0.2, 0.0),
                 lambda: f.set_membership(1, math.inf, 0.35, 0.15), lambda: f.set_membership(2, 35, 0.2, 0.05),
                 lambda: f.set_delta_max(-0.1), lambda: f.set_consequents([[math.nan, 0, 0]])]:
        with pytest.raises(fc.FixedCoreError):
            call()
    initial = f.consequents
    for phi in _decay(50):
        f.step(0.0, phi)
    assert f.consequents != initial
    f.reset()
    assert f.consequents == initial


def test_tunable_membership_widths_match(fxlib):
    e_p = ref.MembershipParams(slope=20.0, centre=0.3, sigma=0.1)
    r = ref.CriticNeuroFuzzy(e_membership=e_p)
    f = fc.FixedFuzzy(True, lib=fxlib)
    f.set_membership(0, 20.0, 0.3, 0.1)
    for phi in _decay(200):
        assert abs(r.step(0, phi) - f.step(0, phi)) < 6e-4


@pytest.mark.vuno
def test_avr_tick_matches_host_bit_for_bit(tmp_path):
    # the AVR's products, weight and normalization loops are asm (fuzzy_q.cpp), the host's C: the same
    # ticks (default, narrow and wide memberships; inputs up to the Q limits; a_max on; critic gains at
    # 100 with consequents near the Q limits: the saturating sums) must print the same delta_ref, r and
    # hash of the consequents and weights
    prog = Path(__file__).parent / "fixtures" / "fuzzy_vectors.cpp"
    avr, host = run_on_avr_and_host(tmp_path, prog, [CORE / "fuzzy_q.cpp", CORE / "fixed.cpp", CORE / "tables.cpp"],
                                    ("fz ",))
    assert len(host) == 3 * 4 * 60
    assert avr == host
    # the ticks reach both limits of delta_ref (0.6 rad) and vary
    outs = {int(s.split()[1]) for s in host}
    assert 161061274 in outs and -161061274 in outs and len(outs) > 100
