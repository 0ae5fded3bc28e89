"""Test-session environment: offscreen rendering and loopback-only ROS for every test."""

import os

# MuJoCo reads MUJOCO_GL once, at its first import: set it before any test imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # even if the shell says otherwise
