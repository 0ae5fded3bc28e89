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
from bidex_common.hand_kinematics import HandKinematics, StackedHandsFK, hand_kinematics
from bidex_common.rotations import matrix_to_rot6d, rot6d_to_matrix

POSE_DIM = 31
N_ACTIVE_CONTACTS = 4


@dataclass
class PosedHands:
    """Everything the energies need, for both hands at once (hand axis = 1).

    Point sets may be strided views (the fast path computes them hand-major, [2, P, B, 3]
    in memory); their values do not depend on the layout."""

    frames: torch.Tensor  # [B, 2, n, 3, 4] world frames [rotation | position] of the bodies
    body_index: torch.Tensor  # [nb] body i's frame is frames[:, :, body_index[i]]
    contacts: torch.Tensor  # [B, 2, K, 3] active contact points
    spen: torch.Tensor  # [B, 2, 41, 3] self-penetration keypoints
    probes: torch.Tensor  # [B, 2, P, 3] penetration probes

    def body_frames(self, rows: torch.Tensor | slice = slice(None)) -> tuple[torch.Tensor,
                                                                          torch.Tensor]:
        """(rot [b, 2, nb, 3, 3], pos [b, 2, nb, 3]) of the candidates ``rows``, in body
        order (gathering only those rows)."""
        frames = self.frames[rows][:, :, self.body_index]
        return frames[..., :3], frames[..., 3]

    @property
    def rot(self) -> torch.Tensor:  # [B, 2, nb, 3, 3] body rotations
        return self.body_frames()[0]

    @property
    def pos(self) -> torch.Tensor:  # [B, 2, nb, 3]
        return self.body_frames()[1]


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
        self.n_probes = int(right.probe_body.shape[0])
        self._fk = StackedHandsFK(self.hands)
        for hk in self.hands[1:]:
            for name in ("probe_body", "spen_body", "contact_body"):
                if not torch.equal(getattr(hk, name), getattr(right, name)):
                    raise ValueError(f"both hands must attach their {name} alike")
        # Probes and keypoints are attached to the posed bodies by a matmul with a constant
        # [points, 4 x bodies] matrix per hand and point set (a row holds the point's
        # homogeneous body-frame coordinates in its body's four columns): cheaper than
        # gathering a 3 x 4 frame per point and scattering its gradient back.
        attached = torch.cat([right.probe_body, right.spen_body])
        self._attach_slots = torch.unique(self._fk.slot_of_body[attached])  # sorted
        column = torch.full((self._fk.n_bodies,), -1, dtype=torch.long)
        column[self._attach_slots] = torch.arange(len(self._attach_slots))

        def attach_matrix(name: str) -> torch.Tensor:
            body = getattr(right, f"{name}_body")
            rows, col = torch.arange(len(body)), column[self._fk.slot_of_body[body]]
            mats = []
            for hk in self.hands:
                m = torch.zeros(len(body), len(self._attach_slots), 4, dtype=torch.float64)
                m[rows, col, :3], m[rows, col, 3] = getattr(hk, f"{name}_local").double(), 1.0
                mats.append(m.flatten(1))
            return [m.to(dtype) for m in mats]  # per hand [points, 4 x attached bodies]

        # Both hands' matrices as one block-diagonal sparse matrix: four non-zeros a row, and
        # sparse @ dense (forward and gradient) is ~3x faster than the dense batched matmul.
        self._attach_probes, self._attach_spen = (
            torch.block_diag(*attach_matrix(name)).to_sparse().coalesce()
            for name in ("probe", "spen"))  # fmt: skip
        # Contacts: only K of 140 per hand are active, so gather their frames instead.
        self._contact_slot = self._fk.slot_of_body[right.contact_body]  # [140]
        self._contact_local = torch.stack([torch.cat([hk.contact_local, torch.ones(
            hk.n_contacts, 1, dtype=dtype)], 1) for hk in self.hands])  # [2, 140, 4] fmt: skip

    def split(self, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return pose[..., :3], rot6d_to_matrix(pose[..., 3:9]), pose[..., 9:]

    def forward(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> PosedHands:
        """Packed pose [B, 2, 31] and contact indices [B, 2, K] -> posed point sets of both
        hands (one batched FK over both hands, one attachment matmul per point set;
        :meth:`forward_reference` is the per-hand reference it is tested against)."""
        if pose.ndim != 3 or pose.shape[1:] != (2, POSE_DIM):
            raise ValueError(f"pose must be [B, 2, {POSE_DIM}], got {tuple(pose.shape)}")
        trans, rot, joints = self.split(pose)
        b = pose.shape[0]
        frames = self._fk.forward_slots(trans, rot, joints)  # [B, 2, nb, 3, 4], slot order
        # per hand, the attached bodies' frame columns, stacked over the two hands
        cols = frames.index_select(2, self._attach_slots).permute(1, 2, 4, 0, 3)
        cols = cols.reshape(-1, b * 3)  # [2 x 4 x attached bodies, B * 3]
        probes, spen = (torch.sparse.mm(m, cols).view(2, -1, b, 3).permute(2, 0, 1, 3)
                        for m in (self._attach_probes, self._attach_spen))  # fmt: skip
        hand = torch.arange(2).view(1, 2, 1)
        active = frames[torch.arange(b).view(b, 1, 1), hand, self._contact_slot[contact_idx]]
        local = self._contact_local[hand, contact_idx]  # [B, 2, K, 4]
        contacts = (active @ local.unsqueeze(-1)).squeeze(-1)
        return PosedHands(frames, self._fk.slot_of_body, contacts, spen, probes)

    def forward_reference(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> PosedHands:
        """The straightforward computation :meth:`forward` must equal: each hand's own
        :meth:`HandKinematics.forward` and point transforms."""
        trans, rot, joints = self.split(pose)
        out: dict[str, list[torch.Tensor]] = {k: [] for k in ("frames", "c", "s", "u")}
        rows = torch.arange(pose.shape[0]).unsqueeze(1)
        for h, hk in enumerate(self.hands):
            r, p = hk.forward(trans[:, h], rot[:, h], joints[:, h])
            idx = contact_idx[:, h]
            body = hk.contact_body[idx]  # [B, K]
            local = hk.contact_local[idx]  # [B, K, 3]
            out["c"].append((r[rows, body] @ local.unsqueeze(-1)).squeeze(-1) + p[rows, body])
            out["s"].append(hk.transform(r, p, hk.spen_body, hk.spen_local))
            out["u"].append(hk.transform(r, p, hk.probe_body, hk.probe_local))
            out["frames"].append(torch.cat([r, p.unsqueeze(-1)], dim=-1))
        return PosedHands(torch.stack(out["frames"], 1), torch.arange(self.hands[0].n_bodies),
                          *(torch.stack(out[k], 1) for k in ("c", "s", "u")))  # fmt: skip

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
