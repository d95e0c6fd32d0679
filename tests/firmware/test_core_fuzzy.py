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
    assert len(host) == 3 * 4 * 60 + 4 * 2 * 40
    assert avr == host
    # the ticks reach both limits of delta_ref (0.6 rad) and vary
    outs = {int(s.split()[1]) for s in host}
    assert 161061274 in outs and -161061274 in outs and len(outs) > 100


# --- the low-speed extension (ours; hil_sim/control/fuzzy.py form "lowspeed") ---------------------------------

def test_schedule_knots_are_generated_from_the_reference():
    # firmware/core/gen_schedule.py writes fuzzy_q.cpp's knots from LOWSPEED_SCHEDULE: up to date
    import subprocess, sys
    gen = CORE / "gen_schedule.py"
    assert subprocess.run([sys.executable, str(gen), "--check"], capture_output=True).returncode == 0
    header = (CORE / "fuzzy_q.h").read_text()
    assert f"#define FX_SCHEDULE_KNOTS {len(ref.LOWSPEED_SCHEDULE)}" in header


@pytest.mark.parametrize("kmh", [0.0, 2.0, 3.0, 3.7, 5.0, 6.25, 8.9, 9.5, 9.99, 10.0, 15.0])
def test_schedule_matches_reference(fxlib, kmh):
    f = fc.FixedFuzzy(True, lib=fxlib)
    f.set_form("lowspeed")
    f.set_speed(kmh / 3.6)
    active, kd, ge, gde, _ = f.schedule
    r_kd, r_ge, r_gde, r_active = ref.lowspeed_schedule(kmh / 3.6)
    assert active == r_active
    # the firmware reads the speed to 0.01 km/h: the gains agree to that resolution of the interpolation
    assert (kd, ge, gde) == pytest.approx((r_kd, r_ge, r_gde), abs=3e-3)
    f.set_form("paper")
    assert f.schedule[:4] == (False, 0.0, 1.0, 1.0)


def test_gyro_de_factor(fxlib):
    # de's gyro part: T pi/180 from the loop period and the decimation. The factor is a Q30 word: within its
    # rounding (0.5 LSB) plus the per-microsecond constant's (0.5 / 2^16 LSB per us), i.e. 3e-6 relative at the
    # 10 ms outer period and 2.7e-5 at 1 ms (18,740 LSB)
    f = fc.FixedFuzzy(True, lib=fxlib)
    for dt_us, dec in ((1000, 10), (2000, 5), (500, 7), (1000, 1), (4000, 25), (65535, 100)):
        f.set_outer_period(dt_us, dec)
        exact = dt_us * dec * 1e-6 * math.pi / 180
        bound = (0.5 + 0.5 * dt_us * dec / 2**16 + 1e-9) / 2**30
        assert abs(f.schedule[4] - exact) <= bound, (dt_us, dec)
    f.set_outer_period(1000, 10)
    assert f.schedule[4] == pytest.approx(0.01 * math.pi / 180, rel=3e-6)


def _run_lowspeed(critic, kmh, fxlib, n=600, seed=1):
    """The extension in fixed point and in the reference on the same ticks (roll, roll rate, steering angle
    of a wobbling recovery): worst delta_ref and consequent differences."""
    kw = dict(k1=0.02, k2=0.3, eta=1.0) if critic else {}
    cls = ref.CriticNeuroFuzzy if critic else ref.FixedFIS
    r = cls(consequents=ref.BENCH_CONSEQUENTS, form="lowspeed", speed_mps=kmh / 3.6, **kw)
    f = fc.FixedFuzzy(critic, lib=fxlib)
    f.set_consequents(ref.BENCH_CONSEQUENTS)
    if critic:
        f.set_critic(0.02, 0.3, 1.0)
    f.set_form("lowspeed")
    f.set_speed(kmh / 3.6)
    f.set_outer_period(1000, 10)
    rng = np.random.default_rng(seed)
    phi, rate, delta = math.radians(-12), 0.0, 0.0
    worst_u = worst_a = 0.0
    for k in range(n):
        rate = 0.9 * rate + 0.3 * rng.standard_normal()
        phi += 0.01 * rate
        delta = 0.9 * delta + 0.05 * rng.standard_normal()
        phi_ref = 0.05 * math.sin(0.01 * k)
        a, b = r.step(phi_ref, phi, rate, delta), f.step(phi_ref, phi, rate, delta)
        worst_u = max(worst_u, abs(a - b))
        worst_a = max(worst_a, float(np.max(np.abs(np.array(f.consequents) - r.consequents))))
    return worst_u, worst_a


@pytest.mark.parametrize("critic", [True, False])
@pytest.mark.parametrize("kmh", [3.0, 4.5, 7.0, 9.5, 10.0])
def test_lowspeed_tracks_reference(fxlib, critic, kmh):
    # the same bounds as the paper's form: delta_ref within 0.1 % of delta_max, consequents within 1e-3
    wu, wa = _run_lowspeed(critic, kmh, fxlib)
    assert wu < 0.001 * ref.DEFAULT_DELTA_MAX_RAD, wu
    assert wa < 1e-3, wa
    if not critic:
        assert wa == 0.0


def test_lowspeed_setters_reject(fxlib):
    f = fc.FixedFuzzy(True, lib=fxlib)
    with pytest.raises(fc.FixedCoreError):
        f.set_form("other")
    for bad in (-0.1, 20.01, math.nan, math.inf):
        with pytest.raises(fc.FixedCoreError):
            f.set_speed(bad)
    assert fxlib.fxc_fuzzy_set_form(f.ptr, 2) != 0
    assert f.schedule[:4] == (False, 0.0, 1.0, 1.0)  # still the paper's, at 10 km/h
