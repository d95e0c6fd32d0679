"""CRC-16/MCRF4XX (MAVLink's "X.25" CRC): poly 0x1021 reflected (0x8408), init 0xFFFF, no final xor.

Check value: crc16(b"123456789") == 0x6F91. The firmware computes the same bytewise form
(firmware/src/proto/link.cpp, MAVLink's crc_accumulate); the host uses a 256-entry table for speed.
"""
from __future__ import annotations

CRC_INIT = 0xFFFF


def crc_accumulate(byte: int, crc: int) -> int:
    """One byte into the CRC, MAVLink's table-free form (what the firmware runs)."""
    tmp = (byte ^ crc) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


def _table():
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        table.append(c)
    return tuple(table)


_TABLE = _table()


def crc16(data, crc: int = CRC_INIT) -> int:
    """CRC-16/MCRF4XX of `data` (bytes-like), continuing from `crc`."""
    t = _TABLE
    for b in data:
        crc = (crc >> 8) ^ t[(crc ^ b) & 0xFF]
    return crc
