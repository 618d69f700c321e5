import sys
from pathlib import Path

import numpy as np
import pytest

from dual_psd_calib.core.model import load_model
from dual_psd_calib.sim.simcell import load_cell

sys.path.insert(0, str(Path(__file__).parent))      # test helpers (rostest) importable
pytest_plugins = ["rostest"]                        # the `ros` fixture for tests over rclpy


@pytest.fixture(scope="session")
def model():
    return load_model()


@pytest.fixture(scope="session")
def cell():
    return load_cell()


@pytest.fixture
def rng():
    return np.random.default_rng(12345)

