"""Hand-built reference grasps with known answers (tests, benchmarks, demos).

A two-palm clamp of a box: both palms pressed flat onto opposite faces. With a small
penetration the compliant wrists squeeze and a light box holds in all six directions; with
zero penetration a heavy box must slip; 5 mm deep must fail the penetration check.
"""

from __future__ import annotations

import numpy as np
import trimesh

from bidex_common.grasp import BimanualGrasp
from bidex_common.hand_kinematics import hand_kinematics
from bidex_common.objects import ObjectAsset
from bidex_common.objects.asset import mass_properties, sample_surface

CLAMP_BOX = (0.16, 0.12, 0.12)
# Palm frames (fingers +z, palm normal -y) facing the box's +x and -x faces.
R_FACING_MINUS_X = np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1.0]])
R_FACING_PLUS_X = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])


def box_asset(size: tuple[float, float, float] = CLAMP_BOX, mass: float = 0.3) -> ObjectAsset:
    """A plain box ObjectAsset (not from the library) with exact geometry."""
    mesh = trimesh.creation.box(size)
    com, inertia = mass_properties(mesh, mass)
    pts, nrm = sample_surface(mesh, seed=0)
    return ObjectAsset(id="fixture/box", category="box", split="user", mesh=mesh,
                       convex_parts=[mesh], mass=mass, com=com, inertia=inertia, points=pts,
                       normals=nrm, geometry_hash=f"fixture-box-{size}")  # fmt: skip


def palm_half_thickness() -> float:
    """Half thickness of the palm's largest collision box (along the palm normal)."""
    hk = hand_kinematics("right")
    k = int(hk.box_half.prod(-1).argmax())
    return float(hk.box_half[k, 1])


def palm_clamp(depth: float = 0.0005, gap: float = 0.0, n: int = 1,
               size: tuple[float, float, float] = CLAMP_BOX) -> BimanualGrasp:  # fmt: skip
    """Two palms on the box's +-x faces, ``depth`` into it (or ``gap`` away from it).

    The palms sit 4.5 cm off-centre so the thumbs (which stand 11 mm proud of the palm)
    overhang the box edge instead of cutting into it, and high enough that the straight
    fingers stand above the box: only the palms touch it."""
    x = size[0] / 2 - depth + gap + palm_half_thickness()
    pos = np.array([[x, -0.045, -0.005], [-x, -0.045, -0.005]])
    rot = np.stack([R_FACING_MINUS_X, R_FACING_PLUS_X])
    return BimanualGrasp(np.repeat(pos[None], n, 0), np.repeat(rot[None], n, 0),
                         np.zeros((n, 2, 22)))  # fmt: skip
