"""The procedural object library: ids, the committed manifest, building and caching assets.

Ids are ``<category>/<idx:03d>``. Everything about an instance derives from seeds computed
from its id, so the same id gives the same geometry on every machine and run. The split is
fixed: instances 0-9 of a seen category are ``seen`` (training), 10-13 ``unseen``; the lamp
and basket categories are ``novel``.

Regenerate the manifest after changing ranges or splits::

    python -m bidex_common.objects --write-manifest
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from . import generators, primitives
from .asset import (
    SPLITS,
    ObjectAsset,
    ObjectError,
    ObjectInfo,
    UnknownObjectError,
    cache_root,
    geometry_hash,
    load_asset,
    mass_properties,
    sample_surface,
    save_asset,
    seed_from,
)
from .generators import CATEGORIES, MAX_PARTS

# Bump on any change that should change geometry on purpose; the cache key also hashes the
# generator sources, so an edit that forgets the bump still cannot serve stale assets.
GENERATOR_VERSION = "1"
SEEN_INSTANCES = 14
SEEN_TRAIN = 10  # instances 0..9 seen, 10..13 unseen
NOVEL_INSTANCES = 8
MANIFEST_PATH = Path(__file__).with_name("manifest.json")
_ID_RE = re.compile(r"^([a-z_]+)/(\d{3})$")


def _generator_hash() -> str:
    h = hashlib.sha256(GENERATOR_VERSION.encode())
    for mod in (generators, primitives):
        h.update(Path(mod.__file__).read_bytes())
    h.update(Path(__file__).read_bytes())
    return h.hexdigest()[:12]


GENERATOR_HASH = _generator_hash()


def _instances(category: str) -> int:
    return NOVEL_INSTANCES if CATEGORIES[category].novel else SEEN_INSTANCES


def all_ids() -> list[str]:
    """Every library id, category by category in a fixed order."""
    return [f"{c}/{i:03d}" for c in CATEGORIES for i in range(_instances(c))]


def split_of(category: str, idx: int) -> str:
    """The fixed split of instance ``idx`` of ``category``."""
    if CATEGORIES[category].novel:
        return "novel"
    return "seen" if idx < SEEN_TRAIN else "unseen"


def parse_id(object_id: str) -> tuple[str, int]:
    """``"pot/007"`` -> ``("pot", 7)``; raises :class:`UnknownObjectError` for other strings."""
    m = _ID_RE.match(object_id)
    if m is None or m.group(1) not in CATEGORIES or int(m.group(2)) >= _instances(m.group(1)):
        raise UnknownObjectError(
            f"unknown object id {object_id!r}: library ids look like 'pot/007' "
            f"(categories: {', '.join(CATEGORIES)}); run `bidex objects` or call "
            "bidex_common.objects.list_objects() to see all valid ids, or pass a path to a "
            "mesh file (.obj/.stl/.ply/.glb/.off) with an extent")
    return m.group(1), int(m.group(2))


def instance_params(object_id: str) -> tuple[float, float]:
    """(extent_m, mass_kg) of an instance: drawn from the category ranges, seeded by the id.

    Mass correlates with size (a bigger pot is heavier) plus per-instance spread, inside the
    category's realistic range for the hollow real object.
    """
    category, _ = parse_id(object_id)
    spec = CATEGORIES[category]
    rng = np.random.default_rng(seed_from(f"params:{object_id}"))
    frac = float(rng.uniform())
    extent = spec.extent_range[0] + frac * (spec.extent_range[1] - spec.extent_range[0])
    u = 0.6 * frac + 0.4 * float(rng.uniform())
    mass = spec.mass_range[0] + u * (spec.mass_range[1] - spec.mass_range[0])
    return round(extent, 4), round(mass, 3)


def generate_manifest() -> dict[str, Any]:
    """The manifest as a dict (what ``manifest.json`` must equal)."""
    objects = []
    for oid in all_ids():
        category, idx = parse_id(oid)
        extent, mass = instance_params(oid)
        objects.append(ObjectInfo(oid, category, split_of(category, idx), extent, mass).to_dict())
    return {
        "generator_version": GENERATOR_VERSION,
        "num_objects": len(objects),
        "categories": {c: {"extent_range_m": list(s.extent_range),
                           "mass_range_kg": list(s.mass_range),
                           "novel": s.novel, "shape": s.description}
                       for c, s in CATEGORIES.items()},
        "objects": objects,
    }


def write_manifest(path: Path | str = MANIFEST_PATH) -> Path:
    """Write the generated manifest as pretty JSON."""
    path = Path(path)
    path.write_text(json.dumps(generate_manifest(), indent=1) + "\n")
    return path


_MANIFEST_CACHE: list[ObjectInfo] | None = None


def _manifest_infos() -> list[ObjectInfo]:
    global _MANIFEST_CACHE
    if _MANIFEST_CACHE is None:
        data = json.loads(MANIFEST_PATH.read_text())
        _MANIFEST_CACHE = [ObjectInfo(**o) for o in data["objects"]]
    return _MANIFEST_CACHE


OBJECT_SETS = ("library", "real", "all")


def list_objects(split: str | None = None, object_set: str = "library") -> list[ObjectInfo]:
    """Objects from the committed manifests (no geometry is built), optionally by split.

    ``object_set``: ``"library"`` (the procedural objects, the default), ``"real"`` (the
    real-object set, ids ``real/<category>/<idx>``) or ``"all"`` (library, then real).
    """
    if split is not None and split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    if object_set not in OBJECT_SETS:
        raise ValueError(f"unknown object set {object_set!r}; choose one of "
                         f"{', '.join(OBJECT_SETS)}")
    out = [] if object_set == "real" else [
        o for o in _manifest_infos() if split is None or o.split == split]
    if object_set != "library":
        from .real import list_real_objects

        out += list_real_objects(split)
    return out


def _cache_path(category: str, idx: int) -> Path:
    return cache_root() / "objects" / f"{category}_{idx:03d}_{GENERATOR_HASH}.npz"


def _clean_union(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Collapse the zero-length edges that overlapping parts leave in the union.

    Done inside manifold (``simplify``), which keeps the mesh a closed 2-manifold; re-merging
    vertices with trimesh's tolerance instead can pinch them into non-manifold edges.
    """
    import manifold3d

    man = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
        tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))
    out = man.simplify(1e-6).to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], dtype=np.float64),
                           np.asarray(out.tri_verts, dtype=np.int64), process=False)


def build_object(object_id: str) -> ObjectAsset:
    """Generate one library object from scratch (no cache)."""
    category, idx = parse_id(object_id)
    spec = CATEGORIES[category]
    extent, mass = instance_params(object_id)
    rng = np.random.default_rng(seed_from(f"shape:{object_id}"))
    parts = spec.build(rng, extent)
    if not 1 <= len(parts) <= MAX_PARTS:
        raise RuntimeError(f"{object_id}: generator made {len(parts)} parts (max {MAX_PARTS})")
    # Normalise: bbox centre to the origin, largest extent exactly the manifest's value. The
    # union's bbox equals the parts' bbox, so this is done once on the parts.
    allv = np.concatenate([p.vertices for p in parts])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    scale = extent / float(np.max(hi - lo))
    mat = np.eye(4)
    mat[:3, :3] *= scale
    mat[:3, 3] = -0.5 * (lo + hi) * scale
    parts = [primitives.transform(p, mat) for p in parts]
    mesh = _clean_union(trimesh.boolean.union(parts, engine="manifold"))
    if not mesh.is_watertight or mesh.volume <= 0:
        raise RuntimeError(f"{object_id}: union is not a watertight solid")
    com, inertia = mass_properties(mesh, mass)
    points, normals = sample_surface(mesh, seed_from(f"points:{object_id}"))
    return ObjectAsset(id=object_id, category=category, split=split_of(category, idx),
                       mesh=mesh, convex_parts=parts, mass=mass, com=com, inertia=inertia,
                       points=points, normals=normals, geometry_hash=geometry_hash(mesh))


def load_library_object(object_id: str, cache: bool = True) -> ObjectAsset:
    """A library object, from the cache when present (and written to it when not)."""
    category, idx = parse_id(object_id)
    path = _cache_path(category, idx)
    if cache and path.exists():
        try:
            asset, _ = load_asset(path)
            if asset.id == object_id:
                return asset
        except Exception as exc:  # a corrupt cache entry is rebuilt, not fatal
            warnings.warn(f"rebuilding {object_id}: unreadable cache file {path} ({exc})",
                          stacklevel=2)
    asset = build_object(object_id)
    if cache:
        try:
            save_asset(asset, path)
        except OSError as exc:  # a read-only home must not break loading
            warnings.warn(f"could not cache {object_id} at {path}: {exc}", stacklevel=2)
    return asset


def load_object(spec: str, extent: float | None = None, *, cache: bool = True) -> ObjectAsset:
    """Load a library object by id (``"pot/007"``), a real object (``"real/vase/002"``) or a
    user mesh by path.

    ``extent`` (metres, 0.05-2.0) is required for user meshes, which are rescaled so their
    largest bbox extent equals it; for library objects it optionally rescales the object
    (mass unchanged).
    """
    spec = str(spec)
    if extent is not None:
        _check_extent(extent, spec)
    from .real import is_real_id, load_real_object
    from .user import MESH_SUFFIXES, load_user_mesh

    if is_real_id(spec):
        asset = load_real_object(spec, cache=cache)
        return asset.scaled(extent) if extent is not None else asset
    path = Path(spec).expanduser()
    if path.suffix.lower() in MESH_SUFFIXES or path.exists():
        if extent is None:
            raise ObjectError(f"{spec}: user meshes need an extent (metres, 0.05-2.0), e.g. "
                              f"load_object({spec!r}, extent=0.4)")
        return load_user_mesh(path, extent, cache=cache)
    asset = load_library_object(spec, cache=cache)
    return asset.scaled(extent) if extent is not None else asset


def _check_extent(extent: float, spec: str) -> None:
    try:
        value = float(extent)
    except (TypeError, ValueError):
        raise ObjectError(f"{spec}: extent must be a number of metres, got {extent!r}") from None
    if not np.isfinite(value) or not 0.05 <= value <= 2.0:
        raise ObjectError(f"{spec}: extent {extent!r} m is out of range (0.05-2.0 m)")


def build_all(cache: bool = True, ids: list[str] | None = None,
              progress: bool = True) -> list[ObjectAsset]:
    """Build (and by default cache) every library object, e.g. to warm the cache."""
    from tqdm import tqdm

    ids = all_ids() if ids is None else ids
    return [load_library_object(oid, cache=cache)
            for oid in tqdm(ids, desc="objects", disable=not progress)]


def _main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write-manifest", action="store_true", help="rewrite manifest.json")
    ap.add_argument("--build-all", action="store_true", help="build and cache every object")
    args = ap.parse_args()
    if args.write_manifest:
        print(f"wrote {write_manifest()}")
    if args.build_all:
        build_all()


if __name__ == "__main__":
    _main()
