"""COBS framing (Cheshire & Baker 1999): a frame never contains 0x00, so 0x00 ends every frame.

Encoding adds one byte per 254 bytes of content (plus one); a receiver that starts in the middle of a
stream resynchronizes at the next 0x00. Transport-independent: bytes in, bytes out.
"""
from __future__ import annotations

from ..errors import BikectlError


class CobsError(BikectlError):
    """A byte string that is not a valid COBS encoding."""


def cobs_encode(data) -> bytes:
    """COBS-encode `data` (no delimiter appended).

    Each zero-free run becomes a block [len + 1][run]; a run of 254 bytes becomes a full block 0xFF that
    implies no zero. Frames here are far below 254 bytes, so the output is the same as MAVLink-era
    PacketSerial and the firmware's encoder (link.cpp) byte for byte."""
    out = bytearray()
    for part in bytes(data).split(b"\x00"):
        while len(part) >= 254:
            out.append(0xFF)
            out += part[:254]
            part = part[254:]
        out.append(len(part) + 1)
        out += part
    return bytes(out)


def cobs_decode(enc) -> bytes:
    """Decode one COBS frame (without its delimiter); raises CobsError on a malformed encoding."""
    enc = bytes(enc)
    n = len(enc)
    if n == 0:
        raise CobsError("empty COBS frame")
    if b"\x00" in enc:
        raise CobsError("zero byte inside a COBS frame")
    out = bytearray()
    i = 0
    while i < n:
        code = enc[i]
        j = i + code
        if j > n:
            raise CobsError(f"COBS block at offset {i} runs past the end of the frame ({code - 1} > {n - i - 1} bytes)")
        out += enc[i + 1:j]
        if j < n and code != 0xFF:
            out.append(0)
        i = j
    return bytes(out)
