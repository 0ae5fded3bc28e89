"""Test-session environment: offscreen rendering and loopback-only ROS for every test."""

import os

# MuJoCo reads MUJOCO_GL once, at its first import: set it before any test imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"  # even if the shell says otherwise


import pytest  # noqa: E402 - after the environment above, which must come first


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch intra-op thread for a module's tests, restored after (as the refine node
    runs): with the cores busy (other tests, a background job) two threads made small
    batches ~10x slower here. Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
