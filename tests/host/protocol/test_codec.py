import math
import random
import struct

import pytest
from hypothesis import given, settings, strategies as st

from bikectl.protocol import (SCHEMA, CobsError, FrameDecoder, ProtocolError, cobs_decode, cobs_encode, crc16,
                              decode, encode, encode_message)
from bikectl.protocol.crc import crc_accumulate

from bikectl.protocol.schema import example_fields as sample_fields

ALL = [m.name for m in SCHEMA.messages]
REJECT = ("cobs_errors", "crc_errors", "bad_length", "unknown_id", "oversized")


def body_of(frame):
    return cobs_decode(frame[:-1])


def reframe(body):
    return cobs_encode(body) + b"\x00"


def counts(dec):
    return {k: v for k, v in dec.counters.as_dict().items() if v and k != "bytes_in"}


def test_crc_check_value_and_bytewise_form():
    assert crc16(b"123456789") == 0x6F91          # CRC-16/MCRF4XX check value
    c = 0xFFFF
    for b in b"123456789":
        c = crc_accumulate(b, c)
    assert c == 0x6F91


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=700))
def test_cobs_round_trip_and_no_zero(data):
    enc = cobs_encode(data)
    assert b"\x00" not in enc
    assert cobs_decode(enc) == data
    assert len(enc) <= len(data) + len(data) // 254 + 1


def test_cobs_against_pypi_cobs():
    cobs = pytest.importorskip("cobs.cobs")
    r = random.Random(5)
    for n in list(range(0, 300)) + [507, 508, 509, 762]:
        data = bytes(r.choice([0, 0, 1, 255, r.randrange(256)]) for _ in range(n))
        assert cobs.decode(cobs_encode(data)) == data
        assert cobs_decode(cobs.encode(data)) == data


def test_cobs_decode_rejects_bad_encodings():
    with pytest.raises(CobsError, match="runs past"):
        cobs_decode(b"\x05\x01\x02")
    with pytest.raises(CobsError, match="zero byte"):
        cobs_decode(b"\x02\x00")
    with pytest.raises(CobsError, match="empty"):
        cobs_decode(b"")


@pytest.mark.parametrize("name", ALL)
def test_round_trip_every_message(name, rng):
    md = SCHEMA.message(name)
    for extreme in (False, True, False):
        fields = sample_fields(md, rng, extreme)
        seq = rng.randrange(256)
        frame = encode(name, seq=seq, **fields)
        assert frame.endswith(b"\x00") and b"\x00" not in frame[:-1]
        assert len(frame) <= SCHEMA.max_encoded_frame
        m = decode(frame)
        assert (m.name, m.id, m.seq) == (name, md.id, seq)
        for k, v in fields.items():
            got = m[k]
            if isinstance(v, list):
                assert got == pytest.approx(v, rel=1e-12, abs=1e-12)
            else:
                assert got == pytest.approx(v, rel=1e-12, abs=1e-12)
        assert encode_message(m) == frame       # the same bytes back


def test_scaled_fields_are_physical_units():
    f = encode("TELEMETRY", seq=1, time_ms=5, phi_deg=-12.34, phi_ref_deg=0, gyro_rate_dps=250.0,
               gyro_bias_dps=-0.123, delta_deg=30, delta_ref_deg=-30, motor_cmd=-0.5, critic_r=0.0123,
               loop_load_pct=37.5, status="ARMED", mode="BALANCE", faults=0, rx_rejected=0, overruns=0)
    body = body_of(f)
    phi_raw, = struct.unpack_from("<h", body, 2 + 4)
    assert phi_raw == -1234
    m = decode(f)
    assert m.phi_deg == pytest.approx(-12.34)
    assert m.loop_load_pct == 37.5 and m.status == 1 and m.mode == SCHEMA.enums["mode"]["BALANCE"]


def test_encode_errors_name_the_problem():
    with pytest.raises(ProtocolError, match="unknown message 'NOPE'"):
        encode("NOPE")
    with pytest.raises(ProtocolError, match="PARAM_SET.value is required"):
        encode("PARAM_SET", param_id=1)
    with pytest.raises(ProtocolError, match="has no field"):
        encode("PARAM_GET", param_id=1, bogus=2)
    with pytest.raises(ProtocolError, match="outside u8"):
        encode("PARAM_GET", param_id=256)
    with pytest.raises(ProtocolError, match="wire range"):
        encode("TELEMETRY", **{**sample_fields(SCHEMA.message("TELEMETRY"), random.Random(1)), "phi_deg": 400})
    with pytest.raises(ProtocolError, match="not one of"):
        encode("COMMAND", command="LAUNCH")
    with pytest.raises(ProtocolError, match="takes 3 values"):
        encode("HIL_SENSOR", tick=1, accel=[1, 2], temp=0, gyro=[0, 0, 0], encoder=0)
    with pytest.raises(ProtocolError, match="seq must be"):
        encode("HELLO", seq=300)
    # a non-finite float goes on the wire (the firmware must refuse it; tests need to send it)
    assert math.isnan(decode(encode("PARAM_SET", param_id=0, value=float("nan"))).value)


def _frames(rng, n=20):
    out = []
    for k in range(n):
        md = rng.choice(SCHEMA.messages)
        out.append(encode(md.name, seq=k, **sample_fields(md, rng)))
    return out


def test_every_single_byte_corruption_is_rejected(rng):
    frame = encode("PARAM_SET", seq=9, param_id=3, value=1.25)
    body = body_of(frame)
    for i in range(len(body)):
        for flip in (0x01, 0x80, 0xFF, 0x5A):
            bad = bytearray(body)
            bad[i] ^= flip
            dec = FrameDecoder()
            assert dec.feed(reframe(bytes(bad))) == []
            c = counts(dec)
            assert sum(c.values()) == 1, c           # exactly one counter
            if i > 0:                                # seq, payload or CRC byte: the CRC catches it
                assert c == {"crc_errors": 1}
    # a flipped byte in the encoded form (COBS structure) is rejected too, never delivered
    for i in range(len(frame) - 1):
        bad = bytearray(frame)
        bad[i] = (bad[i] + 1) & 0xFF or 1
        dec = FrameDecoder()
        assert dec.feed(bytes(bad)) == []
        assert dec.counters.rejected >= 1


def test_truncated_frames_are_bad_length_or_cobs():
    frame = encode("TELEMETRY", seq=1, **sample_fields(SCHEMA.message("TELEMETRY"), random.Random(2)))
    body = body_of(frame)
    for n in range(0, len(body)):
        dec = FrameDecoder()
        assert dec.feed(reframe(body[:n])) == []
        assert counts(dec) == {"bad_length": 1}
    for n in range(1, len(frame) - 1):                # cut on the wire, delimiter kept
        dec = FrameDecoder()
        assert dec.feed(frame[:n] + b"\x00") == []
        assert set(counts(dec)) <= {"cobs_errors", "bad_length", "unknown_id"} and dec.counters.rejected == 1


def test_wrong_payload_size_for_id_is_bad_length():
    body = body_of(encode("PARAM_GET", seq=0, param_id=2))
    dec = FrameDecoder()
    assert dec.feed(reframe(body[:3] + b"\x01" + body[3:])) == []
    assert counts(dec) == {"bad_length": 1}


def test_oversized_frames_are_counted_and_the_next_frame_survives():
    good = encode("ACK", seq=4, request_id=7, request_seq=3)
    dec = FrameDecoder()
    out = dec.feed(bytes(range(1, 200)) + b"\x00" + good)
    assert [m.name for m in out] == ["ACK"]
    assert counts(dec) == {"oversized": 1, "frames_ok": 1}
    # an endless frame fed in small pieces: buffered memory stays bounded, one oversized at its end
    dec = FrameDecoder()
    for _ in range(1000):
        dec.feed(b"\x07" * 50)
        assert len(dec._buf) <= dec.max_encoded
    assert dec.feed(b"\x00" + good)[0].name == "ACK"
    assert counts(dec) == {"oversized": 1, "frames_ok": 1}


def test_unknown_id_is_counted():
    body = bytes([200, 0, 1, 2, 3, 4])
    dec = FrameDecoder()
    assert dec.feed(reframe(body)) == []
    assert counts(dec) == {"unknown_id": 1}
    # a receiver restricted to some messages counts the others as unknown
    dec = FrameDecoder(accept=["HELLO"])
    assert dec.feed(encode("ACK", request_id=1, request_seq=1)) == []
    assert counts(dec) == {"unknown_id": 1}


def test_garbage_between_frames_does_not_lose_frames(rng):
    frames = _frames(rng, 40)
    stream = bytearray()
    for f in frames:
        stream += bytes(rng.randrange(1, 256) for _ in range(rng.randrange(0, 30))) + b"\x00"
        stream += f
    dec = FrameDecoder()
    out = dec.feed(bytes(stream))
    assert [m.seq for m in out] == list(range(40))
    assert dec.counters.frames_ok == 40 and dec.counters.seq_gaps == 0


def test_chunking_does_not_matter(rng):
    stream = b"".join(_frames(rng, 60)) + bytes(rng.randrange(256) for _ in range(500))
    whole = FrameDecoder()
    ref = whole.feed(stream)
    for chunk in (1, 2, 7, 64):
        dec = FrameDecoder()
        got = []
        for i in range(0, len(stream), chunk):
            got += dec.feed(stream[i:i + chunk])
        assert got == ref
        assert dec.counters.as_dict() == whole.counters.as_dict()


def test_sequence_gaps_are_counted():
    dec = FrameDecoder()
    seqs = [0, 1, 2, 5, 6, 10, 255, 0, 1]
    for s in seqs:
        dec.feed(encode("HELLO", seq=s))
    assert dec.counters.frames_ok == len(seqs)
    assert dec.counters.seq_gaps == 2 + 3 + 244
    dec.reset_seq()
    dec.feed(encode("HELLO", seq=100))
    assert dec.counters.seq_gaps == 249


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=400))
def test_random_bytes_never_crash_and_everything_is_accounted(data):
    dec = FrameDecoder()
    out = dec.feed(data + b"\x00")
    c = dec.counters
    assert len(out) == c.frames_ok
    n_frames = sum(1 for p in (data + b"\x00").split(b"\x00")[:-1] if p)
    assert c.frames_ok + c.rejected == n_frames


def test_param_ranges_from_schema():
    kp = SCHEMA.param("pid_kp")
    assert kp.default == 40.0 and kp.problem(40) is None
    assert SCHEMA.param("loop_rate_hz").problem(400)[0] == "OUT_OF_RANGE"
    assert SCHEMA.param("loop_rate_hz").problem(1000) is None
    assert SCHEMA.param("outer_decimation").problem(2.5)[0] == "NOT_INTEGER"
    assert kp.problem(float("inf"))[0] == "NOT_FINITE"
    assert kp.problem(-1)[0] == "OUT_OF_RANGE"
    assert SCHEMA.param(0) is kp
    from bikectl.protocol import SchemaError
    with pytest.raises(SchemaError, match="unknown parameter 'kp'"):
        SCHEMA.param("kp")


def test_reference_bench_defaults():
    p = {x.name: x.default for x in SCHEMA.params}
    assert (p["pid_kp"], p["pid_ki"], p["pid_kd"]) == (40.0, 0.001, 1.0)
    assert (p["critic_k1"], p["critic_k2"], p["eta"]) == (0.02, 0.3, 1.0)
    # the bike build runs at 1 kHz with the outer loop every 10 ticks: the reference's 10 ms outer period;
    # HIL runs (and the reference's FirmwareTwin) keep 500 Hz, set explicitly (hil_sim.hil.runner)
    assert (p["loop_rate_hz"], p["outer_decimation"], p["telemetry_divider"]) == (1000, 10, 10)
    from hil_sim.control import fuzzy
    from hil_sim.loop import ControllerConfig
    cfg = ControllerConfig().resolved("motor")
    assert (cfg.pid_kp, cfg.pid_ki, cfg.pid_kd, cfg.k1, cfg.k2, cfg.eta) == (40.0, 0.001, 1.0, 0.02, 0.3, 1.0)
    # the accelerometer-roll compensation's parameters: the bench's 10 km/h and the paper bike's IMU height
    from hil_sim.bikes import get_bike
    assert p["speed_mps"] == pytest.approx(10 / 3.6, abs=1e-3) and p["imu_height_m"] == get_bike("paper").imu_height_m
    assert p["delta_max"] == cfg.delta_max_rad
    assert p["outer_decimation"] / p["loop_rate_hz"] == pytest.approx(cfg.outer_period_s)
    from hil_sim.hil.runner import HIL_LOOP_RATE_HZ
    assert 1.0 / cfg.loop_period_s == HIL_LOOP_RATE_HZ
    e, de = fuzzy.DEFAULT_E_MEMBERSHIP, fuzzy.DEFAULT_DE_MEMBERSHIP
    assert (p["mf_e_centre"], p["mf_e_slope"], p["mf_e_sigma"]) == (e.centre, e.slope, e.sigma)
    assert (p["mf_de_centre"], p["mf_de_slope"], p["mf_de_sigma"]) == (de.centre, de.slope, de.sigma)
