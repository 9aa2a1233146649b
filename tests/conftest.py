import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede any mujoco import

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
