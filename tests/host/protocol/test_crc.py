"""crc16 (through binascii.crc_hqx on bit-reversed bytes) is the table form and MAVLink's bytewise form."""
import random

from bikectl.protocol.crc import CRC_INIT, crc16, crc16_table, crc_accumulate


def test_check_value_and_the_three_forms_agree():
    assert crc16(b"123456789") == crc16_table(b"123456789") == 0x6F91
    rng = random.Random(7)
    for n in list(range(0, 40)) + [255, 1000]:
        data = bytes(rng.randrange(256) for _ in range(n))
        init = rng.choice([CRC_INIT, 0, rng.randrange(0x10000)])
        slow = init
        for b in data:
            slow = crc_accumulate(b, slow)
        assert crc16(data, init) == crc16_table(data, init) == slow
        assert crc16(bytearray(data), init) == crc16(memoryview(data), init) == crc16(tuple(data), init)
