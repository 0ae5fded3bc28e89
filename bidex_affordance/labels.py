"""Affordance labels from validated grasps (paper section II-B).

Per valid grasp and hand: the hand's surface samples are posed at the grasp; object points
near the hand are selected by their hand distance normalised by the object's bounding-box
diagonal; their inverse-distance-weighted centroid is projected to the nearest sampled
object point: that index is the hand's keypoint x*_h.

Heatmaps are Gaussians A(x_i) = exp(-|x_i - x*|^2 / (2 sigma^2)) with
sigma = SIGMA_FACTOR x bbox diagonal. The first-hand target of an object aggregates all its
keypoints into a multi-centre map: the sum of their Gaussians (a kernel density of where the
valid grasps touch), scaled to a maximum of 1 (:func:`first_hand_target`). Not the max over
the Gaussians: every keypoint then lifts its neighbourhood to 1 however rarely grasps touch
there, so the map fills the object as grasps accumulate (on our shards, the share of points
>= 0.5 went from 0.41 with a quarter of an object's grasps to 0.75 with all of its 224
candidates' grasps; the density map's share was 0.16), and a model trained on it learns
"anywhere". Which hand is "first": both orders of a
valid pair are cooperative pairs, so every valid grasp yields two second-hand samples,
(first = right keypoint, second = left) and (first = left, second = right); each sample keeps
the physical side of its first hand. A sample's second-hand target is one Gaussian at its own
partner ("pair", the default) or the density of the partners of every pair whose first keypoint
lies within one sigma of its own ("compatible"; :func:`second_hand_targets`): the labels
complete one first contact in several places, and a pair target asks a model to guess which.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from bidex_affordance import SECOND_TARGETS
from bidex_common.grasp import BimanualGrasp
from bidex_common.hand import SIDES
from bidex_common.hand_kinematics import hand_kinematics

SIGMA_FACTOR = 0.05  # sigma = 5% of the bbox diagonal: 2-3.5 cm on our 0.3-0.7 m objects
CONTACT_RADIUS_FACTOR = 0.02  # object points within 2% of the diagonal of the hand count
MIN_CONTACT_POINTS = 8  # else fall back to the nearest points


@dataclass(frozen=True)
class LabelConfig:
    sigma_factor: float = SIGMA_FACTOR
    contact_radius_factor: float = CONTACT_RADIUS_FACTOR
    min_contact_points: int = MIN_CONTACT_POINTS


def posed_hand_surface(grasps: BimanualGrasp) -> np.ndarray:
    """Hand surface samples at each grasp: [B, 2, P, 3] in the grasps' frame."""
    out = []
    for h, side in enumerate(SIDES):
        hk = hand_kinematics(side, torch.float64)
        rot, pos = hk.forward(torch.as_tensor(grasps.wrist_pos[:, h]),
                              torch.as_tensor(grasps.wrist_rot[:, h]),
                              torch.as_tensor(grasps.joints[:, h]))  # fmt: skip
        out.append(hk.transform(rot, pos, hk.surface_body, hk.surface_local).numpy())
    return np.stack(out, axis=1)


LABEL_BATCH = 4  # grasps per distance matrix: each costs 2 x 2048 x 8192 float64 = 268 MB


def contact_keypoints(object_points: np.ndarray, bbox_diagonal: float, grasps: BimanualGrasp,
                      config: LabelConfig = LabelConfig(), batch: int = LABEL_BATCH
                      ) -> np.ndarray:  # fmt: skip
    """Keypoint index into ``object_points`` per grasp and hand: [B, 2] (hands right, left).

    Grasps are labelled ``batch`` at a time: the hand-to-object distance matrix of all of an
    object's valid grasps at once grew to 15 GB at 58 grasps and got a datagen worker killed
    by the OOM killer."""
    obj = torch.as_tensor(np.asarray(object_points, dtype=np.float64))
    hands = torch.as_tensor(posed_hand_surface(grasps))  # [B, 2, P, 3]
    return np.concatenate([_keypoints(obj, hands[i:i + batch], bbox_diagonal, config)
                           for i in range(0, len(hands), batch)])  # fmt: skip


def _keypoints(obj: torch.Tensor, hands: torch.Tensor, bbox_diagonal: float,
               config: LabelConfig) -> np.ndarray:  # fmt: skip
    b = hands.shape[0]
    # distance from every object point to the hand (nearest hand surface sample), normalised.
    # A k-d tree per hand answers it in O(N log P); the dense [P, N] distance matrix per hand
    # that it replaces made labelling cost more than validating (0.3 s a grasp).
    from scipy.spatial import cKDTree

    obj_np = obj.numpy()
    dist = torch.as_tensor(np.stack([cKDTree(h).query(obj_np, k=1)[0] for h in
                                     hands.reshape(b * 2, -1, 3).numpy()]),
                           dtype=obj.dtype) / bbox_diagonal  # [B*2, N] fmt: skip
    radius = config.contact_radius_factor
    near = dist <= radius
    # too few points in contact range: take the closest ones instead (a light touch)
    kth = torch.topk(dist, config.min_contact_points, largest=False).values[:, -1:]
    near = near | ((near.sum(-1, keepdim=True) < config.min_contact_points) & (dist <= kth))
    weight = torch.where(near, 1.0 / (dist + 1e-3), torch.zeros_like(dist))
    centroid = (weight @ obj) / weight.sum(-1, keepdim=True)  # [B*2, 3]
    idx = torch.cdist(centroid, obj).argmin(-1)
    return idx.view(b, 2).numpy()


def gaussian_heatmap(points: np.ndarray, centers: np.ndarray, sigma: float) -> np.ndarray:
    """max_k exp(-|x - c_k|^2 / 2 sigma^2) over centres [K, 3] -> [N] (K = 1: one Gaussian)."""
    return _gaussians(points, np.atleast_2d(centers), sigma).max(axis=0).astype(np.float32)


def _gaussians(points: np.ndarray, centers: np.ndarray, sigma: float) -> np.ndarray:
    """exp(-|x - c_k|^2 / 2 sigma^2) of every point for every centre: [K, N]."""
    d2 = ((points[None, :, :] - centers[:, None, :]) ** 2).sum(-1)
    return np.exp(-d2 / (2 * sigma**2))


def first_hand_target(points: np.ndarray, keypoints: np.ndarray, sigma: float) -> np.ndarray:
    """The multi-centre first-hand target [N] of keypoint indices ``keypoints`` (any shape;
    every entry a centre): the sum of their Gaussians divided by its maximum, so regions that
    many valid grasps touch approach 1 and a rarely touched one stays low (see the module
    docstring for why not the max)."""
    centers = np.asarray(points)[np.asarray(keypoints, dtype=np.int64).reshape(-1)]
    if len(centers) == 0:
        raise ValueError("a first-hand target needs at least one keypoint")
    density = np.zeros(len(points), dtype=np.float64)
    for i in range(0, len(centers), 64):  # 64 x N distances at a time
        density += _gaussians(points, centers[i:i + 64], sigma).sum(axis=0)
    return (density / density.max()).astype(np.float32)


# Second-hand targets (SECOND_TARGETS): "pair", one Gaussian at the pair's own second
# keypoint (the paper's "compatible second-hand heatmap" read as that grasp's partner);
# "compatible", the multi-centre map of the second keypoints of every pair whose first keypoint
# lies within COMPATIBLE_RADIUS sigma of this one (the partners the labels allow for it).
COMPATIBLE_RADIUS = 1.0  # in sigma, as the second_neighbours reference of Table II


def ordered_pairs(keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(first indices [2G], second indices [2G], first sides) of the keypoint index pairs
    [G, 2] (right, left): both hand orders of every grasp, (right, left) then (left, right),
    grasp after grasp -- the order of every second-hand sample list."""
    keypoints = np.asarray(keypoints, dtype=np.int64).reshape(-1, 2)
    first = keypoints.reshape(-1)
    second = keypoints[:, ::-1].reshape(-1)
    return first, second, ["right", "left"] * len(keypoints)


def second_hand_targets(points: np.ndarray, keypoints: np.ndarray, sigma: float,
                        kind: str = "pair", radius: float = COMPATIBLE_RADIUS
                        ) -> np.ndarray:  # fmt: skip
    """Second-hand targets [2G, N] of every ordered pair of :func:`ordered_pairs`.
    ``kind="pair"``: one Gaussian at the pair's second keypoint. ``kind="compatible"``: the
    pairs whose first keypoint lies within ``radius * sigma`` of this pair's (itself
    included) each add a Gaussian at their second keypoint, and the sum is scaled to a
    maximum of 1, as the first-hand target is; a first contact that the labels complete in
    several places gets all of them, weighted by how often."""
    if kind not in SECOND_TARGETS:
        raise ValueError(f"second-hand target {kind!r}: choose from {SECOND_TARGETS}")
    points = np.asarray(points, dtype=np.float32)
    first, second, _ = ordered_pairs(keypoints)
    own = _gaussians(points, points[second], sigma).astype(np.float32)  # [2G, N]
    if kind == "pair":
        return own
    xyz = points[first]
    near = (np.linalg.norm(xyz[:, None] - xyz[None], axis=-1) <= radius * sigma)
    density = near.astype(np.float32) @ own  # row i: sum over i's compatible pairs
    return density / density.max(axis=1, keepdims=True)


@dataclass
class ObjectLabels:
    """All labels of one object (aligned with its 8192 surface points)."""

    object_id: str
    keypoints: np.ndarray  # [G, 2] per valid grasp: keypoint index of (right, left) hand
    first_heatmap: np.ndarray  # [N] multi-centre first-hand target
    sigma: float

    def second_samples(self, points: np.ndarray, kind: str = "pair") -> list[dict]:
        """(first keypoint, second-hand target of ``kind``) pairs, both hand orders."""
        first, second, sides = ordered_pairs(self.keypoints)
        targets = second_hand_targets(points, self.keypoints, self.sigma, kind)
        rows = zip(first, second, sides, targets, strict=True)
        return [{"first_index": int(f), "second_index": int(s), "first_side": side,
                 "second_heatmap": t} for f, s, side, t in rows]


def label_object(asset, grasps: BimanualGrasp, config: LabelConfig = LabelConfig()
                 ) -> ObjectLabels:  # fmt: skip
    """Labels from an object's *valid* grasps (object frame)."""
    if len(grasps) == 0:
        raise ValueError(f"no valid grasps to label for {asset.id}")
    points = np.asarray(asset.points, dtype=np.float64)
    kp = contact_keypoints(points, asset.bbox_diagonal, grasps, config)
    sigma = config.sigma_factor * asset.bbox_diagonal
    return ObjectLabels(asset.id, kp, first_hand_target(points, kp, sigma), sigma)


def render_labels(asset, labels: ObjectLabels, path: str, n_pairs: int = 3,
                  second_target: str = "pair") -> str:  # fmt: skip
    """PNG: object points coloured by the first-hand target, and a few (first, second)
    pairs coloured by their second-hand target of kind ``second_target``, keypoints marked
    (the pair's own second keypoint in cyan)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(asset.points)
    rng = np.random.default_rng(0)
    show = rng.choice(len(pts), size=min(3000, len(pts)), replace=False)
    samples = labels.second_samples(pts, second_target)[: 2 * n_pairs : 2]
    fig = plt.figure(figsize=(4 * (1 + len(samples)), 4))
    panels = [("first-hand target (all keypoints)", labels.first_heatmap, labels.keypoints.ravel(),
               None)]  # fmt: skip
    for s in samples:
        panels.append((f"second ({second_target}) | first ({s['first_side']} hand)",
                       s["second_heatmap"],
                       [s["second_index"]], s["first_index"]))  # fmt: skip
    for k, (title, heat, marks, first) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1, projection="3d")
        ax.scatter(*pts[show].T, c=heat[show], cmap="inferno", s=2, vmin=0, vmax=1)
        many = len(marks) > 30  # small, bare markers, or they hide the map under them
        ax.scatter(*pts[np.asarray(marks)].T, c="cyan", s=4 if many else 30, marker="o",
                   edgecolors="none" if many else "k", alpha=0.6 if many else 1.0)  # fmt: skip
        if first is not None:
            ax.scatter(*pts[[first]].T, c="lime", s=60, marker="^", edgecolors="k")
        ax.set_title(title, fontsize=9)
        ax.set_box_aspect(np.ptp(pts, axis=0))
        ax.set_axis_off()
    fig.suptitle(f"{asset.id}: affordance labels from {len(labels.keypoints)} valid grasps")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
