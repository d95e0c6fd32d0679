"""Fixtures for the virtual UNO tests: the vuno binary (built by scripts/build_native.sh, or here if
missing) and the small test firmwares in fw/, compiled with avr-gcc for the ATmega328P."""
import shutil
import subprocess
from pathlib import Path

import pytest

from hil_sim import vuno

FW_DIR = Path(__file__).parent / "fw"
REPO = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="session")
def vuno_bin():
    # Build (idempotent: skipped when up to date) so that the tests run the current sources.
    subprocess.run([str(REPO / "hil_sim" / "vuno" / "build.sh")], check=True, capture_output=True)
    return vuno.binary_path()


@pytest.fixture(scope="session")
def firmware(tmp_path_factory, vuno_bin):
    """firmware(name, hex=False) -> path of tests/hil_sim/vuno/fw/<name>.c built as ELF (or HEX)."""
    out = tmp_path_factory.mktemp("vuno_fw")
    if not shutil.which("avr-gcc"):
        pytest.fail("avr-gcc not installed (Debian gcc-avr)")
    built = {}

    def build(name, hex=False):
        key = (name, hex)
        if key not in built:
            elf = out / f"{name}.elf"
            if not elf.exists():
                subprocess.run(["avr-gcc", "-mmcu=atmega328p", "-DF_CPU=16000000UL", "-Os", "-Wall", "-Werror",
                                "-o", str(elf), str(FW_DIR / f"{name}.c")], check=True)
            path = elf
            if hex:
                path = out / f"{name}.hex"
                subprocess.run(["avr-objcopy", "-O", "ihex", "-R", ".eeprom", str(elf), str(path)], check=True)
            built[key] = path
        return built[key]

    return build
