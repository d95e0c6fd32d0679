"""The firmware's link code (firmware/src/proto/link.cpp) built for the host with g++ and ASan + UBSan:
byte-for-byte agreement with the Python codec both ways, and a bounded fuzz in which it must never
crash, must reject and count every bad frame exactly as the host decoder does, and never deliver one.

The harness is generated here from the schema, so it uses the typed structs by their schema names: a
header that drifted from the schema would not compile."""
import random
import shutil
import struct
import subprocess
import time
from pathlib import Path

import pytest

from bikectl.protocol import SCHEMA, FrameDecoder, cobs_decode, cobs_encode, encode
from bikectl.protocol.schema import example_fields

REPO = Path(__file__).resolve().parents[2]
PROTO = REPO / "firmware" / "src" / "proto"
TO_FW = [m for m in SCHEMA.messages if m.direction == "to_fw"]
FROM_FW = [m for m in SCHEMA.messages if m.direction == "from_fw"]
COUNTERS = ("frames_ok", "cobs_errors", "crc_errors", "bad_length", "unknown_id", "oversized", "seq_gaps")

_CTYPE = {"u8": "uint8_t", "i8": "int8_t", "u16": "uint16_t", "i16": "int16_t", "u32": "uint32_t",
          "i32": "int32_t", "f32": "float"}


def harness_source() -> str:
    L = ['#include "link.h"', "#include <stdio.h>", "#include <stdlib.h>", "#include <string.h>", ""]
    L.append("static void print_msg(const ProtoMsg* m, void*) {")
    L.append('    printf("M %u %u", m->id, m->seq);')
    L.append("    switch (m->id) {")
    for m in SCHEMA.messages:
        lo = m.name.lower()
        L.append(f"#if PROTO_RX_{m.name}")
        L.append(f"    case {m.id}: {{")
        for f in m.fields:
            ref = f"m->u.{lo}.{f.name}"
            for i in range(f.count):
                r = f"{ref}[{i}]" if f.count > 1 else ref
                if f.type == "f32":
                    L.append(f'        printf(" %.9g", (double){r});')
                else:
                    L.append(f'        printf(" %lld", (long long){r});')
        L.append("        break; }")
        L.append("#endif")
    L.append("    default: printf(\" ?\"); break;")
    L.append("    }")
    L.append('    printf("\\n");')
    L.append("}")
    L.append("")
    L.append("static int encode_line(unsigned id, unsigned seq) {")
    L.append("    uint8_t out[PROTO_TX_MAX_ENCODED + 1]; uint8_t n = 0; double v;")
    L.append("    switch (id) {")
    for m in SCHEMA.messages:
        lo = m.name.lower()
        s = "Proto" + "".join(w.capitalize() for w in m.name.lower().split("_"))
        L.append(f"#if PROTO_TX_{m.name}")
        L.append(f"    case {m.id}: {{ {s} s; memset(&s, 0, sizeof s);")
        for f in m.fields:
            for i in range(f.count):
                r = f"s.{f.name}[{i}]" if f.count > 1 else f"s.{f.name}"
                L.append(f'        if (scanf("%lf", &v) != 1) {{ return 1; }}')
                L.append(f'        {r} = ({_CTYPE[f.type]})v;')
        L.append("        n = proto_encode_frame((uint8_t)id, (uint8_t)seq, &s, out, sizeof out); break; }")
        L.append("#endif")
    L.append("    default: n = proto_encode_frame((uint8_t)id, (uint8_t)seq, out, out, sizeof out); break;")
    L.append("    }")
    L.append('    printf("E");')
    L.append('    for (uint8_t i = 0; i < n; i++) printf(" %02x", out[i]);')
    L.append('    printf("\\n");')
    L.append("    return 0;")
    L.append("}")
    L.append("")
    L.append("""int main(int argc, char** argv) {
    if (argc > 1 && strcmp(argv[1], "encode") == 0) {
        unsigned id, seq;
        while (scanf("%u %u", &id, &seq) == 2)
            if (encode_line(id, seq)) return 2;
        return 0;
    }
    // decode: bytes from stdin, in chunks of argv[2] bytes (1: one byte at a time, as from the UART)
    ProtoReceiver rx(print_msg, 0);
    static uint8_t buf[1 << 16];
    size_t n;
    int chunk = argc > 2 ? atoi(argv[2]) : 1;
    while ((n = fread(buf, 1, sizeof buf, stdin)) > 0) {
        for (size_t i = 0; i < n; i += (size_t)chunk) {
            size_t k = n - i < (size_t)chunk ? n - i : (size_t)chunk;
            if (k == 1) rx.feed(buf[i]); else rx.feed(buf + i, (uint16_t)k);
        }
    }
    const ProtoCounters& c = rx.counters();
    printf("C %u %u %u %u %u %u %u %u\\n", c.frames_ok, c.cobs_errors, c.crc_errors, c.bad_length,
           c.unknown_id, c.oversized, c.seq_gaps, rx.rejected());
    return 0;
}""")
    return "\n".join(L) + "\n"


def _build(tmp, all_directions: bool) -> Path:
    if shutil.which("g++") is None:
        pytest.fail("g++ is needed to build the firmware's link code for the host")
    src = tmp / "harness.cpp"
    src.write_text(harness_source())
    exe = tmp / ("harness_all" if all_directions else "harness_fw")
    cmd = ["g++", "-std=gnu++11", "-O1", "-g", "-Wall", "-Wextra", "-Werror", "-fsanitize=address,undefined",
           "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", f"-DPROTO_ALL_DIRECTIONS={int(all_directions)}",
           "-I", str(PROTO), str(src), str(PROTO / "link.cpp"), "-o", str(exe)]
    subprocess.run(cmd, check=True)
    return exe


@pytest.fixture(scope="module")
def harness(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("link_fw"), False)


@pytest.fixture(scope="module")
def harness_all(tmp_path_factory):
    return _build(tmp_path_factory.mktemp("link_all"), True)


def run_decode(exe, data: bytes, chunk: int = 1):
    r = subprocess.run([str(exe), "decode", str(chunk)], input=data, capture_output=True, timeout=60)
    assert r.returncode == 0, r.stderr.decode()[-3000:]
    msgs, counters = [], None
    for line in r.stdout.decode().splitlines():
        parts = line.split()
        if parts[0] == "M":
            msgs.append((int(parts[1]), int(parts[2]), [float(x) for x in parts[3:]]))
        elif parts[0] == "C":
            counters = dict(zip(COUNTERS + ("rejected",), map(int, parts[1:])))
    return msgs, counters


def flat(md, fields):
    out = []
    for f in md.fields:
        v = fields[f.name]
        vals = v if f.count > 1 else [v]
        for x in vals:
            out.append(float(round(x / f.scale)) if f.scale is not None else float(x))
    return out


def python_view(data: bytes, accept):
    dec = FrameDecoder(accept=[m.name for m in accept])
    msgs = dec.feed(data)
    view = [(m.id, m.seq, flat(SCHEMA.by_id[m.id], m.fields)) for m in msgs]
    c = dec.counters.as_dict()
    return view, {k: c[k] & 0xFFFF for k in COUNTERS}


def test_python_frames_decode_identically_in_the_firmware(harness):
    rng = random.Random(11)
    frames, expect = [], []
    for k in range(200):
        md = TO_FW[k % len(TO_FW)]
        f = example_fields(md, rng, extreme=k % 3 == 0)
        frames.append(encode(md.name, seq=k & 0xFF, **f))
        expect.append((md.id, k & 0xFF, flat(md, f)))
    msgs, c = run_decode(harness, b"".join(frames))
    assert [(i, s) for i, s, _ in msgs] == [(i, s) for i, s, _ in expect]
    for (_, _, got), (_, _, want) in zip(msgs, expect):
        assert got == pytest.approx(want, rel=1e-7)
    assert c["frames_ok"] == 200 and c["rejected"] == 0 and c["seq_gaps"] == 0


def _encode_with_harness(exe, cases):
    lines = []
    for md, seq, fields in cases:
        vals = " ".join(repr(v) for v in flat(md, fields))
        lines.append(f"{md.id} {seq} {vals}")
    r = subprocess.run([str(exe), "encode"], input="\n".join(lines) + "\n", capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr[-3000:]
    return [bytes.fromhex("".join(line.split()[1:])) for line in r.stdout.splitlines()]


def test_firmware_frames_are_the_python_encoders_bytes(harness):
    rng = random.Random(12)
    cases = [(md, (7 * k) & 0xFF, example_fields(md, rng, extreme=k % 4 == 0))
             for k, md in enumerate(FROM_FW * 20)]
    got = _encode_with_harness(harness, cases)
    assert got == [encode(md.name, seq=seq, **f) for md, seq, f in cases]
    # the firmware side does not encode what only the host sends
    assert _encode_with_harness(harness, [(TO_FW[0], 0, example_fields(TO_FW[0], rng))]) == [b""]


def test_all_directions_build_round_trips_every_message(harness_all):
    rng = random.Random(13)
    cases = [(md, k & 0xFF, example_fields(md, rng, extreme=k % 2 == 0)) for k, md in enumerate(SCHEMA.messages * 6)]
    frames = _encode_with_harness(harness_all, cases)
    assert frames == [encode(md.name, seq=s, **f) for md, s, f in cases]
    msgs, c = run_decode(harness_all, b"".join(frames))
    assert len(msgs) == len(cases) and c["rejected"] == 0
    for (i, s, got), (md, seq, f) in zip(msgs, cases):
        assert (i, s) == (md.id, seq) and got == pytest.approx(flat(md, f), rel=1e-7)


def test_every_single_byte_corruption_is_rejected_and_never_delivered(harness):
    rng = random.Random(14)
    stream = bytearray()
    n_bad = 0
    for md in TO_FW:
        body = cobs_decode(encode(md.name, seq=3, **example_fields(md, rng))[:-1])
        for i in range(len(body)):
            bad = bytearray(body)
            bad[i] ^= 1 << rng.randrange(8)
            stream += cobs_encode(bytes(bad)) + b"\x00"
            n_bad += 1
    msgs, c = run_decode(harness, bytes(stream))
    assert msgs == []
    assert c["frames_ok"] == 0 and c["rejected"] == n_bad
    assert c == {**python_view(bytes(stream), TO_FW)[1], "rejected": n_bad}


def _mutants(rng, n):
    """Streams of good, corrupted, truncated, oversized, foreign (host-bound) and garbage frames."""
    out = bytearray()
    for _ in range(n):
        kind = rng.randrange(8)
        md = rng.choice(SCHEMA.messages)
        frame = encode(md.name, seq=rng.randrange(256), **example_fields(md, rng))
        body = bytearray(cobs_decode(frame[:-1]))
        if kind == 0:
            out += frame
        elif kind == 1:                               # flipped bytes
            for _ in range(rng.randint(1, 4)):
                body[rng.randrange(len(body))] ^= rng.randrange(1, 256)
            out += cobs_encode(bytes(body)) + b"\x00"
        elif kind == 2:                               # truncated, decoded or on the wire
            cut = rng.randrange(len(frame) - 1)
            out += (cobs_encode(bytes(body[:cut])) + b"\x00") if rng.random() < 0.5 else frame[:cut] + b"\x00"
        elif kind == 3:                               # oversized: padded payload or a long run
            out += cobs_encode(bytes(body) + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80)))) + b"\x00"
        elif kind == 4:                               # random garbage, zeros included
            out += bytes(rng.randrange(256) for _ in range(rng.randrange(1, 120)))
        elif kind == 5:                               # unknown id
            body[0] = rng.choice([0, 99, 200, 255])
            out += cobs_encode(bytes(body)) + b"\x00"
        elif kind == 6:                               # a frame with its delimiter lost: runs into the next
            out += frame[:-1]
        else:                                         # repeated delimiters (resync)
            out += b"\x00" * rng.randrange(1, 4)
    return bytes(out)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fuzzed_streams_agree_with_the_host_decoder(harness, seed):
    rng = random.Random(seed)
    data = _mutants(rng, 3000)
    want_msgs, want_c = python_view(data, TO_FW)
    for chunk in (1, 61):
        msgs, c = run_decode(harness, data, chunk)
        assert [(i, s) for i, s, _ in msgs] == [(i, s) for i, s, _ in want_msgs]
        for (_, _, got), (_, _, want) in zip(msgs, want_msgs):
            assert got == pytest.approx(want, rel=1e-7, nan_ok=True)
        assert {k: c[k] for k in COUNTERS} == want_c
        # every delivered frame was a valid, unmodified to-firmware frame of the stream
        assert all(i in {m.id for m in TO_FW} for i, _, _ in msgs)


def test_random_bytes_for_a_few_seconds_never_crash(harness):
    """Bounded fuzz: about 3 s of random bytes (several MB) through the sanitized parser."""
    rng = random.Random(99)
    t_end = time.monotonic() + 3.0
    total = 0
    while time.monotonic() < t_end:
        data = rng.randbytes(1 << 20) if hasattr(rng, "randbytes") else bytes(rng.getrandbits(8) for _ in range(1 << 20))
        # thin the zeros out sometimes, so long frames and COBS runs happen too
        if rng.random() < 0.5:
            data = data.replace(b"\x00", b"\x01", rng.randrange(len(data)))
        msgs, c = run_decode(harness, data, rng.choice([1, 7, 4096]))
        want_msgs, want_c = python_view(data, TO_FW)
        assert {k: c[k] for k in COUNTERS} == want_c
        assert len(msgs) == len(want_msgs)
        total += len(data)
    assert total >= 1 << 20


def test_parameter_checks_match_the_schema(tmp_path):
    """proto_param_check against ParamDef.problem on edge values of every parameter."""
    src = tmp_path / "p.cpp"
    src.write_text('#include "link.h"\n#include <stdio.h>\n#include <stdlib.h>\n'
                   'int main() { unsigned id, armed; double v;\n'
                   '  while (scanf("%u %u %lf", &id, &armed, &v) == 3)\n'
                   '    printf("%u\\n", proto_param_check((uint8_t)id, (float)v, armed != 0));\n'
                   '  printf("D");\n  for (unsigned i = 0; i <= PROTO_PARAM_COUNT; i++) printf(" %.9g", (double)proto_param_default((uint8_t)i));\n'
                   '  printf("\\n"); return 0; }\n')
    exe = tmp_path / "p"
    subprocess.run(["g++", "-std=gnu++11", "-Wall", "-Wextra", "-Werror", "-fsanitize=address,undefined",
                    "-fno-sanitize-recover=all", "-I", str(PROTO), str(src), str(PROTO / "link.cpp"), "-o", str(exe)],
                   check=True)
    cases = []
    for p in SCHEMA.params:
        span = p.max - p.min
        for v in (p.default, p.min, p.max, p.min - max(1.0, span), p.max + 1.0, p.min + 0.5, float("nan"),
                  float("inf"), -1e30, 1e30) + tuple(p.allowed) + ((p.allowed[0] + 1,) if p.allowed else ()):
            for armed in (0, 1):
                cases.append((p, armed, v))
    cases.append((None, 0, 1.0))
    text = "\n".join(f"{p.id if p else len(SCHEMA.params)} {a} {v!r}" for p, a, v in cases) + "\n"
    r = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=True)
    lines = r.stdout.splitlines()
    codes = SCHEMA.enums["error"]
    for (p, armed, v), got in zip(cases, lines):
        if p is None:
            assert int(got) == codes["UNKNOWN_PARAM"]
            continue
        v32 = struct.unpack("<f", struct.pack("<f", v))[0] if abs(v) < 3e38 or v != v else v
        prob = p.problem(v32)
        want = codes[prob[0]] if prob else (codes["BAD_STATE"] if armed and not p.live else 0)
        assert int(got) == want, (p.name, armed, v)
    defaults = [float(x) for x in lines[-1].split()[1:]]
    assert defaults[:-1] == pytest.approx([p.default for p in SCHEMA.params], rel=1e-7)
    assert defaults[-1] == 0.0


# ---------------------------------------------------------------- the whole command path, sanitized
HOST_HAL = REPO / "tests" / "firmware" / "fixtures" / "host_hal"


def firmware_host_sources(root: Path = REPO):
    """The bike firmware's application, link and core sources as the host builds them: everything but the
    AVR's hal_avr.cpp and main.cpp (hal_host.cpp stands in) and the core's C API for hil_sim."""
    src = root / "firmware" / "src"
    return ([p for p in sorted(src.glob("*.cpp")) if p.name not in ("hal_avr.cpp", "main.cpp")]
            + [src / "proto" / "link.cpp"]
            + [p for p in sorted((root / "firmware" / "core").glob("*.cpp")) if p.name != "core_api.cpp"])


def build_firmware_on_host(out: Path, root: Path = REPO, hil: bool = False) -> Path:
    """The whole firmware (the bike build, or with hil the HIL build) with hal_host.cpp and fuzz_main.cpp,
    under ASan and UBSan (float to integer conversions out of range included: gcc's -fsanitize=undefined
    leaves them out). UBSan does not see a read of an unwritten variable (that needs clang's MSan): the
    virtual UNO's tests pin those answers (test_firmware_limits.py)."""
    cmd = ["g++", "-std=gnu++11", "-O1", "-g", "-Wall", "-Wextra", "-Wno-implicit-fallthrough", "-Werror",
           "-fsanitize=address,undefined,float-cast-overflow", "-fno-sanitize-recover=all",
           "-fno-omit-frame-pointer", f"-DBIKE_HIL={int(hil)}", "-I", str(HOST_HAL), "-I", str(root / "firmware" / "src"),
           "-I", str(root / "firmware" / "src" / "proto"), "-I", str(root / "firmware" / "core"),
           *map(str, firmware_host_sources(root)), str(HOST_HAL / "hal_host.cpp"), str(HOST_HAL / "fuzz_main.cpp"),
           "-o", str(out), "-lm"]
    subprocess.run(cmd, check=True)
    return out


@pytest.fixture(scope="module")
def whole_firmware(tmp_path_factory):
    return build_firmware_on_host(tmp_path_factory.mktemp("fw_host") / "fw_fuzz")


@pytest.fixture(scope="module")
def whole_hil_firmware(tmp_path_factory):
    return build_firmware_on_host(tmp_path_factory.mktemp("fw_host_hil") / "fw_fuzz_hil", hil=True)


def run_whole(exe, data: bytes):
    r = subprocess.run([str(exe)], input=data, capture_output=True, timeout=600)
    head, _, tx = r.stdout.partition(b"\n")
    return r.returncode, r.stderr.decode(errors="replace"), head.decode(), tx


@pytest.mark.parametrize("build,seed", [("uno", 1), ("uno", 2), ("uno_hil", 3)])
def test_the_whole_command_path_under_sanitizers(whole_firmware, whole_hil_firmware, build, seed):
    """Structure-aware frames of every host -> firmware message (valid CRCs, random and adversarial payloads:
    NaN, infinities, FLT_MAX, huge finite values, every parameter's bounds and neighbours; no ARM, no
    REBOOT) and frames the parser must reject, through the firmware's whole receive and command path (in
    the HIL build every HIL_SENSOR, random sensor words included, runs a control step): no sanitizer
    report, never armed, the motor never driven, every parameter in range after every frame
    (fuzz_main.cpp), the rejections counted exactly, every reply a valid frame."""
    from bikectl.protocol.fuzz import FrameFuzzer
    fz = FrameFuzzer(random.Random(seed))
    chunks = [fz.next(2) for _ in range(20000)]
    data = b"".join(c.data for c in chunks)
    rc, err, head, tx = run_whole(whole_firmware if build == "uno" else whole_hil_firmware, data)
    assert rc == 0, err[-3000:]
    _, rejected, overflows, tx_len = head.split()
    assert int(rejected) == fz.bad % 65536 and int(overflows) == 0
    assert all(n > 100 for n in fz.sent.values()), fz.sent          # every message, many times
    dec = FrameDecoder(accept=[m.name for m in FROM_FW])
    replies = dec.feed(tx)
    assert len(tx) == int(tx_len) and dec.counters.rejected == 0
    names = {m.name for m in replies}
    assert {"VERSION", "PARAM_VALUE", "ACK", "ERROR", "CONSEQUENTS", "FAULT_COUNTS", "TELEMETRY"} <= names
    if build == "uno_hil":
        assert "HIL_ACTUATOR" in names


def test_set_mode_out_of_range_in_balance_is_refused_on_the_host_build(whole_firmware):
    """Issue 15 item 2 on the sanitized host build: BALANCE with a ref_deg beyond 5.7e31 or a huge freq_hz
    (a float to uint32 conversion out of range before the fix) answers ERROR BAD_ARGUMENT."""
    frames = b"".join(encode("COMMAND", seq=i, command="SET_MODE", mode="BALANCE", **kw)
                      for i, kw in enumerate([dict(ref_deg=1e35), dict(freq_hz=1e35), dict(amplitude_deg=-1e35)]))
    rc, err, head, tx = run_whole(whole_firmware, frames)
    assert rc == 0, err[-3000:]
    errs = [m for m in FrameDecoder().feed(tx) if m.name == "ERROR"]
    assert [(m.code, m.detail) for m in errs] == [(SCHEMA.enums["error"]["BAD_ARGUMENT"], d) for d in (3, 5, 4)]
