"""Every scene the project builds compiles and steps under random controls with no MuJoCo
warning (the MuJoCo Menagerie habit)."""

import mujoco
import numpy as np
import pytest

from bidex_common.hand import SIDES, hand_model
from bidex_common.objects import list_objects, load_object
from bidex_sim_bridge.scene import build_validation_scene

CATEGORY_FIRST = sorted({o.category: o.id for o in reversed(list_objects())}.values())


def _step_randomly(model: mujoco.MjModel, steps: int = 300, seed: int = 0) -> mujoco.MjData:
    rng = np.random.default_rng(seed)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    lo, hi = model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1]
    for t in range(steps):
        if t % 25 == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
    return data


def _assert_no_warnings(data: mujoco.MjData) -> None:
    counts = {mujoco.mjtWarning(i).name: int(data.warning[i].number)
              for i in range(len(data.warning))}  # fmt: skip
    assert not any(counts.values()), counts


@pytest.mark.parametrize("side", SIDES)
def test_single_hand_model_steps_cleanly(side):
    data = _step_randomly(hand_model(side))
    _assert_no_warnings(data)
    assert np.isfinite(data.qpos).all()


@pytest.mark.parametrize("object_id", CATEGORY_FIRST)
def test_validation_scene_steps_cleanly(object_id):
    scene = build_validation_scene(load_object(object_id))
    model = scene.model
    data = _step_randomly(model, steps=200)
    _assert_no_warnings(data)
    assert np.isfinite(data.qpos).all()
    assert model.nu == 44 and model.nmocap == 2
