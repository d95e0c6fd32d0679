"""fixed.h's float32-in-integers conversions: the firmware's parameter path without a soft-float library.
One vector program (fixtures/f32_vectors.cpp: the float32 edges, each parameter's exponents swept, every
conversion the setters and the firmware use) on simavr and on the host: the same lines, and every line the
exact rational result (round half up, saturated). Against the soft-float conversion it replaced
(floor(v 2^q + 0.5) in float32 arithmetic): the same but where that addition rounded (v 2^q in
[2^22, 2^24) or just below 1/2, within an LSB)."""
import math
import struct
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from avr_and_host import CORE, run_on_avr_and_host

pytestmark = pytest.mark.vuno

INT32_MAX, INT32_MIN = 2**31 - 1, -2**31
PROG = Path(__file__).parent / "fixtures" / "f32_vectors.cpp"
RECIP = [(1 << 22, 22, 12), (1 << 22, 22, 30), (843314857, 27, 36), (1, 0, 0)]


def f32(u: int) -> float:
    return struct.unpack("<f", struct.pack("<I", u & 0xFFFFFFFF))[0]


def half_up(x: Fraction) -> int:
    return math.floor(x + Fraction(1, 2))


def sat(r: int) -> int:
    return max(INT32_MIN, min(INT32_MAX, r))


@pytest.fixture(scope="module")
def lines(tmp_path_factory):
    avr, host = run_on_avr_and_host(tmp_path_factory.mktemp("f32"), PROG, [CORE / "fixed.cpp", CORE / "tables.cpp"],
                                    ("T ", "M ", "R ", "P ", "O ", "F "))
    assert avr == host                      # the same integer code on both targets, bit for bit
    assert len(host) > 15_000
    return [s.split() for s in host]


def test_to_q_is_the_exact_rounding(lines):
    old_differs = 0
    for t in (x for x in lines if x[0] == "T"):
        u, q, ok, r = int(t[1]) & 0xFFFFFFFF, int(t[2]), int(t[3]), int(t[4])
        v = f32(u)
        if not math.isfinite(v) or abs(v) > 1e30:
            assert not ok, t
            continue
        assert ok and r == sat(half_up(Fraction(v) * 2**q)), t
        # the soft-float form it replaced, float32 arithmetic as avr-libc's: floor(v 2^q + 0.5)
        with np.errstate(over="ignore"):
            s = np.float32(v) * np.float32(2.0**q)
        old = INT32_MAX if s >= 2147483647.0 else INT32_MIN if s <= -2147483648.0 else \
            int(math.floor(float(np.float32(s) + np.float32(0.5))))
        if old != r:
            # only where float32's s + 0.5 was not exact (it rounded), and by one
            old_differs += 1
            inexact = Fraction(float(np.float32(s) + np.float32(0.5))) != Fraction(float(s)) + Fraction(1, 2)
            assert abs(old - r) == 1 and inexact, (t, old)
    assert old_differs > 0                   # the vectors do reach the cases where float32's + 0.5 rounded


def test_products_reciprocals_and_steps_are_exact(lines):
    n = {"M": 0, "R": 0, "P": 0}
    for t in lines:
        if t[0] == "M":
            k, u, s, ok, r = int(t[1]), int(t[2]) & 0xFFFFFFFF, int(t[3]), int(t[4]), int(t[5])
            v = f32(u)
            if not math.isfinite(v):
                assert not ok, t
                continue
            if abs(v) < 2.0**-126:
                v = 0.0                          # subnormals count as 0 (below every parameter's range)
            assert ok and r == sat(half_up(Fraction(v) * k / Fraction(2)**s)), t
        elif t[0] == "R":
            u, i, ok, r = int(t[1]) & 0xFFFFFFFF, int(t[2]), int(t[3]), int(t[4])
            v = f32(u)
            if not (math.isfinite(v) and v >= 2.0**-126):
                assert not ok, t
                continue
            num, nq, q = RECIP[i]
            assert ok and r == min(INT32_MAX, half_up(Fraction(num, 2**nq) / Fraction(v) * 2**q)), t
        elif t[0] == "P":
            u, den, r = int(t[1]) & 0xFFFFFFFF, int(t[2]), int(t[3]) & 0xFFFFFFFF
            v = f32(u)
            if not (math.isfinite(v) and v >= 2.0**-126):
                assert r == 0, t
                continue
            assert r == min(INT32_MAX, half_up(Fraction(v) * 2**32 / den)), t
        else:
            continue
        n[t[0]] += 1
    assert min(n.values()) > 400, n


def test_order_nan_and_integers(lines):
    rows = [(f32(int(t[1]) & 0xFFFFFFFF), int(t[2]), int(t[3]), int(t[4])) for t in lines if t[0] == "O"]
    finite = [(v, o) for v, o, nan, _ in rows if not math.isnan(v)]
    for (a, oa) in finite:
        for (b, ob) in finite[:60]:
            assert (a < b) == (oa < ob) and (a == b) == (oa == ob), (a, b)
    for v, _, nan, i in rows:
        assert bool(nan) == math.isnan(v)
        if math.isfinite(v):
            assert i == sat(half_up(Fraction(v) if abs(v) >= 2.0**-126 else Fraction(0)))


def test_q_to_f32_rounds_as_the_conversion(lines):
    rows = [t for t in lines if t[0] == "F"]
    assert len(rows) > 300
    for t in rows:
        u, a, q = int(t[1]) & 0xFFFFFFFF, int(t[2]), int(t[3])
        want = np.float32(a) * np.float32(2.0**-q)     # (float)a rounds to nearest even; 2^-q is exact
        assert u == struct.unpack("<I", struct.pack("<f", float(want)))[0], t
