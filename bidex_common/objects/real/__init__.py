"""The real-object set: household meshes curated from the Debian package sweethome3d-furniture.

Ids are ``real/<category>/<idx:03d>`` (e.g. ``real/vase/002``), apart from the procedural
library's ``pot/007`` style. The committed ``manifest.json`` records, per model, its split, size,
mass, source (library file and catalog entry), author and licence; ``ATTRIBUTION.md`` credits
every model. The processed meshes (binary PLY, metres, z up, closed solids) are committed under
``meshes/``, so loading needs neither the Debian package nor the build script
(``scripts/build_real_objects.py``), which regenerates all of it from the package.

Assets are made by the user-mesh pipeline (:func:`bidex_common.objects.user.load_user_mesh`),
so a real object is judged with the same geometry rules as any user mesh; the manifest then sets
its id, category, split and mass.

>>> [o.id for o in list_real_objects("novel")][:1]   # doctest: +SKIP
['real/lamp/000']
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from ..asset import SPLITS, ObjectAsset, ObjectError, ObjectInfo, UnknownObjectError

REAL_DIR = Path(__file__).resolve().parent
MANIFEST_PATH = REAL_DIR / "manifest.json"
MESH_DIR = REAL_DIR / "meshes"
PARTS_DIR = REAL_DIR / "parts"
REAL_PREFIX = "real/"

_MANIFEST: dict[str, Any] | None = None


def is_real_id(spec: str) -> bool:
    """Whether ``spec`` names the real-object set (``real/...``) rather than a library id."""
    return str(spec).startswith(REAL_PREFIX)


def real_manifest() -> dict[str, Any]:
    """The committed manifest of the real-object set (read once)."""
    global _MANIFEST
    if _MANIFEST is None:
        _MANIFEST = json.loads(MANIFEST_PATH.read_text())
    return _MANIFEST


def real_records() -> list[dict[str, Any]]:
    """Every manifest record (id, split, size, mass, source, author, licence, repair notes)."""
    return list(real_manifest()["objects"])


def real_record(object_id: str) -> dict[str, Any]:
    """The manifest record of one real object; :class:`UnknownObjectError` if there is none."""
    for rec in real_manifest()["objects"]:
        if rec["id"] == object_id:
            return rec
    cats = sorted({r["category"] for r in real_manifest()["objects"]})
    raise UnknownObjectError(
        f"unknown real object id {object_id!r}: real ids look like 'real/vase/002' "
        f"(categories: {', '.join(cats)}); run `bidex objects --set real` to see them all")


def list_real_objects(split: str | None = None) -> list[ObjectInfo]:
    """Real objects from the manifest (no geometry is loaded), optionally of one split."""
    if split is not None and split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    return [ObjectInfo(r["id"], r["category"], r["split"], r["extent_m"], r["mass_kg"])
            for r in real_manifest()["objects"] if split is None or r["split"] == split]


def real_mesh_path(object_id: str) -> Path:
    """The committed mesh file of a real object."""
    return REAL_DIR / real_record(object_id)["mesh"]


def real_parts_path(object_id: str) -> Path:
    """The committed convex collision parts of a real object (``parts/<mesh stem>.npz``)."""
    return PARTS_DIR / f"{Path(real_record(object_id)['mesh']).stem}.npz"


def load_real_object(object_id: str, cache: bool = True) -> ObjectAsset:
    """A real object as an asset: the user-mesh pipeline, then the manifest's identity and mass.

    Inertia is rescaled with the mass (same geometry, so the same shape of the tensor).
    """
    from ..user import load_user_mesh

    rec = real_record(object_id)
    parts = real_parts_path(object_id)
    if not parts.is_file():
        failed = PARTS_DIR / "failed.json"
        reason = json.loads(failed.read_text()).get(object_id) if failed.is_file() else None
        raise ObjectError(reason or f"{object_id}: its collision parts file {parts} is missing "
                          "(scripts/build_real_parts.py writes the set's parts)")
    asset = load_user_mesh(REAL_DIR / rec["mesh"], float(rec["extent_m"]), cache=cache,
                           name=rec["id"], parts_file=parts)
    mass = float(rec["mass_kg"])
    return dataclasses.replace(asset, id=rec["id"], category=rec["category"], split=rec["split"],
                               mass=mass, inertia=asset.inertia * (mass / asset.mass))
