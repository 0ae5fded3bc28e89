"""User meshes: load, validate, normalise, convex-decompose (CoACD) and cache."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import warnings
from dataclasses import dataclass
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
# Version of the surface sampling and mass pipeline. It seeds each mesh's surface sample, which
# every label indexes: bumping it invalidates every label of every user and real mesh.
USER_PIPELINE_VERSION = "1"
# Version of the convex decomposition (DECOMPOSITIONS, BULGE_LIMIT_MM): a change rebuilds the
# cached parts but leaves the surface sample, so labels of objects whose parts stay the same
# stay valid (datagen shards record their parts' hash, ``ObjectAsset.parts_hash``).
DECOMPOSITION_VERSION = "2"
# Collision parts that bulge past the mesh by more than this (CoACD fills concavities) get a
# warning on import: grasps are judged against the parts, which then misrepresent the object.
BULGE_WARN_MM = 5.0
# A decomposition whose parts bulge past the mesh by more than this is redone finer (the next
# of DECOMPOSITIONS): a finger-width error, where a grasp on the parts is no longer a grasp on
# the object (a bowl's filled cavity, a pot's filled handle loop).
BULGE_LIMIT_MM = 20.0
MAX_RAW_EXTENT = 1000.0  # larger raw extents are almost surely a unit or export bug


@dataclass(frozen=True)
class Decomposition:
    """One CoACD setting. ``preprocess`` "auto" remeshes non-manifold input on a coarse voxel
    grid first, which can close a cavity (real/pot/001: one part, 136 mm past the mesh);
    "off" decomposes the repaired watertight mesh itself."""

    threshold: float
    max_hulls: int
    preprocess: str = "off"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Tried in order until the parts bulge at most BULGE_LIMIT_MM past the mesh (else the one
# that bulges least is kept). The first is the setting every object used before: objects it
# serves keep their parts. Finer rungs cost CoACD time (real/bowl/003: 10, 12, 16 s) and
# parts (the optimiser's plane band and the simulator's contacts scale with them).
DECOMPOSITIONS = (Decomposition(0.08, 16, "auto"), Decomposition(0.08, 16, "off"),
                  Decomposition(0.05, 32, "off"), Decomposition(0.03, 48, "off"))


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


def _coacd_parts(vertices: np.ndarray, faces: np.ndarray,
                 setting: Decomposition) -> list[tuple[np.ndarray, np.ndarray]]:  # fmt: skip
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(coacd.Mesh(vertices, faces), threshold=setting.threshold,
                            max_convex_hull=setting.max_hulls,
                            preprocess_mode=setting.preprocess, preprocess_resolution=30,
                            resolution=1000, mcts_iterations=60, mcts_nodes=15, seed=0)
    return [(np.asarray(v), np.asarray(f)) for v, f in parts]


def _hulls(parts: list[tuple[np.ndarray, np.ndarray]], mesh: trimesh.Trimesh
           ) -> list[trimesh.Trimesh]:  # fmt: skip
    out = []
    for verts, faces in parts:
        part = trimesh.Trimesh(verts, faces, process=True)
        if len(part.faces) >= 4 and part.volume > 0:
            out.append(part.convex_hull)  # CoACD parts are hulls already; this fixes winding
    return out or [mesh.convex_hull]


def _decompose(mesh: trimesh.Trimesh, name: str
               ) -> tuple[list[trimesh.Trimesh], dict, dict]:  # fmt: skip
    """Convex parts of ``mesh`` by CoACD, with their deviation from ``mesh``
    (:func:`mesh_deviation`) and the decomposition record (the setting kept, every bulge
    tried). CoACD runs in a child process: on some meshes it fails an assertion in its C++
    triangle intersection and aborts whatever process runs it (real/box/002 took down a
    datagen run, and would a sim node): that setting is skipped, and when every setting
    aborts, it is an ObjectError."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool
    from multiprocessing import get_context

    from .geometry import PartsGeometry

    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    best: tuple[list, dict, Decomposition] | None = None
    tried: list[dict] = []
    # ``mesh`` is watertight (the repaired mesh or, failing that, its hull), which "off" needs
    for setting in DECOMPOSITIONS:
        try:
            with ProcessPoolExecutor(1, mp_context=get_context("spawn")) as pool:
                raw = pool.submit(_coacd_parts, vertices, faces, setting).result()
        except BrokenProcessPool:
            tried.append({**setting.to_dict(), "error": "CoACD aborted"})
            continue
        parts = _hulls(raw, mesh)
        deviation = mesh_deviation(mesh, PartsGeometry(parts), count=5000)
        tried.append({**setting.to_dict(), "parts": len(parts),
                      "bulge_max_mm": deviation["bulge_max_mm"]})
        if best is None or deviation["bulge_max_mm"] < best[1]["bulge_max_mm"]:
            best = (parts, deviation, setting)
        if deviation["bulge_max_mm"] <= BULGE_LIMIT_MM:
            break
    if best is None:
        raise ObjectError(f"{name}: the convex decomposition (CoACD) crashed on this mesh with "
                          f"every one of its {len(DECOMPOSITIONS)} settings (its process "
                          "aborted)")
    parts, deviation, setting = best
    record = {"version": DECOMPOSITION_VERSION, "kept": setting.to_dict(), "tried": tried}
    return parts, deviation, record


def _open_mesh_warning(name: str) -> str:
    return (f"{name}: mesh is not watertight even after repair; its convex hull is used for "
            "the signed distance, mass properties and collision")


def _deviation_warning(name: str, n_parts: int, deviation: dict,
                       shipped: bool = False) -> str | None:  # fmt: skip
    # shipped parts (the real set's) were decomposed as finely as needed when the set was
    # built: only those the finest setting left beyond the limit are worth a warning each load
    if deviation["bulge_max_mm"] <= (BULGE_LIMIT_MM if shipped else BULGE_WARN_MM):
        return None
    return (f"{name}: its {n_parts} convex collision parts bulge up to "
            f"{deviation['bulge_max_mm']:.1f} mm past the mesh (95th percentile "
            f"{deviation['bulge_p95_mm']:.1f} mm); the optimiser and the simulator both judge "
            "grasps against the parts (bidex geometry reports both measurements)")


def _cache_key(path: Path, extent: float) -> str:
    """The mesh's identity at this extent and sampling pipeline: it seeds the surface sample."""
    h = hashlib.sha256(path.read_bytes())
    h.update(f"|extent={float(extent)!r}|v{USER_PIPELINE_VERSION}".encode())
    return h.hexdigest()[:24]


def _cache_file_key(key: str, parts_file: Path | None = None) -> str:
    """The cache file's name: the mesh's key and the decomposition's version, or the given
    parts file's content."""
    source = (f"parts={hashlib.sha256(parts_file.read_bytes()).hexdigest()}" if parts_file
              else f"decomposition={DECOMPOSITION_VERSION}")  # fmt: skip
    return hashlib.sha256(f"{key}|{source}".encode()).hexdigest()[:24]


def save_parts(path: Path, parts: list[trimesh.Trimesh], decomposition: dict,
               deviation: dict, mesh_key: str) -> None:  # fmt: skip
    """Write convex parts with their decomposition record and deviation from the mesh (what
    :func:`load_user_mesh` takes as ``parts_file``), atomically. ``mesh_key`` (see
    :func:`mesh_key`) names the mesh file and extent they were made for."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez_compressed(
            fh, part_vertices=np.concatenate([p.vertices for p in parts]).astype(np.float64),
            part_faces=np.concatenate([p.faces for p in parts]).astype(np.int32),
            part_nv=np.array([len(p.vertices) for p in parts], np.int64),
            part_nf=np.array([len(p.faces) for p in parts], np.int64),
            decomposition=np.array(json.dumps(decomposition)),
            collision_vs_mesh=np.array(json.dumps(deviation)), mesh_key=np.array(mesh_key))
    tmp.replace(path)


def mesh_key(path: Path | str, extent: float) -> str:
    """The identity of a mesh file at an extent, which parts are made for (and which seeds its
    surface sample)."""
    return _cache_key(Path(path).expanduser(), extent)


def load_parts(path: Path, name: str, mesh_key: str | None = None
               ) -> tuple[list[trimesh.Trimesh], dict, dict]:  # fmt: skip
    """(parts, deviation, decomposition record) from a :func:`save_parts` file; ObjectError
    naming it when it cannot be read or, given ``mesh_key``, was made for another mesh file
    or extent."""
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        if mesh_key is not None and str(d["mesh_key"]) != mesh_key:
            raise ObjectError(f"{name}: the collision parts in {path} were made for another "
                              "mesh file or extent than the one loaded (was the mesh rebuilt? "
                              "scripts/build_real_parts.py makes them again)")
        parts, ov, of = [], 0, 0
        for nv, nf in zip(d["part_nv"], d["part_nf"], strict=True):
            parts.append(trimesh.Trimesh(d["part_vertices"][ov:ov + nv],
                                         d["part_faces"][of:of + nf], process=False))
            ov, of = ov + int(nv), of + int(nf)
        return (parts, json.loads(str(d["collision_vs_mesh"])),
                json.loads(str(d["decomposition"])))
    except ObjectError:
        raise
    except Exception as exc:
        raise ObjectError(f"{name}: unreadable collision parts file {path} "
                          f"({type(exc).__name__}: {exc})") from exc


def decompose_mesh_file(path: Path | str, extent: float, name: str | None = None
                        ) -> tuple[list[trimesh.Trimesh], dict, dict]:  # fmt: skip
    """(parts, deviation from the mesh, decomposition record) of a mesh file at ``extent``,
    as :func:`load_user_mesh` makes them (through its cache): what :func:`save_parts` ships."""
    path = Path(path).expanduser()
    asset = load_user_mesh(path, extent, cache=True, name=name)
    cpath = cache_root() / "user_objects" / f"{_cache_file_key(_cache_key(path, extent))}.npz"
    try:
        _, extra = load_asset(cpath)
        return (list(asset.convex_parts), json.loads(str(extra["collision_vs_mesh"])),
                json.loads(str(extra["decomposition"])))
    except Exception as exc:  # the cache could not be written or read back
        raise ObjectError(f"{name or path}: its decomposition was not cached at {cpath} "
                          f"({type(exc).__name__}: {exc}); is the cache directory "
                          "writable?") from exc


def load_user_mesh(path: Path | str, extent: float, cache: bool = True,
                   name: str | None = None, parts_file: Path | None = None) -> ObjectAsset:
    """Load a mesh file as an asset of largest extent ``extent`` metres (see ``load_object``);
    ``name`` is what messages call it (default: the path). ``parts_file`` (:func:`save_parts`)
    gives the convex collision parts instead of decomposing the mesh (the real set ships its
    parts, so every machine judges grasps against the same ones)."""
    path = Path(path).expanduser()
    name = name or str(path)
    _check_file(path)
    key = _cache_key(path, extent)
    cpath = cache_root() / "user_objects" / f"{_cache_file_key(key, parts_file)}.npz"
    if cache and cpath.exists():
        try:
            asset, extra = load_asset(cpath)
            if asset.sdf_source != "mesh":
                warnings.warn(_open_mesh_warning(name), stacklevel=3)
            deviation = json.loads(str(extra["collision_vs_mesh"]))
            message = _deviation_warning(name, len(asset.convex_parts), deviation,
                                         shipped=parts_file is not None)  # fmt: skip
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
    if parts_file is not None:
        parts, deviation, decomposition = load_parts(parts_file, name, key)
    else:
        parts, deviation, decomposition = _decompose(solid, name)
    points, normals = sample_surface(mesh, seed_from(f"points:{key}"))
    asset = ObjectAsset(id=f"user/{path.stem}", category="user", split="user", mesh=mesh,
                        convex_parts=parts, mass=mass, com=com, inertia=inertia, points=points,
                        normals=normals, geometry_hash=geometry_hash(mesh),
                        sdf_source=sdf_source, sdf_mesh=sdf_mesh)
    if sdf_mesh is not None and parts_file is None:  # fitted to the hull: measure on the mesh
        deviation = mesh_deviation(mesh, asset.collision, count=5000)
    message = _deviation_warning(name, len(parts), deviation, shipped=parts_file is not None)
    if message:
        warnings.warn(message, stacklevel=3)
    if cache:
        _save_cache(asset, cpath, name, deviation, decomposition)
    return asset


def _save_cache(asset: ObjectAsset, cpath: Path, name: str, deviation: dict,
                decomposition: dict) -> None:  # fmt: skip
    extra = {"source": name, "collision_vs_mesh": json.dumps(deviation),
             "decomposition": json.dumps(decomposition)}
    try:
        save_asset(asset, cpath, extra=extra)
    except OSError as exc:
        warnings.warn(f"could not cache {name} at {cpath}: {exc}", stacklevel=3)
