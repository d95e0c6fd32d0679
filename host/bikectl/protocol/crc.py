"""CRC-16/MCRF4XX (MAVLink's "X.25" CRC): poly 0x1021 reflected (0x8408), init 0xFFFF, no final xor.

Check value: crc16(b"123456789") == 0x6F91. The firmware computes the same bytewise form
(firmware/src/proto/link.cpp, MAVLink's crc_accumulate); the host uses a 256-entry table for speed.
"""
from __future__ import annotations

import binascii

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


def crc16_table(data, crc: int = CRC_INIT) -> int:
    """CRC-16/MCRF4XX of `data` by the 256-entry table, a byte at a time (the readable form; crc16 is it)."""
    t = _TABLE
    for b in data:
        crc = (crc >> 8) ^ t[(crc ^ b) & 0xFF]
    return crc


_REFLECT8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))


def _reflect16(x: int) -> int:
    return _REFLECT8[x & 0xFF] << 8 | _REFLECT8[x >> 8]


def crc16(data, crc: int = CRC_INIT) -> int:
    """CRC-16/MCRF4XX of `data` (bytes-like), continuing from `crc`.

    In C through binascii.crc_hqx, the same polynomial unreflected (XMODEM's): a reflected CRC is the
    unreflected one over the bit-reversed bytes from the bit-reversed register, bit-reversed back. The HIL
    loop checks two frames a tick; crc16_table is the same function a byte at a time (tested equal)."""
    return _reflect16(binascii.crc_hqx(bytes(data).translate(_REFLECT8), _reflect16(crc)))
