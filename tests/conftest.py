"""Shared pytest set-up: make the flat project files importable and rendering headless."""

import os
import sys

import pytest
import torch

# The project is a flat set of files in the repository root (envs.py, world_model.py, ...):
# put that root on sys.path so that `import envs` works however pytest is started.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Headless MuJoCo rendering, before anything imports dm_control (envs.py sets the same default).
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture(autouse=True)
def one_thread():
    """Run every test on one intra-op thread, and restore the setting afterwards.

    The models in the tests are tiny (32-128 wide): a second thread only adds synchronisation, and when
    the cores are busy (CI, tests beside a training run) thread spin-waits made one update up to 100x
    slower (2 s instead of 20 ms) in our measurements.
    """
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
