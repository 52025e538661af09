import numpy as np
import pytest

from rpod.config import load_scenario


@pytest.fixture(scope="session")
def sc():
    return load_scenario()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
