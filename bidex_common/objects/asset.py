"""Object types shared by the library and user meshes: ``ObjectInfo``, ``ObjectAsset``."""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .geometry import PartsGeometry, raycasting_scene

NUM_SURFACE_POINTS = 8192
SPLITS = ("seen", "unseen", "novel", "user")


class ObjectError(ValueError):
    """A mesh or an object request that cannot be turned into an asset (the message says why)."""


class UnknownObjectError(KeyError):
    """An object id that is not in the library."""

    def __str__(self) -> str:  # KeyError would print the repr of the message
        return str(self.args[0]) if self.args else "unknown object"


@dataclass(frozen=True)
class ObjectInfo:
    """What the manifest knows about an object, available without building any geometry."""

    id: str
    category: str
    split: str
    extent_m: float
    mass_kg: float

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "category": self.category, "split": self.split,
                "extent_m": self.extent_m, "mass_kg": self.mass_kg}


@dataclass(eq=False)
class ObjectAsset:
    """A ready-to-use object in its own frame (z up, origin at the bounding-box centre, metres).

    ``inertia`` is the uniform-density solid's inertia tensor of ``mesh`` about ``com``, scaled
    to ``mass`` (I = I_unit_density * mass / volume). The real objects are hollow, so this
    underestimates their rotational inertia somewhat; it is a consistent, positive-definite
    choice that MuJoCo accepts and that keeps the COM where the geometry says it is.
    """

    id: str
    category: str
    split: str
    mesh: trimesh.Trimesh
    convex_parts: list[trimesh.Trimesh]
    mass: float
    com: np.ndarray
    inertia: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    geometry_hash: str
    # "mesh" when the SDF is exact; "convex_hull" for an unrepairable open user mesh.
    sdf_source: str = "mesh"
    sdf_mesh: trimesh.Trimesh | None = field(default=None, repr=False)
    _scene: Any = field(default=None, init=False, repr=False)
    _collision: Any = field(default=None, init=False, repr=False)

    @property
    def extent_m(self) -> float:
        """Largest bounding-box extent (metres)."""
        return float(np.max(self.mesh.extents))

    @property
    def bbox_diagonal(self) -> float:
        """Length of the bounding-box diagonal (metres)."""
        return float(np.linalg.norm(self.mesh.extents))

    @property
    def parts_hash(self) -> str:
        """Hash of the convex collision parts (vertices to 1 µm, faces): what the optimiser's
        distance field and the simulator are built from, so caches and labels made on the
        parts are keyed by it (a redone decomposition keeps ``geometry_hash``, the mesh's)."""
        h = hashlib.sha256()
        for part in self.convex_parts:
            h.update(np.ascontiguousarray(np.round(part.vertices, 6) + 0.0).tobytes())
            h.update(np.ascontiguousarray(part.faces, dtype=np.int64).tobytes())
        return h.hexdigest()[:16]

    @property
    def collision(self) -> PartsGeometry:
        """The collision shape (the union of the convex parts) MuJoCo collides with."""
        if self._collision is None:
            self._collision = PartsGeometry(self.convex_parts)
        return self._collision

    def signed_distance(self, query: np.ndarray) -> np.ndarray:
        """Signed distance of (M, 3) points to the *collision* shape, positive outside: the
        shape the simulator judges grasps against, so the optimiser refines against it too
        (see :mod:`bidex_common.objects.geometry`)."""
        q = _check_query(query)
        return self.collision.signed_distance(q) if len(q) else np.zeros(0, np.float32)

    def mesh_signed_distance(self, query: np.ndarray) -> np.ndarray:
        """Signed distance of (M, 3) points to the visual mesh (or its hull stand-in)."""
        q = _check_query(query)
        if len(q) == 0:
            return np.zeros(0, dtype=np.float32)
        scene = self._raycasting_scene()
        import open3d as o3d

        # Three rays decide inside/outside by majority: one ray can flip the sign when it grazes
        # an edge of these axis-aligned, many-coplanar-faces meshes.
        d = scene.compute_signed_distance(o3d.core.Tensor(np.ascontiguousarray(q)), nsamples=3)
        return d.numpy().astype(np.float32)

    def _raycasting_scene(self) -> Any:
        if self._scene is None:
            self._scene = raycasting_scene(self.sdf_mesh if self.sdf_mesh is not None
                                           else self.mesh)  # fmt: skip
        return self._scene

    def info(self) -> ObjectInfo:
        """The manifest-style summary of this asset."""
        return ObjectInfo(id=self.id, category=self.category, split=self.split,
                          extent_m=round(self.extent_m, 4), mass_kg=round(float(self.mass), 3))

    def __getstate__(self) -> dict[str, Any]:
        # The open3d scene is neither picklable nor worth shipping to worker processes.
        state = self.__dict__.copy()
        state["_scene"] = None
        state["_collision"] = None
        return state

    def scaled(self, extent: float) -> ObjectAsset:
        """A copy uniformly rescaled so its largest extent is ``extent``.

        Mass and id are kept (the geometry hash changes); inertia scales with the square.
        """
        s = float(extent) / self.extent_m
        mesh = self.mesh.copy()
        mesh.apply_scale(s)
        parts = []
        for p in self.convex_parts:
            q = p.copy()
            q.apply_scale(s)
            parts.append(q)
        sdf_mesh = None
        if self.sdf_mesh is not None:
            sdf_mesh = self.sdf_mesh.copy()
            sdf_mesh.apply_scale(s)
        return ObjectAsset(id=self.id, category=self.category, split=self.split, mesh=mesh,
                           convex_parts=parts, mass=self.mass, com=self.com * s,
                           inertia=self.inertia * s * s,
                           points=(self.points * s).astype(np.float32),
                           normals=self.normals.copy(), geometry_hash=geometry_hash(mesh),
                           sdf_source=self.sdf_source, sdf_mesh=sdf_mesh)


# --------------------------------------------------------------------------- helpers


def _check_query(query: np.ndarray) -> np.ndarray:
    q = np.asarray(query, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] != 3:
        raise ValueError(f"query must have shape (M, 3), got {q.shape}")
    return q


def geometry_hash(mesh: trimesh.Trimesh) -> str:
    """sha256 of the vertices rounded to 1 µm and the faces: the object's geometric identity."""
    v = np.round(np.asarray(mesh.vertices, dtype=np.float64), 6) + 0.0  # + 0.0 folds -0.0
    f = np.asarray(mesh.faces, dtype=np.int64)
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(v).tobytes())
    h.update(np.ascontiguousarray(f).tobytes())
    return h.hexdigest()


def mass_properties(mesh: trimesh.Trimesh, mass: float) -> tuple[np.ndarray, np.ndarray]:
    """COM and inertia about the COM of the solid ``mesh`` scaled to total ``mass``."""
    props = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).mass_properties
    volume = float(props.volume)
    if not np.isfinite(volume) or volume <= 0:
        raise ObjectError(f"mesh has non-positive volume ({volume})")
    # trimesh's inertia is for density 1 about the centre of mass, object axes.
    inertia = np.asarray(props.inertia, dtype=np.float64) * (mass / volume)
    inertia = 0.5 * (inertia + inertia.T)
    return np.asarray(props.center_mass, dtype=np.float64), inertia


def sample_surface(mesh: trimesh.Trimesh, seed: int,
                   count: int = NUM_SURFACE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface samples and the outward normals of their faces (seeded)."""
    pts, face_idx = trimesh.sample.sample_surface(mesh, count, seed=seed)
    normals = np.asarray(mesh.face_normals[face_idx], dtype=np.float64)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return pts.astype(np.float32), normals.astype(np.float32)


def seed_from(text: str) -> int:
    """A platform-independent 63-bit seed from a string (Python's hash() is salted)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def cache_root() -> Path:
    """``$BIDEX_CACHE_DIR`` if set, else ``~/.cache/bidex``."""
    env = os.environ.get("BIDEX_CACHE_DIR")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "bidex"


# --------------------------------------------------------------------------- npz cache


def save_asset(asset: ObjectAsset, path: Path, extra: dict[str, Any] | None = None) -> None:
    """Write an asset atomically (temp file + rename) so a crashed writer never leaves junk."""
    path.parent.mkdir(parents=True, exist_ok=True)
    counts_v = np.array([len(p.vertices) for p in asset.convex_parts], dtype=np.int64)
    counts_f = np.array([len(p.faces) for p in asset.convex_parts], dtype=np.int64)
    arrays: dict[str, Any] = {
        "id": np.array(asset.id), "category": np.array(asset.category),
        "split": np.array(asset.split), "sdf_source": np.array(asset.sdf_source),
        "vertices": np.asarray(asset.mesh.vertices, dtype=np.float64),
        "faces": np.asarray(asset.mesh.faces, dtype=np.int64),
        "part_vertices": np.concatenate([p.vertices for p in asset.convex_parts]),
        "part_faces": np.concatenate([p.faces for p in asset.convex_parts]).astype(np.int64),
        "part_nv": counts_v, "part_nf": counts_f,
        "mass": np.array(asset.mass), "com": asset.com, "inertia": asset.inertia,
        "points": asset.points, "normals": asset.normals,
        "geometry_hash": np.array(asset.geometry_hash),
    }
    if asset.sdf_mesh is not None:
        arrays["sdf_vertices"] = np.asarray(asset.sdf_mesh.vertices, dtype=np.float64)
        arrays["sdf_faces"] = np.asarray(asset.sdf_mesh.faces, dtype=np.int64)
    for k, v in (extra or {}).items():
        arrays[f"extra_{k}"] = np.array(v)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem, suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def load_asset(path: Path) -> tuple[ObjectAsset, dict[str, Any]]:
    """Read an asset written by :func:`save_asset`; raises on a missing or corrupt file."""
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    parts = []
    ov = of = 0
    for nv, nf in zip(d["part_nv"], d["part_nf"], strict=True):
        parts.append(trimesh.Trimesh(d["part_vertices"][ov:ov + nv],
                                     d["part_faces"][of:of + nf], process=False))
        ov += int(nv)
        of += int(nf)
    sdf_mesh = None
    if "sdf_vertices" in d:
        sdf_mesh = trimesh.Trimesh(d["sdf_vertices"], d["sdf_faces"], process=False)
    asset = ObjectAsset(
        id=str(d["id"]), category=str(d["category"]), split=str(d["split"]),
        mesh=trimesh.Trimesh(d["vertices"], d["faces"], process=False), convex_parts=parts,
        mass=float(d["mass"]), com=d["com"], inertia=d["inertia"], points=d["points"],
        normals=d["normals"], geometry_hash=str(d["geometry_hash"]),
        sdf_source=str(d["sdf_source"]), sdf_mesh=sdf_mesh)
    extra = {k[len("extra_"):]: d[k] for k in d if k.startswith("extra_")}
    return asset, extra
