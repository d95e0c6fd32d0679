import math

import numpy as np
import pytest

from hil_sim.bikes import (BENCHMARK_PARAMETERS, BIKE_NAMES, G_BENCHMARK_MPS2, BikeParams, from_physical,
                           get_bike, scale_mass)
from hil_sim.plant import eigenvalues

# Meijaard et al. 2007, section 4 (published canonical matrices, K0 without gravity).
PUB_M = [[80.81722, 2.31941332208709], [2.31941332208709, 0.29784188199686]]
PUB_C1 = [[0, 33.86641391492494], [-0.85035641456978, 1.68540397397560]]
PUB_K0 = [[-80.95, -2.59951685249872], [-2.59951685249872, -0.80329488458618]]
PUB_K2 = [[0, 76.59734589573222], [0, 2.65431523794604]]


def test_names_and_unknown_bike():
    assert set(BIKE_NAMES) == {"paper", "benchmark"}
    with pytest.raises(ValueError) as exc:
        get_bike("tandem")
    assert "tandem" in str(exc.value) and "paper" in str(exc.value) and "benchmark" in str(exc.value)


def test_paper_matrices_are_eq_4_to_7():
    b = get_bike("paper")
    np.testing.assert_array_equal(b.M, [[1.43, 0.18], [0.18, 0.08]])
    np.testing.assert_array_equal(b.C1, [[0, 2.34], [-0.32, 0.42]])
    np.testing.assert_array_equal(b.K1, [[-32.53, -4.3], [-4.3, -1.6]])
    np.testing.assert_array_equal(b.K2, [[0, 4.3], [0, 0.6]])


def test_matrices_are_read_only():
    b = get_bike("paper")
    with pytest.raises(ValueError):
        b.M[0, 0] = 2.0


def test_from_physical_reproduces_published_benchmark_matrices():
    b = from_physical(BENCHMARK_PARAMETERS, "bench-from-physical")
    np.testing.assert_allclose(b.M, PUB_M, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.C1, PUB_C1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.K1, G_BENCHMARK_MPS2 * np.array(PUB_K0), rtol=0, atol=1e-11)
    np.testing.assert_allclose(b.K2, PUB_K2, rtol=0, atol=1e-12)
    ref = get_bike("benchmark")
    np.testing.assert_allclose(b.K1, ref.K1, atol=1e-11)
    assert b.wheelbase_m == 1.02 and b.trail_m == 0.08 and b.steer_axis_tilt_rad == pytest.approx(math.pi / 10)
    assert b.imu_height_m == pytest.approx(0.9)  # rear frame mass centre height
    # the caller's dict is not modified
    assert "IRzz" not in BENCHMARK_PARAMETERS


def test_from_physical_bad_input_names_the_parameter():
    par = dict(BENCHMARK_PARAMETERS)
    del par["IFyy"]
    with pytest.raises(ValueError, match="IFyy"):
        from_physical(par, "x")
    par = dict(BENCHMARK_PARAMETERS, mB="heavy")
    with pytest.raises(ValueError, match="mB"):
        from_physical(par, "x")


def _meijaard_entries(lam, w, c, SA, ST, SF, mTzT, g=9.81):
    """Meijaard 2007 appendix A formulas for the entries the paper bike's geometry must reproduce."""
    mu = c / w * math.cos(lam)
    return {
        "K1pd": -g * SA, "K1dd": -g * SA * math.sin(lam), "K1pp": g * mTzT,
        "K2pd": (ST - mTzT) / w * math.cos(lam), "K2dd": (SA + SF * math.sin(lam)) / w * math.cos(lam),
        "C1dp": -(mu * ST + SF * math.cos(lam)),
    }


def test_paper_geometry_is_consistent_with_its_matrices():
    b = get_bike("paper")
    SA = -b.K1[0, 1] / 9.81
    mTzT = b.K1[0, 0] / 9.81
    e = _meijaard_entries(b.steer_axis_tilt_rad, b.wheelbase_m, b.trail_m, SA, b.spin_ST_kgm, b.spin_SF_kgm, mTzT)
    # The paper prints two or three significant digits: agree within that rounding.
    assert e["K1dd"] == pytest.approx(b.K1[1, 1], abs=0.005)
    assert e["K2pd"] == pytest.approx(b.K2[0, 1], abs=0.01)
    assert e["K2dd"] == pytest.approx(b.K2[1, 1], abs=0.005)
    assert e["C1dp"] == pytest.approx(b.C1[1, 0], abs=0.005)
    # plausible small-bike geometry
    assert 0.6 < b.wheelbase_m < 1.0 and 0.03 < b.trail_m < 0.15
    assert math.radians(10) < b.steer_axis_tilt_rad < math.radians(30)


def test_scale_mass_matches_loaded_physical_bike():
    """Scaling every mass and inertia except the wheels' polar inertias, through bicycleparameters,
    must give what scale_mass gives from the matrices alone."""
    f = 1.2
    par = {k: (v * f if (k.startswith("m") or k.startswith("I")) and k not in ("IRyy", "IFyy") else v)
           for k, v in BENCHMARK_PARAMETERS.items()}
    loaded = from_physical(par, "loaded")
    scaled = scale_mass(get_bike("benchmark"), f)
    for key in ("M", "C1", "K1", "K2"):
        np.testing.assert_allclose(getattr(scaled, key), getattr(loaded, key), rtol=1e-12, atol=1e-12)
    assert scaled.mass_scale == pytest.approx(1.2)


def test_scale_mass_everything_keeps_eigenvalues():
    b = get_bike("paper")
    s = scale_mass(b, 1.2, keep_wheel_spin=False)
    np.testing.assert_allclose(eigenvalues(s, 1.4), eigenvalues(b, 1.4), atol=1e-12)
    np.testing.assert_allclose(s.M, 1.2 * b.M)
    # with the wheels kept, a heavier bike is less self-stable at 10 km/h
    heavy = scale_mass(b, 1.2)
    assert max(eigenvalues(heavy, 10 / 3.6).real) > max(eigenvalues(b, 10 / 3.6).real)


@pytest.mark.parametrize("bad", [0, -1.0, float("nan"), float("inf"), "2"])
def test_scale_mass_rejects_bad_factor(bad):
    with pytest.raises(ValueError, match="mass scale"):
        scale_mass(get_bike("paper"), bad)


def test_bikeparams_validates():
    with pytest.raises(ValueError, match="2x2"):
        BikeParams("x", M=[[1, 0, 0]], C1=np.zeros((2, 2)), K1=np.zeros((2, 2)), K2=np.zeros((2, 2)),
                   wheelbase_m=1, trail_m=0.1, steer_axis_tilt_rad=0.3, imu_height_m=0.5)
    with pytest.raises(ValueError, match="positive definite"):
        BikeParams("x", M=[[1, 2], [2, 1]], C1=np.zeros((2, 2)), K1=np.zeros((2, 2)), K2=np.zeros((2, 2)),
                   wheelbase_m=1, trail_m=0.1, steer_axis_tilt_rad=0.3, imu_height_m=0.5)
    with pytest.raises(ValueError, match="wheelbase"):
        BikeParams("x", M=np.eye(2), C1=np.zeros((2, 2)), K1=np.zeros((2, 2)), K2=np.zeros((2, 2)),
                   wheelbase_m=0, trail_m=0.1, steer_axis_tilt_rad=0.3, imu_height_m=0.5)
