import numpy as np
import pytest

from torchrl_pcjepa import make_env


@pytest.fixture(scope="session")
def cube_env():
    """The Cube env is slow to build (ogbench compiles the scene, our BVHs are built): share one."""
    return make_env("cube", seed=0)


@pytest.fixture
def rng():
    return np.random.default_rng(0)
