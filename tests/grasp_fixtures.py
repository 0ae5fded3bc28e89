"""The synthesized box/000 grasp of tests/data/box000_grasp.json and its table placement, and
the fixture box's cloud on the table (not a test module; imported by the tests that need
them)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np

from bidex_common.arm import DEFAULT_LAYOUT
from bidex_common.grasp import BimanualGrasp

DATA = Path(__file__).parent / "data"


def fixture_grasp() -> tuple[BimanualGrasp, dict]:
    """(the object-frame grasp, its placement ``{rot_x_deg, yaw_deg, xy}``)."""
    d = json.loads((DATA / "box000_grasp.json").read_text())
    g = BimanualGrasp(np.array([d["wrist_pos"]]), np.array([d["wrist_rot"]]),
                      np.array([d["joints"]]), np.array([d["first_hand"]]), "object",
                      d["object_id"])  # fmt: skip
    return g, d["placement"]


def placed_pose(asset, placement: dict) -> tuple[np.ndarray, np.ndarray]:
    """4x4 base <- object resting on the table turned as ``placement`` says, and its quat
    (w, x, y, z)."""
    a, y = math.radians(placement["rot_x_deg"]), math.radians(placement["yaw_deg"])
    rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    R = rz @ rx
    z = DEFAULT_LAYOUT.table_top_z - (np.asarray(asset.mesh.vertices) @ R.T)[:, 2].min()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [*placement["xy"], z]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, R.ravel())
    return T, quat


#: the fixture box's centre resting on the table (z = 0) at the table centre
BOX_ON_TABLE = np.array([0.55, 0.0, 0.06])


def box_cloud_on_table() -> tuple[np.ndarray, np.ndarray]:
    """The fixture box as the camera sees it: base frame, no bottom face, every third point
    (~2k): (points, normals)."""
    from bidex_sim_bridge.fixtures import box_asset

    box = box_asset()
    pts = np.asarray(box.points, float) + BOX_ON_TABLE
    nrm = np.asarray(box.normals, float)
    seen = nrm[:, 2] > -0.5
    return pts[seen][::3], nrm[seen][::3]
