"""Exact finger-finger penetration of one hand: capsule against capsule.

The self-penetration term of BimanGrasp (``energy.e_spen``) compares 41 keypoints per hand; two
finger capsules can cross between keypoints, and the validator (protocol 2) rejects any grasp
whose fingers overlap by 1 mm or more. This term measures what the validator measures for the
fingers: for every pair of capsules on different finger groups (``bidex_common.hand.
finger_group``) the depth ``r_i + r_j - |segment_i - segment_j|``, from the exact distance
between the two capsule axes.
"""

from __future__ import annotations

import torch

from bidex_common.hand import finger_group
from bidex_common.hand_kinematics import HandKinematics


def capsule_pairs(hand: HandKinematics) -> tuple[torch.Tensor, torch.Tensor]:
    """Index pairs (i < j) of the hand's capsules that lie on different finger groups."""
    group = [finger_group(hand.body_names[int(b)]) for b in hand.cap_body]
    pairs = [(i, j) for i in range(len(group)) for j in range(i + 1, len(group))
             if group[i] != group[j]]  # fmt: skip
    first, second = zip(*pairs, strict=True) if pairs else ((), ())
    return torch.as_tensor(first, dtype=torch.long), torch.as_tensor(second, dtype=torch.long)


def segment_distance(a0: torch.Tensor, a1: torch.Tensor, b0: torch.Tensor, b1: torch.Tensor,
                     eps: float = 1e-12) -> torch.Tensor:  # fmt: skip
    """Distance between segments [..., 3] a0-a1 and b0-b1 (closest points clamped to both
    segments; the standard closed form, see Ericson, Real-Time Collision Detection 5.1.9)."""
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    a = (d1 * d1).sum(-1).clamp(min=eps)
    e = (d2 * d2).sum(-1).clamp(min=eps)
    f = (d2 * r).sum(-1)
    c = (d1 * r).sum(-1)
    b = (d1 * d2).sum(-1)
    denom = (a * e - b * b).clamp(min=eps)
    s = ((b * f - c * e) / denom).clamp(0, 1)
    t = (b * s + f) / e
    # t outside [0, 1]: clamp it and recompute s for that end of segment b
    t_clamped = t.clamp(0, 1)
    s = torch.where(t == t_clamped, s, ((b * t_clamped - c) / a).clamp(0, 1))
    gap = (a0 + s.unsqueeze(-1) * d1) - (b0 + t_clamped.unsqueeze(-1) * d2)
    return (gap.square().sum(-1) + eps).sqrt()


class FingerCollision:
    """Finger-finger penetration of posed hands, per hand: [B, nb, 3, 3] frames -> [B]."""

    def __init__(self, hand: HandKinematics, margin: float = 0.0) -> None:
        self.hand = hand
        self.first, self.second = capsule_pairs(hand)
        self.reach = hand.cap_radius[self.first] + hand.cap_radius[self.second] + margin

    def depths(self, rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """[B, pairs] penetration depth (negative: the capsules are apart)."""
        geoms = self.hand.posed_geoms(rot, pos)
        dist = segment_distance(geoms.p0[:, self.first], geoms.p1[:, self.first],
                                geoms.p0[:, self.second], geoms.p1[:, self.second])
        return self.reach - dist

    def __call__(self, rot: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        return torch.relu(self.depths(rot, pos)).sum(-1)
