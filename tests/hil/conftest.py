"""Fixtures of the HIL tests: the firmware builds (a private copy of the tree, so parallel builds never
race) and `firmware_in_loop`, which is the virtual UNO by default and the real board with --port."""
import os
import shutil
from pathlib import Path

import pytest

from bikectl.build import build
from hil_sim.hil import PortHil, VunoHil, VunoPeripherals

REPO = Path(__file__).resolve().parents[2]


def _build(env, dest):
    # BIKECTL_HIL_FIRMWARE_TREE: a folder with platformio.ini + firmware/ to test instead of this checkout's
    src = Path(os.environ.get("BIKECTL_HIL_FIRMWARE_TREE", REPO))
    proj = dest / env
    proj.mkdir(parents=True)
    shutil.copy(src / "platformio.ini", proj / "platformio.ini")
    shutil.copytree(src / "firmware", proj / "firmware", ignore=shutil.ignore_patterns(".pio", "bench"))
    res = build(env, proj)
    assert res.elf is not None, res.output[-2000:]
    return res.elf


@pytest.fixture(scope="session")
def hil_elf(tmp_path_factory):
    return _build("uno_hil", tmp_path_factory.mktemp("hil_fw"))


@pytest.fixture(scope="session")
def bike_elf(tmp_path_factory):
    return _build("uno", tmp_path_factory.mktemp("bike_fw"))


@pytest.fixture
def firmware_in_loop(request):
    """A factory of the firmware to put in the loop: the uno_hil build on the virtual UNO, or, with
    `pytest --port PORT`, the real UNO flashed with uno_hil (the same tests then run against the board)."""
    port = request.config.getoption("--port")
    opened = []

    def make():
        fw = PortHil(port) if port else VunoHil(request.getfixturevalue("hil_elf"))
        opened.append(fw)
        return fw
    yield make
    for fw in opened:
        fw.close()


@pytest.fixture
def peripherals(bike_elf):
    opened = []

    def make():
        fw = VunoPeripherals(bike_elf)
        opened.append(fw)
        return fw
    yield make
    for fw in opened:
        fw.close()
