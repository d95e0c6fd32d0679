"""Parameters in EEPROM and the time their messages take, on the virtual UNO's simulated-time serial channel
(deterministic to the cycle; the vuno's EEPROM takes the datasheet's 3.4 ms per byte): an image with a good
CRC but a value the schema refuses is refused whole; a reset at any point of PARAM_SAVE never boots a mix of
the old and the new values; PARAM_LOAD_DEFAULTS and PARAM_SAVE stall the receiver for a documented time, so a
host sends nothing after them until their ACK (docs/protocol.md), and what follows the ACK at line rate is
never lost."""
import math

import pytest

from bikectl.protocol import SCHEMA
from firmware_stack import eeprom_image
from firmware_vuno import SerialBike, build_firmware

pytestmark = pytest.mark.vuno

SRC = SCHEMA.enums["param_source"]
F = SCHEMA.enums["fault"]
F_CPU = 16_000_000


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    return build_firmware("uno", tmp_path_factory.mktemp("fw_params"))


def pid(name):
    return SCHEMA.param(name).id


def boot_with(fw, tmp_path, image: bytes):
    ee = tmp_path / "ee.bin"
    ee.write_bytes(image)
    b = SerialBike(fw.elf, eeprom_file=ee)
    return b, b.boot()


# ---------------------------------------------------------------- a good CRC over a refused value
@pytest.mark.parametrize("name,bad", [("pid_kp", 5000.0), ("kalman_r", math.nan), ("adaptation", 0.5),
                                      ("loop_rate_hz", 400.0), ("steer_counts_per_rev", 100.0),
                                      ("fall_limit_deg", math.inf)])
def test_an_image_with_a_good_crc_and_a_refused_value_is_refused_whole(fw, tmp_path, name, bad):
    """All or nothing (params.cpp): the image's other, valid, changed value is not taken either."""
    image = eeprom_image({name: bad, "pid_ki": 0.25})
    b, v = boot_with(fw, tmp_path, image)
    with b:
        assert v.param_source == SRC["DEFAULTS_CORRUPT"], v
        assert b.value("pid_ki") == pytest.approx(SCHEMA.param("pid_ki").default)
        assert b.value(name) == pytest.approx(SCHEMA.param(name).default, rel=1e-7)
        b.run(F_CPU // 50)
        tel = [m for _, m in b.msgs if m.name == "TELEMETRY"]
        assert tel and tel[-1].faults & F["EEPROM_FALLBACK"]
    good, v = boot_with(fw, tmp_path, eeprom_image({"pid_ki": 0.25}))      # the same image, valid: taken
    with good:
        assert v.param_source == SRC["EEPROM"] and good.value("pid_ki") == 0.25


# ---------------------------------------------------------------- a reset in the middle of PARAM_SAVE
OLD = {"pid_kp": 41.0, "critic_k2": 0.25, "mf_de_slope": 30.0, "telemetry_divider": 10, "hil_timeout_ms": 300,
       "kalman_q_bias": 0.002, "imu_height_m": 0.5}
NEW = {"pid_kp": 57.0, "critic_k2": 0.5, "mf_de_slope": 20.0, "telemetry_divider": 4, "hil_timeout_ms": 700,
       "kalman_q_bias": 0.004, "imu_height_m": 0.3}


def save_then_reset(fw, tmp_path, cut_cycles):
    """Boot from OLD, set NEW, PARAM_SAVE, reset `cut_cycles` after the save frame was queued (None: after
    its ACK); the boot after the reset: (param_source, {name: value}), the save's length in cycles."""
    b, v = boot_with(fw, tmp_path, eeprom_image(OLD))
    with b:
        assert v.param_source == SRC["EEPROM"]
        for k, x in NEW.items():
            assert b.request("PARAM_SET", param_id=pid(k), value=float(x)).name == "PARAM_VALUE"
        b.msgs.clear()
        t0 = b.send(b.frame("PARAM_SAVE"))
        if cut_cycles is None:
            cyc, ack = b.wait_for(lambda m: m.name in ("ACK", "ERROR"))
            assert ack.name == "ACK"
            took = cyc - t0
        else:
            b.uno.run_cycles(cut_cycles)
            took = None
        b.reset()
        b.msgs.clear()
        v = b.boot()
        return v.param_source, {k: b.value(k) for k in OLD}, took


def test_a_reset_during_param_save_never_boots_a_mix(fw, tmp_path):
    """The CRC covers header and values and is written last: cut anywhere, the next boot has the old values
    (nothing written yet), the new ones (all written), or the defaults with DEFAULTS_CORRUPT; never some old
    and some new values taken as good."""
    src, vals, took = save_then_reset(fw, tmp_path, None)
    assert src == SRC["EEPROM"] and vals == pytest.approx(NEW)
    changed = 4 * len(NEW) + 2                    # bytes that differ: at most 4 per value, and the CRC
    assert took <= changed * 54_400 + F_CPU // 100   # 3.4 ms a byte (the frame and the reply: < 10 ms)
    seen = set()
    for frac in (0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.97, 0.995, 1.02):
        src, vals, _ = save_then_reset(fw, tmp_path, int(took * frac))
        if src == SRC["EEPROM"]:
            assert vals == pytest.approx(OLD) or vals == pytest.approx(NEW), (frac, vals)
            seen.add("old" if vals == pytest.approx(OLD) else "new")
        else:
            assert src == SRC["DEFAULTS_CORRUPT"], (frac, src)
            assert vals == pytest.approx({k: SCHEMA.param(k).default for k in OLD})
            seen.add("corrupt")
    assert {"corrupt", "new"} <= seen, seen


# ---------------------------------------------------------------- the wait, at line rate
RX_RING = 128                       # hal_avr.cpp RX_SIZE


def ring_worth(b) -> int:
    """PARAM_GET frames in one RX ring (18 of 7 bytes): what the docs guarantee after an ACK. A longer burst of
    requests is not covered: each PARAM_VALUE is longer than its PARAM_GET, so the replies' line falls behind
    the requests' and the ring fills while the firmware waits for TX room (40 back to back lose bytes on the
    timing-true UNO; every host tool waits for each reply)."""
    return RX_RING // len(b.frame("PARAM_GET", param_id=0))


def burst(b, n):
    """n PARAM_GET frames back to back, queued at once: they arrive at the line rate (500 kbaud)."""
    return b"".join(b.frame("PARAM_GET", param_id=i % len(SCHEMA.params)) for i in range(n))


def rx_overflows(b):
    b.msgs.clear()
    b.send(b"\x00")                  # ends a frame cut short by lost bytes (the host's handshake does the same)
    return b.request("FAULT_COUNTS_GET").rx_overflows


@pytest.mark.parametrize("request_name", ["PARAM_LOAD_DEFAULTS", "PARAM_SAVE"])
def test_bytes_after_the_ack_at_line_rate_are_never_lost(fw, tmp_path, request_name):
    """The host waits for the ACK (bikectl.params does), then sends at line rate: every frame answered, no
    byte lost. Sent before the ACK instead, the same burst overruns the 128-byte UART ring while the firmware
    is busy: the documented reason to wait."""
    b, _ = boot_with(fw, tmp_path, b"\xff" * 1024)
    with b:
        assert b.request("PARAM_SET", param_id=pid("pid_kp"), value=55.0).name == "PARAM_VALUE"
        b.msgs.clear()
        t0 = b.send(b.frame(request_name))
        cyc, ack = b.wait_for(lambda m: m.name in ("ACK", "ERROR"))
        assert ack.name == "ACK"
        stall_ms = (cyc - t0) * 1000 / F_CPU
        print(f"{request_name}: ACK {stall_ms:.2f} ms after the request was queued")
        n = ring_worth(b)
        b.send(burst(b, n))
        b.run(F_CPU // 10)
        assert sum(1 for _, m in b.msgs if m.name == "PARAM_VALUE") == n
        assert rx_overflows(b) == 0
        # the same burst right behind the request, before its ACK
        assert b.request("PARAM_SET", param_id=pid("pid_kp"), value=56.0).name == "PARAM_VALUE"
        b.msgs.clear()
        b.send(b.frame(request_name) + burst(b, 2 * n))      # two rings' worth: no reader during the stall
        b.run(F_CPU // 2)
        assert rx_overflows(b) > 0
    if request_name == "PARAM_LOAD_DEFAULTS":
        assert stall_ms < 8.0                 # docs/protocol.md states the measured figure
    else:
        assert stall_ms > 100.0               # a first save onto a blank EEPROM: every byte, 3.4 ms each


# ---------------------------------------------------------------- the consequents in the image (CONSEQUENTS_SET)
# A learned-looking table (every word different), as FXQ_A words: multiples of 4 below 2^26, so that the float32
# of CONSEQUENTS holds them exactly (24 significant bits)
LEARNED = [w & ~3 for j in range(9) for w in (j * 4099 - 20000, -(2 << 22) - j * 777_777, -(8 << 22) + j * 1_234_567)]


def consequents(b):
    """The firmware's current table as FXQ_A words (CONSEQUENTS carries float32 of them: exact for the words
    used here)."""
    out = []
    for g in range(3):
        b.send(b.frame("CONSEQUENTS_GET", group=g))
        out += list(b.wait_for(lambda m: m.name == "CONSEQUENTS" and m.group == g)[1].a)
    return [round(v * 2**22) for v in out]


def set_table(b, words):
    for j in range(9):
        r = b.request("CONSEQUENTS_SET", rule=j, a=words[3 * j:3 * j + 3])
        assert r.name == "ACK", (j, r)


def test_a_table_set_and_saved_boots_from_eeprom(fw, tmp_path):
    """CONSEQUENTS_SET writes the initial and the current table; PARAM_SAVE saves it in the parameters' image
    (layout 2, the same CRC: byte for byte what firmware_stack.eeprom_image builds); the next boot loads it."""
    assert all(abs(w) < 2**26 and w % 4 == 0 for w in LEARNED)
    b, v = boot_with(fw, tmp_path, b"\xff" * 1024)
    with b:
        assert consequents(b) == [0, -2 << 22, -8 << 22] * 9          # the built-in table
        set_table(b, LEARNED)
        assert consequents(b) == LEARNED
        assert b.request("COMMAND", command="RESET_ADAPTATION").name == "ACK"
        assert consequents(b) == LEARNED                                # the initial table, not only the current
        assert b.request("PARAM_SAVE").name == "ACK"
    image = eeprom_image(table_words=LEARNED)
    assert (tmp_path / "ee.bin").read_bytes()[:282] == image[:282]
    b, v = boot_with(fw, tmp_path, (tmp_path / "ee.bin").read_bytes())
    with b:
        assert v.param_source == SRC["EEPROM"]
        assert consequents(b) == LEARNED


def test_consequents_set_refusals_store_nothing(fw, tmp_path):
    b, _ = boot_with(fw, tmp_path, b"\xff" * 1024)
    with b:
        r = b.request("CONSEQUENTS_SET", rule=9, a=[0, 0, 0])
        assert r.name == "ERROR" and r.code == SCHEMA.enums["error"]["BAD_ARGUMENT"]
        # the third word is out of range: the first two (valid) are not stored either
        r = b.request("CONSEQUENTS_SET", rule=2, a=[123, 456, -(500 << 22) - 1])
        assert r.name == "ERROR" and r.code == SCHEMA.enums["error"]["OUT_OF_RANGE"] and r.detail == 2
        assert consequents(b)[6:9] == [0, -2 << 22, -8 << 22]
        assert b.request("CONSEQUENTS_SET", rule=2, a=[123, 456, -(500 << 22)]).name == "ACK"   # the limit itself
        assert consequents(b)[6:9] == [123, 456, -(500 << 22)]


def test_an_image_with_a_good_crc_and_a_table_word_out_of_range_is_refused_whole(fw, tmp_path):
    words = list(LEARNED)
    words[13] = (500 << 22) + 1
    b, v = boot_with(fw, tmp_path, eeprom_image({"pid_ki": 0.25}, table_words=words))
    with b:
        assert v.param_source == SRC["DEFAULTS_CORRUPT"], v
        assert b.value("pid_ki") == pytest.approx(SCHEMA.param("pid_ki").default)
        assert consequents(b) == [0, -2 << 22, -8 << 22] * 9          # the built-in table back
