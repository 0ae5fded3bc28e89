"""Batched rotation helpers (torch and numpy), all in the (w, x, y, z) quaternion convention."""

from __future__ import annotations

import numpy as np
import torch


def rot6d_to_matrix(rot6d: torch.Tensor) -> torch.Tensor:
    """[..., 6] (first two columns, Zhou et al. 2019) -> [..., 3, 3] by Gram-Schmidt."""
    a1, a2 = rot6d[..., 0:3], rot6d[..., 3:6]
    b1 = torch.nn.functional.normalize(a1, dim=-1)
    b2 = torch.nn.functional.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(rot: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] -> [..., 6]: the first two columns."""
    return torch.cat([rot[..., :, 0], rot[..., :, 1]], dim=-1)


def quat_to_matrix(quat: torch.Tensor) -> torch.Tensor:
    """[..., 4] unit quaternions (w, x, y, z) -> [..., 3, 3]."""
    w, x, y, z = quat.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(quat.shape[:-1] + (3, 3))


def axis_angle_to_matrix(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues: unit axis [..., 3], angle [...] -> [..., 3, 3]."""
    x, y, z = axis.unbind(-1)
    c, s = torch.cos(angle), torch.sin(angle)
    t = 1 - c
    rows = [
        t * x * x + c, t * x * y - s * z, t * x * z + s * y,
        t * x * y + s * z, t * y * y + c, t * y * z - s * x,
        t * x * z - s * y, t * y * z + s * x, t * z * z + c,
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(angle.shape + (3, 3))


def matrix_to_quat_np(rot: np.ndarray) -> np.ndarray:
    """[..., 3, 3] numpy rotation matrices -> [..., 4] (w, x, y, z), w >= 0."""
    import mujoco

    flat = np.asarray(rot, dtype=np.float64).reshape(-1, 9)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):  # MuJoCo's robust conversion; small N only (scene set-up)
        mujoco.mju_mat2Quat(out[i], m)
    out *= np.where(out[:, :1] < 0, -1.0, 1.0)
    return out.reshape(np.shape(rot)[:-2] + (4,))


def random_rotations(n: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """Uniformly random rotations [n, 3, 3] (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return quat_to_matrix(q)
