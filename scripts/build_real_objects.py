#!/usr/bin/env python3
"""Build the real-object set from the Debian package ``sweethome3d-furniture``.

Reads the five ``.sh3f`` zip libraries, takes the curated candidates below, and for each:

1. parses the OBJ geometry (materials ignored), applies the catalog's ``modelRotation``,
   converts Sweet Home 3D's y-up frame to z-up, and stretches the model to the catalog's
   width x depth x height in cm, as Sweet Home 3D itself displays it (OBJ units are
   arbitrary);
2. rescales it uniformly to bimanual size: the catalog's largest side, clipped to
   0.2-0.7 m (the scale factor relative to the real size is recorded);
3. repairs it: vertices merged across texture and normal seams, windings made consistent,
   small holes filled and planar openings capped; parts that stay open are dropped when they
   are a negligible share of the surface and reject the model otherwise;
4. fuses the closed parts into one solid (manifold union), keeps the largest connected body
   (rejecting the model when the others are not negligible), decimates it to a few thousand
   faces while keeping it a closed 2-manifold, and checks it again exactly as the user-mesh
   loader will read it;
5. writes the processed mesh (binary PLY, metres, z up, bbox-centred) under
   ``bidex_common/objects/real/meshes/``, the manifest, the attribution file and a build
   report that lists every rejection with its reason.

The split is seeded: per seen category a seeded shuffle puts about a third of the instances in
``unseen`` (at least one) and the rest in ``seen``; the categories in ``NOVEL_CATEGORIES`` are
held out whole (``novel``).

Usage (needs the Debian package; tests and loading use only the committed output)::

    sudo apt-get install sweethome3d-furniture
    .venv/bin/python scripts/build_real_objects.py
    .venv/bin/python scripts/build_real_parts.py   # the collision parts of the new meshes
"""

from __future__ import annotations

import argparse
import codecs
import io
import json
import re
import sys
import time
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bidex_common.objects.asset import seed_from  # noqa: E402
from bidex_common.objects.generators import CATEGORIES as LIBRARY_CATEGORIES  # noqa: E402
from bidex_common.objects.real import (  # noqa: E402
    MANIFEST_PATH,
    MESH_DIR,
    REAL_DIR,
    REAL_PREFIX,
)
from bidex_common.objects.user import default_mass  # noqa: E402

FURNITURE_DIR = Path("/usr/share/sweethome3d/furniture")
APT_HINT = ("the real-object set is built from the Debian package sweethome3d-furniture; "
            "install it with: sudo apt-get update && sudo apt-get install -y "
            "sweethome3d-furniture   (as root: apt-get update -qq && apt-get install -y "
            "sweethome3d-furniture)")
BUILD_VERSION = "1"
MIN_EXTENT_M, MAX_EXTENT_M = 0.2, 0.7
TARGET_FACES = 3000
MAX_FACES = 4000
OPEN_PART_AREA_TOL = 0.02  # open parts, together below this share of the surface, are dropped
LOOSE_BODY_VOLUME_TOL = 0.03  # disconnected bodies below this share of the volume are dropped
TOUCH_GAP_FRACTION = 0.005  # bodies closer than this share of the extent count as touching
MAX_STRETCH = 1.25  # catalog box vs model aspect: larger stretches mean a bad catalog entry
NOVEL_CATEGORIES = ("lamp", "toy")
MIN_PER_CATEGORY = 2
UNSEEN_FRACTION = 1.0 / 3.0
REPORT_PATH = REAL_DIR / "build_report.json"
ATTRIBUTION_PATH = REAL_DIR / "ATTRIBUTION.md"

LIBRARIES = {
    "BlendSwap-CC-0.sh3f": {
        "licence": "CC0-1.0", "licence_url": "https://creativecommons.org/publicdomain/zero/1.0/",
        "credit": "Blend Swap model, cleaned and converted to OBJ by Emmanuel Puybaret / eTeks"},
    "BlendSwap-CC-BY.sh3f": {
        "licence": "CC-BY-3.0", "licence_url": "https://creativecommons.org/licenses/by/3.0/",
        "credit": "Blend Swap model, cleaned and converted to OBJ by Emmanuel Puybaret / eTeks"},
    "KatorLegaz.sh3f": {
        "licence": "CC-BY-3.0-US",
        "licence_url": "https://creativecommons.org/licenses/by/3.0/us/",
        "credit": "(C) 2003-2008 Andrew Kator & Jennifer Legaz"},
    "Reallusion.sh3f": {
        "licence": "CC-BY-3.0-US",
        "licence_url": "https://creativecommons.org/licenses/by/3.0/us/",
        "credit": "(C) Reallusion"},
    "Scopia.sh3f": {
        "licence": "CC-BY-3.0", "licence_url": "https://creativecommons.org/licenses/by/3.0/",
        "credit": "(C) 2014-2020 Emmanuel PUYBARET / eTeks and Scopia Visual Interfaces "
                  "Systems, s.l. (http://www.scopia.es)"},
}

# Curated candidates: catalog id -> real-set category. Chosen by name and catalog size from
# the household models (furniture, characters, vehicles, flat or wall-mounted items left out).
CANDIDATES: dict[str, str] = {
    # vases and jars
    "Scopia#vase1": "vase", "Scopia#vase2": "vase", "Scopia#vase3": "vase", "Scopia#jar": "vase",
    "Scopia#vase5": "vase", "Scopia#pottery": "vase",
    "Scopia#old_jar": "jar", "Scopia#sugar": "jar", "Scopia#spiceTower": "jar",
    "Blend Swap CC-BY#utensilsPot": "jar", "Scopia#penbox": "jar",
    "Scopia#paperTowelHolder": "jar", "Scopia#complements2": "jar", "Scopia#candle": "jar",
    # bottles
    "Blend Swap CC-0#mamadeira": "bottle", "Blend Swap CC-0#yogurtBottle": "bottle",
    "Blend Swap CC-0#tetrapak": "bottle", "Blend Swap CC-0#flacon": "bottle",
    "Blend Swap CC-BY#beer_bottle": "bottle", "Kator Legaz#spray-bottle": "bottle",
    "Kator Legaz#red-wine-bottle-01": "bottle", "Scopia#wine_bottle": "bottle",
    "Scopia#com_bath": "bottle", "Scopia#com_bath2_jabon_pijo": "bottle",
    "Scopia#medicoscopia_bottle": "bottle", "Scopia#medicoscopia_bottle2": "bottle",
    "Blend Swap CC-0#fireExtinguisher": "bottle",
    # cups, mugs, glasses
    "Blend Swap CC-0#caffe_final": "cup", "Blend Swap CC-0#plasticCup": "cup",
    "Blend Swap CC-0#beerGlass": "cup", "Blend Swap CC-BY#coffee_cup": "cup",
    "Blend Swap CC-BY#glass": "cup", "Blend Swap CC-BY#cocktailGlass": "cup",
    "Kator Legaz#coffee-mug": "cup", "Kator Legaz#12-oz-glass": "cup",
    "Kator Legaz#highball-glass": "cup", "Scopia#cup": "cup",
    # bowls
    "Kator Legaz#bowl": "bowl", "Scopia#bowl": "bowl", "Scopia#bowlWithFruits": "bowl",
    "Scopia#bowlWithSalad": "bowl", "Scopia#cendrier": "bowl", "Scopia#apples": "bowl",
    "Blend Swap CC-0#potty": "bowl",
    # teapots, kettles, jugs
    "Scopia#teapot": "kettle", "Blend Swap CC-BY#espressokettle": "kettle",
    "Blend Swap CC-BY#boiler": "kettle", "Blend Swap CC-BY#coffeePress": "kettle",
    "Scopia#creamer": "kettle",
    # pots and pans
    "Blend Swap CC-BY#largePan": "pot", "Scopia#cooker": "pot",
    "Scopia#deepFryerWithFrenchFries": "pot",
    # small appliances and electronics
    "Blend Swap CC-0#kitchenaid": "appliance", "Blend Swap CC-0#coffeeBrewer": "appliance",
    "Blend Swap CC-BY#kitchenblender": "appliance", "Blend Swap CC-BY#kitchenScale": "appliance",
    "Kator Legaz#coffee-maker": "appliance", "Scopia#toaster": "appliance",
    "Scopia#squeezer": "appliance", "Scopia#coffee_machine": "appliance",
    "Blend Swap CC-0#tableFan": "appliance", "Blend Swap CC-0#riggedFan": "appliance",
    "Blend Swap CC-BY#radio": "appliance", "Blend Swap CC-0#speaker2": "appliance",
    "Blend Swap CC-0#speaker3": "appliance", "Blend Swap CC-BY#wirelessOfficePhone3": "appliance",
    "Scopia#phone": "appliance", "Scopia#sandwichMaker": "appliance",
    # dustbins
    "Blend Swap CC-0#dustbin": "dustbin", "Kator Legaz#park-trashcan": "dustbin",
    "Kator Legaz#residential-trashcan": "dustbin", "Kator Legaz#bullet-trash-can": "dustbin",
    "Kator Legaz#recycling-bin": "dustbin", "Blend Swap CC-0#toiletBrush": "dustbin",
    # boxes, crates, cases
    "Blend Swap CC-0#ammoBox": "box", "Blend Swap CC-0#crate": "box", "Blend Swap CC-0#box": "box",
    "Blend Swap CC-0#lockedLocker": "box", "Blend Swap CC-BY#gift": "box",
    "Blend Swap CC-BY#breadBox": "box", "Blend Swap CC-BY#sef-kasa": "box",
    "Kator Legaz#trunk-large": "box", "Scopia#cardboard-box": "box",
    "Scopia#open-cardboard-box": "box", "Scopia#letters_box": "box",
    "Scopia#medicoscopia_box": "box",
    # trays, boards, plates
    "Blend Swap CC-BY#choppingBoard": "tray", "Scopia#sushi_tray": "tray", "Scopia#tray": "tray",
    "Scopia#bandeja": "tray", "Kator Legaz#dinner-plate": "tray",
    "Kator Legaz#bread-plate": "tray", "Blend Swap CC-BY#chessboard": "tray",
    "Scopia#birthday_cake": "food",
    # baskets
    "Scopia#shopping-basket": "basket", "Scopia#clothes-basket": "basket",
    # lamps and lanterns (held out)
    "Blend Swap CC-0#desklamp": "lamp", "Blend Swap CC-0#lamp2": "lamp",
    "Blend Swap CC-0#JapaneseLantern": "lamp", "Blend Swap CC-0#outdoorLamp": "lamp",
    "Blend Swap CC-BY#lamp": "lamp", "Blend Swap CC-BY#campingLamp": "lamp",
    "Kator Legaz#pedestal-vase-lamp": "lamp", "Kator Legaz#porch-light": "lamp",
    "Scopia#desk_lamp1": "lamp", "Scopia#desk_lamp2": "lamp", "Scopia#little_lamp1": "lamp",
    "Scopia#little_lamp2": "lamp", "Scopia#little_lamp3": "lamp", "Scopia#table_lamp": "lamp",
    "Scopia#livingroom_lamp1": "lamp",
    # stools and poufs
    "Blend Swap CC-0#stool": "stool", "Blend Swap CC-0#stool2": "stool",
    "Blend Swap CC-0#silla2": "stool", "Blend Swap CC-BY#green_stool": "stool",
    "Kator Legaz#bar-stool": "stool", "Scopia#kitchen_stool": "stool", "Scopia#puff": "stool",
    "Scopia#children_chair": "stool", "Blend Swap CC-BY#childChair": "stool",
    # toys (held out)
    "Blend Swap CC-0#caballito": "toy", "Blend Swap CC-0#teddyBear": "toy",
    "Blend Swap CC-0#basketball": "toy", "Blend Swap CC-0#woodToy": "toy",
    "Blend Swap CC-BY#carrito-de-madera": "toy", "Blend Swap CC-BY#ballonFoot": "toy",
    "Blend Swap CC-BY#toyTrain": "toy", "Blend Swap CC-BY#xylophone": "toy",
    "Scopia#doll": "toy", "Scopia#rabbit": "toy", "Blend Swap CC-0#chicken": "toy",
    # bags, shoes, hats
    "Blend Swap CC-0#briefcase": "bag", "Blend Swap CC-0#handbag": "bag",
    "Blend Swap CC-BY#backpack": "bag", "Scopia#sneakers": "bag", "Scopia#woman_shoes": "bag",
    "Scopia#casque": "hat", "Blend Swap CC-0#bootie": "bag",
    # outdoor and tools
    "Kator Legaz#fire-hydrant": "outdoor", "Kator Legaz#hose-reel": "outdoor",
    "Scopia#cone": "outdoor",
    # more small containers, food, hats
    "Blend Swap CC-0#cosmeticsPot": "jar", "Blend Swap CC-BY#saltShaker": "bottle",
    "Kator Legaz#ashtray": "bowl", "Scopia#com_bath2_soap": "bottle",
    "Blend Swap CC-0#bread": "food", "Blend Swap CC-BY#hamburger": "food",
    "Scopia#roasted-chicken": "food", "Blend Swap CC-0#cupcake": "food",
    "Scopia#chapeau": "hat", "Scopia#casquette": "hat",
}

# Real categories that correspond to a procedural library category take its mass range (kg)
# and extent range (m): mass grows with size across the range, as in the library.
LIBRARY_ANALOGUE = {"pot": "pot", "tray": "tray", "box": "box", "dustbin": "bucket",
                    "bowl": "basin", "kettle": "kettle", "appliance": "appliance",
                    "lamp": "lamp", "basket": "basket", "jar": "jug", "vase": "jug"}


class Rejected(Exception):
    """A candidate that cannot become a clean solid; the message is the recorded reason."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


@dataclass
class CatalogEntry:
    """One model of a ``PluginFurnitureCatalog.properties``."""

    library: str
    index: int
    catalog_id: str
    name: str
    sh3d_category: str
    width_cm: float
    depth_cm: float
    height_cm: float
    creator: str
    model: str
    model_rotation: np.ndarray | None


# --------------------------------------------------------------------------- catalog


def read_properties(text: str) -> dict[str, str]:
    """A Java ``.properties`` file as a dict (``\\uXXXX`` escapes decoded)."""
    props: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#") or "=" not in line:
            continue
        key, value = line.split("=", 1)
        value = value.strip()
        if "\\u" in value:
            value = codecs.decode(value, "unicode_escape")
        props[key.strip()] = value
    return props


def read_catalog(sh3f: Path) -> list[CatalogEntry]:
    """Every model entry of one ``.sh3f`` library."""
    with zipfile.ZipFile(sh3f) as z:
        props = read_properties(z.read("PluginFurnitureCatalog.properties").decode("latin-1"))
    indices = sorted({int(k.split("#", 1)[1]) for k in props if k.startswith("id#")})
    entries = []
    for i in indices:
        rot = props.get(f"modelRotation#{i}")
        entries.append(CatalogEntry(
            library=sh3f.name, index=i, catalog_id=props[f"id#{i}"], name=props[f"name#{i}"],
            sh3d_category=props.get(f"category#{i}", ""),
            width_cm=float(props[f"width#{i}"]), depth_cm=float(props[f"depth#{i}"]),
            height_cm=float(props[f"height#{i}"]), creator=props.get(f"creator#{i}", ""),
            model=props[f"model#{i}"].lstrip("/"),
            model_rotation=(np.array([float(x) for x in rot.split()]).reshape(3, 3)
                            if rot else None)))
    return entries


def model_source_url(z: zipfile.ZipFile, model: str) -> str | None:
    """The original download address named in a model folder's licence file, if any."""
    folder = model.rsplit("/", 1)[0] + "/"
    for name in z.namelist():
        if name.startswith(folder) and "licen" in name.lower():
            text = z.read(name).decode("utf-8", "replace")
            m = re.search(r"https?://(?:www\.)?blendswap\.com/blends?/view/\d+", text)
            if m:
                return m.group(0)
    return None


# --------------------------------------------------------------------------- geometry


def read_obj(z: zipfile.ZipFile, model: str) -> trimesh.Trimesh:
    """The model's triangles, all groups concatenated, materials ignored."""
    data = z.read(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loaded = trimesh.load(io.BytesIO(data), file_type="obj", force="mesh", process=False,
                              skip_materials=True)
    if isinstance(loaded, trimesh.Scene):
        loaded = trimesh.util.concatenate([g for g in loaded.dump()
                                           if isinstance(g, trimesh.Trimesh)])
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise Rejected("unreadable", "no triangles in the OBJ")
    return trimesh.Trimesh(loaded.vertices, loaded.faces, process=False)


# Sweet Home 3D: x = width, y = height (up), z = depth (towards the viewer). Ours: z up.
SH3D_TO_ZUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def place_in_catalog_box(mesh: trimesh.Trimesh, entry: CatalogEntry) -> tuple[
        trimesh.Trimesh, float]:
    """Rotate to z-up and stretch to the catalog's box in metres; returns (mesh, stretch).

    ``stretch`` is the largest ratio between the per-axis scale factors, i.e. how far the
    model's own proportions differ from the catalog box (1.0 = uniform scaling).
    """
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if entry.model_rotation is not None:
        v = v @ entry.model_rotation.T
    v = v @ SH3D_TO_ZUP.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    size = hi - lo
    if np.any(size <= 1e-9):
        raise Rejected("degenerate", "zero extent along an axis")
    box = np.array([entry.width_cm, entry.depth_cm, entry.height_cm]) / 100.0
    factors = box / size
    v = (v - 0.5 * (lo + hi)) * factors
    stretch = float(factors.max() / factors.min())
    return trimesh.Trimesh(v, mesh.faces, process=False), stretch


def cap_planar_loops(mesh: trimesh.Trimesh, planarity: float = 0.08) -> int:
    """Close boundary loops that are roughly planar with a fan of triangles; returns the count.

    Openings such as a vase's mouth or a cup's rim on a single-sided model are such loops;
    ``trimesh.repair.fill_holes`` only closes triangles and quads.
    """
    if mesh.is_watertight:
        return 0
    edges = mesh.edges_sorted
    groups = trimesh.grouping.group_rows(edges, require_count=1)
    if len(groups) == 0:
        return 0
    boundary = mesh.edges[groups]  # directed as in their faces
    nxt = {int(a): int(b) for a, b in boundary}
    if len(nxt) != len(boundary):  # a vertex starts two boundary edges: not simple loops
        return 0
    seen: set[int] = set()
    new_faces = []
    new_vertices = []
    base = len(mesh.vertices)
    v = np.asarray(mesh.vertices)
    for start in list(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        cur = nxt.get(start)
        while cur is not None and cur != start and cur not in seen:
            loop.append(cur)
            seen.add(cur)
            cur = nxt.get(cur)
        if cur != start or len(loop) < 3:
            continue
        pts = v[loop]
        centre = pts.mean(axis=0)
        _, sv, _ = np.linalg.svd(pts - centre, full_matrices=False)
        if sv[0] <= 0 or sv[-1] / sv[0] > planarity:
            continue
        c = base + len(new_vertices)
        new_vertices.append(centre)
        # A boundary edge a->b belongs to a face with a->b; the cap's face must use b->a.
        for a, b in zip(loop, loop[1:] + loop[:1], strict=True):
            new_faces.append([b, a, c])
    if not new_faces:
        return 0
    mesh.vertices = np.vstack([v, np.asarray(new_vertices)])
    mesh.faces = np.vstack([mesh.faces, np.asarray(new_faces)])
    return len(new_vertices)


def to_manifold(mesh: trimesh.Trimesh):
    import manifold3d

    man = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
        tri_verts=np.asarray(mesh.faces, dtype=np.uint32)))
    if man.status() != manifold3d.Error.NoError:
        raise ValueError(str(man.status()))
    return man


def from_manifold(man) -> trimesh.Trimesh:
    out = man.to_mesh()
    return trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], dtype=np.float64),
                           np.asarray(out.tri_verts, dtype=np.int64), process=False)


def repair(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, list[str]]:
    """One closed solid from the model's parts, or :class:`Rejected` with the reason."""
    import manifold3d

    touch_gap = TOUCH_GAP_FRACTION * float(np.max(mesh.extents))
    notes: list[str] = []
    mesh = mesh.copy()
    n_raw = len(mesh.vertices)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    notes.append(f"merged vertices {n_raw} -> {len(mesh.vertices)}")
    parts = mesh.split(only_watertight=False)
    total_area = float(sum(p.area for p in parts))
    closed, still_open, repaired = [], [], 0
    for part in parts:
        was_closed = part.is_watertight and part.is_winding_consistent
        if not was_closed:
            trimesh.repair.fix_winding(part)
        if not part.is_watertight:
            trimesh.repair.fill_holes(part)
            if not part.is_watertight:
                cap_planar_loops(part)
                part.merge_vertices()
        # A closed part must also enclose volume: a two-sided sheet is "closed" but empty.
        min_volume = 1e-6 * float(np.max(part.extents)) ** 3
        if (part.is_watertight and part.is_winding_consistent
                and abs(part.volume) > min_volume):
            if not was_closed:
                repaired += 1
            if part.volume < 0:
                part.invert()
            closed.append(part)
        else:
            still_open.append(part)
    # Open leftovers may be dropped only while they are, together, a negligible share of the
    # surface (labels, decals, a flat sticker); anything more is a real hole in the object.
    still_open.sort(key=lambda p: p.area)
    dropped_area, open_big = 0.0, []
    for part in still_open:
        if dropped_area + part.area <= OPEN_PART_AREA_TOL * total_area:
            dropped_area += float(part.area)
        else:
            open_big.append(part)
    if open_big:
        share = sum(p.area for p in open_big) / total_area
        raise Rejected("open surface", f"{len(open_big)} of {len(parts)} parts stay open after "
                       f"repair ({100 * share:.0f}% of the surface)")
    if not closed:
        raise Rejected("open surface", "no closed part")
    if repaired:
        notes.append(f"repaired {repaired} open or inconsistently wound part(s) "
                     "(fix_winding, fill_holes, planar caps)")
    if dropped_area > 0:
        notes.append(f"dropped open parts with {100 * dropped_area / total_area:.1f}% of the "
                     "surface")
    solids = []
    for part in closed:
        try:
            solids.append(to_manifold(part))
        except ValueError as exc:
            if part.area < OPEN_PART_AREA_TOL * total_area:
                continue
            raise Rejected("non-manifold", f"a closed part is not a 2-manifold ({exc})") from None
    union = manifold3d.Manifold.batch_boolean(solids, manifold3d.OpType.Add)
    shells = union.decompose()
    # A shell of negative volume bounds an internal cavity; dropping it fills the cavity.
    cavities = [m for m in shells if m.volume() <= 0]
    bodies = sorted((m for m in shells if m.volume() > 0), key=lambda m: -m.volume())
    if not bodies:
        raise Rejected("degenerate", "the union has no volume")
    if cavities:
        notes.append(f"filled {len(cavities)} internal cavities")
    total_volume = sum(b.volume() for b in bodies)
    # Parts that rest on each other (a lid on a pot, fruit in a bowl) are one rigid object:
    # bodies within TOUCH_GAP of the main body (directly or through another) stay with it.
    attached, rest = [bodies[0]], bodies[1:]
    grew = True
    while grew and rest:
        grew = False
        for b in list(rest):
            if any(a.min_gap(b, 2 * touch_gap) <= touch_gap for a in attached):
                attached.append(b)
                rest.remove(b)
                grew = True
    loose = sum(b.volume() for b in rest)
    if loose > LOOSE_BODY_VOLUME_TOL * total_volume:
        raise Rejected("disconnected", f"{len(rest)} of {len(bodies)} separate bodies do not "
                       f"touch the main one ({100 * loose / total_volume:.0f}% of the volume)")
    if rest:
        notes.append(f"dropped {len(rest)} loose bodies with "
                     f"{100 * loose / total_volume:.1f}% of the volume")
    if len(attached) > 1:
        notes.append(f"{len(attached)} touching bodies (gap <= {1000 * touch_gap:.1f} mm) kept "
                     "as one rigid object")
    solid = from_manifold(manifold3d.Manifold.batch_boolean(attached, manifold3d.OpType.Add))
    notes.append(f"{len(parts)} parts fused")
    return solid, notes


def decimate(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Fewer than ``MAX_FACES`` faces, still a closed 2-manifold (manifold's simplify)."""
    if len(mesh.faces) <= TARGET_FACES:
        return mesh
    man = to_manifold(mesh)
    extent = float(np.max(mesh.extents))
    tol = 2e-4 * extent
    out = man
    for _ in range(12):
        out = man.simplify(tol)
        if out.num_tri() <= TARGET_FACES:
            break
        tol *= 1.6
    if out.num_tri() > MAX_FACES:
        raise Rejected("too detailed", f"{out.num_tri()} faces left at tolerance "
                       f"{1000 * tol:.1f} mm")
    return from_manifold(out)


def separate_pinches(mesh: trimesh.Trimesh, step: float = 1e-5) -> int:
    """Move apart vertices that share a position; returns how many were moved.

    Manifold output keeps two vertices where shells touch or a surface pinches; a loader that
    merges coincident vertices (trimesh's ``process=True``) would weld them into a non-manifold
    point or edge. Each such vertex moves ``step`` metres (10 µm) towards the centre of its own
    neighbours, into its own side of the touch, so welding cannot join them.
    """
    v = np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64)
    _, inverse, counts = np.unique(v, axis=0, return_inverse=True, return_counts=True)
    dup = np.flatnonzero(counts[inverse.reshape(-1)] > 1)
    if len(dup) == 0:
        return 0
    neighbours = mesh.vertex_neighbors
    for i in dup:
        centre = v[neighbours[i]].mean(axis=0)
        d = centre - v[i]
        n = float(np.linalg.norm(d))
        if n > 0:
            v[i] = v[i] + d * min(step / n, 0.25)
    mesh.vertices = v
    return int(len(dup))


def write_ply(mesh: trimesh.Trimesh, path: Path) -> None:
    """Binary little-endian PLY, float32 vertices and int32 faces: small and exact enough."""
    v = np.asarray(mesh.vertices, dtype="<f4")
    f = np.asarray(mesh.faces, dtype="<i4")
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(v)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {len(f)}\nproperty list uchar int vertex_indices\nend_header\n")
    faces = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = f
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(header.encode("ascii") + v.tobytes() + faces.tobytes())


def reload_check(path: Path) -> trimesh.Trimesh:
    """Read the file back the way the user-mesh loader does and insist it is a clean solid."""
    loaded = trimesh.load(str(path), force="mesh", process=False)
    mesh = trimesh.Trimesh(loaded.vertices, loaded.faces, process=True, validate=True)
    if len(mesh.faces) != len(loaded.faces):
        raise Rejected("lost watertightness", f"the loader's validation drops "
                       f"{len(loaded.faces) - len(mesh.faces)} degenerate faces")
    if not mesh.is_watertight or not mesh.is_winding_consistent or mesh.volume <= 0:
        raise Rejected("lost watertightness", "the written mesh is not a closed solid after "
                       "float32 rounding and the loader's validation")
    return mesh


# --------------------------------------------------------------------------- mass, split


def real_mass(category: str, extent: float) -> float:
    """Mass like the library's: the analogue category's range by size, else ``default_mass``."""
    analogue = LIBRARY_ANALOGUE.get(category)
    if analogue is None:
        return round(default_mass(extent), 3)
    spec = LIBRARY_CATEGORIES[analogue]
    lo, hi = spec.extent_range
    frac = float(np.clip((extent - lo) / (hi - lo), 0.0, 1.0))
    return round(spec.mass_range[0] + frac * (spec.mass_range[1] - spec.mass_range[0]), 3)


def assign_splits(by_category: dict[str, list[dict]]) -> None:
    """Seeded split per category (see the module doc); also numbers the instances."""
    for category, records in by_category.items():
        records.sort(key=lambda r: r["source"]["catalog_id"])
        rng = np.random.default_rng(seed_from(f"real-split:{category}"))
        order = rng.permutation(len(records))
        n_unseen = max(1, round(UNSEEN_FRACTION * len(records))) if len(records) > 1 else 0
        unseen = set(order[:n_unseen].tolist())
        for i, rec in enumerate(records):
            rec["id"] = f"{REAL_PREFIX}{category}/{i:03d}"
            if category in NOVEL_CATEGORIES:
                rec["split"] = "novel"
            else:
                rec["split"] = "unseen" if i in unseen else "seen"


# --------------------------------------------------------------------------- build


def process(z: zipfile.ZipFile, entry: CatalogEntry, category: str) -> tuple[
        dict, trimesh.Trimesh]:
    """One candidate as (record, processed solid), or :class:`Rejected` with the reason."""
    raw = read_obj(z, entry.model)
    placed, stretch = place_in_catalog_box(raw, entry)
    if stretch > MAX_STRETCH:
        raise Rejected("catalog mismatch", f"the model's proportions differ from the catalog "
                       f"box by x{stretch:.2f}")
    real_extent = max(entry.width_cm, entry.depth_cm, entry.height_cm) / 100.0
    extent = float(np.clip(real_extent, MIN_EXTENT_M, MAX_EXTENT_M))
    placed.apply_scale(extent / real_extent)
    solid, notes = repair(placed)
    solid = decimate(solid)
    lo, hi = solid.bounds
    solid.apply_translation(-0.5 * (lo + hi))
    # Dropped decals or loose bits can shrink the box: the target size is the whole model's.
    solid.apply_scale(extent / float(np.max(hi - lo)))
    moved = separate_pinches(solid)
    if moved:
        notes.append(f"moved {moved} coincident vertices apart by 10 µm (touching shells)")
    return {
        "category": category,
        "name": entry.name,
        "scale_to_real": round(extent / real_extent, 4),
        "real_size_cm": [entry.width_cm, entry.depth_cm, entry.height_cm],
        "stretch": round(stretch, 3),
        "notes": notes,
        "raw_faces": len(raw.faces),
    }, solid


def build(furniture_dir: Path = FURNITURE_DIR) -> dict:
    """Build the whole set and write the meshes, manifest, attribution and report."""
    if not furniture_dir.is_dir() or not list(furniture_dir.glob("*.sh3f")):
        raise SystemExit(f"error: {furniture_dir} has no .sh3f libraries; {APT_HINT}")
    t0 = time.time()
    catalogs = {p.name: read_catalog(p) for p in sorted(furniture_dir.glob("*.sh3f"))}
    by_id = {e.catalog_id: e for entries in catalogs.values() for e in entries}
    wanted = CANDIDATES
    missing = sorted(set(wanted) - set(by_id))
    accepted: dict[str, list[dict]] = {}
    solids: dict[str, trimesh.Trimesh] = {}
    checked_meshes: dict[str, trimesh.Trimesh] = {}
    rejected = [{"catalog_id": k, "category": wanted[k], "reason": "not in catalog",
                 "detail": "no such id in the installed libraries"} for k in missing]
    zips = {name: zipfile.ZipFile(furniture_dir / name) for name in catalogs}
    for catalog_id, category in wanted.items():
        entry = by_id.get(catalog_id)
        if entry is None:
            continue
        z = zips[entry.library]
        lib = LIBRARIES[entry.library]
        source = {"library": entry.library, "catalog_id": catalog_id, "index": entry.index,
                  "model": entry.model, "sh3d_category": entry.sh3d_category}
        url = model_source_url(z, entry.model)
        if url:
            source["original_url"] = url
        try:
            rec, solid = process(z, entry, category)
        except Rejected as exc:
            rejected.append({"catalog_id": catalog_id, "category": category, "name": entry.name,
                             "reason": exc.reason, "detail": exc.detail})
            print(f"  reject {catalog_id:<45} {exc}")
            continue
        except Exception as exc:  # a crash in a third-party repair is a rejection, with why
            rejected.append({"catalog_id": catalog_id, "category": category, "name": entry.name,
                             "reason": "repair failed", "detail": f"{type(exc).__name__}: {exc}"})
            print(f"  reject {catalog_id:<45} repair failed: {exc}")
            continue
        # Judge the file as the loader will read it before the model counts for the split.
        scratch = REAL_DIR / "meshes" / ".check.ply"
        write_ply(solid, scratch)
        try:
            checked = reload_check(scratch)
        except Rejected as exc:
            rejected.append({"catalog_id": catalog_id, "category": category, "name": entry.name,
                             "reason": exc.reason, "detail": exc.detail})
            print(f"  reject {catalog_id:<45} {exc}")
            continue
        finally:
            scratch.unlink(missing_ok=True)
        rec.update(author=entry.creator or lib["credit"], licence=lib["licence"],
                   licence_url=lib["licence_url"], credit=lib["credit"], source=source)
        accepted.setdefault(category, []).append(rec)
        solids[catalog_id] = solid
        checked_meshes[catalog_id] = checked
        print(f"  accept {catalog_id:<45} {category:<9} {len(solid.faces):5d} faces")
    for category in [c for c, recs in accepted.items() if len(recs) < MIN_PER_CATEGORY]:
        for rec in accepted.pop(category):
            rejected.append({"catalog_id": rec["source"]["catalog_id"], "category": category,
                             "name": rec["name"], "reason": "category too small",
                             "detail": f"fewer than {MIN_PER_CATEGORY} models of the category "
                                       "survived, so it cannot have seen and unseen instances"})
    assign_splits(accepted)

    for old in MESH_DIR.glob("*.ply"):
        old.unlink()
    objects = []
    for category in sorted(accepted):
        for rec in accepted[category]:
            catalog_id = rec["source"]["catalog_id"]
            rel = f"meshes/{rec['id'][len(REAL_PREFIX):].replace('/', '_')}.ply"
            write_ply(solids[catalog_id], REAL_DIR / rel)
            mesh = checked_meshes[catalog_id]
            extent = float(np.max(mesh.extents))
            objects.append({
                "id": rec["id"], "category": category, "split": rec["split"],
                "extent_m": round(extent, 4), "mass_kg": real_mass(category, extent),
                "size_m": [round(float(x), 4) for x in mesh.extents],
                "faces": len(mesh.faces), "volume_l": round(1000 * float(mesh.volume), 3),
                "mesh": rel, "name": rec["name"], "author": rec["author"],
                "licence": rec["licence"], "licence_url": rec["licence_url"],
                "credit": rec["credit"], "source": rec["source"],
                "real_size_cm": rec["real_size_cm"], "scale_to_real": rec["scale_to_real"],
                "stretch": rec["stretch"], "watertight": True, "repair": rec["notes"],
            })
    for z in zips.values():
        z.close()
    manifest = {
        "build_version": BUILD_VERSION,
        "source": "Debian package sweethome3d-furniture (/usr/share/sweethome3d/furniture)",
        "num_objects": len(objects),
        "novel_categories": list(NOVEL_CATEGORIES),
        "extent_range_m": [MIN_EXTENT_M, MAX_EXTENT_M],
        "objects": objects,
    }
    MANIFEST_PATH.write_text(json.dumps(manifest, indent=1, ensure_ascii=False) + "\n")
    write_attribution(objects)
    report = summarise(objects, rejected, time.time() - t0)
    REPORT_PATH.parent.mkdir(parents=True, exist_ok=True)
    REPORT_PATH.write_text(json.dumps(report, indent=1, ensure_ascii=False) + "\n")
    return report


def write_attribution(objects: list[dict]) -> None:
    lines = [
        "# Attribution: the real-object set",
        "",
        "The meshes under `meshes/` are derived from 3D models distributed in the Debian package",
        "`sweethome3d-furniture` (Sweet Home 3D furniture libraries, version 1.8, by Emmanuel",
        "Puybaret / eTeks). They were changed: rotated to z-up, rescaled, repaired into closed",
        "solids, fused and decimated (see `scripts/build_real_objects.py`); materials and",
        "textures were dropped. Each model keeps its licence:",
        "",
        "- CC0-1.0: https://creativecommons.org/publicdomain/zero/1.0/ (credit given anyway)",
        "- CC-BY-3.0: https://creativecommons.org/licenses/by/3.0/",
        "- CC-BY-3.0-US: https://creativecommons.org/licenses/by/3.0/us/",
        "",
        "| id | model | author | licence | source |",
        "|---|---|---|---|---|",
    ]
    for o in objects:
        src = o["source"]
        where = f"{src['library']}: {src['model']}"
        if "original_url" in src:
            where += f" ({src['original_url']})"
        lines.append(f"| {o['id']} | {o['name']} | {o['author']}; {o['credit']} | "
                     f"{o['licence']} | {where} |")
    ATTRIBUTION_PATH.write_text("\n".join(lines) + "\n")


def summarise(objects: list[dict], rejected: list[dict], seconds: float) -> dict:
    per_category: dict[str, dict[str, int]] = {}
    for o in objects:
        c = per_category.setdefault(o["category"], {"seen": 0, "unseen": 0, "novel": 0})
        c[o["split"]] += 1
    by_reason: dict[str, int] = {}
    for r in rejected:
        by_reason[r["reason"]] = by_reason.get(r["reason"], 0) + 1
    size = sum((REAL_DIR / o["mesh"]).stat().st_size for o in objects)
    return {
        "build_version": BUILD_VERSION,
        "command": " ".join(sys.argv),
        "seconds": round(seconds, 1),
        "candidates": len(objects) + len(rejected),
        "accepted": len(objects),
        "categories": len(per_category),
        "per_category": per_category,
        "rejected": len(rejected),
        "rejected_by_reason": by_reason,
        "rejections": rejected,
        "mesh_bytes": size,
        "faces_max": max((o["faces"] for o in objects), default=0),
        "faces_mean": round(float(np.mean([o["faces"] for o in objects])), 1) if objects else 0,
    }


def render_sheet(path: Path, columns: int = 12, points: int = 1500) -> Path:
    """Contact sheet of the committed set, straight from the meshes (no convex decomposition).

    Same look as ``bidex objects --render`` (height-coloured surface samples, equal axes, each
    object filling its panel); titles give id, split, name, extent and mass.
    """
    import math

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bidex_common.objects.render import draw_points_panel

    objects = json.loads(MANIFEST_PATH.read_text())["objects"]
    rows = math.ceil(len(objects) / columns)
    fig = plt.figure(figsize=(2.0 * columns, 2.25 * rows), dpi=80)
    for k, o in enumerate(objects):
        mesh = trimesh.load(str(REAL_DIR / o["mesh"]), force="mesh", process=False)
        pts, _ = trimesh.sample.sample_surface(mesh, points, seed=seed_from(o["id"]) % 2**32)
        half = 0.5 * float(np.max(mesh.extents))
        draw_points_panel(fig.add_subplot(rows, columns, k + 1, projection="3d"), pts, half,
                          f"{o['id'][len(REAL_PREFIX):]} {o['split']}\n{o['name'][:22]}\n"
                          f"{o['extent_m']:.2f} m {o['mass_kg']:.1f} kg")
    fig.tight_layout(pad=0.2, rect=(0.0, 0.0, 1.0, 0.985))  # room for the top row's titles
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--furniture-dir", type=Path, default=FURNITURE_DIR)
    ap.add_argument("--render", metavar="PNG", type=Path,
                    help="only draw the contact sheet of the committed set (no package needed)")
    args = ap.parse_args()
    if args.render:
        print(f"rendered {render_sheet(args.render)}")
        return 0
    report = build(args.furniture_dir)
    print(json.dumps({k: v for k, v in report.items() if k != "rejections"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
