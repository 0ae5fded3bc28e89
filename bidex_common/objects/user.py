"""User meshes: load, validate, normalise, convex-decompose (CoACD) and cache."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import trimesh

from .asset import (
    ObjectAsset,
    ObjectError,
    cache_root,
    geometry_hash,
    load_asset,
    mass_properties,
    sample_surface,
    save_asset,
    seed_from,
)
from .geometry import mesh_deviation

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".glb", ".gltf", ".off")
USER_PIPELINE_VERSION = "1"
# Collision parts that bulge past the mesh by more than this (CoACD fills concavities) get a
# warning on import: grasps are judged against the parts, which then misrepresent the object.
BULGE_WARN_MM = 5.0
MAX_RAW_EXTENT = 1000.0  # larger raw extents are almost surely a unit or export bug
COACD_THRESHOLD = 0.08
COACD_MAX_HULLS = 16


def default_mass(extent: float) -> float:
    """Default mass of a user object: 1 kg at 0.4 m, growing with surface area (~extent^2).

    Household objects are hollow, so mass follows shell area rather than volume; clamped to the
    0.3-3 kg range of the library.
    """
    return float(np.clip(1.0 * (extent / 0.4) ** 2, 0.3, 3.0))


def _check_file(path: Path) -> None:
    name = str(path)
    if not path.exists():
        raise ObjectError(f"{name}: file not found")
    if not path.is_file():
        raise ObjectError(f"{name}: not a regular file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ObjectError(f"{name}: unsupported mesh format {path.suffix!r} "
                          f"(use one of {', '.join(MESH_SUFFIXES)})")


def _read_mesh(path: Path) -> trimesh.Trimesh:
    name = str(path)
    try:
        # process=False: trimesh's processing would silently drop NaN vertices we must report.
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as exc:
        raise ObjectError(f"{name}: could not be parsed as a mesh ({type(exc).__name__}: "
                          f"{exc})") from exc
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
        if not geoms:
            raise ObjectError(f"{name}: contains no triangle mesh (could not be parsed as a mesh)")
        loaded = trimesh.util.concatenate(geoms)
    if not isinstance(loaded, trimesh.Trimesh):
        raise ObjectError(f"{name}: is not a triangle mesh (got {type(loaded).__name__})")
    return loaded


def _validate(mesh: trimesh.Trimesh, name: str) -> None:
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces)
    if len(v) == 0:
        raise ObjectError(f"{name}: could not be parsed as a mesh (no vertices or faces found; "
                          "is it really a mesh file?)")
    if len(f) == 0:
        raise ObjectError(f"{name}: empty mesh (no faces); is it a point cloud or an empty file?")
    if not np.all(np.isfinite(v)):
        bad = int((~np.isfinite(v)).any(axis=1).sum())
        raise ObjectError(f"{name}: {bad} vertices have non-finite (NaN/inf) coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise ObjectError(f"{name}: faces index vertices that do not exist")
    raw_extent = float(np.max(v.max(axis=0) - v.min(axis=0)))
    if raw_extent > MAX_RAW_EXTENT:
        raise ObjectError(f"{name}: raw extent {raw_extent:.3g} units is absurdly large "
                          f"(> {MAX_RAW_EXTENT:g}); check the export units")
    if raw_extent <= 1e-9 or float(mesh.area) <= 1e-12 * max(raw_extent, 1e-9) ** 2:
        raise ObjectError(f"{name}: degenerate mesh (zero size or zero surface area)")
    # Flat in some direction, not just axis-aligned: smallest principal spread vs the largest.
    used = v[np.unique(f)]
    sv = np.linalg.svd(used - used.mean(axis=0), compute_uv=False)
    if sv[-1] <= 1e-3 * sv[0]:
        raise ObjectError(f"{name}: degenerate mesh: it is flat (zero thickness), so it has no "
                          "volume to grasp")


def _coacd_parts(vertices: np.ndarray, faces: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), threshold=COACD_THRESHOLD,
                            max_convex_hull=COACD_MAX_HULLS, preprocess_resolution=30,
                            resolution=1000, mcts_iterations=60, mcts_nodes=15, seed=0)
    return [(np.asarray(v), np.asarray(f)) for v, f in parts]


def _decompose(mesh: trimesh.Trimesh, name: str) -> list[trimesh.Trimesh]:
    """Convex parts of ``mesh`` by CoACD, run in a child process: on some meshes CoACD fails
    an assertion in its C++ triangle intersection and aborts whatever process runs it
    (real/box/002 took down a datagen run, and would a sim node); here that is an ObjectError."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing import get_context

    try:
        with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
            parts = pool.submit(_coacd_parts, np.asarray(mesh.vertices, dtype=np.float64),
                                np.asarray(mesh.faces, dtype=np.int64)).result()
    except BrokenProcessPool:
        raise ObjectError(f"{name}: the convex decomposition (CoACD) crashed on this mesh (its "
                          "process aborted)") from None
    out = []
    for verts, faces in parts:
        part = trimesh.Trimesh(verts, faces, process=True)
        if len(part.faces) >= 4 and part.volume > 0:
            out.append(part.convex_hull)  # CoACD parts are hulls already; this fixes winding
    if not out:
        out = [mesh.convex_hull]
    return out


def _open_mesh_warning(name: str) -> str:
    return (f"{name}: mesh is not watertight even after repair; its convex hull is used for "
            "the signed distance, mass properties and collision")


def _deviation_warning(name: str, n_parts: int, deviation: dict) -> str | None:
    if deviation["bulge_max_mm"] <= BULGE_WARN_MM:
        return None
    return (f"{name}: its {n_parts} convex collision parts bulge up to "
            f"{deviation['bulge_max_mm']:.1f} mm past the mesh (95th percentile "
            f"{deviation['bulge_p95_mm']:.1f} mm); the optimiser and the simulator both judge "
            "grasps against the parts (bidex geometry reports both measurements)")


def _cache_key(path: Path, extent: float) -> str:
    h = hashlib.sha256(path.read_bytes())
    h.update(f"|extent={float(extent)!r}|v{USER_PIPELINE_VERSION}".encode())
    return h.hexdigest()[:24]


def load_user_mesh(path: Path | str, extent: float, cache: bool = True,
                   name: str | None = None) -> ObjectAsset:
    """Load a mesh file as an asset of largest extent ``extent`` metres (see ``load_object``);
    ``name`` is what messages call it (default: the path)."""
    path = Path(path).expanduser()
    name = name or str(path)
    _check_file(path)
    key = _cache_key(path, extent)
    cpath = cache_root() / "user_objects" / f"{key}.npz"
    if cache and cpath.exists():
        try:
            asset, extra = load_asset(cpath)
            if asset.sdf_source != "mesh":
                warnings.warn(_open_mesh_warning(name), stacklevel=3)
            if "collision_vs_mesh" in extra:
                deviation = json.loads(str(extra["collision_vs_mesh"]))
            else:  # cached before the measurement was recorded: measure once, keep it
                deviation = mesh_deviation(asset.mesh, asset.collision, count=5000)
                _save_cache(asset, cpath, name, deviation)
            message = _deviation_warning(name, len(asset.convex_parts), deviation)
            if message:
                warnings.warn(message, stacklevel=3)
            return asset
        except Exception as exc:
            warnings.warn(f"rebuilding {name}: unreadable cache file {cpath} ({exc})",
                          stacklevel=2)
    mesh = _read_mesh(path)
    _validate(mesh, name)
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True, validate=True)
    if len(mesh.faces) == 0:
        raise ObjectError(f"{name}: empty mesh after removing degenerate faces")
    lo, hi = mesh.bounds
    mesh.apply_translation(-0.5 * (lo + hi))
    mesh.apply_scale(float(extent) / float(np.max(hi - lo)))

    sdf_mesh = None
    sdf_source = "mesh"
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_winding(mesh)
    trimesh.repair.fix_normals(mesh)
    if not mesh.is_watertight or mesh.volume <= 0:
        sdf_source = "convex_hull"
        sdf_mesh = mesh.convex_hull
        warnings.warn(_open_mesh_warning(name), stacklevel=3)
    solid = sdf_mesh if sdf_mesh is not None else mesh
    if solid.volume <= 1e-12:
        raise ObjectError(f"{name}: degenerate mesh (zero volume)")
    mass = default_mass(float(extent))
    com, inertia = mass_properties(solid, mass)
    parts = _decompose(solid, name)
    points, normals = sample_surface(mesh, seed_from(f"points:{key}"))
    asset = ObjectAsset(id=f"user/{path.stem}", category="user", split="user", mesh=mesh,
                        convex_parts=parts, mass=mass, com=com, inertia=inertia, points=points,
                        normals=normals, geometry_hash=geometry_hash(mesh),
                        sdf_source=sdf_source, sdf_mesh=sdf_mesh)
    deviation = mesh_deviation(mesh, asset.collision, count=5000)
    message = _deviation_warning(name, len(parts), deviation)
    if message:
        warnings.warn(message, stacklevel=3)
    if cache:
        _save_cache(asset, cpath, name, deviation)
    return asset


def _save_cache(asset: ObjectAsset, cpath: Path, name: str, deviation: dict) -> None:
    try:
        save_asset(asset, cpath, extra={"source": name,
                                        "collision_vs_mesh": json.dumps(deviation)})
    except OSError as exc:
        warnings.warn(f"could not cache {name} at {cpath}: {exc}", stacklevel=3)
