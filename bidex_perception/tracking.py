"""Where the object is, from its sensed cloud alone (a rig without ground-truth poses).

:class:`CloudTracker` registers each new object cloud to the first one (open3d point-to-point
ICP, started from the previous transform) and moves the first cloud's centroid with the
result. A centroid of the visible points would jump when the hands cover part of the object;
the registration follows the rigid object through partial occlusion, so the execution checks
(pushed before the grasp, lifted, slipped during the hold) measure the object's motion.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


class TrackingError(RuntimeError):
    """The new cloud does not match the object (lost, or too few points)."""


@dataclass
class CloudTracker:
    reference: np.ndarray  # (N, 3) the object cloud at the start, base frame
    max_distance_m: float = 0.04  # ICP correspondence distance
    voxel_m: float = 0.005  # both clouds thinned to this before registration
    min_fitness: float = 0.3  # share of reference points matched, below: lost
    iterations: int = 50
    transform: np.ndarray = field(default_factory=lambda: np.eye(4))
    fitness: float = 1.0

    def __post_init__(self) -> None:
        ref = np.asarray(self.reference, dtype=np.float64)
        if ref.ndim != 2 or ref.shape[1] != 3 or len(ref) < 10 or not np.isfinite(ref).all():
            raise TrackingError(f"reference cloud must be >= 10 finite points (N, 3), got "
                                f"{ref.shape}")  # fmt: skip
        self.reference = ref
        self.start = ref.mean(0)
        self._ref = self._cloud(ref)

    def _cloud(self, points: np.ndarray):
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        return pc.voxel_down_sample(self.voxel_m) if self.voxel_m > 0 else pc

    def position(self, points: np.ndarray) -> np.ndarray:
        """The object's reference point (the start cloud's centroid) as ``points`` (N, 3),
        a newer cloud of the same object, shows it now."""
        import open3d as o3d

        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 10 or not np.isfinite(pts).all():
            raise TrackingError(f"cloud must be >= 10 finite points (N, 3), got {pts.shape}")
        reg = o3d.pipelines.registration
        # coarse then fine: a lift moves the object a few centimetres between two clouds
        T = self.transform
        for dist in (2.5 * self.max_distance_m, self.max_distance_m):
            res = reg.registration_icp(
                self._ref, self._cloud(pts), dist, T,
                reg.TransformationEstimationPointToPoint(),
                reg.ICPConvergenceCriteria(max_iteration=self.iterations))  # fmt: skip
            T = np.asarray(res.transformation)
        self.fitness = float(res.fitness)
        if self.fitness < self.min_fitness:
            raise TrackingError(f"the cloud matches the object poorly ({100 * self.fitness:.0f} "
                                f"% of its points within {100 * self.max_distance_m:.0f} cm): "
                                "lost it")  # fmt: skip
        self.transform = T
        return T[:3, :3] @ self.start + T[:3, 3]
