"""Shared pytest options: `--port` runs the board tests against a real UNO."""
import pytest


def pytest_addoption(parser):
    parser.addoption("--port", default=None, help="serial port of a real UNO for tests marked 'board'")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--port"):
        return
    skip = pytest.mark.skip(reason="needs a real board: pass --port")
    for item in items:
        if "board" in item.keywords:
            item.add_marker(skip)
