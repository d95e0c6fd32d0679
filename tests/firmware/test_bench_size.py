"""`bikectl bench size` (bikectl.bench_size): the firmware's flash and static RAM by source module, from
the line table of a build with line information that must be byte-identical to the plain build."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from bikectl import bench_size

REPO = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(shutil.which("avr-gcc") is None, reason="needs Debian's gcc-avr")


@pytest.fixture(scope="module")
def size_uno(tmp_path_factory):
    return bench_size.measure_size("uno", workdir=tmp_path_factory.mktemp("size"))


def test_modules_add_up_to_the_build(size_uno):
    r = size_uno
    assert r["identical_to_plain_build"]
    mods = {m["module"]: m for m in r["modules"]}
    # every byte of flash (.text + the .data image) and of static RAM lands in exactly one row
    assert sum(m["flash"] for m in r["modules"]) == r["flash_used"] == r["text"] + r["data"]
    assert sum(m["ram"] for m in r["modules"]) == r["ram_used"] == r["ram_platformio"]
    assert r["flash_free"] == r["flash_max"] - r["flash_used"] and r["flash_max"] == 32256
    # the firmware's modules, the core's and the protocol's, each with its code
    for m in ("tick", "telemetry", "settings", "messages", "hal", "proto", "core/fuzzy_q", "core/kalman_q",
              "core/fixed", "core/tables"):
        assert mods[m]["flash"] > 0, m
    assert mods["core/tables"]["const"] > 1000            # the sigmoid, Gaussian and atan tables
    assert mods["app"]["ram"] >= 500                       # ControlStep, the parameters, the safety latch
    # the vector table at flash address 0 is the C runtime's, not the module of a variable without storage
    # whose DWARF location reads 0 (the folded reference app::ctl once took the 246 B from 0 to the tables)
    assert mods["C runtime: vectors, start-up, exit"]["flash"] >= 26 * 4 and mods["app"]["const"] == 0
    # nothing unattributed but padding
    assert all(not m["module"].startswith("?") or m["flash"] <= 2 for m in r["modules"])


def test_the_command_prints_the_table(size_uno, capsys):
    text = bench_size.format_table(size_uno)
    assert text.startswith(f"uno: flash {size_uno['flash_used']:,} of 32,256 B")
    assert "| core/fuzzy_q |" in text and "| total |" in text


def test_module_names():
    root = REPO
    assert bench_size.module_of(str(root / "firmware/src/telemetry.cpp"), root) == "telemetry"
    assert bench_size.module_of("firmware/src/hal_avr.cpp", root) == "hal"
    assert bench_size.module_of("firmware/src/proto/protocol_gen.h", root) == "proto"
    assert bench_size.module_of("firmware/core/fixed.h", root) == "core/fixed"
    assert bench_size.module_of("/usr/lib/avr/include/util/crc16.h", root) is None


def test_unknown_env_is_a_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "bikectl.cli", "bench", "size", "--env", "nano"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode != 0 and "invalid choice: 'nano'" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(bench_size.SizeError, match="unknown firmware environment 'nano'"):
        bench_size.measure_size("nano", workdir=tmp_path)
