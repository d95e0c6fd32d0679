"""TSK fuzzy controller: Table I memberships, rule order, normalization guard, the critic's update
(eq 15, 20-24) on all 27 consequents, the plant-gradient sign, reset and parameter validation."""
import math
import warnings

import numpy as np
import pytest

from hil_sim.control import fuzzy
from hil_sim.control import (
    DEFAULT_CONSEQUENTS, DEFAULT_DE_MEMBERSHIP, DEFAULT_E_MEMBERSHIP, PLANT_GRADIENT_SIGN,
    CriticNeuroFuzzy, FixedFIS, MembershipParams, ParameterError, infer, memberships, rule_weights,
)

from paper_bike import K1, K2, V_10KMH, run_fuzzy, state_space


# ---------------------------------------------------------------- memberships (Table I)
def table1(x, slope, centre, sigma):
    return (1 / (1 + math.exp(slope * (x + centre))), math.exp(-x * x / (2 * sigma * sigma)),
            1 / (1 + math.exp(-slope * (x - centre))))


@pytest.mark.parametrize("x", [-0.5, -0.2, -0.13, -0.05, 0.0, 0.03, 0.1, 0.2, 0.31, 0.6])
def test_membership_values_match_table_1(x):
    np.testing.assert_allclose(memberships(x, DEFAULT_E_MEMBERSHIP), table1(x, 35, 0.2, 0.05), rtol=1e-13)
    np.testing.assert_allclose(memberships(x, DEFAULT_DE_MEMBERSHIP), table1(x, 35, 0.35, 0.15), rtol=1e-13)


def test_membership_landmarks():
    n, z, p = memberships(-0.2, DEFAULT_E_MEMBERSHIP)
    assert n == pytest.approx(0.5) and memberships(0.2, DEFAULT_E_MEMBERSHIP)[2] == pytest.approx(0.5)
    assert memberships(0.0, DEFAULT_E_MEMBERSHIP)[1] == 1.0
    assert memberships(0.05, DEFAULT_E_MEMBERSHIP)[1] == pytest.approx(math.exp(-0.5))
    assert memberships(0.15, DEFAULT_DE_MEMBERSHIP)[1] == pytest.approx(math.exp(-0.5))
    assert memberships(0.35, DEFAULT_DE_MEMBERSHIP)[2] == pytest.approx(0.5)


def test_membership_far_out_does_not_overflow():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(memberships(1e6, DEFAULT_E_MEMBERSHIP), [0.0, 0.0, 1.0])
        np.testing.assert_array_equal(memberships(-1e6, DEFAULT_E_MEMBERSHIP), [1.0, 0.0, 0.0])


def test_membership_widths_are_parameters():
    mp = MembershipParams(slope=10.0, centre=0.1, sigma=0.2)
    np.testing.assert_allclose(memberships(0.07, mp), table1(0.07, 10, 0.1, 0.2), rtol=1e-13)


# ---------------------------------------------------------------- rules and normalization
def test_rule_order_is_3_ie_plus_ide():
    labels = {"N": -0.6, "Z": 0.0, "P": 0.6}
    de_labels = {"N": -0.9, "Z": 0.0, "P": 0.9}
    for j, (le, lde) in enumerate((a, b) for a in "NZP" for b in "NZP"):
        w = rule_weights(labels[le], de_labels[lde])
        assert int(np.argmax(w)) == j, fuzzy.RULE_NAMES[j]
        assert fuzzy.RULE_NAMES[j] == f"e={le},de={lde}"


def test_product_t_norm():
    e, de = 0.12, -0.2
    me, mde = memberships(e, DEFAULT_E_MEMBERSHIP), memberships(de, DEFAULT_DE_MEMBERSHIP)
    w = rule_weights(e, de)
    for ie in range(3):
        for ide in range(3):
            assert w[3 * ie + ide] == pytest.approx(me[ie] * mde[ide], rel=1e-15)


def test_output_is_normalized_weighted_sum_of_consequents():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(9, 3))
    for e, de in [(0.0, 0.0), (0.17, -0.02), (-0.4, 0.3), (0.25, 0.5)]:
        w = rule_weights(e, de)
        expected = sum(w[j] * (a[j, 0] + a[j, 1] * e + a[j, 2] * de) for j in range(9)) / sum(w)  # eq 19
        u, wn = infer(e, de, a)
        assert u == pytest.approx(expected, rel=1e-12)
        assert wn.sum() == pytest.approx(1.0, rel=1e-14)


def test_table_1_weight_sum_never_reaches_the_guard():
    # Minimum about 0.028, at |e| = 0.125 rad, |de| = 0.275 rad/tick (both inputs between their sets).
    grid = np.linspace(-1, 1, 401)
    sums = [rule_weights(e, de).sum() for e in grid for de in grid]
    assert 0.02 < min(sums) < 0.04


def test_normalization_guard_uses_uniform_weights():
    narrow = MembershipParams(slope=1000.0, centre=0.5, sigma=0.001)
    e, de = 0.25, 0.25
    assert rule_weights(e, de, narrow, narrow).sum() < fuzzy.WEIGHT_SUM_EPS
    a = np.arange(27, dtype=float).reshape(9, 3)
    u, wn = infer(e, de, a, narrow, narrow)
    np.testing.assert_array_equal(wn, np.full(9, 1 / 9))
    assert u == pytest.approx(np.mean(a[:, 0] + a[:, 1] * e + a[:, 2] * de))
    # Just above the threshold the ordinary normalization applies.
    w = np.zeros(9)
    w[4] = 2e-9
    np.testing.assert_array_equal(fuzzy.normalize(w), np.eye(9)[4])


# ---------------------------------------------------------------- fixed FIS
def test_fis_errors_and_fixed_consequents():
    fis = FixedFIS()
    d0 = fis.step(0.0, -0.1)
    assert fis.e == pytest.approx(0.1) and fis.de == 0.0  # de = 0 on the first tick
    fis.step(0.02, -0.05)
    assert fis.e == pytest.approx(0.07) and fis.de == pytest.approx(0.07 - 0.1)
    np.testing.assert_array_equal(fis.consequents, DEFAULT_CONSEQUENTS)
    assert fis.r == 0.0
    fis.reset()
    assert fis.step(0.0, -0.1) == d0 and fis.de == 0.0
    with pytest.raises(ValueError):
        fis.consequents[0, 0] = 1.0  # read-only view


def test_output_clamped_to_delta_max():
    fis = FixedFIS(delta_max_rad=0.3)
    assert fis.step(0.0, -0.5) == -0.3
    assert fis.u < -0.3
    assert FixedFIS(delta_max_rad=0.3).step(0.0, 0.5) == 0.3


def test_default_consequents_steer_into_the_lean():
    a = np.array(DEFAULT_CONSEQUENTS)
    assert a.shape == (9, 3)
    for e in (0.02, 0.1, 0.3, 0.6):
        for de in (-0.05, 0.0, 0.05):
            u, _ = infer(e, de, a)
            assert u == pytest.approx(-infer(-e, -de, a)[0], abs=1e-12)   # odd symmetric
        # Leaning left (phi < 0, e > 0), at rest: steer left (delta_ref < 0).
        assert infer(e, 0.0, a)[0] < 0.0
    # Larger proportional gain for large |e|.
    gain_small = -infer(0.01, 0.0, a)[0] / 0.01
    gain_large = -infer(0.5, 0.0, a)[0] / 0.5
    assert gain_large > 1.3 * gain_small


# ---------------------------------------------------------------- critic update (eq 15, 20-24)
def test_no_update_on_first_tick():
    c = CriticNeuroFuzzy()
    c.step(0.0, -0.2)
    np.testing.assert_array_equal(c.consequents, DEFAULT_CONSEQUENTS)
    assert c.r == pytest.approx(0.05 * 0.2)  # r is still reported (k1 e + k2 * 0)


WIDE = MembershipParams(slope=8.0, centre=0.1, sigma=0.1)


@pytest.mark.parametrize("s", [-1, 1])
def test_update_of_all_27_consequents_against_eq_20_24(s):
    rng = np.random.default_rng(5)
    a_init = rng.normal(0.0, 1.0, size=(9, 3))
    k1, k2, eta = 0.3, 0.2, 0.7
    c = CriticNeuroFuzzy(consequents=a_init, k1=k1, k2=k2, eta=eta, plant_gradient_sign=s,
                         delta_max_rad=100.0,  # no clamp: compare u itself
                         e_membership=WIDE, de_membership=WIDE)
    # Wide memberships (configurable widths) so that every rule fires noticeably on every tick and
    # all 27 increments are well above rounding; Table I's narrow sets leave some rules at ~1e-14.
    ticks = [(0.05, 0.18), (0.0, 0.03), (-0.01, -0.13), (0.1, 0.25)]
    e_hist, de_hist, wn_hist = [], [], []
    a = a_init.copy()
    for k, (phi_ref, phi) in enumerate(ticks):
        e = phi_ref - phi
        de = e - e_hist[-1] if k else 0.0
        r = k1 * e + k2 * de                                        # eq 15
        if k:
            x_prev = (1.0, e_hist[-1], de_hist[-1])
            for j in range(9):
                for i in range(3):                                  # eq 22, 23, 24 (i = 0, 1, 2)
                    delta = s * eta * r * x_prev[i] * wn_hist[-1][j]
                    assert delta != 0.0 or x_prev[i] == 0.0  # de_prev = 0 on the first update
                    a[j, i] += delta
        w = rule_weights(e, de, WIDE, WIDE)
        wn = w / w.sum()
        expected_u = sum(wn[j] * (a[j, 0] + a[j, 1] * e + a[j, 2] * de) for j in range(9))
        out = c.step(phi_ref, phi)
        assert c.e == pytest.approx(e, abs=1e-15) and c.de == pytest.approx(de, abs=1e-15)
        assert c.r == pytest.approx(r, rel=1e-13)
        np.testing.assert_allclose(c.wn, wn, rtol=1e-12)
        np.testing.assert_allclose(c.consequents, a, rtol=1e-12, atol=1e-15)
        assert out == pytest.approx(expected_u, rel=1e-12)   # computed with the updated consequents
        e_hist.append(e)
        de_hist.append(de)
        wn_hist.append(wn)
    assert min(wn.min() for wn in wn_hist) > 1e-3
    assert np.all(np.abs(a - a_init) > 1e-6)  # every one of the 27 moved...
    np.testing.assert_allclose(c.consequents - a_init, a - a_init, rtol=1e-10)  # ...by eq 22-24


def test_reset_restores_initial_consequents():
    c = CriticNeuroFuzzy(eta=2.0)
    for phi in (-0.2, -0.18, -0.15, -0.1):
        c.step(0.0, phi)
    assert not np.array_equal(c.consequents, DEFAULT_CONSEQUENTS)
    c.reset()
    np.testing.assert_array_equal(c.consequents, DEFAULT_CONSEQUENTS)
    assert c.ticks == 0 and c.e == 0.0 and c.de == 0.0


def test_consequent_clamp():
    a0 = np.zeros((9, 3))
    c = CriticNeuroFuzzy(consequents=a0, k1=1.0, k2=0.0, eta=100.0, a_max=0.5)
    for phi in (-0.3, -0.3, -0.3):
        c.step(0.0, phi)
    assert np.max(np.abs(c.consequents)) == 0.5
    with pytest.raises(ParameterError, match="a_max"):
        CriticNeuroFuzzy(a_max=1.0)  # smaller than the default table's gains


# ---------------------------------------------------------------- the plant-gradient sign
def test_sign_from_the_paper_plant_matrices():
    # Steady turn (eq 1 with q' = q'' = 0, no roll torque): K00 phi + K01 delta = 0 with K = K1 + v^2 K2.
    K = K1 + V_10KMH ** 2 * K2
    static_gain = -K[0, 1] / K[0, 0]        # roll per steer that the turn can hold: +0.89
    assert static_gain > 0
    # K00 < 0: with the steer held, the roll is an inverted pendulum; it runs away from that
    # equilibrium, i.e. opposite to static_gain: d(phi)/d(delta) < 0 in the long run.
    assert K[0, 0] < 0
    assert PLANT_GRADIENT_SIGN == int(np.sign(K[0, 1] / K[0, 0])) == -1


def test_steer_right_makes_the_bike_fall_left():
    # Steer held at +0.01 rad (right) from upright: the roll row of eq 1 with delta' = delta'' = 0,
    # M00 phi'' + K00 phi + K01 delta = 0, integrated exactly (matrix exponential).
    import scipy.linalg
    K = K1 + V_10KMH ** 2 * K2
    m00 = 1.43
    A = np.array([[0.0, 1.0], [-K[0, 0] / m00, 0.0]])
    b = np.array([0.0, -K[0, 1] / m00 * 0.01])
    aug = np.zeros((3, 3))
    aug[:2, :2], aug[:2, 2] = A, b
    E = scipy.linalg.expm(aug * 0.01)
    x, phis = np.zeros(2), []
    for _ in range(100):
        x = E[:2, :2] @ x + E[:2, 2]
        phis.append(x[0])
    assert phis[-1] < 10 * phis[50] < 0.0    # it falls left, faster and faster
    # Closed form: phi = phi_eq (1 - cosh(lambda t)), phi_eq = -K01/K00 * delta > 0.
    lam = math.sqrt(-K[0, 0] / m00)
    assert phis[-1] == pytest.approx(-K[0, 1] / K[0, 0] * 0.01 * (1 - math.cosh(lam * 1.0)), rel=1e-9)


# A table made for this crude loop (its PID takes the derivative on the measurement, so the steering lags by
# Kp/Kd = 0.67 s and the outer law needs a large derivative gain); the project's DEFAULT_CONSEQUENTS are tuned
# for the real loop (derivative on the error, docs/controllers.md section 7) and are not meant for this one.
LAGGING_LOOP_TABLE = [[0.0, -(4.5 if ie != 1 else 3.0), -(150.0 if ide != 1 else 120.0)]
                      for ie in range(3) for ide in range(3)]


def test_wrong_sign_diverges_right_sign_balances():
    # Case-1-like crude loop: paper's bike at 10 km/h, continuous steer PID 300/100/200, 10 ms tick.
    right = CriticNeuroFuzzy(consequents=LAGGING_LOOP_TABLE, **CriticNeuroFuzzy.SIMULATION_PARAMS)
    t, phi, _ = run_fuzzy(right, phi0_deg=-15.0, t_end=10.0)
    assert t[-1] == pytest.approx(9.99) and abs(np.degrees(phi[-1])) < 0.1
    assert np.max(np.abs(np.degrees(phi))) < 15.1
    wrong = CriticNeuroFuzzy(consequents=LAGGING_LOOP_TABLE, plant_gradient_sign=+1,
                             **CriticNeuroFuzzy.SIMULATION_PARAMS)
    t, phi, _ = run_fuzzy(wrong, phi0_deg=-15.0, t_end=10.0)
    assert np.degrees(phi[-1]) < -60.0  # fell over (to the left, the side it started on)
    # With the bench's faster learning (k1 = 0.4, eta = 1) the wrong sign falls in a few hundred ms.
    wrong = CriticNeuroFuzzy(consequents=LAGGING_LOOP_TABLE, plant_gradient_sign=+1,
                             **CriticNeuroFuzzy.BENCH_PARAMS)
    t, phi, _ = run_fuzzy(wrong, phi0_deg=-15.0, t_end=10.0)
    assert t[np.argmax(np.abs(phi) > np.radians(30))] < 0.5


# ---------------------------------------------------------------- parameter validation
@pytest.mark.parametrize("kwargs, name", [
    ({"eta": -0.1}, "learning rate"), ({"eta": float("nan")}, "learning rate"),
    ({"k1": float("inf")}, "k1"), ({"k2": -1.0}, "k2"), ({"a_max": 0.0}, "a_max"),
    ({"delta_max_rad": 0.0}, "delta_max_rad"), ({"delta_max_rad": "wide"}, "delta_max_rad"),
    ({"plant_gradient_sign": 0}, "plant_gradient_sign"),
    ({"consequents": np.zeros((9, 2))}, "consequents"),
    ({"consequents": np.full((9, 3), np.nan)}, "consequents"),
    ({"e_membership": (35, 0.2, 0.05)}, "e_membership"),
])
def test_bad_parameters_rejected(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        CriticNeuroFuzzy(**kwargs)


@pytest.mark.parametrize("kwargs, name", [
    ({"slope": 0.0}, "slope"), ({"centre": -0.2}, "centre"), ({"sigma": float("nan")}, "sigma"),
    ({"sigma": 0.0}, "sigma"),
])
def test_bad_membership_widths_rejected(kwargs, name):
    params = {"slope": 35.0, "centre": 0.2, "sigma": 0.05, **kwargs}
    with pytest.raises(ValueError, match=name):
        MembershipParams(**params)


def test_setters_validate_and_never_store_bad_values():
    c = CriticNeuroFuzzy()
    for attr, bad in [("eta", -1.0), ("k1", float("nan")), ("k2", float("inf")), ("a_max", -3.0),
                      ("delta_max_rad", 0.0), ("e_membership", None), ("de_membership", 0.3)]:
        before = getattr(c, attr)
        with pytest.raises(ParameterError):
            setattr(c, attr, bad)
        assert getattr(c, attr) == before
    c.eta = 0.25
    c.de_membership = MembershipParams(30.0, 0.3, 0.1)
    assert c.eta == 0.25 and c.de_membership.centre == 0.3


def test_non_finite_input_rejected_without_touching_the_state():
    c = CriticNeuroFuzzy()
    c.step(0.0, -0.1)
    a = c.consequents.copy()
    with pytest.raises(ParameterError, match="phi_rad"):
        c.step(0.0, float("nan"))
    with pytest.raises(ParameterError, match="phi_ref_rad"):
        c.step(float("inf"), 0.0)
    np.testing.assert_array_equal(c.consequents, a)
    assert c.ticks == 1 and c.e == pytest.approx(0.1)


# ---------------------------------------------------------------- the low-speed extension (ours, not the paper's)
from hil_sim.control.fuzzy import (  # noqa: E402
    BENCH_CONSEQUENTS, CONTROLLER_FORMS, LOWSPEED_PAPER_FROM_KMH, LOWSPEED_SCHEDULE, lowspeed_schedule,
)


def _ticks(n=300, seed=3):
    """Roll, roll rate, steering angle and reference of a wobbling recovery, one outer tick apart."""
    rng = np.random.default_rng(seed)
    phi, rate, delta = math.radians(-10), 0.0, 0.0
    for k in range(n):
        rate = 0.9 * rate + 0.3 * rng.standard_normal()
        phi += 0.01 * rate
        delta = 0.9 * delta + 0.05 * rng.standard_normal()
        yield 0.05 * math.sin(0.01 * k), phi, rate, delta


def test_forms():
    assert CONTROLLER_FORMS == ("paper", "lowspeed")
    assert FixedFIS().form == "paper"  # the paper's controller is the default
    with pytest.raises(ParameterError, match="form must be one of paper, lowspeed"):
        FixedFIS(form="fast")
    with pytest.raises(ParameterError, match="roll_rate_rad_s and delta_rad"):
        FixedFIS(form="lowspeed", speed_mps=1.0).step(0.0, 0.1)


def test_schedule_knots_every_km_h_in_q12_ending_in_the_paper():
    # the firmware stores them so (firmware/core/gen_schedule.py): every 1 km/h from 3, multiples of 1/4096
    for i, k in enumerate(LOWSPEED_SCHEDULE):
        assert k.speed_kmh == 3.0 + i
        for v in (k.steer_feedback, k.e_gain, k.de_gain):
            assert v * 4096 == int(v * 4096) and 0 <= v < 16
    last = LOWSPEED_SCHEDULE[-1]
    assert (last.speed_kmh, last.steer_feedback, last.e_gain, last.de_gain) == (LOWSPEED_PAPER_FROM_KMH, 0, 1, 1)


def test_schedule_interpolates_and_clamps():
    k3, k4 = LOWSPEED_SCHEDULE[0], LOWSPEED_SCHEDULE[1]
    assert lowspeed_schedule(2.0 / 3.6) == (k3.steer_feedback, k3.e_gain, k3.de_gain, True)  # below the first
    mid = lowspeed_schedule(3.5 / 3.6)
    assert mid[:3] == pytest.approx(((k3.steer_feedback + k4.steer_feedback) / 2, (k3.e_gain + k4.e_gain) / 2,
                                     (k3.de_gain + k4.de_gain) / 2)) and mid[3]
    for kmh in (10.0, 12.0, 30.0):
        assert lowspeed_schedule(kmh / 3.6) == (0.0, 1.0, 1.0, False)


def test_lowspeed_from_the_last_knot_is_the_paper_controller_exactly():
    # at and above 10 km/h the extension changes nothing: the same outputs and consequents bit for bit
    for cls, kw in ((FixedFIS, {}), (CriticNeuroFuzzy, dict(k1=0.02, k2=0.3, eta=1.0))):
        paper = cls(consequents=BENCH_CONSEQUENTS, **kw)
        ours = cls(consequents=BENCH_CONSEQUENTS, form="lowspeed", speed_mps=10 / 3.6, **kw)
        for phi_ref, phi, rate, delta in _ticks():
            assert ours.step(phi_ref, phi, rate, delta) == paper.step(phi_ref, phi)
        assert np.array_equal(ours.consequents, paper.consequents)


def test_lowspeed_output_de_and_gains():
    # delta_ref = k_delta delta + u, u = sum wn (a0 + a1 g_e e + a2 g_de de), de = dphi_ref - T rate
    k_delta, g_e, g_de, active = lowspeed_schedule(5 / 3.6)
    assert active
    f = FixedFIS(consequents=BENCH_CONSEQUENTS, form="lowspeed", speed_mps=5 / 3.6, delta_max_rad=10.0)
    f.step(0.01, -0.05, 0.0, 0.0)  # the first tick: de = 0
    assert f.de == 0.0
    phi_ref, phi, rate, delta = 0.015, -0.04, 0.7, 0.12
    out = f.step(phi_ref, phi, rate, delta)
    e = phi_ref - phi
    assert f.de == pytest.approx((0.015 - 0.01) - 0.01 * rate)  # T = 10 ms
    u, _ = infer(e, f.de, BENCH_CONSEQUENTS, e_gain=g_e, de_gain=g_de)
    assert f.u == pytest.approx(u)
    assert out == pytest.approx(k_delta * delta + u)


def test_lowspeed_critic_leaves_a0_and_updates_a1_a2_as_eq_20_24():
    c = CriticNeuroFuzzy(consequents=BENCH_CONSEQUENTS, k1=0.5, k2=0.5, eta=1.0, form="lowspeed", speed_mps=5 / 3.6)
    ticks = list(_ticks(40))
    c.step(*ticks[0])
    for t in ticks[1:]:
        a_before, e_prev, de_prev, wn_prev = c.consequents.copy(), c.e, c.de, c.wn.copy()
        c.step(*t)
        # unscaled inputs in the gradient (the schedule stands for 1/|dy/du|: docs/controllers.md, section 9)
        expected = a_before + (-1 * 1.0 * c.r) * np.outer(wn_prev, [0.0, e_prev, de_prev])
        np.testing.assert_allclose(c.consequents, expected, atol=1e-15)
    assert np.array_equal(c.consequents[:, 0], np.zeros(9))
    assert not np.allclose(c.consequents[:, 1:], np.array(BENCH_CONSEQUENTS)[:, 1:])


def test_lowspeed_speed_is_validated_and_keeps_the_schedule():
    f = FixedFIS(form="lowspeed", speed_mps=5 / 3.6)
    before = f.schedule
    with pytest.raises(ParameterError):
        f.speed_mps = -1.0
    assert f.schedule == before
    f.speed_mps = 12 / 3.6
    assert f.schedule == (0.0, 1.0, 1.0, False)
    assert FixedFIS(form="paper", speed_mps=3 / 3.6).schedule == (0.0, 1.0, 1.0, False)
