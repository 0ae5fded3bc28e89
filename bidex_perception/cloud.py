"""RGB-D -> the object's point cloud in the robot ``base`` frame (library code, no ROS).

Pipeline (:func:`object_cloud`): back-project the valid depth pixels (:func:`depth_to_points`,
OpenCV pinhole convention: pixel (u, v) = (column, row), camera frame x right, y down,
z forward, depth = z), move them to the base frame with the camera-to-base extrinsic, crop the
workspace box above the table, remove the table plane (RANSAC near the known table height,
falling back to the known height), cluster (DBSCAN) and keep the clusters that stand on the
table (drops the hands and arms hovering above it and small outlier clusters), estimate
normals (open3d, oriented away from the cloud centroid by default), and take exactly
``n_points`` by farthest point sampling (fpsample), padding by resampling when the view holds
fewer points.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from bidex_common.arm import DEFAULT_LAYOUT, DualArmLayout
from bidex_common.pointcloud import estimate_normals  # noqa: F401  (re-exported)

N_POINTS = 8192

class PerceptionError(ValueError):
    """Input that yields no object cloud (the message says why)."""


def default_workspace(layout: DualArmLayout = DEFAULT_LAYOUT, height: float = 0.8,
                      margin: float = 0.0) -> tuple[float, ...]:  # fmt: skip
    """(xmin, xmax, ymin, ymax, zmin, zmax): the table top of ``layout`` and ``height`` above."""
    center, half = layout.table_box()
    top = layout.table_top_z
    return (center[0] - half[0] - margin, center[0] + half[0] + margin,
            center[1] - half[1] - margin, center[1] + half[1] + margin,
            top - 0.02, top + height)  # fmt: skip


def intrinsics_matrix(intrinsics) -> np.ndarray:
    """3x3 K from a CameraInfo-like mapping (fx, fy, cx, cy) or a 3x3 array."""
    if isinstance(intrinsics, Mapping):
        try:
            fx, fy = float(intrinsics["fx"]), float(intrinsics["fy"])
            cx, cy = float(intrinsics["cx"]), float(intrinsics["cy"])
        except KeyError as err:
            raise ValueError(f"intrinsics need fx, fy, cx, cy; missing {err}") from None
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        K = np.asarray(intrinsics, dtype=float)
        if K.shape != (3, 3):
            raise ValueError(f"intrinsics must be a mapping or a 3x3 matrix, got {K.shape}")
    if not (np.isfinite(K).all() and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError("intrinsics must be finite with positive focal lengths")
    return K


def _check_depth(depth) -> np.ndarray:
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0:
        raise PerceptionError(f"depth must be a non-empty (H, W) image, got shape {depth.shape}")
    return depth.astype(np.float32, copy=False)


def valid_depth_mask(depth, min_depth: float = 0.05, max_depth: float = 5.0) -> np.ndarray:
    """Pixels with a finite depth in (``min_depth``, ``max_depth``) [m]; 0/inf/nan are invalid."""
    depth = _check_depth(depth)
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > min_depth) & (depth < max_depth)


def depth_to_points(depth, intrinsics, min_depth: float = 0.05, max_depth: float = 5.0,
                    return_index: bool = False):  # fmt: skip
    """Back-project valid depth pixels to (N, 3) float32 points in the camera (optical) frame.

    ``return_index``: also return the (N,) flat pixel indices (row * W + col) of the points."""
    depth = _check_depth(depth)
    K = intrinsics_matrix(intrinsics)
    mask = valid_depth_mask(depth, min_depth, max_depth)
    idx = np.flatnonzero(mask)
    v, u = np.divmod(idx, depth.shape[1])
    z = depth.ravel()[idx].astype(np.float64)
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    pts = np.column_stack([x, y, z]).astype(np.float32)
    return (pts, idx) if return_index else pts


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to (N, 3) points."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"transform must be a finite 4x4 matrix, got shape {T.shape}")
    p = np.asarray(points, dtype=np.float32)
    R, t = T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32)
    out = np.empty((len(p), 3), dtype=np.float32)
    for i in range(3):  # column-wise: much faster than a (N, 3) @ (3, 3) matmul
        out[:, i] = p[:, 0] * R[i, 0] + p[:, 1] * R[i, 1] + p[:, 2] * R[i, 2] + t[i]
    return out


@dataclass(frozen=True)
class SegmentConfig:
    """Table removal and clustering parameters (metres)."""

    plane_margin: float = 0.006  # drop points closer than this to (or below) the table plane
    plane_search: float = 0.015  # RANSAC candidates: within this of the known table height
    plane_max_tilt_deg: float = 10.0  # accept a RANSAC plane only this close to horizontal
    ransac_threshold: float = 0.004
    ransac_iterations: int = 200
    voxel: float = 0.01  # clusters: 26-connected components of an occupancy grid of this size
    min_cluster_voxels: int = 20  # smaller clusters are outliers
    support_tol: float = 0.03  # a kept cluster reaches this close to the table plane
    require_support: bool = True  # keep only clusters standing on the table


def _table_plane(points: np.ndarray, table_height: float, cfg: SegmentConfig):
    """(normal (3,), d) of the table plane n.p + d = 0 with n up, or None (use the known height)."""
    near = points[np.abs(points[:, 2] - table_height) < cfg.plane_search]
    if len(near) < 50:
        return None
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(near.astype(np.float64)))
    model, inliers = pcd.segment_plane(cfg.ransac_threshold, 3, cfg.ransac_iterations,
                                       probability=0.99999)  # fmt: skip
    n, d = np.asarray(model[:3], dtype=float), float(model[3])
    norm = np.linalg.norm(n)
    if norm < 1e-9 or len(inliers) < 0.3 * len(near):
        return None
    n, d = n / norm, d / norm
    if n[2] < 0:
        n, d = -n, -d
    if n[2] < np.cos(np.radians(cfg.plane_max_tilt_deg)):
        return None
    center = near.mean(0)
    height_at_center = -(d + n[0] * center[0] + n[1] * center[1]) / n[2]
    if abs(height_at_center - table_height) > cfg.plane_search:
        return None
    return n, d


def crop(points, workspace: tuple | None = None) -> np.ndarray:
    """Finite points inside the box (xmin, xmax, ymin, ymax, zmin, zmax) (default: the table)."""
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
    ws = default_workspace() if workspace is None else tuple(float(v) for v in workspace)
    if len(ws) != 6:
        raise ValueError("workspace must be (xmin, xmax, ymin, ymax, zmin, zmax)")
    lo, hi = np.array(ws[0::2]), np.array(ws[1::2])
    with np.errstate(invalid="ignore"):
        return pts[((pts >= lo) & (pts <= hi)).all(1)]  # NaN compares False: dropped


def segment_object(points_base, table_height: float = 0.0, workspace: tuple | None = None,
                   config: SegmentConfig = SegmentConfig(), arm_q: Mapping | None = None,
                   layout: DualArmLayout = DEFAULT_LAYOUT,
                   near: np.ndarray | None = None, near_radius: float = 0.0,
                   ) -> np.ndarray:  # fmt: skip
    """The object's points among base-frame ``points_base`` (N, 3): workspace crop, table plane
    removal, the robot's own points when ``arm_q`` (side -> 6 joint angles) is given, and the
    clusters that stand on the table (hands and arms hover, small clusters are outliers).
    When none stands on the table and ``near`` (3,) is given (where the object was last
    seen), the clusters whose centroid lies within ``near_radius`` of it are the object: held
    up by the hands, it no longer stands on anything.
    Raises :class:`PerceptionError` ("no object on the table") when nothing is left."""
    pts = crop(points_base, workspace)
    if len(pts) == 0:
        raise PerceptionError("no object on the table: no points inside the workspace")
    plane = _table_plane(pts, table_height, config)
    n, d = plane if plane is not None else (np.array([0.0, 0.0, 1.0]), -float(table_height))
    height = pts.astype(np.float64) @ n + d  # signed height above the table plane
    above = height > config.plane_margin
    pts, height = pts[above], height[above]
    if arm_q:
        mine = ~robot_self_filter(pts, arm_q, layout)
        pts, height = pts[~mine], height[~mine]
    if len(pts) == 0:
        raise PerceptionError("no object on the table: nothing above the table plane")

    from scipy import ndimage

    cells = np.floor((pts - pts.min(0)) / config.voxel).astype(np.int64)
    grid = np.zeros(cells.max(0) + 1, dtype=bool)
    grid[cells[:, 0], cells[:, 1], cells[:, 2]] = True
    labels, n_labels = ndimage.label(grid, structure=np.ones((3, 3, 3), dtype=bool))
    point_label = labels[cells[:, 0], cells[:, 1], cells[:, 2]]
    voxels = np.bincount(labels.ravel(), minlength=n_labels + 1)
    lowest = np.full(n_labels + 1, np.inf)
    np.minimum.at(lowest, point_label, height)
    keep = voxels >= config.min_cluster_voxels
    big = keep.copy()
    if config.require_support:
        keep &= lowest <= config.support_tol
    keep[0] = big[0] = False
    out = pts[keep[point_label]]
    if len(out) == 0 and near is not None and near_radius > 0:
        sums = np.zeros((n_labels + 1, 3))
        np.add.at(sums, point_label, pts.astype(np.float64))
        counts = np.bincount(point_label, minlength=n_labels + 1)
        centroids = sums / np.maximum(counts, 1)[:, None]
        close = np.linalg.norm(centroids - np.asarray(near, dtype=float), axis=1) <= near_radius
        out = pts[(big & close)[point_label]]
        if len(out) == 0:
            raise PerceptionError(f"no object on the table, and none within {near_radius:g} m "
                                  "of where it was last seen")  # fmt: skip
    if len(out) == 0:
        raise PerceptionError("no object on the table: no cluster stands on the table")
    return out


def sample_points(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """Exactly ``n`` indices into ``points``: farthest point sampling when there are enough,
    else every point once plus uniformly resampled repeats."""
    m = len(points)
    if m == 0:
        raise PerceptionError("no points to sample")
    if m == n:
        return np.arange(n)
    if m > n:
        import fpsample

        pts = np.ascontiguousarray(points, dtype=np.float32)
        idx = fpsample.bucket_fps_kdline_sampling(pts, n, h=7, start_idx=seed % m)
        return np.asarray(idx, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.concatenate([np.arange(m), rng.integers(0, m, n - m)])


def _dh_step(q: float, row) -> np.ndarray:
    ct, st, ca, sa = np.cos(q), np.sin(q), np.cos(row.alpha), np.sin(row.alpha)
    return np.array([[ct, -st * ca, st * sa, row.a * ct], [st, ct * ca, -ct * sa, row.a * st],
                     [0.0, sa, ca, row.d], [0.0, 0.0, 0.0, 1.0]])  # fmt: skip


@functools.lru_cache(maxsize=2)
def _hand_box(side: str) -> tuple[np.ndarray, np.ndarray]:
    """Palm-frame AABB (lo, hi) of every hand geom over open, mid and fully flexed fingers."""
    import mujoco

    from bidex_common.hand import hand_model

    m = hand_model(side)
    d = mujoco.MjData(m)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    lim = m.jnt_range
    for q in (np.clip(0.0, lim[:, 0], lim[:, 1]), lim.mean(1), lim[:, 1], lim[:, 0]):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        for g in range(m.ngeom):
            c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
            corners = c + h * np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
            w = corners @ d.geom_xmat[g].reshape(3, 3).T + d.geom_xpos[g]
            lo, hi = np.minimum(lo, w.min(0)), np.maximum(hi, w.max(0))
    return lo, hi


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def robot_self_filter(points, arm_q: Mapping, layout: DualArmLayout = DEFAULT_LAYOUT,
                      padding: float = 0.02) -> np.ndarray:  # fmt: skip
    """Mask (N,) of the base-frame points that are *not* on the robot: points within
    ``padding`` of an arm link capsule or of a hand's bounding box are masked out.

    ``arm_q`` maps side -> 6 arm joint angles (a JointState's arm part); geometry comes from
    :mod:`bidex_common.arm` (UR5e DH, link capsules, layout, hand mount) and the hand MJCF, as
    a robot self-filter does with the robot description and the joint states."""
    from bidex_common.arm import LINK_BODIES, UR5E_DH, arm_capsules

    pts = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(pts), dtype=bool)
    caps = arm_capsules()
    for side, q in arm_q.items():
        q = np.asarray(q, dtype=float).ravel()
        if q.shape != (6,):
            raise ValueError(f"arm_q[{side!r}] must hold 6 joint angles, got {q.shape}")
        T = layout.base_transform(side)
        frames = {LINK_BODIES[0]: T}
        for k, row in enumerate(UR5E_DH):
            c, s_ = np.cos(q[k]), np.sin(q[k])
            rz = np.array([[c, -s_, 0, 0], [s_, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
            frames[LINK_BODIES[k + 1]] = T @ rz
            T = T @ _dh_step(q[k], row)
        segs = []
        for cap in caps:
            F = frames[cap.body]
            segs.append((F[:3, :3] @ cap.p0 + F[:3, 3], F[:3, :3] @ cap.p1 + F[:3, 3],
                         cap.radius + padding))  # fmt: skip
        ends = np.array([e for a, b, _ in segs for e in (a, b)])
        reach = max(r for *_, r in segs)
        near = np.flatnonzero(((pts > ends.min(0) - reach) & (pts < ends.max(0) + reach)).all(1))
        for a, b, r in segs:  # only points inside the arm's bounding box can be on the arm
            hit = _segment_distance(pts[near], a, b) <= r
            keep[near[hit]] = False
        palm = T @ layout.hand_mount_transform(side)  # T is the flange now
        local = (pts - palm[:3, 3]) @ palm[:3, :3]
        lo, hi = _hand_box(side)
        keep &= ~((local > lo - padding) & (local < hi + padding)).all(1)
    return keep


def object_cloud(rgb, depth, intrinsics, camera_to_base, n_points: int = N_POINTS,
                 table_height: float = 0.0, workspace: tuple | None = None,
                 config: SegmentConfig = SegmentConfig(), normal_radius: float = 0.02,
                 orient: str = "centroid", seed: int = 0, max_depth: float = 5.0,
                 arm_q: Mapping | None = None, layout: DualArmLayout = DEFAULT_LAYOUT,
                 near: np.ndarray | None = None, near_radius: float = 0.0,
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """The object's cloud in the base frame: (points (n, 3) float32, unit normals (n, 3)).

    ``rgb`` (H, W, 3) may be None (only its shape is checked); ``depth`` (H, W) metres with
    0/inf/nan for no return; ``intrinsics`` a CameraInfo-like mapping (fx, fy, cx, cy) or K;
    ``camera_to_base`` the 4x4 ``T_base_camera`` of the optical frame; ``arm_q`` (side -> 6
    joint angles, optional) removes the robot's own points first (:func:`robot_self_filter`);
    ``near`` / ``near_radius``: a lifted object (:func:`segment_object`).
    Raises ValueError (:class:`PerceptionError`) for an empty depth image or no object."""
    depth = _check_depth(depth)
    if rgb is not None and np.asarray(rgb).shape[:2] != depth.shape:
        raise ValueError(f"rgb {np.asarray(rgb).shape} and depth {depth.shape} differ in size")
    if n_points < 1:
        raise ValueError("n_points must be positive")
    cam = depth_to_points(depth, intrinsics, max_depth=max_depth)
    if len(cam) == 0:
        raise PerceptionError("empty depth image: no valid depth pixels")
    T = np.asarray(camera_to_base, dtype=float)
    base = transform_points(cam, T)
    obj = segment_object(base, table_height, workspace, config, arm_q, layout, near,
                         near_radius)  # fmt: skip
    idx = sample_points(obj, n_points, seed)
    # Normals on the distinct points that are kept: the sampled ones when there were more than
    # enough (evenly spread, cheap), else the whole segment.
    uniq = np.unique(idx)
    normals = np.zeros((len(obj), 3), dtype=np.float32)
    normals[uniq] = estimate_normals(obj[uniq], normal_radius, orient=orient,
                                     viewpoint=T[:3, 3])  # fmt: skip
    return obj[idx].astype(np.float32), normals[idx]
