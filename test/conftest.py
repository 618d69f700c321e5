import numpy as np
import pytest

from dual_psd_calib.core.model import load_model
from dual_psd_calib.core.simcell import load_cell


@pytest.fixture(scope="session")
def model():
    return load_model()


@pytest.fixture(scope="session")
def cell():
    return load_cell()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
