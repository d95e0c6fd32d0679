"""Fixtures that build the fixed-point core for the host (the same sources as the UNO build)."""
import shutil

import pytest

from hil_sim import fixed_core


@pytest.fixture(scope="session")
def fxlib(tmp_path_factory):
    if shutil.which("g++") is None:
        pytest.fail("g++ is needed to build the core for the host")
    path = fixed_core.build_library(tmp_path_factory.mktemp("fxcore"))
    return fixed_core.load_library(path)

