"""Initial hand-pair poses for the optimiser: random (inflated convex hull) and keypoints.

Palm convention (hand MJCF): the palm normal is the wrist frame's -y axis, fingers point
along +z. A pose "approaching along a" has -y = a. The palm centre is the centre of the front
face of the palm's largest collision box, read from the model.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree

from bidex_common.hand import SIDES, finger_joint_limits
from bidex_common.hand_kinematics import hand_kinematics
from bidex_refine.hand_pair import N_ACTIVE_CONTACTS, HandPair


@dataclass(frozen=True)
class InitConfig:
    hull_inflation: float = 0.2  # x object radius (DexGraspNet)
    palm_distance: tuple[float, float] = (0.03, 0.08)  # m beyond the inflated hull (random)
    keypoint_offset: float = 0.05  # m from the keypoint to the palm centre (keypoints)
    # keypoints: approach direction between the paper's ray to the centre of mass (0) and the
    # inward surface normal at the keypoint (1); see keypoint_init
    normal_weight: float = 0.0
    cone_deg: float = 30.0  # approach jitter
    joint_sigma: float = 0.1  # x joint range, truncated normal around the open pose
    open_flexion: float = 0.2  # open pose: each flexion joint at this fraction of its range
    thumb_opposition: float = 0.6  # THJ4 fraction of its range toward the palm
    # keypoints: "ray" is the paper's start (palm facing the ray to the centre of mass, open
    # hand, random twist); "prior" places each hand as a validated grasp held the most similar
    # surface patch (bidex_refine.grasp_prior), pre-shaped, at its standoff
    start: str = "ray"
    prior_top_k: int = 8  # prior: draw among this many most similar records
    # prior: instead of drawing one of the top_k at random, take the one whose transferred
    # hand penetrates the object least (summed probe depth, as E_pen measures it): a grasp of
    # another object may overlap this one, most on thin walls and stems
    prior_rerank: bool = False
    prior_backoff: float = 0.0  # prior: m the hand is moved out along the surface normal
    prior_open: float = 0.0  # prior: fraction of the way from the stored joints to open_pose
    # active contacts at the start: "random" (DexGraspNet) or "nearest" (the contact
    # candidates nearest the surface, one per body: the links that face it)
    contacts: str = "random"
    # keypoints: draw this many times the candidates' keypoint pairs, build every start and
    # keep the candidates whose starts collide least (object, other hand, own fingers: see
    # start_collision). A start through a thin wall or into the other hand stays there; 1 =
    # no pool
    start_pool: int = 1

    def __post_init__(self) -> None:
        if self.start not in ("ray", "prior"):
            raise ValueError(f"start must be 'ray' or 'prior', got {self.start!r}")
        if self.contacts not in ("random", "nearest"):
            raise ValueError(f"contacts must be 'random' or 'nearest', got {self.contacts!r}")
        if not 0.0 <= self.prior_open <= 1.0:
            raise ValueError(f"prior_open must be in [0, 1], got {self.prior_open}")
        if not (isinstance(self.start_pool, int) and self.start_pool >= 1):
            raise ValueError(f"start_pool must be a positive integer, got {self.start_pool!r}")


def palm_center_local(side: str) -> np.ndarray:
    """Centre of the palm's front face (largest collision box, -y face) in the wrist frame."""
    hk = hand_kinematics(side, torch.float64)
    k = int(torch.argmax(hk.box_half.prod(-1)))
    c, rot, h = hk.box_center[k].numpy(), hk.box_rot[k].numpy(), hk.box_half[k].numpy()
    return c + rot @ np.array([0.0, -h[1], 0.0])


def open_pose(side: str, config: InitConfig = InitConfig()) -> np.ndarray:
    """A canonical open hand: flexion joints slightly bent, thumb rotated toward the palm."""
    from bidex_common.hand import finger_joint_names

    lim = finger_joint_limits(side)
    names = finger_joint_names(side)
    lo, hi = lim[:, 0], lim[:, 1]
    q = np.zeros(len(names))
    flex = ~np.isclose(np.abs(lo), np.abs(hi))
    toward = np.where(np.abs(hi) > np.abs(lo), hi, lo)
    q[flex] = config.open_flexion * toward[flex]
    q[names.index("THJ4")] = config.thumb_opposition * hi[names.index("THJ4")]
    return q


def rotation_from_approach(approach: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """[B,3] unit approach directions + [B] twist angles -> [B,3,3] with -y = approach."""
    a = approach / np.linalg.norm(approach, axis=-1, keepdims=True)
    helper = np.where(np.abs(a[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.cross(a, u)
    fingers = np.cos(twist)[:, None] * u + np.sin(twist)[:, None] * v  # perpendicular to a
    y = -a
    x = np.cross(y, fingers)
    return np.stack([x, y, fingers], axis=-1)


def _jitter_in_cone(dirs: np.ndarray, cone_deg: float, rng: np.random.Generator) -> np.ndarray:
    """Rotate each unit direction by a random angle in [0, cone] about a random axis."""
    n = dirs.shape[0]
    axis = np.cross(dirs, rng.normal(size=(n, 3)))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    ang = np.deg2rad(cone_deg) * rng.random(n)
    c, s = np.cos(ang)[:, None], np.sin(ang)[:, None]
    along = axis * (axis * dirs).sum(-1, keepdims=True)
    out = dirs * c + np.cross(axis, dirs) * s + along * (1 - c)
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _sample_joints(n: int, config: InitConfig, rng: np.random.Generator) -> np.ndarray:
    out = np.empty((n, 2, 22))
    for h, side in enumerate(SIDES):
        lim = finger_joint_limits(side)
        mu = open_pose(side, config)
        sigma = config.joint_sigma * (lim[:, 1] - lim[:, 0])
        q = mu + sigma * rng.normal(size=(n, 22))
        # truncated normal: resample the few draws outside the limits, then clip
        for _ in range(8):
            bad = (q < lim[:, 0]) | (q > lim[:, 1])
            if not bad.any():
                break
            q[bad] = (mu + sigma * rng.normal(size=(n, 22)))[bad]
        out[:, h] = np.clip(q, lim[:, 0], lim[:, 1])
    return out


def _wrist_from_palm(palm_center: np.ndarray, rot: np.ndarray, side: str) -> np.ndarray:
    return palm_center - np.einsum("bij,j->bi", rot, palm_center_local(side))


def _assemble(palm_centers: np.ndarray, approaches: np.ndarray, config: InitConfig,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """[B,2,3] palm centres and [B,2,3] approach directions -> wrist pos, rot, joints."""
    n = palm_centers.shape[0]
    pos = np.empty((n, 2, 3))
    rot = np.empty((n, 2, 3, 3))
    for h, side in enumerate(SIDES):
        rot[:, h] = rotation_from_approach(approaches[:, h], rng.uniform(0, 2 * np.pi, n))
        pos[:, h] = _wrist_from_palm(palm_centers[:, h], rot[:, h], side)
    return pos, rot, _sample_joints(n, config, rng)


def random_init(asset, n: int, seed: int, config: InitConfig = InitConfig()
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """DexGraspNet-style: points on the object's inflated convex hull, approach inward with
    cone jitter and random roll; the second hand starts on the opposite side (the first
    point mirrored through the centre of mass, projected back onto the inflated hull).

    Uses ``asset``'s own hull (a public implementation reused the last object's hull for
    every object's right hand)."""
    if n <= 0:
        raise ValueError(f"number of candidates must be positive, got {n}")
    rng = np.random.default_rng(seed)
    hull = asset.mesh.convex_hull
    center = np.asarray(asset.com, dtype=float)
    radius = float(asset.bbox_diagonal) / 2
    inflated = hull.copy()
    offset = inflated.vertices - center
    inflated.vertices = inflated.vertices + config.hull_inflation * radius * offset / (
        np.linalg.norm(offset, axis=1, keepdims=True) + 1e-12)  # fmt: skip
    first, _ = trimesh.sample.sample_surface(inflated, n, seed=int(rng.integers(2**31)))
    mirrored = 2 * center - first
    second, _, _ = trimesh.proximity.closest_point(inflated, mirrored)
    points = np.stack([first, second], axis=1)  # [n, 2, 3] on the inflated hull
    on_hull, _, _ = trimesh.proximity.closest_point(hull, points.reshape(-1, 3))
    inward = on_hull.reshape(n, 2, 3) - points
    inward /= np.linalg.norm(inward, axis=-1, keepdims=True) + 1e-12
    approach = _jitter_in_cone(inward.reshape(-1, 3), config.cone_deg, rng).reshape(n, 2, 3)
    dist = rng.uniform(*config.palm_distance, size=(n, 2, 1))
    return _assemble(points - approach * dist, approach, config, rng)


def keypoint_init(asset, keypoints: np.ndarray, seed: int, config: InitConfig = InitConfig(),
                  prior=None, exclude_object: str | None = None, pick=None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Paper section II-D: per candidate and hand a surface keypoint x_h [B, 2, 3] (hand order
    right, left). Approach a_h = (c_O - x_h)/|c_O - x_h|, palm normal along a_h, random twist
    about a_h, palm centre ``keypoint_offset`` outside the surface along -a_h.

    ``config.normal_weight`` w > 0 tilts a_h toward the inward normal -n(x_h) of the object
    point nearest the keypoint: a_h = normalise((1 - w) a_com + w (-n)). Where the surface
    is not facing the centre of mass (the end of a long object, a handle, a rim) the ray to
    the centre runs nearly along the surface and the palm starts inside the object or
    grazing it; along the normal it starts facing the surface.

    ``config.start == "prior"`` instead retrieves each hand's pose from ``prior`` (a
    :class:`bidex_refine.grasp_prior.GraspPrior`; ``exclude_object`` leaves out one object's
    records), backed off ``config.prior_backoff`` along the normal and opened by
    ``config.prior_open``. With ``config.prior_rerank`` a hand takes, of its
    ``config.prior_top_k`` most similar records, the least penetrating one, or the one
    ``pick(pos, rot, q, depth)`` chooses ([B, 2, k] arrays and penetration depths -> [B, 2]
    indices; e.g. the arms' reachability, ``bidex_refine.reach``)."""
    keypoints = np.asarray(keypoints, dtype=float)
    if keypoints.ndim != 3 or keypoints.shape[1:] != (2, 3):
        raise ValueError(f"keypoints must be [B, 2, 3], got {keypoints.shape}")
    if not np.isfinite(keypoints).all():
        raise ValueError("keypoints contain NaN or inf")
    if config.start == "prior":
        return _prior_init(asset, keypoints, seed, config, prior, exclude_object, pick)
    rng = np.random.default_rng(seed)
    center = np.asarray(asset.com, dtype=float)
    approach = center - keypoints
    norm = np.linalg.norm(approach, axis=-1, keepdims=True)
    if (norm < 1e-6).any():
        raise ValueError("a keypoint coincides with the object's centre of mass")
    approach /= norm
    w = float(config.normal_weight)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f"normal_weight must be in [0, 1], got {w}")
    if w > 0:
        points = np.asarray(asset.points, dtype=float)
        normals = np.asarray(asset.normals, dtype=float)
        nearest = cKDTree(points).query(keypoints.reshape(-1, 3))[1]
        inward = -normals[nearest].reshape(keypoints.shape)
        blend = (1 - w) * approach + w * inward
        norm = np.linalg.norm(blend, axis=-1, keepdims=True)
        # opposite directions cancel (a normal pointing at the centre): keep the ray there
        approach = np.where(norm > 1e-6, blend / np.maximum(norm, 1e-12), approach)
    return _assemble(keypoints - approach * config.keypoint_offset, approach, config, rng)


def _prior_init(asset, keypoints: np.ndarray, seed: int, config: InitConfig, prior,
                exclude_object: str | None, pick=None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    if prior is None:
        raise ValueError("the prior start needs a grasp prior (bidex train --model prior)")
    points = np.asarray(asset.points, dtype=float)
    normals = np.asarray(asset.normals, dtype=float)
    if config.prior_rerank:
        from bidex_refine.grasp_prior import choose

        top = prior.retrieve_top(points, normals, keypoints, config.prior_top_k, exclude_object)
        depth = penetration_depths(*top, asset.signed_distance)
        pos, rot, q = choose(*top, depth.argmin(-1) if pick is None else pick(*top, depth))
    else:
        pos, rot, q = prior.retrieve(points, normals, keypoints, seed, config.prior_top_k,
                                     exclude_object)  # fmt: skip
    if config.prior_backoff:
        nearest = cKDTree(points).query(keypoints.reshape(-1, 3))[1]
        pos = pos + config.prior_backoff * normals[nearest].reshape(keypoints.shape)
    if config.prior_open:
        for h, side in enumerate(SIDES):
            q[:, h] += config.prior_open * (open_pose(side, config) - q[:, h])
    return pos, rot, q


def penetration_depths(pos: np.ndarray, rot: np.ndarray, joints: np.ndarray,
                       signed_distance) -> np.ndarray:
    """Per candidate and hand, how deep each of k hand poses (pos [B, 2, k, 3], rot
    [B, 2, k, 3, 3], joints [B, 2, k, 22]) penetrates the object -> [B, 2, k] metres: the
    hand's penetration probes' (radius - signed distance)+ summed, as ``E_pen`` sums it;
    ``signed_distance`` maps [P, 3] numpy points to [P] (positive outside). Its argmin over
    the last axis is the least penetrating pose (the grasp-ready start's rerank)."""
    b, _, k = pos.shape[:3]
    hands = _hand_pair()

    def pairs(a: np.ndarray) -> torch.Tensor:  # [B, 2, k, ...] -> [B*k, 2, ...]
        return torch.as_tensor(np.moveaxis(a, 2, 1).reshape(b * k, 2, *a.shape[3:]),
                               dtype=hands.dtype)  # fmt: skip

    pose = hands.pack(pairs(pos), pairs(rot), pairs(joints))
    with torch.no_grad():
        probes = hands.forward(pose, torch.zeros(b * k, 2, N_ACTIVE_CONTACTS,
                                                 dtype=torch.long)).probes  # fmt: skip
    pts = probes.reshape(-1, 3).numpy().astype(np.float64)
    sdf = np.asarray(signed_distance(pts), dtype=np.float64).reshape(probes.shape[:3])
    depth = np.maximum(hands.probe_radius.numpy()[None] - sdf, 0.0).sum(-1)  # [B*k, 2]
    return np.moveaxis(depth.reshape(b, k, 2), 1, 2)


@lru_cache(maxsize=1)
def _hand_pair() -> HandPair:
    """The hand kinematics, read once per process."""
    return HandPair()


def nearest_contacts(hands: HandPair, pose: torch.Tensor, signed_distance) -> torch.Tensor:
    """[B, 2, K] contact indices: per hand the K contact candidates nearest the object's
    surface (smallest |signed distance|), at most one per hand body, so the active contacts
    sit on K different links that face the surface."""
    b, n = pose.shape[0], hands.n_contact_candidates
    every = torch.arange(n).expand(b, 2, n)
    with torch.no_grad():
        points = hands.forward(pose, every).contacts  # [B, 2, n, 3]
        score = signed_distance(points.reshape(-1, 3)).abs().reshape(b, 2, n)
    body = hands.hands[0].contact_body  # [n], the same attachment for both hands
    chosen = []
    for _ in range(N_ACTIVE_CONTACTS):  # K picks, each over the whole batch at once
        pick = score.argmin(-1)  # [B, 2]
        chosen.append(pick)
        score = score.masked_fill(body[None, None, :] == body[pick].unsqueeze(-1), float("inf"))
    return torch.stack(chosen, -1)


def initial_state(hands: HandPair, pos: np.ndarray, rot: np.ndarray, joints: np.ndarray,
                  seed: int, signed_distance=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Packed pose [B,2,31] and active contact indices [B,2,4]: random, or with
    ``signed_distance`` (a torch callable [P, 3] -> [P]) the ones nearest the surface."""
    pose = hands.pack(*(torch.as_tensor(a, dtype=hands.dtype) for a in (pos, rot, joints)))
    if not torch.isfinite(pose).all():
        raise ValueError("initial poses contain NaN or inf")
    if signed_distance is not None:
        return pose, nearest_contacts(hands, pose, signed_distance)
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randint(hands.n_contact_candidates, (pose.shape[0], 2, N_ACTIVE_CONTACTS),
                        generator=gen)  # fmt: skip
    return pose, idx


def start_collision(energy, pose: torch.Tensor, contact_idx: torch.Tensor) -> np.ndarray:
    """How much each start [B, 2, 31] collides -> [B]: the weighted penetration terms of
    ``energy`` (a :class:`bidex_refine.energy.GraspEnergy`): hand-object (``pen``),
    hand-hand and self-penetration, summed over both hands. The other terms (contact
    distance, force closure, joint limits) are what a short refinement fixes; a collision
    through a thin wall or into the other hand it seldom undoes."""
    with torch.no_grad():
        terms = energy.terms(pose, contact_idx)
    cfg = energy.config
    total = (cfg.w_pen * terms["pen"] + cfg.w_hand_hand * terms["hand_hand"]
             + cfg.w_spen * terms["spen"])  # fmt: skip
    return total.sum(-1).double().numpy()


def least_colliding(collision: np.ndarray, n: int) -> np.ndarray:
    """Indices of the ``n`` least colliding starts (``start_collision``), in their drawn
    order; NaN ranks last."""
    collision = np.where(np.isfinite(collision), collision, np.inf)
    keep = np.argsort(collision, kind="stable")[:n]
    return np.sort(keep)
