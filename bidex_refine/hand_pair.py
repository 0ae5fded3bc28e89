"""Two ShadowHands as one batched, differentiable object: packed pose -> posed point sets.

A candidate's optimisation variable is ``pose`` [B, 2, 31] = per hand (right, left):
translation (3), 6D rotation (6), 22 finger joints; plus integer ``contact_idx`` [B, 2, K]
into each hand's 140 contact candidates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bidex_common.grasp import BimanualGrasp
from bidex_common.hand import SIDES
from bidex_common.hand_kinematics import HandKinematics, hand_kinematics
from bidex_common.rotations import matrix_to_rot6d, rot6d_to_matrix

POSE_DIM = 31
N_ACTIVE_CONTACTS = 4


@dataclass
class PosedHands:
    """Everything the energies need, for both hands at once (hand axis = 1)."""

    rot: torch.Tensor  # [B, 2, nb, 3, 3] body rotations
    pos: torch.Tensor  # [B, 2, nb, 3]
    contacts: torch.Tensor  # [B, 2, K, 3] active contact points
    spen: torch.Tensor  # [B, 2, 41, 3] self-penetration keypoints
    probes: torch.Tensor  # [B, 2, P, 3] penetration probes


class HandPair:
    """Batched kinematics of the right and left hand (shared code, per-side models)."""

    def __init__(self, dtype: torch.dtype = torch.float32) -> None:
        self.hands: tuple[HandKinematics, HandKinematics] = tuple(
            hand_kinematics(side, dtype) for side in SIDES
        )  # type: ignore[assignment]
        right = self.hands[0]
        self.dtype = dtype
        self.n_joints = right.n_joints
        self.lower = torch.stack([h.lower for h in self.hands])  # [2, 22]
        self.upper = torch.stack([h.upper for h in self.hands])
        self.n_contact_candidates = right.n_contacts
        self.spen_radius = torch.stack([h.spen_radius for h in self.hands])
        self.probe_radius = torch.stack([h.probe_radius for h in self.hands])  # [2, P]
        # Self-penetration pairs: keypoints on different fingers (or finger vs palm).
        group = right.body_group[right.spen_body]
        self.spen_pair_mask = (group[:, None] != group[None, :]).to(dtype)

    def split(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return pose[..., :3], rot6d_to_matrix(pose[..., 3:9]), pose[..., 9:]

    def forward(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> PosedHands:
        if pose.ndim != 3 or pose.shape[1:] != (2, POSE_DIM):
            raise ValueError(f"pose must be [B, 2, {POSE_DIM}], got {tuple(pose.shape)}")
        trans, rot, joints = self.split(pose)
        out: dict[str, list[torch.Tensor]] = {k: [] for k in ("rot", "pos", "c", "s", "u")}
        b = pose.shape[0]
        rows = torch.arange(b).unsqueeze(1)
        for h, hk in enumerate(self.hands):
            r, p = hk.forward(trans[:, h], rot[:, h], joints[:, h])
            idx = contact_idx[:, h]
            body = hk.contact_body[idx]  # [B, K]
            local = hk.contact_local[idx]  # [B, K, 3]
            out["c"].append((r[rows, body] @ local.unsqueeze(-1)).squeeze(-1) + p[rows, body])
            out["s"].append(hk.transform(r, p, hk.spen_body, hk.spen_local))
            out["u"].append(hk.transform(r, p, hk.probe_body, hk.probe_local))
            out["rot"].append(r)
            out["pos"].append(p)
        return PosedHands(
            rot=torch.stack(out["rot"], 1), pos=torch.stack(out["pos"], 1),
            contacts=torch.stack(out["c"], 1), spen=torch.stack(out["s"], 1),
            probes=torch.stack(out["u"], 1),
        )  # fmt: skip

    # --- conversions -----------------------------------------------------------------------
    @staticmethod
    def pack(trans: torch.Tensor, rot: torch.Tensor, joints: torch.Tensor) -> torch.Tensor:
        """[B,2,3], [B,2,3,3], [B,2,22] -> pose [B,2,31]."""
        return torch.cat([trans, matrix_to_rot6d(rot), joints], dim=-1)

    def to_grasp(self, pose: torch.Tensor, first_hand: np.ndarray | None = None,
                 object_id: str = "") -> BimanualGrasp:  # fmt: skip
        trans, rot, joints = self.split(pose.detach().double())
        lo, hi = self.lower.double(), self.upper.double()
        joints = torch.maximum(torch.minimum(joints, hi), lo)  # within limits, as hardware
        return BimanualGrasp(trans.numpy(), rot.numpy(), joints.numpy(), first_hand,
                             "object", object_id)  # fmt: skip

    def from_grasp(self, grasp: BimanualGrasp) -> torch.Tensor:
        t = torch.as_tensor(grasp.wrist_pos, dtype=self.dtype)
        r = torch.as_tensor(grasp.wrist_rot, dtype=self.dtype)
        q = torch.as_tensor(grasp.joints, dtype=self.dtype)
        return self.pack(t, r, q)
