"""Object geometry for the energies: a cached signed-distance grid queried by trilinear lookup.

Point-to-point nearest-neighbour SDFs cost O(points x object samples) per query and their
backward pass dominates an optimiser step; a voxel grid costs O(points) whatever the object.
The grid is sampled once from the exact signed distance of the object's *collision* shape,
the union of its convex parts that MuJoCo collides with (``ObjectAsset.signed_distance``, see
:mod:`bidex_common.objects.geometry`), with outward normals from its central differences, and
cached per mesh and parts hash. Outside the grid the distance to the grid box is added, so the
field stays continuous and keeps pulling far-away points toward the object.

Near the surface a 4 mm grid is not always good enough: trilinear interpolation rounds edges
by up to 1.6 mm and loses walls thinner than a cell. Where the grid is off the exact distance
by more than ``PLANE_TOL_M`` (flagged per grid sample when the grid is built) and within
``BAND_M`` of the surface, the field is evaluated from the parts' face planes instead,
``min_k max_f (n_f . x + d_f)``: exact inside a part (the per-part depth the simulator's
contacts measure), exact outside where the nearest feature is a face, and a lower bound
(conservative: it reads "closer") near edges and vertices. It blends into the grid over
``BLEND_M`` so the field stays continuous. Clouds have no parts; their field is the grid.

On a robot only a sensed cloud exists: :meth:`ObjectModel.from_point_cloud` samples the same
grid from :class:`CloudGeometry`, the signed distance to the nearest cloud point's *surfel* (a
disk of the cloud's spacing, signed by that point's normal). A cloud seen from one camera
covers one side of the object: just behind the visible surface the field is negative (inside),
so the optimiser treats the unseen part as solid, which is the conservative reading. A cloud's
grid is built per request, so it is sampled exactly only within reach of the surface and
interpolated from every other sample elsewhere (:func:`_banded_sdf`, about a third of the
nearest-point queries).
"""

from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

GRID_VERSION = 4  # 3: from the collision parts, not the visual mesh; 4: + plane flags
BAND_M = 0.017  # beyond the largest hand probe radius (13 mm) + margin + the grid error
BLEND_M = 0.002
PLANE_TOL_M = 1e-4  # grid interpolation error above which the face planes take over
EXACT_BAND_M = 0.012  # a banded grid is exact this close to the surface (contacts, probes)
CLOUD_COARSE_STRIDE = 2  # a cloud's grid: exact distance every 2 samples + near the surface


@dataclass
class ObjectModel:
    """Torch view of one ObjectAsset (object frame) or sensed cloud (the cloud's frame, e.g.
    the robot base): metres, CPU tensors."""

    object_id: str
    points: torch.Tensor  # (N, 3) surface samples
    normals: torch.Tensor  # (N, 3) outward
    centroid: torch.Tensor  # (3,) centre of mass
    radius: float  # half the bounding-box diagonal
    lo: torch.Tensor  # (3,) grid box corners
    hi: torch.Tensor
    volume: torch.Tensor  # (1, 4, D, H, W): sdf + 3 normal components, indexed [z, y, x]
    # (K, F, 4) face planes (n, d) of the K convex collision parts, padded with planes that
    # never win the max; None for sensed clouds
    part_planes: torch.Tensor | None = None
    part_bounds: torch.Tensor | None = None  # (K, 2, 3) each part's vertex bounds
    # (D*H*W,) bool: grid samples near which the planes are needed (see _needs_planes);
    # None: wherever the band reaches
    plane_samples: torch.Tensor | None = None

    def __post_init__(self) -> None:
        # Bulk distance queries (the hand probes, most of a step's cost) interpolate from a
        # table holding each cell's 8 corner samples side by side: one row gather per point
        # instead of grid_sample's 8 scattered reads (a 1.1x faster step, B = 256). Their gradient
        # is the stored normal of the nearest voxel (an SDF's gradient is its unit normal)
        # instead of grid_sample's backward, which costs 3-4x the forward pass.
        sdf = self.volume[0, 0]  # [D, H, W]
        d, h, w = sdf.shape
        self._sdf_corners = torch.stack([
            sdf[dz:d - 1 + dz, dy:h - 1 + dy, dx:w - 1 + dx]
            for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], -1).reshape(-1, 8)  # fmt: skip
        self._normal_table = self.volume[0, 1:].reshape(3, -1).T.contiguous()  # [DHW, 3]
        self._dims = torch.tensor(self.volume.shape[2:][::-1])  # (W, H, D) = x, y, z counts
        # grid units per metre, the last cell's lower corner, and flat strides (x fastest)
        self._to_grid = (self._dims - 1) / (self.hi - self.lo)
        self._last_cell = (self._dims - 2).clamp(min=0).to(self.lo.dtype)
        self._cell_strides = torch.tensor([1, w - 1, (w - 1) * (h - 1)], dtype=self.lo.dtype)
        self._voxel_strides = torch.tensor([1, w, w * h], dtype=self.lo.dtype)
        # each part's own faces as (4, F_k), without the padding that never wins the max: a
        # many-sided part pads every other part to its count, and the band's cost is the faces
        self._planes_t = [] if self.part_planes is None else [
            part[(part[:, :3] != 0).any(-1)].T.contiguous() for part in self.part_planes]
        self._part_boxes = [] if self.part_bounds is None else [
            (b[0] - BAND_M, b[1] + BAND_M) for b in self.part_bounds]

    @classmethod
    def from_asset(cls, asset, resolution: int = 128, pad: float = 0.05,
                   cache_dir: Path | None = None) -> ObjectModel:  # fmt: skip
        """Build (or load from cache) the SDF grid of ``asset``; ``pad`` metres around it."""
        points = np.asarray(asset.points, dtype=np.float32)
        if points.ndim != 2 or points.shape[0] == 0 or points.shape[1] != 3:
            raise ValueError(f"object {asset.id} has no surface points (shape {points.shape})")
        if not np.isfinite(points).all():
            raise ValueError(f"object {asset.id} has non-finite surface points")
        lo = asset.mesh.bounds[0] - pad
        hi, _ = grid_box(lo, asset.mesh.bounds[1] + pad, resolution)
        volume = _cached_grid(asset, lo, hi, resolution, cache_dir)
        return cls(
            object_id=asset.id,
            points=torch.as_tensor(points),
            normals=torch.as_tensor(np.asarray(asset.normals, dtype=np.float32)),
            centroid=torch.as_tensor(np.asarray(asset.com, dtype=np.float32)),
            radius=float(asset.bbox_diagonal) / 2,
            lo=torch.as_tensor(lo, dtype=torch.float32),
            hi=torch.as_tensor(hi, dtype=torch.float32),
            volume=torch.as_tensor(volume[:4]).unsqueeze(0),
            plane_samples=(torch.as_tensor(volume[4].reshape(-1) > 0.5)
                           if volume.shape[0] == 5 else None),
            part_planes=padded_part_planes(asset.convex_parts),
            part_bounds=torch.as_tensor(np.stack([p.bounds for p in asset.convex_parts]),
                                        dtype=torch.float32),
        )

    @classmethod
    def from_point_cloud(cls, points, normals=None, *, object_id: str = "cloud",
                         resolution: int = 128, pad: float = 0.05,
                         surfel_radius: float | None = None, normal_radius: float = 0.02,
                         hull_clip: bool = True, support_z: float | None = None,
                         cache: bool = False,
                         cache_dir: Path | None = None) -> ObjectModel:  # fmt: skip
        """The SDF grid of a sensed cloud (its own frame, e.g. the robot base), see
        :class:`CloudGeometry`. ``normals`` None: estimated (open3d PCA, radius
        ``normal_radius``, oriented away from the centroid). ``cache``: keep the grid on disk
        keyed by the cloud's hash, as :meth:`from_asset` does; off by default because every
        sensor cloud is new and a 128-resolution grid takes tens of MB. ``hull_clip``: close
        the unseen side with the cloud's convex hull, extended down to the plane z =
        ``support_z`` when given (see :class:`CloudGeometry`)."""
        geo = CloudGeometry.build(points, normals, object_id=object_id,
                                  surfel_radius=surfel_radius, normal_radius=normal_radius,
                                  hull_clip=hull_clip, support_z=support_z)  # fmt: skip
        return cls.from_geometry(geo, resolution=resolution, pad=pad, cache=cache,
                                 cache_dir=cache_dir)

    @classmethod
    def from_geometry(cls, geo: CloudGeometry, resolution: int = 128, pad: float = 0.05,
                      cache: bool = False, cache_dir: Path | None = None) -> ObjectModel:
        """The SDF grid of a :class:`CloudGeometry` (see :meth:`from_point_cloud`)."""
        if resolution < 2:
            raise ValueError(f"grid resolution must be >= 2, got {resolution}")
        lo = geo.bounds[0] - pad
        hi, _ = grid_box(lo, geo.bounds[1] + pad, resolution)
        stride = CLOUD_COARSE_STRIDE
        volume = (_cached_grid(geo, lo, hi, resolution, cache_dir, stride) if cache
                  else _sample_grid(geo, lo, hi, resolution, stride))  # fmt: skip
        return cls(
            object_id=geo.id,
            points=torch.as_tensor(geo.points.astype(np.float32)),
            normals=torch.as_tensor(geo.normals.astype(np.float32)),
            centroid=torch.as_tensor(geo.com, dtype=torch.float32),
            radius=geo.bbox_diagonal / 2,
            lo=torch.as_tensor(lo, dtype=torch.float32),
            hi=torch.as_tensor(hi, dtype=torch.float32),
            volume=torch.as_tensor(volume).unsqueeze(0),
        )

    def _lookup(self, volume: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        flat = x.reshape(-1, 3)
        inside_box = torch.maximum(torch.minimum(flat, self.hi), self.lo)
        # (sum of squares).sqrt(): linalg.vector_norm is several times slower on CPU here
        outside = ((flat - inside_box).square().sum(-1) + 1e-12).sqrt() - 1e-6
        coords = (inside_box - self.lo) / (self.hi - self.lo) * 2 - 1
        sample = F.grid_sample(volume, coords.view(1, -1, 1, 1, 3), mode="bilinear",
                               padding_mode="border", align_corners=True)  # fmt: skip
        return sample.view(volume.shape[1], -1), outside

    def query(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (positive outside) and outward unit normal at points x [..., 3]."""
        sample, outside = self._lookup(self.volume, x)
        dist = sample[0] + outside
        normal = sample[1:].T
        band = self._band(x.reshape(-1, 3), dist)
        if band is not None:
            idx, weight, plane_dist, plane_normal = band
            dist = dist.index_put((idx,), weight * plane_dist + (1 - weight) * dist[idx])
            normal = normal.index_put((idx,), weight[:, None] * plane_normal
                                      + (1 - weight[:, None]) * normal[idx])  # fmt: skip
        normal = normal / (normal.square().sum(-1, keepdim=True) + 1e-12).sqrt()
        return dist.view(x.shape[:-1]), normal.view(*x.shape[:-1], 3)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance only (positive outside) at x [..., 3]; fast gradient."""
        flat = x.reshape(-1, 3)
        inside_box = torch.maximum(torch.minimum(flat, self.hi), self.lo)
        outside = ((flat - inside_box).square().sum(-1) + 1e-12).sqrt() - 1e-6
        dist = _GridSDF.apply(inside_box, self) + outside
        band = self._band(flat, dist)
        if band is not None:
            idx, weight, plane_dist, _ = band
            dist = dist.index_put((idx,), weight * plane_dist + (1 - weight) * dist[idx])
        return dist.view(x.shape[:-1])

    def _band(self, flat: torch.Tensor, grid_dist: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None:
        """The points within ``BAND_M`` of the surface (by the grid, either side), their blend
        weight toward the plane field (1 within ``BAND_M - BLEND_M``), the plane field's distance
        (differentiable) and its gradient, the active face's normal."""
        if self.part_planes is None:
            return None
        # deep inside, the grid's 1-2 mm error is small beside the penetration it reports
        near = grid_dist.detach().abs() < BAND_M
        if self.plane_samples is not None:  # only where the grid itself is not exact enough
            unit = ((flat.detach() - self.lo) / (self.hi - self.lo)).clamp(0, 1)
            cell = (unit * (self._dims - 1)).round().long()
            sample = (cell[:, 2] * self._dims[1] + cell[:, 1]) * self._dims[0] + cell[:, 0]
            near &= self.plane_samples[sample]
        idx = torch.nonzero(near).squeeze(1)
        if idx.numel() == 0:
            return None
        pts = flat[idx]
        planes = self.part_planes
        with torch.no_grad():
            # Which plane is active (max over a part's faces, min over the parts) needs no
            # gradient; only parts whose box (grown by the band) holds a point are evaluated.
            p = pts.detach()
            # homogeneous coordinates: one matmul per part, no broadcast copy of the offsets
            ph = torch.cat([p, torch.ones(len(p), 1)], dim=1)
            best = torch.full((len(p),), float("inf"))
            best_plane = torch.zeros((len(p), 4))
            for k in range(planes.shape[0]):
                lo, hi = self._part_boxes[k]
                sel = torch.nonzero(((p >= lo) & (p <= hi)).all(-1)).squeeze(1)
                if sel.numel() == 0:
                    continue
                value, face = (ph[sel] @ self._planes_t[k]).max(-1)
                better = value < best[sel]
                sel, face = sel[better], face[better]
                best[sel] = value[better]
                best_plane[sel] = planes[k, face]
            known = torch.isfinite(best)  # outside every grown box: the grid is exact enough
        idx, pts, best_plane = idx[known], pts[known], best_plane[known]
        if idx.numel() == 0:
            return None
        plane_normal = best_plane[:, :3]
        plane_dist = (pts * plane_normal).sum(-1) + best_plane[:, 3]
        weight = ((BAND_M - grid_dist[idx].detach().abs()) / BLEND_M).clamp(0, 1)
        return idx, weight, plane_dist, plane_normal


MIN_CLOUD_POINTS = 16  # fewer cannot describe a graspable surface (nor fit normals)


@dataclass
class CloudGeometry:
    """An object known only by a point cloud with outward normals: the ``ObjectAsset`` subset
    that the SDF grid and the initialisations read (``id``, ``points``, ``normals``, ``com``,
    ``bbox_diagonal``, ``geometry_hash``, ``signed_distance``, ``mesh`` = the convex hull).

    Signed distance at x: take the nearest cloud point p with normal n, split x - p into its
    normal part s = (x - p).n and tangential part t; the distance is that to a disk of radius
    ``surfel_radius`` about p in the tangent plane, sqrt(s^2 + max(t - r, 0)^2), signed by s.
    The plain distance to the nearest point would leave a floor of about half the point
    spacing on the surface itself (contacts could never reach zero distance) and jump sign
    there; the disk version is zero on the sampled surface and the point distance far away.
    The radius defaults to the median nearest-neighbour spacing of the cloud.

    A single view leaves the object's far side unseen, and there the nearest visible point's
    normal calls everything behind the visible surface "inside": a phantom solid reaching to
    the edge of the grid that no finger could wrap around. With ``hull_clip`` (default) the
    solid is intersected with the convex hull of the cloud (SDF of an intersection: the max of
    the two), so the unseen side is closed by the hull's faces. The hull part is the largest
    plane distance of its faces: exact inside the hull, a lower bound of the distance outside
    it, with the right sign everywhere. ``support_z`` (the table top under an object resting
    on it) adds every point's drop onto that plane to the hull: the object fills the space
    under what the camera saw down to the table, within the hull, which closes the hidden
    lower back and the few millimetres above the table that table removal cut off. Parts that
    the view misses entirely (a handle on the far side) stay unknown to the model.
    """

    id: str
    points: np.ndarray  # (N, 3) float64
    normals: np.ndarray  # (N, 3) unit, outward
    surfel_radius: float
    hull_clip: bool = True
    support_z: float | None = None
    com: np.ndarray = field(init=False)  # the cloud centroid (a partial view biases it)
    bounds: np.ndarray = field(init=False)  # (2, 3)
    geometry_hash: str = field(init=False)
    hull_planes: np.ndarray | None = field(init=False)  # (F, 4): n.x + d <= 0 inside

    def __post_init__(self) -> None:
        self.com = self.points.mean(0)
        self.bounds = np.stack([self.points.min(0), self.points.max(0)])
        digest = hashlib.sha256(np.ascontiguousarray(self.points, np.float32).tobytes())
        digest.update(np.ascontiguousarray(self.normals, np.float32).tobytes())
        digest.update(f"{self.surfel_radius:.9f}|{self.hull_clip}|{self.support_z}".encode())
        self.geometry_hash = "cloud-" + digest.hexdigest()[:24]
        self.hull_planes = None
        if self.hull_clip:
            hull_pts = self.points
            if self.support_z is not None:
                dropped = self.points.copy()
                dropped[:, 2] = min(float(self.support_z), float(self.points[:, 2].min()))
                hull_pts = np.vstack([self.points, dropped])
            self.hull_planes = _hull_planes(hull_pts)

    @classmethod
    def build(cls, points, normals=None, object_id: str = "cloud",
              surfel_radius: float | None = None, normal_radius: float = 0.02,
              hull_clip: bool = True, support_z: float | None = None) -> CloudGeometry:  # fmt: skip
        """Check the cloud (ValueError naming the problem), estimate missing normals."""
        pts = _check_rows("points", points)
        if len(pts) < MIN_CLOUD_POINTS:
            raise ValueError(f"cloud has {len(pts)} points, need at least {MIN_CLOUD_POINTS}")
        if normals is None:
            from bidex_common.pointcloud import estimate_normals

            nrm = estimate_normals(pts, normal_radius)
        else:
            nrm = _check_rows("normals", normals)
            if len(nrm) != len(pts):
                raise ValueError(f"{len(nrm)} normals for {len(pts)} points")
            length = np.linalg.norm(nrm, axis=1, keepdims=True)
            if (length < 1e-6).any():
                raise ValueError(f"normals has {int((length < 1e-6).sum())} zero-length rows")
            nrm = nrm / length
        if surfel_radius is None:
            surfel_radius = median_spacing(pts)
        if not np.isfinite(surfel_radius) or surfel_radius < 0:
            raise ValueError(f"surfel_radius must be a finite length >= 0, got {surfel_radius}")
        if support_z is not None and not np.isfinite(support_z):
            raise ValueError(f"support_z must be finite, got {support_z}")
        return cls(object_id, pts, nrm, float(surfel_radius), bool(hull_clip),
                   None if support_z is None else float(support_z))

    @property
    def bbox_diagonal(self) -> float:
        return float(np.linalg.norm(self.bounds[1] - self.bounds[0]))

    @functools.cached_property
    def _tree(self):
        from scipy.spatial import cKDTree

        # Uncompacted nodes with larger leaves: the same answers, queried 2-6x faster on camera
        # clouds, whose depth quantisation puts many points on a few shared coordinates
        # (a box/000 view: 8192 points on 151 distinct x values), where compacted nodes degrade.
        return cKDTree(self.points, leafsize=32, compact_nodes=False)

    def nearest(self, query) -> tuple[np.ndarray, np.ndarray]:
        """Distance to and index of the nearest cloud point for (M, 3) query points."""
        d, j = self._tree.query(np.asarray(query, dtype=np.float64).reshape(-1, 3), k=1)
        return np.asarray(d), np.asarray(j)

    @functools.cached_property
    def mesh(self):
        """The cloud's convex hull (trimesh), for the random (inflated-hull) initialisation."""
        import trimesh

        return trimesh.convex.convex_hull(self.points)

    def signed_distance(self, query: np.ndarray) -> np.ndarray:
        """Signed distance of (M, 3) points (positive outside), see the class docstring."""
        q = np.asarray(query, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"query must have shape (M, 3), got {q.shape}")
        if len(q) == 0:
            return np.zeros(0, dtype=np.float32)
        _, j = self._tree.query(q, k=1, workers=-1)
        v = q - self.points[j]
        s = np.einsum("ij,ij->i", v, self.normals[j])
        t = np.sqrt(np.maximum(np.einsum("ij,ij->i", v, v) - s * s, 0.0))
        dist = np.sqrt(s * s + np.maximum(t - self.surfel_radius, 0.0) ** 2)
        sdf = np.where(s < 0, -dist, dist)
        if self.hull_planes is not None:
            # Only points behind the surface need the hull: where the surfel distance is >= 0
            # it already is at least the distance to the hull, which contains every point
            # (up to the surfel radius).
            neg = np.flatnonzero(sdf < 0)
            sdf[neg] = np.maximum(sdf[neg], self.hull_distance(q[neg]))
        return sdf.astype(np.float32)

    def hull_distance(self, query: np.ndarray, chunk: int = 65536) -> np.ndarray:
        """Largest face-plane distance of the cloud's convex hull at (M, 3) points (negative
        inside; see the class docstring); -inf (no constraint) when there is no hull."""
        q = np.asarray(query, dtype=np.float64).reshape(-1, 3)
        if self.hull_planes is None:
            return np.full(len(q), -np.inf)
        # float32 halves the cost of the (chunk, F) products (F: a few hundred faces) and is
        # exact enough: the grid stores float32 anyway
        n = self.hull_planes[:, :3].T.astype(np.float32)
        d = self.hull_planes[:, 3].astype(np.float32)
        q32 = q.astype(np.float32)
        out = np.empty(len(q))
        for i in range(0, len(q), chunk):
            out[i:i + chunk] = (q32[i:i + chunk] @ n + d).max(axis=1)
        return out


def padded_part_planes(parts) -> torch.Tensor:
    """(K, F, 4) face planes of the convex parts (see ObjectModel.part_planes); a part with
    fewer faces is padded with (0, 0, 0, -1): distance -1 m, which never wins the max."""
    from bidex_common.objects.geometry import part_planes

    planes, owner = part_planes(parts)
    k = int(owner.max()) + 1
    f = int(np.bincount(owner).max())
    out = np.zeros((k, f, 4), dtype=np.float32)
    out[..., 3] = -1.0
    for i in range(k):
        rows = planes[owner == i]
        out[i, : len(rows)] = rows
    return torch.as_tensor(out)


def _hull_planes(points: np.ndarray) -> np.ndarray | None:
    """Unit-normal plane equations (F, 4) of the convex hull (outward n, n.x + d <= 0 inside),
    or None for a degenerate (flat or collinear) cloud, which then is not clipped."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return ConvexHull(points).equations.copy()
    except (QhullError, ValueError):
        return None


def _check_rows(name: str, a) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (N, 3) array: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} holds {int((~np.isfinite(arr)).any(1).sum())} rows with NaN "
                         "or inf")  # fmt: skip
    return arr


def median_spacing(points: np.ndarray) -> float:
    """Median distance from a point to its nearest neighbour (duplicates ignored)."""
    from scipy.spatial import cKDTree

    pts = np.unique(np.asarray(points, dtype=np.float64), axis=0)
    if len(pts) < 2:
        return 0.0
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(np.median(d[:, 1]))


def _cache_root(cache_dir: Path | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    from bidex_common.objects.asset import cache_root

    return cache_root() / "sdf_grids"


def _cached_grid(asset, lo: np.ndarray, hi: np.ndarray, resolution: int,
                 cache_dir: Path | None, coarse_stride: int = 1) -> np.ndarray:  # fmt: skip
    banded = f"|banded{coarse_stride}:{EXACT_BAND_M}" if coarse_stride > 1 else ""
    # the grid samples the collision parts: a redone decomposition keeps the mesh's
    # geometry_hash, so the parts' hash is part of the key (clouds have no parts)
    parts = getattr(asset, "parts_hash", "")
    key = hashlib.sha256(
        f"{GRID_VERSION}|{asset.geometry_hash}|{parts}|{np.round(lo, 6)}|{np.round(hi, 6)}|"
        f"{resolution}{banded}".encode()
    ).hexdigest()[:20]  # fmt: skip
    root = _cache_root(cache_dir)
    path = root / f"{key}.npy"
    if path.exists():
        try:
            vol = np.load(path)
            if vol.shape[0] in (4, 5):
                return vol
        except (OSError, ValueError):
            pass  # corrupt cache entry: rebuild below
    vol = _sample_grid(asset, lo, hi, resolution, coarse_stride)
    root.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npy")
    np.save(tmp, vol)
    tmp.replace(path)
    return vol


def grid_box(lo: np.ndarray, hi: np.ndarray, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Cubic cells, ``resolution`` samples along the longest side: the upper corner rounded
    up to whole cells (the lookup maps [lo, hi] onto the sample grid, so it must be exact)
    and the sample counts per axis (x, y, z)."""
    spacing = float((hi - lo).max()) / (resolution - 1)
    counts = np.maximum(2, np.ceil((hi - lo) / spacing - 1e-9).astype(int) + 1)
    return lo + spacing * (counts - 1), counts


def _sample_grid(asset, lo: np.ndarray, hi: np.ndarray, resolution: int,
                 coarse_stride: int = 1) -> np.ndarray:
    """(4 or 5, D, H, W) grid channels: signed distance, outward unit normal, and for assets with
    convex parts the face-plane flags (:func:`_needs_planes`). ``coarse_stride`` k > 1: the
    exact distance only within reach of the surface (:func:`_banded_sdf`)."""
    spacing = float((hi - lo).max()) / (resolution - 1)
    _, counts = grid_box(lo, hi, resolution)
    axes = [np.linspace(lo[i], hi[i], counts[i]) for i in range(3)]
    if coarse_stride > 1:
        sdf = _banded_sdf(asset, lo, spacing, counts, coarse_stride)
    else:
        zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        query = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
        sdf = np.asarray(asset.signed_distance(query), dtype=np.float32).reshape(zz.shape)
    grads = np.gradient(sdf, spacing)  # along z, y, x
    normal = np.stack([grads[2], grads[1], grads[0]])
    normal /= np.linalg.norm(normal, axis=0, keepdims=True) + 1e-9
    channels = [sdf[None], normal.astype(np.float32)]
    if getattr(asset, "convex_parts", None):
        channels.append(_needs_planes(asset, sdf, axes, spacing)[None])
    return np.concatenate(channels, axis=0)


def _banded_sdf(asset, lo: np.ndarray, spacing: float, counts: np.ndarray,
                stride: int) -> np.ndarray:
    """(D, H, W) signed distance on the grid, exact only in the coarse cells that the surface
    can reach and trilinear between coarse samples elsewhere.

    The exact field is sampled first every ``stride`` samples. The distance's magnitude is
    1-Lipschitz, so in a coarse cell whose eight corners agree in sign and are all farther from
    the surface than the cell's diagonal plus ``EXACT_BAND_M``, every point is farther than
    ``EXACT_BAND_M``: there the field only has to pull a far finger toward the object or push a
    deep one out, and the coarse interpolation does. Most of a box around an object is such
    cells, and the exact distance is the costly part of a cloud's grid (a nearest-point query
    per sample)."""
    coarse_counts = -(-(counts - 1) // stride) + 1  # the last coarse sample may lie past hi
    step = stride * spacing
    caxes = [lo[i] + step * np.arange(coarse_counts[i]) for i in range(3)]
    zz, yy, xx = np.meshgrid(caxes[2], caxes[1], caxes[0], indexing="ij")
    coarse = np.asarray(asset.signed_distance(np.stack([xx, yy, zz], -1).reshape(-1, 3)),
                        dtype=np.float32).reshape(zz.shape)  # fmt: skip
    corners = _cell_corners(coarse)
    # a cell whose corners disagree in sign holds the surface or one of the seams where the
    # nearest point's normal flips the sign: neither interpolates
    near_cell = ((np.abs(corners).min(0) <= step * np.sqrt(3.0) + EXACT_BAND_M)
                 | ((corners.min(0) < 0) & (corners.max(0) > 0)))  # fmt: skip
    # fine sample f along an axis lies in coarse cell f // k (the last cell for the end sample)
    # and, on a cell boundary, also in the cell before: it is exact when either cell is near
    dims = [counts[2], counts[1], counts[0]]  # z, y, x
    cells = []
    for axis, n in enumerate(dims):
        f = np.arange(n)
        c0 = np.minimum(f // stride, near_cell.shape[axis] - 1)
        c1 = np.where((f % stride == 0) & (f > 0), f // stride - 1, c0)
        cells.append((c0, c1))
    need = np.zeros(dims, dtype=bool)
    for cz in cells[0]:
        for cy in cells[1]:
            for cx in cells[2]:
                need |= near_cell[np.ix_(cz, cy, cx)]
    sdf = _upsample(coarse, stride, dims)
    iz, iy, ix = np.nonzero(need)
    exact = np.stack([lo[0] + spacing * ix, lo[1] + spacing * iy, lo[2] + spacing * iz], 1)
    sdf[iz, iy, ix] = np.asarray(asset.signed_distance(exact), dtype=np.float32)
    return sdf


def _cell_corners(grid: np.ndarray) -> np.ndarray:
    """(8, D-1, H-1, W-1): each cell's eight corner samples of a (D, H, W) grid."""
    d, h, w = grid.shape
    return np.stack([grid[i:i + d - 1, j:j + h - 1, k:k + w - 1]
                     for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _upsample(coarse: np.ndarray, stride: int, dims: list) -> np.ndarray:
    """Trilinear interpolation of a coarse grid onto the samples f = 0..n-1 (coarse f / k)."""
    out = coarse
    for axis, n in enumerate(dims):
        f = np.arange(n)
        i0 = np.minimum(f // stride, coarse.shape[axis] - 2)
        w = (f / stride - i0).astype(np.float32)
        shape = [1, 1, 1]
        shape[axis] = n
        w = w.reshape(shape)
        out = np.take(out, i0, axis=axis) * (1 - w) + np.take(out, i0 + 1, axis=axis) * w
    return np.ascontiguousarray(out, dtype=np.float32)


def _needs_planes(asset, sdf: np.ndarray, axes: list[np.ndarray], spacing: float) -> np.ndarray:
    """(D, H, W) 1.0 at the grid samples near which trilinear interpolation of the grid is off
    the exact distance by more than ``PLANE_TOL_M`` (edges, thin walls), else 0.0.

    Checked at the centre of every cell within the band, where the interpolation is the mean
    of the cell's 8 corners; a sample is flagged when any cell it bounds is, and the flags are
    grown by one sample, so a point's nearest sample carries its cell's verdict."""
    from scipy.ndimage import binary_dilation

    corners = _cell_corners(sdf)
    near = np.abs(corners).min(0) < BAND_M + spacing
    cz, cy, cx = np.nonzero(near)
    centres = np.stack([axes[0][cx] + spacing / 2, axes[1][cy] + spacing / 2,
                        axes[2][cz] + spacing / 2], axis=1)  # fmt: skip
    exact = np.asarray(asset.signed_distance(centres), dtype=np.float32)
    bad_cell = np.zeros(near.shape, dtype=bool)
    bad_cell[cz, cy, cx] = np.abs(corners[:, cz, cy, cx].mean(0) - exact) > PLANE_TOL_M
    flag = np.zeros(sdf.shape, dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                flag[i:i + bad_cell.shape[0], j:j + bad_cell.shape[1],
                     k:k + bad_cell.shape[2]] |= bad_cell  # fmt: skip
    return binary_dilation(flag).astype(np.float32)


class _GridSDF(torch.autograd.Function):
    """Trilinear SDF lookup (points inside the grid box) whose backward uses the nearest
    voxel's stored unit normal; the same values as grid_sample with align_corners."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, model: ObjectModel) -> torch.Tensor:  # type: ignore[override]
        grid = (points - model.lo) * model._to_grid
        corner = torch.minimum(grid.floor().clamp_(min=0), model._last_cell)
        frac = grid - corner
        # flat indices as float matmuls: exact below 2^24 cells, a 256^3 grid's 1.7e7
        cell = (corner @ model._cell_strides).long()
        c = model._sdf_corners.index_select(0, cell)  # [M, 8]: x fastest, then y, then z
        fx, fy, fz = frac[:, 0:1], frac[:, 1:2], frac[:, 2]
        c = torch.lerp(c[:, 0::2], c[:, 1::2], fx)  # [M, 4]
        c = torch.lerp(c[:, 0::2], c[:, 1::2], fy)  # [M, 2]
        value = torch.lerp(c[:, 0], c[:, 1], fz)
        if ctx.needs_input_grad[0]:
            nearest = corner + (frac > 0.5).to(frac.dtype)
            flat = (nearest @ model._voxel_strides).long()
            ctx.save_for_backward(model._normal_table.index_select(0, flat))
        return value

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        (normal,) = ctx.saved_tensors
        return grad_out.unsqueeze(-1) * normal, None
