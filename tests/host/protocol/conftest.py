"""Shared fixtures of the protocol tests."""
import random

import pytest

from bikectl.protocol import SCHEMA


@pytest.fixture
def rng():
    return random.Random(1234)


@pytest.fixture
def schema():
    return SCHEMA
