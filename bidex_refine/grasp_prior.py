"""A grasp-ready start from a surface keypoint: retrieve how validated grasps held a similar spot.

Every labelled keypoint of the affordance dataset comes from a validated grasp whose wrist
pose and finger joints are known. This module stores, per hand and keypoint, that hand's pose
in the keypoint's *surface frame* together with a descriptor of the surface around the
keypoint. A new keypoint on any object (a library object, a mesh, a sensed cloud) gets the
stored hand poses of the most similar surface patches, transferred into its own surface frame:
the palm at the standoff, approach and twist the validated grasp had, the fingers pre-shaped.

Surface frame at a point x with outward normal n: z = n; x = the object's up axis projected
onto the tangent plane; y = z cross x. Where the normal is nearly vertical (a top face, a
bottom) x points horizontally from x toward the cloud's centroid instead (the world x axis at
the centroid itself). Library objects and the robot's base frame both have z up, so "the hand
held the handle from above" transfers between objects and into the graph, and a turn of the
object about the vertical turns the retrieved hands with it.

Descriptor: the surface's height above the tangent plane, averaged over a grid of cells at two
scales (a finger's and a hand's), plus how vertical the normal is. Empty cells read as the
surface having fallen away (height -radius): the end of a handle, a rim, a thin wall.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

UP = np.array([0.0, 0.0, 1.0])
FALLBACK = np.array([1.0, 0.0, 0.0])
PRIOR_VERSION = 1


@dataclass(frozen=True)
class PatchConfig:
    radii: tuple[float, ...] = (0.03, 0.08)  # m: one finger's width, the hand's span
    cells: int = 4  # cells per side of each scale's grid
    neighbours: int = 96  # nearest cloud points looked at per scale (after subsampling)
    coarse_points: int = 2048  # the coarse scale reads a fixed subsample of the cloud
    normal_weight: float = 2.0  # weight of the normal's up component against the patches


def surface_frames(normals: np.ndarray, points: np.ndarray | None = None,
                   center: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
    """[M, 3] outward unit normals (at ``points`` [M, 3] of a cloud centred at ``center``) ->
    [M, 3, 3] rotations whose columns are (x, y, z = n); see the module docstring."""
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    fallback = np.broadcast_to(FALLBACK, n.shape)
    if points is not None and center is not None:
        inward = np.asarray(center, dtype=np.float64) - np.asarray(points, dtype=np.float64)
        inward = inward.reshape(-1, 3) * [1.0, 1.0, 0.0]
        length = np.linalg.norm(inward, axis=-1, keepdims=True)
        fallback = np.where(length > 1e-3, inward / np.maximum(length, 1e-12), fallback)
    ref = np.where(np.abs(n @ UP)[:, None] > 0.95, fallback, UP)
    x = ref - (ref * n).sum(-1, keepdims=True) * n
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)
    y = np.cross(n, x)
    return np.stack([x, y, n], axis=-1)


def _subsample(points: np.ndarray, size: int) -> np.ndarray:
    if len(points) <= size:
        return points
    rng = np.random.default_rng(0)  # fixed: the same cloud always gives the same descriptor
    return points[np.sort(rng.choice(len(points), size, replace=False))]


def patch_descriptors(points: np.ndarray, query: np.ndarray, query_normals: np.ndarray,
                      config: PatchConfig = PatchConfig()) -> np.ndarray:  # fmt: skip
    """Descriptors [M, D] of the cloud ``points`` [N, 3] around ``query`` [M, 3] with outward
    normals ``query_normals`` [M, 3] (see the module docstring)."""
    points = np.asarray(points, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    frames = surface_frames(query_normals, query, points.mean(0))
    m, c = len(query), config.cells
    parts = []
    for s, radius in enumerate(config.radii):
        cloud = points if s == 0 else _subsample(points, config.coarse_points)
        k = min(config.neighbours, len(cloud))
        dist, idx = cKDTree(cloud).query(query, k=k, distance_upper_bound=np.sqrt(2) * radius)
        dist, idx = dist.reshape(m, k), idx.reshape(m, k)
        found = np.isfinite(dist)
        nbr = cloud[np.minimum(idx, len(cloud) - 1)] - query[:, None]  # [M, k, 3]
        local = np.einsum("mkj,mji->mki", nbr, frames)  # coordinates in the surface frame
        cell = np.floor((local[..., :2] + radius) / (2 * radius) * c).astype(np.int64)
        inside = found & (cell >= 0).all(-1) & (cell < c).all(-1)
        flat = np.where(inside, np.arange(m)[:, None] * c * c + cell[..., 0] * c + cell[..., 1],
                        m * c * c)  # fmt: skip  (one overflow slot for points outside)
        height_sum = np.bincount(flat.ravel(), weights=local[..., 2].ravel(),
                                 minlength=m * c * c + 1)[:-1]  # fmt: skip
        count = np.bincount(flat.ravel(), minlength=m * c * c + 1)[:-1]
        height = np.where(count > 0, height_sum / np.maximum(count, 1), -radius)
        parts.append(np.clip(height / radius, -1.0, 1.0).reshape(m, c * c))
    parts.append(config.normal_weight * frames[:, :, 2] @ UP[:, None])
    return np.concatenate(parts, axis=1)


@dataclass
class GraspPrior:
    """Stored hand poses in keypoint surface frames, per hand side (0 = right, 1 = left)."""

    descriptors: np.ndarray  # [R, D]
    side: np.ndarray  # [R] int: 0 right, 1 left
    local_rot: np.ndarray  # [R, 3, 3] wrist rotation in the keypoint's surface frame
    local_pos: np.ndarray  # [R, 3] wrist position in the keypoint's surface frame
    joints: np.ndarray  # [R, 22]
    object_ids: np.ndarray  # [R] str: the object each record came from
    config: PatchConfig = PatchConfig()

    def __post_init__(self) -> None:
        r = len(self.side)
        shapes = {"descriptors": (r, self.descriptors.shape[1] if self.descriptors.ndim == 2
                                  else -1),
                  "local_rot": (r, 3, 3), "local_pos": (r, 3), "joints": (r, 22),
                  "object_ids": (r,)}  # fmt: skip
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"grasp prior {name} must be {shape}, "
                                 f"got {getattr(self, name).shape}")  # fmt: skip
        for h in (0, 1):
            if not (self.side == h).any():
                raise ValueError(f"grasp prior holds no {('right', 'left')[h]}-hand records")

    def __len__(self) -> int:
        return len(self.side)

    @classmethod
    def from_grasps(cls, object_id: str, points: np.ndarray, normals: np.ndarray,
                    keypoint_index: np.ndarray, wrist_pos: np.ndarray, wrist_rot: np.ndarray,
                    joints: np.ndarray, config: PatchConfig = PatchConfig()) -> GraspPrior:
        """Records of one object's validated grasps: ``keypoint_index`` [G, 2] (right, left)
        into ``points``, wrist poses [G, 2, 3] / [G, 2, 3, 3] and joints [G, 2, 22]."""
        kp = np.asarray(keypoint_index, dtype=np.int64).reshape(-1)  # hand-major per grasp
        points = np.asarray(points, dtype=np.float64)
        x, n = points[kp], np.asarray(normals)[kp]
        frames = surface_frames(n, x, points.mean(0))  # [2G, 3, 3]
        rot = np.asarray(wrist_rot, dtype=np.float64).reshape(-1, 3, 3)
        pos = np.asarray(wrist_pos, dtype=np.float64).reshape(-1, 3)
        local_rot = np.einsum("rji,rjk->rik", frames, rot)
        local_pos = np.einsum("rji,rj->ri", frames, pos - x)
        return cls(patch_descriptors(points, x, n, config), np.tile([0, 1], len(kp) // 2),
                   local_rot, local_pos, np.asarray(joints, dtype=np.float64).reshape(-1, 22),
                   np.full(len(kp), object_id, dtype=object), config)  # fmt: skip

    @classmethod
    def concatenate(cls, priors: list[GraspPrior]) -> GraspPrior:
        if not priors:
            raise ValueError("no grasp records to build a prior from")
        return cls(*(np.concatenate([getattr(p, k) for p in priors]) for k in
                     ("descriptors", "side", "local_rot", "local_pos", "joints", "object_ids")),
                   priors[0].config)  # fmt: skip

    def save(self, path: str | Path, provenance: dict | None = None) -> Path:
        import json

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"version": PRIOR_VERSION, "config": self.config.__dict__,
                "provenance": provenance or {}}  # fmt: skip
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, descriptors=self.descriptors.astype(np.float32),
                            side=self.side.astype(np.int8),
                            local_rot=self.local_rot.astype(np.float32),
                            local_pos=self.local_pos.astype(np.float32),
                            joints=self.joints.astype(np.float32),
                            object_ids=self.object_ids.astype(str), meta=json.dumps(meta))
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> GraspPrior:
        """Read a saved prior; a missing, unreadable or mismatched file is a ValueError."""
        import json
        import zipfile

        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no grasp prior at {path} (build one: bidex train --model prior)")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in ("descriptors", "side", "local_rot", "local_pos",
                                             "joints", "object_ids")}  # fmt: skip
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, json.JSONDecodeError) as exc:
            raise ValueError(f"grasp prior {path} is unreadable: {exc}") from None
        if meta.get("version") != PRIOR_VERSION:
            raise ValueError(f"grasp prior {path} has version {meta.get('version')}, "
                             f"this code reads {PRIOR_VERSION}; rebuild it")  # fmt: skip
        cfg = meta["config"]
        config = PatchConfig(**{k: tuple(v) if isinstance(v, list) else v
                                for k, v in cfg.items()})  # fmt: skip
        return cls(arrays["descriptors"].astype(np.float64), arrays["side"].astype(np.int64),
                   arrays["local_rot"].astype(np.float64), arrays["local_pos"].astype(np.float64),
                   arrays["joints"].astype(np.float64), arrays["object_ids"].astype(object),
                   config)  # fmt: skip

    def retrieve(self, points: np.ndarray, normals: np.ndarray, keypoints: np.ndarray,
                 seed: int, top_k: int = 8, exclude_object: str | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Start poses for keypoints [B, 2, 3] (right, left) on the cloud ``points`` with
        outward ``normals``: per candidate and hand, one of the ``top_k`` records of that hand
        with the most similar patch (drawn at random, seeded), transferred into the keypoint's
        surface frame -> wrist pos [B, 2, 3], rot [B, 2, 3, 3], joints [B, 2, 22].

        ``exclude_object`` leaves out the records of that object (choosing settings on a seen
        object without retrieving its own grasps)."""
        pos, rot, q = self.retrieve_top(points, normals, keypoints, top_k, exclude_object)
        b, _, k = pos.shape[:3]
        rng = np.random.default_rng(seed)
        pick = np.stack([rng.integers(k, size=b) for _ in (0, 1)], axis=1)  # [B, 2]
        return choose(pos, rot, q, pick)

    def retrieve_top(self, points: np.ndarray, normals: np.ndarray, keypoints: np.ndarray,
                     top_k: int = 8, exclude_object: str | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Every one of the ``top_k`` most similar records per candidate and hand, transferred
        as :meth:`retrieve` does -> pos [B, 2, k, 3], rot [B, 2, k, 3, 3], joints
        [B, 2, k, 22] (k = ``top_k``, or fewer where the prior holds fewer records)."""
        keypoints = np.asarray(keypoints, dtype=np.float64)
        b = keypoints.shape[0]
        nearest = cKDTree(points).query(keypoints.reshape(-1, 3))[1]
        normals_at = np.asarray(normals, dtype=np.float64)[nearest]
        desc = patch_descriptors(points, keypoints.reshape(-1, 3), normals_at, self.config)
        points = np.asarray(points, dtype=np.float64)
        frames = surface_frames(normals_at, keypoints, points.mean(0)).reshape(b, 2, 3, 3)
        desc = desc.reshape(b, 2, -1)
        keep = np.ones(len(self), dtype=bool)
        if exclude_object is not None:
            keep &= self.object_ids != exclude_object
        rows_per_hand = [np.flatnonzero(keep & (self.side == h)) for h in (0, 1)]
        if min(len(r) for r in rows_per_hand) == 0:
            h = int(np.argmin([len(r) for r in rows_per_hand]))
            raise ValueError(f"the grasp prior has no {('right', 'left')[h]}-hand records "
                             "left to retrieve from")  # fmt: skip
        k = min(top_k, *(len(r) for r in rows_per_hand))
        pos, rot, q = np.empty((b, 2, k, 3)), np.empty((b, 2, k, 3, 3)), np.empty((b, 2, k, 22))
        for h, rows in enumerate(rows_per_hand):
            d2 = ((desc[:, h, None, :] - self.descriptors[rows][None]) ** 2).sum(-1)  # [B, R]
            best = rows[np.argpartition(d2, k - 1, axis=1)[:, :k]]  # [B, k]
            f = frames[:, h, None]  # [B, 1, 3, 3]
            rot[:, h] = f @ self.local_rot[best]
            pos[:, h] = keypoints[:, h, None] + np.einsum("bkij,bkj->bki", f, self.local_pos[best])
            q[:, h] = self.joints[best]
        return pos, rot, q


def choose(pos: np.ndarray, rot: np.ndarray, q: np.ndarray, pick: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Record ``pick[b, h]`` of :meth:`GraspPrior.retrieve_top`'s k per candidate and hand ->
    pos [B, 2, 3], rot [B, 2, 3, 3], joints [B, 2, 22]."""
    b = np.arange(pos.shape[0])[:, None]
    h = np.arange(2)[None, :]
    return pos[b, h, pick], rot[b, h, pick], q[b, h, pick]


_CACHE: dict[tuple[str, int], GraspPrior] = {}


def load_prior_cached(path: str | Path) -> GraspPrior:
    """:meth:`GraspPrior.load`, kept in memory per file and modification time (one prior is
    shared by every request of a process; a rebuilt file is read again)."""
    path = Path(path)
    try:
        key = (str(path.resolve()), path.stat().st_mtime_ns)
    except OSError:
        return GraspPrior.load(path)  # the ValueError that names the missing file
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = GraspPrior.load(path)
    return _CACHE[key]
