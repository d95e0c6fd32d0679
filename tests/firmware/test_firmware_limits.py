"""Every documented parameter limit on the bike firmware (virtual UNO), at, just inside and just outside
its bounds, plus the allowed sets and the values IEEE-754 makes awkward (FLT_MAX, infinities, NaN,
denormals): the firmware answers exactly what the schema (docs/protocol.md, "Parameters") says, in the
documented check order. The answer expected is ParamDef.problem(), the host's copy of that order."""
import math
import struct

import numpy as np
import pytest

from bikectl.protocol import SCHEMA
from firmware_vuno import Bike, build_firmware

pytestmark = pytest.mark.vuno

E = SCHEMA.enums["error"]
FLT_MAX = float(np.finfo(np.float32).max)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def next32(x: float, toward: float) -> float:
    return float(np.nextafter(np.float32(x), np.float32(toward)))


def edge_values(p):
    """At, just inside and just outside each bound (float32 neighbours; +-1 for integers), the allowed set
    and its nearest non-members."""
    lo, hi = f32(p.min), f32(p.max)
    if p.type == "int":
        vals = [lo, lo + 1, lo - 1, hi, hi - 1, hi + 1, lo + 0.5]
    else:
        vals = [lo, next32(lo, math.inf), next32(lo, -math.inf), hi, next32(hi, -math.inf), next32(hi, math.inf)]
    for a in p.allowed:
        vals += [a, a + 1, a - 1]
    return sorted(set(vals), key=vals.index)


def expected(p, v):
    bad = p.problem(v)
    if bad is None and p.name == "telemetry_divider" and v >= 1 and \
            SCHEMA.param("loop_rate_hz").default / v > SCHEMA.max_telemetry_hz:
        return "OUT_OF_RANGE"   # the firmware's own limit (PARAM_SET's last check) at the default loop rate
    return "PARAM_VALUE" if bad is None else bad[0]


@pytest.fixture(scope="module")
def bike(tmp_path_factory):
    fw = build_firmware("uno", tmp_path_factory.mktemp("fw_limits"))
    # at the firmware's own defaults throughout (every accepted value is followed by the default again)
    with Bike(fw.elf, loop_rate_hz=None) as b:
        b.boot()
        yield b


def answer(bike, p, v):
    r = bike.request("PARAM_SET", param_id=p.id, value=v)
    if r.name == "PARAM_VALUE":
        # put the default back at once: the next value is tried from the documented state
        back = bike.request("PARAM_SET", param_id=p.id, value=p.default)
        assert back.name == "PARAM_VALUE", (p.name, back)
        assert r.value == f32(v), (p.name, v, r)
        return "PARAM_VALUE"
    assert r.name == "ERROR" and r.detail == p.id, (p.name, v, r)
    return SCHEMA.enum_name("error", r.code)


@pytest.mark.parametrize("name", [p.name for p in SCHEMA.params])
def test_every_limit_at_inside_and_outside(bike, name):
    p = SCHEMA.param(name)
    got = {v: answer(bike, p, v) for v in edge_values(p)}
    want = {v: expected(p, v) for v in edge_values(p)}
    assert got == want


@pytest.mark.parametrize("v,code", [(FLT_MAX, "OUT_OF_RANGE"), (-FLT_MAX, "OUT_OF_RANGE"),
                                    (math.inf, "NOT_FINITE"), (-math.inf, "NOT_FINITE"), (math.nan, "NOT_FINITE"),
                                    (1e-45, "OUT_OF_RANGE"), (3.3e38, "OUT_OF_RANGE")])
def test_ieee_extremes_follow_the_documented_order(bike, v, code):
    """Finite first, then the range: FLT_MAX is finite, so it is OUT_OF_RANGE, never NOT_FINITE."""
    for name in ("pid_kp", "loop_rate_hz", "kalman_r"):
        p = SCHEMA.param(name)
        if not (name == "pid_kp" and v == 1e-45):            # a denormal is inside pid_kp's [0, 2000]
            assert expected(p, v) == code, (name, v)
        assert answer(bike, p, v) == expected(p, v), (name, v)


FLOAT_FIELDS = [(i, f) for i, f in enumerate(SCHEMA.message("COMMAND").fields) if f.min is not None]


def set_mode(bike, **fields):
    r = bike.request("COMMAND", command="SET_MODE", **fields)
    return (r.name, None, None) if r.name == "ACK" else (r.name, SCHEMA.enum_name("error", r.code), r.detail)


def test_command_fields_have_documented_ranges():
    assert [f.name for _, f in FLOAT_FIELDS] == ["ref_deg", "amplitude_deg", "freq_hz", "delay_s"]


@pytest.mark.parametrize("mode", ["MOTOR_OFF", "BALANCE", "TRACK", "MANUAL"])
def test_set_mode_refuses_a_field_outside_its_range_in_every_mode(bike, mode):
    """Issue 15: a huge finite ref_deg or amplitude in BALANCE or MOTOR_OFF was ACKed and stored as an
    unwritten integer, a huge freq_hz converted to uint32 out of range. Every field is checked in every
    mode now, and nothing changes on a refusal."""
    assert set_mode(bike, mode="BALANCE")[0] == "ACK"
    for index, f in FLOAT_FIELDS:
        for v in (next32(f.max, math.inf), next32(f.min, -math.inf), 1e35, -1e35, 5.8e31, FLT_MAX, -FLT_MAX):
            assert set_mode(bike, mode=mode, **{f.name: v}) == ("ERROR", "BAD_ARGUMENT", index), (f.name, v)
        for v in (math.inf, -math.inf, math.nan):
            assert set_mode(bike, mode=mode, **{f.name: v}) == ("ERROR", "NOT_FINITE", index), (f.name, v)
    bike.ticks(20)
    assert bike.until(lambda t: True).mode == SCHEMA.enums["mode"]["BALANCE"]      # never switched


@pytest.mark.parametrize("mode", ["MOTOR_OFF", "BALANCE"])
def test_set_mode_takes_every_field_at_its_bounds(bike, mode):
    for _, f in FLOAT_FIELDS:
        for v in (f.min, f.max):
            assert set_mode(bike, mode=mode, **{f.name: v})[0] == "ACK", (f.name, v)
    assert set_mode(bike, mode="TRACK", shape="SINE", freq_hz=50.0, amplitude_deg=1.0)[0] == "ACK"
    assert set_mode(bike, mode="TRACK", shape="STEP", delay_s=3600.0, ref_deg=1.0)[0] == "ACK"
    assert set_mode(bike, mode="BALANCE")[0] == "ACK"


def test_encoder_scale_is_right_at_the_counts_minimum(bike):
    """steer_counts_per_rev's minimum is where the core's Q36 scale stops saturating: a quarter turn reads
    90 deg there (at 100 counts, accepted before, it read 44.8 deg)."""
    p = SCHEMA.param("steer_counts_per_rev")
    for counts in (p.min, p.min + 2, p.default):
        assert bike.request("PARAM_SET", param_id=p.id, value=float(counts)).name == "PARAM_VALUE"
        q = int(counts) // 4
        # the quarter turn over 10 ticks (the vuno spreads a tick's edges over its window: all 200 in one
        # 1 kHz tick would be an edge every 80 cycles, faster than the encoder ISR when TWI_vect runs too)
        for k in range(1, 11):
            bike.encoder = q * k // 10
            bike.ticks(1)
        t0 = bike.until(lambda t: True).time_ms
        bike.ticks(30)
        # a frame built after the move (frames reach the host on wall time: the newest one may be older)
        t = bike.until(lambda t: t.time_ms >= t0 + 30)
        for k in range(9, -1, -1):
            bike.encoder = q * k // 10
            bike.ticks(1)
        bike.ticks(30)
        assert t.delta_deg == pytest.approx(360.0 * q / counts, abs=0.011), counts
    assert bike.request("PARAM_SET", param_id=p.id, value=p.default).name == "PARAM_VALUE"
