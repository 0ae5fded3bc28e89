"""BimanGrasp-style grasp energy: separate terms, weights in one dataclass.

Every term returns a per-hand tensor [B, 2] (terms that couple the hands split their value
evenly), so the same code serves bimanual optimisation (accept/reject a pair on the sum)
and independent single-hand optimisation (Uni2Bim: accept/reject each hand on its own row,
with force closure computed per hand and no hand-hand term).

Units: distances in metres. Defaults follow BimanGrasp's weights:
E = E_fc + 100 E_dis + 125 E_pen + 10 E_spen + 10 E_hand_hand + 1 E_joints (+ 0.5 E_vew).

Optional (off by default, ``w_table = 0``): E_table, the hands' penetration below the plane
z = ``table_height`` of the object's frame, for an object resting on a table (the robot graph
builds its object model in the base frame, where the table top is a known height).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from bidex_refine.hand_pair import HandPair, PosedHands
from bidex_refine.object_model import ObjectModel
from bidex_refine.self_collision import FingerCollision

FC_FORMS = ("dexgraspnet", "bimangrasp")
COUPLINGS = ("bimanual", "independent")


@dataclass(frozen=True)
class EnergyConfig:
    w_fc: float = 1.0
    w_dis: float = 100.0
    w_pen: float = 125.0
    w_spen: float = 10.0
    w_hand_hand: float = 10.0
    w_joints: float = 1.0
    w_vew: float = 0.0  # BimanGrasp's wrench-volume term; off by default (needs the SVD form)
    # "dexgraspnet": ||sum_k w(n_k)||^2, the squared net wrench of unit normal forces. Smooth
    # and cheap, and zero exactly when the normals balance. "bimangrasp": log(s_max/s_min+1)/10
    # of the 6 x K grasp matrix; its SVD gradient is ill-conditioned when singular values
    # meet, which the annealer tolerates but the gradient check does not.
    fc_form: str = "dexgraspnet"
    coupling: str = "bimanual"
    spen_threshold: float = 0.02  # m, keypoint pairs closer than this are penalised
    pen_margin: float = 0.0005  # m: keep the hand surface this far out (validation: < 1 mm)
    # Table plane z = table_height in the object model's frame; 0 weight = no table (the
    # library objects float in the validator, so the default must leave results unchanged).
    w_table: float = 0.0
    table_height: float = 0.0
    table_margin: float = 0.0  # m: keep the hand this far above the table top
    # Exact finger-finger penetration (capsule axes, bidex_refine.self_collision), what the
    # validator's self_collision check measures; the keypoint term above misses crossings
    # between keypoints. 0 = off.
    w_fingers: float = 0.0
    fingers_margin: float = 0.0005  # m: keep fingers this far apart (validation: < 1 mm)

    def __post_init__(self) -> None:
        if self.fc_form not in FC_FORMS:
            raise ValueError(f"fc_form must be one of {FC_FORMS}, got {self.fc_form!r}")
        if self.coupling not in COUPLINGS:
            raise ValueError(f"coupling must be one of {COUPLINGS}, got {self.coupling!r}")


def grasp_matrix(points: torch.Tensor, normals: torch.Tensor, centroid: torch.Tensor,
                 scale: float) -> torch.Tensor:  # fmt: skip
    """[B, K, 3] contacts with inward normals -> [B, 6, K] unit-normal-force wrenches.

    Torques use lever arms divided by ``scale`` (the object radius) so force and torque rows
    are comparable for objects of any size."""
    arm = (points - centroid) / scale
    torque = torch.cross(arm, normals, dim=-1)
    return torch.cat([normals, torque], dim=-1).transpose(1, 2)


def e_fc(points: torch.Tensor, normals: torch.Tensor, obj: ObjectModel, form: str) -> torch.Tensor:
    """Force-closure energy of contact sets [B, K, 3] -> [B]."""
    g = grasp_matrix(points, -normals, obj.centroid, obj.radius)
    if form == "dexgraspnet":
        return g.sum(-1).square().sum(-1)
    s = torch.linalg.svdvals(g)  # [B, 6] when K >= 6; else the rank is deficient anyway
    return torch.log(s[:, 0] / (s[:, -1] + 1e-6) + 1) / 10


def e_vew(points: torch.Tensor, normals: torch.Tensor, obj: ObjectModel) -> torch.Tensor:
    s = torch.linalg.svdvals(grasp_matrix(points, -normals, obj.centroid, obj.radius))
    return torch.exp(-torch.log(s + 1e-6).sum(-1) / 10)


def e_dis(contact_sdf: torch.Tensor) -> torch.Tensor:
    """Contact points should touch the surface: sum |sdf| per hand. [B, 2, K] -> [B, 2]."""
    return contact_sdf.abs().sum(-1)


def e_pen(probe_sdf: torch.Tensor, radius: torch.Tensor, margin: float) -> torch.Tensor:
    """Penetration depth of the hand into the object, summed per hand: [B, 2, P] -> [B, 2].

    Probes (hand_kinematics) are capsule-axis points with the capsule radius and palm-surface
    points with radius 0; a probe penetrates by radius + margin - sdf when positive."""
    return torch.relu(radius + margin - probe_sdf).sum(-1)


def e_table(probes: torch.Tensor, radius: torch.Tensor, table_height: float,
            margin: float) -> torch.Tensor:  # fmt: skip
    """Penetration of the hand probes [B, 2, P, 3] (radius [2, P]) below the table plane
    z = ``table_height``, summed per hand -> [B, 2]: a probe sphere's bottom must stay
    ``margin`` above the plane (same probes and radii as :func:`e_pen`)."""
    return torch.relu(table_height + margin + radius - probes[..., 2]).sum(-1)


SPEN_SELECT_MARGIN = 1e-4  # m: far above the ~1e-6 m error of the Gram-form distances


def e_spen(spen: torch.Tensor, pair_mask: torch.Tensor, threshold: float) -> torch.Tensor:
    """Self-penetration: keypoints of different fingers closer than ``threshold`` -> [B, 2]:
    the sum over ordered pairs (i, j) of relu(threshold - |x_i - x_j|) * mask_ij / 2.

    Only pairs closer than the threshold contribute (a few of 41 x 41 per hand), so
    gradient-free squared distances (Gram form) pick the unordered pairs i < j within
    ``threshold + SPEN_SELECT_MARGIN``, and the exact distance is taken, with gradient, on
    those alone: every pair left out has an exactly zero term. Differentiating a full cdist
    cost several times more. :func:`e_spen_reference` is the all-pairs sum."""
    flat = spen.flatten(0, 1)  # [B * 2, n, 3]
    weight = (pair_mask + pair_mask.T) / 2  # (i, j) and (j, i) together
    with torch.no_grad():
        # |x_i - x_j|^2 = [-2 x_i, |x_i|^2, 1] . [x_j, 1, |x_j|^2]: one batched matmul
        sq, one = flat.square().sum(-1, keepdim=True), torch.ones_like(flat[..., :1])
        d2 = torch.bmm(torch.cat([-2 * flat, sq, one], -1),
                       torch.cat([flat, one, sq], -1).transpose(1, 2))  # fmt: skip
        upper = torch.triu(weight != 0, diagonal=1)
        reach = max(threshold + SPEN_SELECT_MARGIN, 0.0) ** 2
        row, i, j = torch.nonzero((d2 < reach) & upper).unbind(1)
    # + 1e-20: a zero (not NaN) gradient should two keypoints ever coincide, as cdist gives
    dist = ((flat[row, i] - flat[row, j]).square().sum(-1) + 1e-20).sqrt()
    value = torch.relu(threshold - dist) * weight[i, j]
    out = flat.new_zeros(flat.shape[0]).index_add(0, row, value).view(spen.shape[:2])
    # a masked pair (i, i) has distance 0: a constant, as in the all-pairs sum
    return out + torch.diagonal(pair_mask).sum() * max(threshold, 0.0) / 2


def e_spen_reference(spen: torch.Tensor, pair_mask: torch.Tensor,
                     threshold: float) -> torch.Tensor:  # fmt: skip
    """:func:`e_spen` as the plain all-pairs sum with exact distances (the reference)."""
    flat = spen.flatten(0, 1)
    d = torch.cdist(flat, flat, compute_mode="donot_use_mm_for_euclid_dist")
    d = d.view(*spen.shape[:2], *pair_mask.shape)
    return (torch.relu(threshold - d) * pair_mask).sum((-1, -2)) / 2


def probe_signed_distance(obj: ObjectModel, probes: torch.Tensor) -> torch.Tensor:
    """``obj.signed_distance`` at probes [B, 2, P, 3] -> [B, 2, P]. The lookup is pointwise, so
    when the probes are a hand-major view ([2, P, B, 3] in memory, as
    :meth:`HandPair.forward` makes them) it runs on that memory directly instead of on a
    batch-major copy."""
    hand_major = probes.permute(1, 2, 0, 3)
    if hand_major.is_contiguous():
        return obj.signed_distance(hand_major).permute(2, 0, 1)
    return obj.signed_distance(probes)


HAND_PAIR_RANGE = 0.3  # m between hand centres beyond which two hands cannot touch


def e_hand_hand(hands: HandPair, posed: PosedHands) -> torch.Tensor:
    """Symmetric hand-hand penetration -> [B]: each hand's penetration probes against the
    other hand's exact capsule/box SDF, in both directions (the released BimanGrasp code
    checks only one). Evaluated only for pairs whose hands are within reach of each other
    and whose bounding spheres come within a probe radius, and there only for the probes
    inside the other hand's bounding sphere (grown by the probe's radius): every other
    probe's SDF is at least its radius, so its penetration is exactly zero: without the cut
    this term dominates the energy's cost."""
    b = posed.probes.shape[0]
    centre = posed.spen.mean(2)  # [B, 2, 3]
    near = torch.nonzero((centre[:, 0] - centre[:, 1]).norm(dim=-1) < HAND_PAIR_RANGE)[:, 0]
    out = posed.probes.new_zeros(b)
    if near.numel() == 0:
        return out
    rot, pos = posed.body_frames(near)
    geoms = [hand.posed_geoms(rot[:, h], pos[:, h]) for h, hand in enumerate(hands.hands)]
    with torch.no_grad():
        spheres = [hand.bounding_sphere(g) for hand, g in zip(hands.hands, geoms, strict=True)]
        # Every probe lies within its own hand's sphere, so two hands whose spheres stay
        # farther apart than the largest probe radius (plus rounding slack) cannot touch.
        reach = spheres[0][1] + spheres[1][1] + float(hands.probe_radius.max()) + 1e-6
        touching = torch.nonzero((spheres[0][0] - spheres[1][0]).norm(dim=-1) < reach)[:, 0]
    if touching.numel() == 0:
        return out
    rows = near[touching]
    slot = torch.full((b,), -1, dtype=torch.long)  # batch row -> index into near
    slot[near] = torch.arange(near.numel())
    for into, source in ((1, 0), (0, 1)):  # left hand's SDF at right probes, then the reverse
        hand, radius = hands.hands[into], hands.probe_radius[source]
        with torch.no_grad():
            # The probe test runs on the whole batch, in the probes' own memory layout (no
            # gather of the touching rows); other rows get a sphere of radius -inf.
            centre = posed.probes.new_zeros(b, 3).index_copy(0, rows, spheres[into][0][touching])
            sphere_r = posed.probes.new_full((b,), -torch.inf).index_copy(
                0, rows, spheres[into][1][touching])  # fmt: skip
            gap = posed.probes[:, source] - centre.unsqueeze(1)  # [B, P, 3]
            # per component: a size-3 reduction over a strided view is ~2.5x slower
            gap2 = gap[..., 0] * gap[..., 0] + gap[..., 1] * gap[..., 1] + gap[..., 2] * gap[..., 2]
            # inside the sphere grown by the probe radius (squared: no root over all probes)
            reach = (sphere_r[:, None] + radius).clamp(min=0).square()
            pair, probe = torch.nonzero(gap2 < reach).unbind(1)
        if pair.numel() == 0:
            continue
        # The selected probes re-posed from their body frames: indexing the full probe
        # tensor would scatter its gradient into a zero-filled copy of all the probes.
        src = hands.hands[source]
        frame = posed.frames[pair, source, posed.body_index[src.probe_body[probe]]]
        x = frame[..., 3] + (frame[..., :3] @ src.probe_local[probe].unsqueeze(-1))[..., 0]
        sdf = hand.geom_distance(geoms[into][slot[pair]], x.unsqueeze(1))[:, 0]
        out = out.index_add(0, pair, torch.relu(radius[probe] - sdf))
    return out


def e_joints(joints: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    """Hinge on joint limits: [B, 2, 22] -> [B, 2]."""
    return (torch.relu(joints - upper) + torch.relu(lower - joints)).sum(-1)


class GraspEnergy:
    """Evaluates all terms for a batch of candidate pairs on one object."""

    def __init__(self, obj: ObjectModel, config: EnergyConfig = EnergyConfig(),
                 hands: HandPair | None = None) -> None:  # fmt: skip
        self.obj = obj
        self.config = config
        self.hands = hands or HandPair()
        self._fingers = ([FingerCollision(h, config.fingers_margin) for h in self.hands.hands]
                         if config.w_fingers else [])  # fmt: skip

    def terms(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> dict[str, torch.Tensor]:
        """Unweighted terms, each [B, 2] (pair terms split evenly over the two hands)."""
        cfg, hands, obj = self.config, self.hands, self.obj
        posed: PosedHands = hands.forward(pose, contact_idx)
        b, _, k, _ = posed.contacts.shape
        contact_sdf, contact_n = obj.query(posed.contacts)  # [B, 2, K], [B, 2, K, 3]
        probe_sdf = probe_signed_distance(obj, posed.probes)  # [B, 2, P]
        out = {
            "dis": e_dis(contact_sdf),
            "pen": e_pen(probe_sdf, hands.probe_radius, cfg.pen_margin),
            "spen": e_spen(posed.spen, hands.spen_pair_mask, cfg.spen_threshold),
            "joints": e_joints(pose[..., 9:], hands.lower, hands.upper),
        }
        if self._fingers:
            rot, pos = posed.rot, posed.pos
            out["fingers"] = torch.stack([term(rot[:, h], pos[:, h])
                                          for h, term in enumerate(self._fingers)], 1)
        if cfg.w_table:  # only when enabled: the default energy keeps its terms and cost
            out["table"] = e_table(posed.probes, hands.probe_radius, cfg.table_height,
                                   cfg.table_margin)  # fmt: skip
        if cfg.coupling == "bimanual":
            both_p = posed.contacts.reshape(b, 2 * k, 3)
            both_n = contact_n.reshape(b, 2 * k, 3)
            fc = e_fc(both_p, both_n, obj, cfg.fc_form)
            out["fc"] = fc.unsqueeze(1).expand(b, 2) / 2
            hh = e_hand_hand(hands, posed)
            out["hand_hand"] = hh.unsqueeze(1).expand(b, 2) / 2
            if cfg.w_vew:
                out["vew"] = e_vew(both_p, both_n, obj).unsqueeze(1).expand(b, 2) / 2
        else:
            fc = e_fc(posed.contacts.flatten(0, 1), contact_n.flatten(0, 1), obj, cfg.fc_form)
            out["fc"] = fc.view(b, 2)
            out["hand_hand"] = torch.zeros_like(out["fc"])
            if cfg.w_vew:
                vew = e_vew(posed.contacts.flatten(0, 1), contact_n.flatten(0, 1), obj)
                out["vew"] = vew.view(b, 2)
        return out

    def weighted(self, terms: dict[str, torch.Tensor]) -> torch.Tensor:
        """Per-hand weighted sum [B, 2]."""
        cfg = self.config
        total = torch.zeros_like(terms["dis"])
        for name, value in terms.items():
            total = total + getattr(cfg, f"w_{name}") * value
        return total

    def __call__(self, pose: torch.Tensor, contact_idx: torch.Tensor) -> torch.Tensor:
        return self.weighted(self.terms(pose, contact_idx))
