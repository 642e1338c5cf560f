"""Shared pytest set-up: make the flat project files importable and rendering headless."""

import os
import sys

# The project is a flat set of files in the repository root (envs.py, world_model.py, ...):
# put that root on sys.path so that `import envs` works however pytest is started.
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Headless MuJoCo rendering, before anything imports dm_control (envs.py sets the same default).
os.environ.setdefault("MUJOCO_GL", "egl")
