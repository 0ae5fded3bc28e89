"""One collision geometry: the union of an object's convex parts, as MuJoCo collides with it.

MuJoCo collides a mesh geom as its convex hull, so an object's collision shape is the union of
its convex parts. The optimiser must refine against that same shape, or a grasp that rests on
the visual mesh's concavity (which the parts fill) is judged "penetrating" by the simulator.
This module gives the union's signed distance exactly as the simulator sees it, and the two
measurements the object pipeline reports:

* :func:`parts_signed_distance`: outside every part, the Euclidean distance to the nearest
  part surface (exact: the nearest point of the union then lies on some part's boundary);
  inside, minus the deepest penetration into any single part, ``min_k max_f (n_f . x + d_f)``
  over part k's face planes (exact inside a convex polytope). MuJoCo's contact depth is per
  geom pair, i.e. per part, so this is what its penetration check measures, not the depth
  below the union's outer boundary.
* :func:`surface_disagreement`: how far a distance field (the optimiser's grid) is from that
  exact field on and just off the collision surface. Stored per object in the manifest.
* :func:`mesh_deviation`: how far the collision shape lies from the visual mesh (CoACD parts
  bulge past a curved surface and fill concavities): reported on mesh import.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

# Surface samples used by the measurements; seeded, so a manifest value is reproducible.
N_SURFACE_SAMPLES = 20000
OFFSET_M = 0.001  # the band checked off the surface: the validator's 1 mm penetration limit


def raycasting_scene(mesh: trimesh.Trimesh):
    """An open3d RaycastingScene of ``mesh``'s triangles (distance and inside queries)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
                        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)))
    return scene


def part_planes(parts: Sequence[trimesh.Trimesh]) -> tuple[np.ndarray, np.ndarray]:
    """Face planes of every part, (F, 4) rows (n, d) with unit outward n (n.x + d <= 0 inside),
    and the part index of each row (F,)."""
    planes, owner = [], []
    for k, part in enumerate(parts):
        n = np.asarray(part.face_normals, dtype=np.float64)
        # one vertex per face fixes the offset; hull faces are planar
        v = np.asarray(part.vertices, dtype=np.float64)[np.asarray(part.faces)[:, 0]]
        planes.append(np.concatenate([n, -(n * v).sum(1, keepdims=True)], axis=1))
        owner.append(np.full(len(n), k))
    return np.concatenate(planes), np.concatenate(owner)


def part_depths(planes: np.ndarray, owner: np.ndarray, query: np.ndarray,
                chunk: int = 32768) -> np.ndarray:  # fmt: skip
    """(M, K) largest plane distance of each part at each query point: negative inside the part
    (minus the exact distance to its boundary), a lower bound of the distance outside."""
    q = np.asarray(query, dtype=np.float32).reshape(-1, 3)
    k = int(owner.max()) + 1
    order = np.argsort(owner, kind="stable")
    starts = np.searchsorted(owner[order], np.arange(k))
    n = planes[order, :3].T.astype(np.float32)
    d = planes[order, 3].astype(np.float32)
    out = np.empty((len(q), k), dtype=np.float32)
    for i in range(0, len(q), chunk):
        out[i:i + chunk] = np.maximum.reduceat(q[i:i + chunk] @ n + d, starts, axis=1)
    return out


@dataclass
class PartsGeometry:
    """The union of convex parts with its exact (simulator-consistent) signed distance."""

    parts: Sequence[trimesh.Trimesh]

    def __post_init__(self) -> None:
        if not self.parts:
            raise ValueError("an object needs at least one convex collision part")
        self.planes, self.owner = part_planes(self.parts)
        self._scene = None

    def _raycasting_scene(self):
        if self._scene is None:
            self._scene = raycasting_scene(trimesh.util.concatenate(list(self.parts)))
        return self._scene

    def signed_distance(self, query: np.ndarray) -> np.ndarray:
        """(M,) signed distance to the union of the parts (positive outside), see the module
        docstring; float32."""
        import open3d as o3d

        q = np.ascontiguousarray(np.asarray(query, dtype=np.float32).reshape(-1, 3))
        if len(q) == 0:
            return np.zeros(0, dtype=np.float32)
        deepest = part_depths(self.planes, self.owner, q).min(axis=1)
        out = self._raycasting_scene().compute_distance(o3d.core.Tensor(q)).numpy()
        inside = deepest < 0
        out[inside] = deepest[inside]
        return out.astype(np.float32)

    def surface_samples(self, count: int = N_SURFACE_SAMPLES,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """Points on the union's outer surface with their outward normals: area-weighted
        samples of every part's faces, less those buried inside another part."""
        merged = trimesh.util.concatenate(list(self.parts))
        owner = np.repeat(np.arange(len(self.parts)), [len(p.faces) for p in self.parts])
        pts, face = trimesh.sample.sample_surface(merged, 2 * count, seed=seed)
        depth = part_depths(self.planes, self.owner, pts)
        depth[np.arange(len(pts)), owner[face]] = np.inf  # a point is on its own part's face
        keep = np.flatnonzero(depth.min(axis=1) > -1e-6)[:count]
        return (pts[keep].astype(np.float64),
                np.asarray(merged.face_normals[face[keep]], dtype=np.float64))


def surface_disagreement(geometry: PartsGeometry,
                         field: Callable[[np.ndarray], np.ndarray],
                         count: int = N_SURFACE_SAMPLES, seed: int = 0) -> dict:  # fmt: skip
    """How far ``field`` (e.g. the optimiser's grid) is from the exact collision distance,
    on the collision surface and ``OFFSET_M`` in and out along its normal: max, 99th
    percentile and mean of |field - exact| in mm."""
    pts, nrm = geometry.surface_samples(count, seed)
    query = np.concatenate([pts, pts + OFFSET_M * nrm, pts - OFFSET_M * nrm])
    err = np.abs(np.asarray(field(query), dtype=np.float64)
                 - geometry.signed_distance(query)) * 1e3  # fmt: skip
    return {"max_mm": round(float(err.max()), 3),
            "p99_mm": round(float(np.percentile(err, 99)), 3),
            "mean_mm": round(float(err.mean()), 4), "n_points": int(len(query))}


def mesh_deviation(mesh: trimesh.Trimesh, geometry: PartsGeometry,
                   count: int = N_SURFACE_SAMPLES, seed: int = 0) -> dict:  # fmt: skip
    """How far the collision shape is from the visual mesh, in mm: at samples of the mesh
    surface, the collision shape's signed distance (negative: the parts bulge past the mesh
    there; positive: the parts leave out part of the mesh). ``bulge_*`` and ``gap_*`` are
    maxima and 95th percentiles of either side."""
    pts, _ = trimesh.sample.sample_surface(mesh, count, seed=seed)
    d = geometry.signed_distance(pts).astype(np.float64) * 1e3
    bulge, gap = np.maximum(-d, 0.0), np.maximum(d, 0.0)
    return {"bulge_max_mm": round(float(bulge.max()), 3),
            "bulge_p95_mm": round(float(np.percentile(bulge, 95)), 3),
            "gap_max_mm": round(float(gap.max()), 3),
            "gap_p95_mm": round(float(np.percentile(gap, 95)), 3)}
