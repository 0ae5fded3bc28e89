"""Offscreen pictures of grasps in the validation scene (MuJoCo renderer, EGL on CPU)."""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from bidex_common.grasp import BimanualGrasp
from bidex_common.hand import SIDES
from bidex_common.rotations import matrix_to_quat_np
from bidex_sim_bridge.scene import ContactParams, build_validation_scene

# (azimuth, elevation) of the views in one picture
VIEWS: tuple[tuple[float, float], ...] = ((135.0, -25.0), (45.0, -25.0), (-90.0, -80.0))


def _scene_with_light(asset) -> mujoco.MjModel:
    scene = build_validation_scene(asset, ContactParams())
    return scene, scene.model


def render_grasps(asset, grasps: BimanualGrasp, path: str | Path, titles: list[str] | None = None,
                  size: tuple[int, int] = (320, 320), max_grasps: int = 4) -> Path:  # fmt: skip
    """Save a PNG grid: one row per grasp (up to ``max_grasps``), one column per view."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scene, model = _scene_with_light(asset)
    model.vis.headlight.ambient[:] = [0.45, 0.45, 0.45]
    model.vis.headlight.diffuse[:] = [0.6, 0.6, 0.6]
    data = mujoco.MjData(model)
    n = min(len(grasps), max_grasps)
    h, w = size
    renderer = mujoco.Renderer(model, h, w)
    opt = mujoco.MjvOption()
    opt.geomgroup[:] = [1, 1, 1, 0, 0, 0]  # object (0) and visual hand meshes (1), no colliders
    cam = mujoco.MjvCamera()
    cam.lookat[:] = 0.0
    cam.distance = 2.2 * max(asset.extent_m, 0.25)
    quats = matrix_to_quat_np(grasps.wrist_rot)
    fig, axes = plt.subplots(n, len(VIEWS), figsize=(3 * len(VIEWS), 3 * n), squeeze=False)
    for i in range(n):
        mujoco.mj_resetData(model, data)
        data.qpos[scene.object_qpos] = [0, 0, 0, 1, 0, 0, 0]
        for hnd, side in enumerate(SIDES):
            data.qpos[scene.hand_qpos[side]] = grasps.joints[i, hnd]
            pose = np.concatenate([grasps.wrist_pos[i, hnd], quats[i, hnd]])
            data.qpos[scene.wrist_qpos[side]] = pose
            data.mocap_pos[scene.mocap_id[side]] = pose[:3]
            data.mocap_quat[scene.mocap_id[side]] = pose[3:]
        mujoco.mj_forward(model, data)
        for k, (az, el) in enumerate(VIEWS):
            cam.azimuth, cam.elevation = az, el
            renderer.update_scene(data, camera=cam, scene_option=opt)
            ax = axes[i, k]
            ax.imshow(renderer.render())
            ax.set_axis_off()
            if k == 0:
                ax.set_title(titles[i] if titles else f"grasp {i}", fontsize=9, loc="left")
    renderer.close()
    fig.suptitle(f"{asset.id}: right hand + left hand (mirrored)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
