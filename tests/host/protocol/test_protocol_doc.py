"""A peer implementation from docs/protocol.md alone: the CRC's parameters and check value, and every
message's CRC extra, recomputed from the page's text (its prose rule and its generated tables), without
bikectl.protocol. Fails when the page stops saying enough to get the extras right."""
import re
from pathlib import Path

import pytest

DOC = (Path(__file__).resolve().parents[3] / "docs" / "protocol.md").read_text()


def _crc_from_doc():
    """CRC-16 built from the parameters the page states (reflected polynomial, init), checked against the
    page's check value."""
    m = re.search(r"polynomial 0x[0-9A-Fa-f]+ reflected = 0x([0-9A-Fa-f]+), init 0x([0-9A-Fa-f]+), no final xor", DOC)
    assert m, "docs/protocol.md no longer states the CRC's reflected polynomial and init"
    poly, init = int(m.group(1), 16), int(m.group(2), 16)

    def crc(data: bytes) -> int:
        c = init
        for b in data:
            c ^= b
            for _ in range(8):
                c = (c >> 1) ^ poly if c & 1 else c >> 1
        return c

    check = re.search(r'crc\("123456789"\) = 0x([0-9A-Fa-f]+)', DOC)
    assert check and crc(b"123456789") == int(check.group(1), 16)
    return crc


def _messages_from_doc():
    """[(name, stated extra, [(type, name, count, scale text or None)])] from the generated tables."""
    out = []
    for sec in re.finditer(r"^#### (\w+) \(id \d+, CRC extra (\d+)\)\n(.*?)(?=^####|^### )", DOC, re.M | re.S):
        fields = []
        for row in re.finditer(r"^\| \d+ \| `(\w+)` \| (\w+)(?:\[(\d+)\])? \| ([^|]*) \|", sec.group(3), re.M):
            scale = row.group(4).strip() or None
            fields.append((row.group(2), row.group(1), int(row.group(3) or 1), scale))
        out.append((sec.group(1), int(sec.group(2)), fields))
    return out


def extra_text(name, fields) -> bytes:
    """The page's rule: `NAME type name [*scale] ...`, each item followed by a space, then the array lengths."""
    text = name + " "
    for ftype, fname, _, scale in fields:
        text += f"{ftype} {fname} " + (f"*{scale} " if scale else "")
    return text.encode("ascii") + bytes(count for _, _, count, _ in fields if count > 1)


def fold(c: int) -> int:
    return (c & 0xFF) ^ (c >> 8)


def test_the_page_lists_every_message_with_its_fields():
    msgs = _messages_from_doc()
    assert len(msgs) >= 17
    tel = dict((n, f) for n, _, f in msgs)["TELEMETRY"]
    assert ("i16", "phi_deg", 1, "0.01") in tel and ("u8", "loop_load_pct", 1, "0.5") in tel


@pytest.mark.parametrize("name,extra,fields", _messages_from_doc(), ids=lambda v: v if isinstance(v, str) else "")
def test_crc_extra_recomputed_from_the_page(name, extra, fields):
    assert fold(_crc_from_doc()(extra_text(name, fields))) == extra


def test_worked_examples_are_what_the_rule_gives():
    """The prose's examples (TELEMETRY's full text, CONSEQUENTS, an empty message) agree with the rule
    applied to the tables, and with the CRC values the prose gives."""
    crc = _crc_from_doc()
    msgs = {n: f for n, _, f in _messages_from_doc()}
    prose = DOC.split("<!-- BEGIN GENERATED TABLES")[0]
    for name in ("TELEMETRY", "CONSEQUENTS", "PARAM_SAVE"):
        m = re.search(rf"`({name}(?:\s[^`]*)?\s)`(?:\s+and\s+the\s+byte\s+(\d+))?,\s+c\s+=\s+0x([0-9A-F]{{4}}),"
                      rf"\s+extra\s+(?:0x..\s+\^\s+0x..\s+=\s+)?(\d+)", prose)
        assert m, f"the worked example of {name} is gone from docs/protocol.md"
        text = re.sub(r"\s+", " ", m.group(1)).encode() + (bytes([int(m.group(2))]) if m.group(2) else b"")
        assert text == extra_text(name, msgs[name])
        assert crc(text) == int(m.group(3), 16) and fold(crc(text)) == int(m.group(4))
