"""Object geometry for the energies: a cached signed-distance grid queried by trilinear lookup.

Point-to-point nearest-neighbour SDFs cost O(points x object samples) per query and their
backward pass dominates an optimiser step; a voxel grid costs O(points) whatever the object.
The grid is sampled once from the exact mesh SDF (open3d RaycastingScene, via
``ObjectAsset.signed_distance``), with outward normals from its central differences, and
cached per geometry hash. Outside the grid the distance to the grid box is added, so the
field stays continuous and keeps pulling far-away points toward the object.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

GRID_VERSION = 2


@dataclass
class ObjectModel:
    """Torch view of one ObjectAsset (object frame, metres, CPU tensors)."""

    object_id: str
    points: torch.Tensor  # (N, 3) surface samples
    normals: torch.Tensor  # (N, 3) outward
    centroid: torch.Tensor  # (3,) centre of mass
    radius: float  # half the bounding-box diagonal
    lo: torch.Tensor  # (3,) grid box corners
    hi: torch.Tensor
    volume: torch.Tensor  # (1, 4, D, H, W): sdf + 3 normal components, indexed [z, y, x]

    def __post_init__(self) -> None:
        # grid_sample's cost is per channel: bulk distance queries use a 1-channel copy, and
        # their gradient is the stored normal of the nearest voxel (an SDF's gradient is its
        # unit normal) instead of grid_sample's backward, which costs 3-4x the forward pass.
        self._sdf_volume = self.volume[:, :1].contiguous()
        self._normal_table = self.volume[0, 1:].reshape(3, -1).T.contiguous()  # [DHW, 3]
        self._dims = torch.tensor(self.volume.shape[2:][::-1])  # (W, H, D) = x, y, z counts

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
        normal = sample[1:].T
        normal = normal / (normal.square().sum(-1, keepdim=True) + 1e-12).sqrt()
        return (sample[0] + outside).view(x.shape[:-1]), normal.view(*x.shape[:-1], 3)

    def signed_distance(self, x: torch.Tensor) -> torch.Tensor:
        """Signed distance only (positive outside) at x [..., 3]; fast gradient."""
        flat = x.reshape(-1, 3)
        inside_box = torch.maximum(torch.minimum(flat, self.hi), self.lo)
        outside = ((flat - inside_box).square().sum(-1) + 1e-12).sqrt() - 1e-6
        return (_GridSDF.apply(inside_box, self) + outside).view(x.shape[:-1])


def _cache_root(cache_dir: Path | None) -> Path:
    if cache_dir is not None:
        return Path(cache_dir)
    from bidex_common.objects.asset import cache_root

    return cache_root() / "sdf_grids"


def _cached_grid(asset, lo: np.ndarray, hi: np.ndarray, resolution: int,
                 cache_dir: Path | None) -> np.ndarray:  # fmt: skip
    key = hashlib.sha256(
        f"{GRID_VERSION}|{asset.geometry_hash}|{np.round(lo, 6)}|{np.round(hi, 6)}|{resolution}"
        .encode()
    ).hexdigest()[:20]  # fmt: skip
    root = _cache_root(cache_dir)
    path = root / f"{key}.npy"
    if path.exists():
        try:
            vol = np.load(path)
            if vol.shape[0] == 4:
                return vol
        except (OSError, ValueError):
            pass  # corrupt cache entry: rebuild below
    vol = _sample_grid(asset, lo, hi, resolution)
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


def _sample_grid(asset, lo: np.ndarray, hi: np.ndarray, resolution: int) -> np.ndarray:
    spacing = float((hi - lo).max()) / (resolution - 1)
    _, counts = grid_box(lo, hi, resolution)
    axes = [np.linspace(lo[i], hi[i], counts[i]) for i in range(3)]
    zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
    query = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
    sdf = np.asarray(asset.signed_distance(query), dtype=np.float32).reshape(zz.shape)
    grads = np.gradient(sdf, spacing)  # along z, y, x
    normal = np.stack([grads[2], grads[1], grads[0]])
    normal /= np.linalg.norm(normal, axis=0, keepdims=True) + 1e-9
    return np.concatenate([sdf[None], normal.astype(np.float32)], axis=0)


class _GridSDF(torch.autograd.Function):
    """Trilinear SDF lookup whose backward uses the nearest voxel's stored unit normal."""

    @staticmethod
    def forward(ctx, points: torch.Tensor, model: ObjectModel) -> torch.Tensor:  # type: ignore[override]
        unit = (points - model.lo) / (model.hi - model.lo)
        coords = unit * 2 - 1
        value = F.grid_sample(model._sdf_volume, coords.view(1, -1, 1, 1, 3), mode="bilinear",
                              padding_mode="border", align_corners=True).view(-1)  # fmt: skip
        if ctx.needs_input_grad[0]:
            dims = model._dims
            cell = (unit * (dims - 1)).round().long()
            cell = torch.minimum(cell.clamp(min=0), dims - 1)
            flat = (cell[:, 2] * dims[1] + cell[:, 1]) * dims[0] + cell[:, 0]
            ctx.save_for_backward(model._normal_table[flat])
        return value

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):  # type: ignore[override]
        (normal,) = ctx.saved_tensors
        return grad_out.unsqueeze(-1) * normal, None
