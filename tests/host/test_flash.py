"""bikectl.flash and `bikectl flash`: HEX checks, avrdude through optiboot on the virtual UNO (build,
upload with progress, verify, the new firmware answers), and each error a person meets."""
import os
import shutil
import subprocess
import sys

import pytest

from bikectl.flash import APP_FLASH_MAX, FlashError, build_and_upload, diagnose, find_avrdude, read_hex, upload_hex
from bikectl.connection import PortBusyError, connect
from bikectl.errors import BikectlError
from bikectl.protocol import SCHEMA

from board_helpers import free_running, pty_pair, run_denied, uno_build

needs_avrdude = pytest.mark.skipif(not shutil.which("avrdude"), reason="avrdude not installed")


def hex_line(addr, data, kind=0):
    rec = bytes([len(data), addr >> 8, addr & 0xFF, kind]) + bytes(data)
    return ":" + (rec + bytes([(-sum(rec)) & 0xFF])).hex().upper()


EOF_LINE = ":00000001FF"


@pytest.fixture(scope="module")
def fw(tmp_path_factory):
    return uno_build(tmp_path_factory.getbasetemp())


# ------------------------------------------------------------------ HEX files
def test_read_hex_of_the_built_firmware(fw):
    info = read_hex(fw.hex)
    assert info.data_bytes == fw.flash_used and info.end_address <= APP_FLASH_MAX


@pytest.mark.parametrize("content,match", [
    (None, r"HEX file .* not found \(build it"),
    ("\x7fELF\x01\x01", "is not an Intel HEX file .*not the .elf or .bin"),
    (hex_line(0, [1, 2, 3])[:-2] + "00\n" + EOF_LINE, "line 1 has a bad checksum"),
    (hex_line(0, [1, 2, 3])[:-4] + "\n" + EOF_LINE, "line 1 has the wrong length"),
    (hex_line(0, [1, 2, 3]), "no end-of-file record"),
    (EOF_LINE, "holds no data"),
    (hex_line(0x7E00, [0] * 16) + "\n" + EOF_LINE, r"ends at byte 32272: beyond the 32256 bytes .*optiboot"),
])
def test_bad_hex_files_are_named(tmp_path, content, match):
    f = tmp_path / "fw.hex"
    if content is not None:
        f.write_text(content)
    with pytest.raises(FlashError, match=match):
        read_hex(f)


def test_extended_address_records_count(tmp_path):
    f = tmp_path / "fw.hex"
    f.write_text(hex_line(0, [0x10, 0x00], kind=2) + "\n" + hex_line(0, [1]) + "\n" + EOF_LINE)  # base 0x10000
    with pytest.raises(FlashError, match="ends at byte 65537"):
        read_hex(f)
    f.write_text(hex_line(0, [0x00, 0x00], kind=4) + "\n" + hex_line(0x100, [1, 2]) + "\n" + EOF_LINE)
    assert (read_hex(f).data_bytes, read_hex(f).end_address) == (2, 0x102)


def test_avrdude_missing(tmp_path):
    with pytest.raises(FlashError, match=r"avrdude not found .*apt-get install avrdude\) or pass --avrdude PATH"):
        find_avrdude(str(tmp_path / "avrdude"))


def test_avrdude_messages_become_advice():
    """avrdude 7.1's own wording for failures that cannot be produced on the virtual UNO."""
    cases = {
        'avrdude OS error: ser_open(): can\'t open device "/dev/ttyACM0": Device or resource busy': "is busy",
        'avrdude OS error: ser_open(): can\'t open device "/dev/ttyACM0": Permission denied': "dialout",
        'avrdude OS error: ser_open(): can\'t open device "/dev/ttyACM9": No such file or directory': "no such port",
        "avrdude error: verification mismatch, first mismatch at byte 0x0042\n   0x0c != 0xff": "verify failed",
        "avrdude error: Expected signature for ATmega328P is 1E 95 0F": "not an ATmega328P",
        "avrdude error: programmer is not responding\navrdude warning: attempt 1 of 1: not in sync: resp=0x00":
            "no sync with the bootloader",
    }
    for out, want in cases.items():
        assert want in diagnose(out, "/dev/ttyACM0", "fw.hex"), out
    assert diagnose("something new\nlast line", "P", "h").endswith("avrdude failed on P:\nsomething new\nlast line")


# ------------------------------------------------------------------ on the virtual UNO
@needs_avrdude
@pytest.mark.vuno
def test_build_upload_verify_and_the_new_firmware_answers(fw, tmp_path):
    flash = tmp_path / "flash.bin"
    phases = []
    with free_running(bootloader=True, flash_file=flash) as uno:
        res = build_and_upload("uno", uno.port, lambda p, f: phases.append((p, f)), project_dir=fw.project_dir)
        assert res.build.hex == fw.hex and res.build.compiled == []       # up to date: nothing recompiled
        assert res.upload.bytes_written == res.upload.bytes_verified == fw.flash_used
        assert (res.version.schema_hash, SCHEMA.enum_name("variant", res.version.variant)) == (SCHEMA.schema_hash,
                                                                                              "BIKE")
        seen = [p for i, (p, _) in enumerate(phases) if i == 0 or phases[i - 1][0] != p]
        assert seen == ["building", "writing", "verifying"]
        for name in ("writing", "verifying"):
            fr = [f for p, f in phases if p == name]
            assert fr[0] == 0.0 and fr[-1] == 1.0 and fr == sorted(fr) and len(fr) == 51

        # the command line, a given HEX, not verified, no handshake: still talks to optiboot after a reset
        r = subprocess.run([sys.executable, "-m", "bikectl.cli", "flash", "--hex", str(fw.hex), "--port", uno.port,
                            "--no-verify", "--no-check"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout == f"flashed {fw.hex} to {uno.port}: {fw.flash_used} bytes written (not verified), " \
                           f"{r.stdout.split(', ')[-1]}"
        assert "writing    [##############################] 100%" in r.stderr and "verifying" not in r.stderr

        # a real avrdude answer for the wrong chip, on the same bootloader. avrdude resets a board by pulsing
        # DTR, which a pty cannot carry; bikectl left HUPCL cleared (DTR kept), so set it as `stty hupcl`
        # does: the vuno then resets at avrdude's open, as a UNO whose DTR dropped at the last close
        assert subprocess.run(["stty", "-F", uno.port, "hupcl"]).returncode == 0
        bad = subprocess.run(["avrdude", "-c", "arduino", "-p", "atmega168", "-P", uno.port, "-b", "115200",
                              "-x", "attempts=1", "-U", f"flash:v:{fw.hex}:i"], capture_output=True, text=True,
                             timeout=60)
        assert bad.returncode != 0
        assert "is not an ATmega328P" in diagnose(bad.stderr, uno.port, fw.hex)
    # the flashed firmware persists: the next run boots it without a bootloader
    with free_running(flash_file=flash) as uno, connect(uno.port) as link:
        assert link.version.param_count == len(SCHEMA.params)


@needs_avrdude
@pytest.mark.vuno
def test_no_sync_when_the_board_has_no_bootloader(fw):
    with free_running(fw.elf) as uno:
        with pytest.raises(FlashError, match=r"no sync with the bootloader on .*wrong port .*did not reset into its "
                                             r"bootloader .*another bootloader") as e:
            upload_hex(fw.hex, uno.port, attempts=1)
        assert "not in sync" in e.value.output


def test_busy_port_is_refused_before_avrdude_runs(fw):
    master, slave, name = pty_pair()
    try:
        from bikectl.connection import open_port
        held = open_port(name)
        try:
            with pytest.raises(PortBusyError, match="is busy"):
                upload_hex(fw.hex, name)
        finally:
            held.close()
    finally:
        os.close(master)
        os.close(slave)


def test_permission_denied_and_missing_port(fw, tmp_path):
    with pytest.raises(BikectlError, match="no such port"):
        upload_hex(fw.hex, str(tmp_path / "ttyACM9"))
    master, slave, name = pty_pair()
    try:
        code = ("import sys; sys.path[:0] = %r\nfrom bikectl.flash import upload_hex\n"
                "try:\n    upload_hex(%r, %r)\nexcept Exception as e:\n    print(e)\n") % (sys.path, str(fw.hex), name)
        r = run_denied(code, name)
        assert "permission denied opening" in r.stdout and "dialout" in r.stdout, r.stdout + r.stderr
    finally:
        os.close(master)
        os.close(slave)


def test_flash_command_errors(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "bikectl.cli", "flash", *a], capture_output=True,
                                    text=True, timeout=60)
    r = run("--hex", str(tmp_path / "none.hex"), "--port", "/dev/null")
    assert r.returncode == 2 and "none.hex not found" in r.stderr and "Traceback" not in r.stderr
    r = run("--hex", "x.hex", "--no-build")
    assert r.returncode == 2 and "--hex and --no-build exclude each other" in r.stderr
    with pytest.raises(FlashError, match="needs a serial device path"):
        upload_hex(_one_byte_hex(tmp_path), "loop://")


def _one_byte_hex(tmp_path):
    f = tmp_path / "one.hex"
    f.write_text(hex_line(0, [0]) + "\n" + EOF_LINE + "\n")
    return f


@needs_avrdude
@pytest.mark.board
def test_flash_a_real_uno(request, fw):
    """pytest --port /dev/ttyACM0 tests/host -m board: builds, flashes and checks the `uno` firmware."""
    res = build_and_upload("uno", request.config.getoption("--port"), project_dir=fw.project_dir)
    assert res.upload.bytes_verified == fw.flash_used and res.version.schema_hash == SCHEMA.schema_hash


def test_no_build_uses_the_last_build_or_says_there_is_none(fw, tmp_path):
    from bikectl.flash import built_hex
    assert built_hex("uno", fw.project_dir) == fw.hex
    shutil.copy(fw.project_dir / "platformio.ini", tmp_path / "platformio.ini")
    with pytest.raises(FlashError, match=r"no built firmware for uno_hil at .*: build it \(drop --no-build\)"):
        built_hex("uno_hil", tmp_path)
    with pytest.raises(FlashError, match="unknown firmware environment 'mega': one of uno, uno_hil"):
        build_and_upload("mega", "/dev/null")
