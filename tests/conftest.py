import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # Parallel test workers share the cores: OpenMP threads that busy-wait for work (libgomp's default)
    # then steal the other worker's core. Passive waiting keeps every thread count, hence every
    # result, what it is in a serial run (set before torch loads libgomp; subprocesses inherit it).
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    return np.random.default_rng(0)
