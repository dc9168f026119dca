import numpy as np
import pytest


@pytest.fixture(scope="session")
def panel():
    from peghole.cad import load_workpiece

    return load_workpiece("panel")


@pytest.fixture(scope="session")
def plate():
    from peghole.cad import load_workpiece

    return load_workpiece("plate")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
