import copy
import subprocess
import sys

import pytest

from bikectl.protocol import SchemaError
from bikectl.protocol.gen_firmware import HEADER_PATH, generate
from bikectl.protocol.schema import SCHEMA_PATH, crc_extra, load_schema, parse_schema

try:
    import tomllib
except ModuleNotFoundError:
    import tomli as tomllib


def raw_doc():
    with open(SCHEMA_PATH, "rb") as fh:
        return tomllib.load(fh)


def test_committed_header_matches_the_schema():
    """Drift check: regenerate and compare with the committed firmware header."""
    assert HEADER_PATH.read_text() == generate(load_schema()), \
        "firmware/src/proto/protocol_gen.h is stale: run python -m bikectl.protocol.gen_firmware"


def test_check_mode_exit_codes(tmp_path):
    out = tmp_path / "p.h"
    cmd = [sys.executable, "-m", "bikectl.protocol.gen_firmware", "--out", str(out)]
    assert subprocess.run(cmd + ["--check"], capture_output=True).returncode == 1
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    r = subprocess.run(cmd + ["--check"], capture_output=True, text=True)
    assert r.returncode == 0 and "up to date" in r.stdout


def test_header_compiles_as_gnu11_and_for_avr(tmp_path):
    src = tmp_path / "t.cpp"
    src.write_text('#include "protocol_gen.h"\nint main() { ProtoMsg m; m.id = PROTO_ID_HELLO; return m.id - 1; }\n')
    inc = str(HEADER_PATH.parent)
    subprocess.run(["g++", "-std=gnu++11", "-Wall", "-Wextra", "-Werror", "-I", inc, str(src), "-o",
                    str(tmp_path / "t")], check=True)
    subprocess.run(["avr-g++", "-std=gnu++11", "-mmcu=atmega328p", "-Os", "-Wall", "-Wextra", "-Werror", "-I", inc,
                    "-c", str(src), "-o", str(tmp_path / "t.o")], check=True)


def test_hash_and_crc_extra_follow_the_layout():
    base = parse_schema(raw_doc())
    doc = raw_doc()
    tel = next(m for m in doc["message"] if m["name"] == "TELEMETRY")
    tel["fields"][1]["scale"] = 0.02                      # same bytes, different meaning
    changed = parse_schema(doc)
    assert changed.schema_hash != base.schema_hash
    assert changed.message("TELEMETRY").crc_extra != base.message("TELEMETRY").crc_extra
    doc = raw_doc()
    doc["message"][0]["description"] = "prose only"       # prose does not change compatibility
    assert parse_schema(doc).schema_hash == base.schema_hash
    doc = raw_doc()
    doc["param"][0]["default"] = 41.0
    assert parse_schema(doc).schema_hash != base.schema_hash


def _broken(mutate):
    doc = raw_doc()
    mutate(doc)
    return doc


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["message"][1].update(id=1), "unique"),
    (lambda d: d["message"][0]["fields"][0].update(type="u64"), "unknown type"),
    (lambda d: d["message"][0]["fields"][0].update(name="seq"), "lower_snake_case and not one of"),
    (lambda d: d["message"][0].update(direction="both"), "direction"),
    (lambda d: d["message"][4]["fields"][1].update(count=20), "max_encoded_frame"),
    (lambda d: d["param"][1].update(id=7), "out of order"),
    (lambda d: d["param"][0].update(default=5000.0), "default refused"),
    (lambda d: d["param"][14].update(default=400), "default refused"),
    (lambda d: d["message"][2]["fields"][1].update(enum="nope"), "unknown enum"),
    (lambda d: d["message"][2]["fields"][1].update(scale=-1), "scale must be"),
])
def test_schema_errors_are_clear(mutate, match):
    with pytest.raises(SchemaError, match=match):
        parse_schema(_broken(mutate))


def test_bad_schema_file(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text("[protocol\n")
    with pytest.raises(SchemaError, match="not valid TOML"):
        load_schema(p)
    with pytest.raises(SchemaError, match="cannot read"):
        load_schema(tmp_path / "missing.toml")


def test_crc_extra_matches_mavlink_construction():
    # MAVLink: crc over "NAME " + "type name " per field (+ array lengths); extra = low ^ high byte
    from bikectl.protocol.crc import crc16
    s = load_schema()
    md = s.message("ACK")
    c = crc16(b"ACK u8 request_id u8 request_seq ")
    assert crc_extra("ACK", md.fields) == (c & 0xFF) ^ (c >> 8) == md.crc_extra


def test_docs_tables_match_the_schema():
    from bikectl.protocol.gen_firmware import DOC_PATH, update_doc
    text = DOC_PATH.read_text()
    assert text == update_doc(text, load_schema()), \
        "docs/protocol.md's tables are stale: run python -m bikectl.protocol.gen_firmware --docs"
    for m in load_schema().messages:
        assert f"`{m.name}`" in text
