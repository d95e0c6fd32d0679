"""Optiboot on the virtual UNO: avrdude flashes through the pty, verifies, the new program runs; flash
and EEPROM persist in files across runs."""
import shutil
import subprocess
import time

import pytest
import serial

from hil_sim.vuno import EXIT_OK, VirtualUno, bootloader_path

pytestmark = pytest.mark.vuno


def read_line(port, timeout=5.0):
    buf = b""
    end = time.monotonic() + timeout
    while not buf.endswith(b"\n") and time.monotonic() < end:
        buf += port.read(port.in_waiting or 1)
    return buf


def test_optiboot_image_is_496_bytes():
    hexfile = bootloader_path()
    data = 0
    for line in hexfile.read_text().split():
        if line[7:9] == "00":
            data += int(line[1:3], 16)
            assert int(line[3:7], 16) >= 0x7E00
    assert data == 496 + 2  # .text plus the 2-byte version word at 0x7FFE


@pytest.mark.skipif(not shutil.which("avrdude"), reason="avrdude not installed")
def test_avrdude_flashes_through_optiboot_and_flash_persists(firmware, tmp_path):
    flash = tmp_path / "flash.bin"
    hexfile = firmware("echo", hex=True)
    with VirtualUno(bootloader=True, flash_file=flash, lockstep=False, wall_timeout=120) as uno:
        r = subprocess.run(["avrdude", "-c", "arduino", "-p", "atmega328p", "-b", "115200", "-P", uno.port,
                            "-U", f"flash:w:{hexfile}:i"], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "bytes of flash verified" in r.stderr
        # A new open resets into optiboot (EXTRF), which times out and starts the new program.
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:
            assert read_line(s) == b"boot\n"
    assert uno.returncode == EXIT_OK
    assert flash.stat().st_size == 32768
    # The next run boots the persisted flash without a firmware argument or bootloader.
    with VirtualUno(flash_file=flash, lockstep=False, wall_timeout=30) as uno:
        with serial.Serial(uno.port, 115200, timeout=0.2) as s:
            assert read_line(s) == b"boot\n"
            s.write(b"ok?")
            assert s.read(3) == b"ok?"


def test_eeprom_survives_restart(firmware, tmp_path):
    """The fixture increments EEPROM byte 0 at each boot; one boot per run (lockstep, no client)."""
    ee = tmp_path / "eeprom.bin"
    for n in (1, 2, 3):
        with VirtualUno(firmware("eeprom"), eeprom_file=ee) as uno:
            uno.run_cycles(16_000_000 // 20)  # 50 ms: boot, EEPROM write (3.4 ms), banner
        assert uno.returncode == EXIT_OK
        data = ee.read_bytes()
        # erased EEPROM reads 0xFF, so the first boot stores 0x00
        assert len(data) == 1024 and data[0] == (0xFF + n) & 0xFF and data[1:] == b"\xff" * 1023


def test_eeprom_write_takes_the_datasheets_time(firmware, tmp_path):
    """ATmega328P datasheet, Table 8-2: 3.4 ms per EEPROM byte, EEPE set meanwhile (simavr 1.6 alone writes
    at once and never makes eeprom_busy_wait wait: hil_sim/vuno/eeprom_timing.c)."""
    import json
    ee, prof = tmp_path / "eeprom.bin", tmp_path / "p.json"
    with VirtualUno(firmware("eeprom_time"), eeprom_file=ee, profile_json=prof, lockstep=False,
                    wall_timeout=60) as uno:
        assert uno.wait(60) == EXIT_OK
    r = json.loads(prof.read_text())["regions"]["6"]
    per_byte = 16_000_000 * 3400 // 1_000_000          # 54,400 cycles
    assert 10 * per_byte <= r["max"] <= 10 * per_byte + 1000, r
    assert ee.read_bytes()[:10] == bytes(range(0x40, 0x4A))
