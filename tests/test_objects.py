"""Tests of the object library (bidex_common.objects)."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import time
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bidex_common.objects import (
    NUM_SURFACE_POINTS,
    ObjectAsset,
    ObjectError,
    UnknownObjectError,
    all_ids,
    build_all,
    build_object,
    generate_manifest,
    list_objects,
    load_object,
)
from bidex_common.objects import library as lib
from bidex_common.objects import user as user_mod
from bidex_common.objects.generators import CATEGORIES, MAX_PARTS

SEEN = ["pot", "tray", "box", "bucket", "basin", "crate", "barrel", "kettle", "jug",
        "appliance", "suitcase"]
NOVEL = ["lamp", "basket"]


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch):
    # Never read or pollute the user's ~/.cache/bidex from tests.
    monkeypatch.setenv("BIDEX_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "bidex_cache"))


@pytest.fixture(scope="module")
def all_assets() -> dict[str, ObjectAsset]:
    """Every library object built from scratch (about 10 s on 2 cores)."""
    return {oid: build_object(oid) for oid in all_ids()}


def _subset_ids() -> list[str]:
    """The first and last instance of every category: the expensive checks run on these."""
    out = []
    for c in SEEN + NOVEL:
        ids = [i for i in all_ids() if i.startswith(c + "/")]
        out += [ids[0], ids[-1]]
    return out


# --------------------------------------------------------------------------- manifest


def test_manifest_ids_categories_and_splits() -> None:
    objs = list_objects()
    assert len(objs) == 170
    assert len({o.id for o in objs}) == 170
    cats = Counter(o.category for o in objs)
    assert set(cats) == set(SEEN + NOVEL)
    assert all(cats[c] == 14 for c in SEEN) and all(cats[c] == 8 for c in NOVEL)
    splits = Counter(o.split for o in objs)
    assert splits == {"seen": 110, "unseen": 44, "novel": 16}
    assert {o.category for o in objs if o.split == "novel"} == set(NOVEL)
    for o in objs:
        cat, idx = o.id.split("/")
        assert cat == o.category and len(idx) == 3
        if o.category in SEEN:
            assert o.split == ("seen" if int(idx) < 10 else "unseen")
    assert [o.id for o in objs] == all_ids()


def test_list_objects_filters_by_split() -> None:
    assert len(list_objects("seen")) == 110
    assert len(list_objects("unseen")) == 44
    assert {o.category for o in list_objects("novel")} == {"lamp", "basket"}
    assert list_objects("user") == []
    with pytest.raises(ValueError, match="split"):
        list_objects("training")


def test_manifest_on_disk_matches_generated() -> None:
    on_disk = json.loads(lib.MANIFEST_PATH.read_text())
    assert on_disk == generate_manifest(), (
        "manifest.json is stale: run `python -m bidex_common.objects --write-manifest`")


def test_manifest_extent_and_mass_ranges() -> None:
    for o in list_objects():
        spec = CATEGORIES[o.category]
        assert 0.2 <= o.extent_m <= 0.7, o
        assert 0.3 <= o.mass_kg <= 3.0, o
        assert spec.extent_range[0] - 1e-4 <= o.extent_m <= spec.extent_range[1] + 1e-4, o
        assert spec.mass_range[0] - 1e-3 <= o.mass_kg <= spec.mass_range[1] + 1e-3, o
    # Sizes vary per instance, not one size per category.
    for c in SEEN + NOVEL:
        ext = [o.extent_m for o in list_objects() if o.category == c]
        assert max(ext) - min(ext) > 0.03, c


# --------------------------------------------------------------------------- geometry


def test_build_is_deterministic_and_ids_differ(all_assets: dict[str, ObjectAsset]) -> None:
    again = build_object("kettle/003")
    ref = all_assets["kettle/003"]
    assert again.geometry_hash == ref.geometry_hash
    np.testing.assert_array_equal(again.points, ref.points)
    np.testing.assert_array_equal(again.normals, ref.normals)
    assert len({a.geometry_hash for a in all_assets.values()}) == len(all_assets)


def test_geometry_is_the_same_in_a_fresh_process(all_assets: dict[str, ObjectAsset]) -> None:
    # Guards against hidden per-process state (salted hash(), set order, global RNG).
    code = ("from bidex_common.objects import build_object as b; "
            "print(b('basket/005').geometry_hash, b('suitcase/012').geometry_hash)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env={**os.environ, "PYTHONHASHSEED": "12345"})
    assert out.stdout.split() == [all_assets["basket/005"].geometry_hash,
                                  all_assets["suitcase/012"].geometry_hash]


def test_every_object_is_a_valid_solid(all_assets: dict[str, ObjectAsset]) -> None:
    manifest = {o.id: o for o in list_objects()}
    for oid, a in all_assets.items():
        info = manifest[oid]
        assert a.info() == info, oid
        assert a.extent_m == pytest.approx(info.extent_m, abs=1e-4), oid
        assert a.mesh.is_watertight and a.mesh.is_winding_consistent, oid
        assert a.mesh.volume > 0 and a.mesh.body_count == 1, oid
        # Object frame: bbox centred at the origin.
        np.testing.assert_allclose(a.mesh.bounds.mean(axis=0), 0.0, atol=1e-6, err_msg=oid)
        assert a.bbox_diagonal >= a.extent_m
        assert 1 <= len(a.convex_parts) <= MAX_PARTS, oid
        assert all(p.is_convex and p.volume > 0 for p in a.convex_parts), oid
        assert np.all(a.com >= a.mesh.bounds[0]) and np.all(a.com <= a.mesh.bounds[1]), oid
        assert a.points.shape == (NUM_SURFACE_POINTS, 3) and a.points.dtype == np.float32
        assert a.normals.shape == (NUM_SURFACE_POINTS, 3) and a.normals.dtype == np.float32


def test_inertia_is_physical(all_assets: dict[str, ObjectAsset]) -> None:
    for oid, a in all_assets.items():
        inertia = a.inertia
        assert inertia.shape == (3, 3)
        np.testing.assert_allclose(inertia, inertia.T, atol=1e-12, err_msg=oid)
        moments = np.linalg.eigvalsh(inertia)
        assert moments.min() > 0, oid
        i1, i2, i3 = moments
        assert i1 + i2 >= i3 * (1 - 1e-9), oid
        # Order of magnitude check: between a point mass at 1 cm and a thin shell of the extent.
        assert a.mass * 0.01**2 < moments.max() < a.mass * a.extent_m**2, oid


@pytest.mark.parametrize("oid", _subset_ids())
def test_surface_points_and_normals(oid: str, all_assets: dict[str, ObjectAsset]) -> None:
    a = all_assets[oid]
    p = a.points.astype(np.float64)
    n = a.normals.astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.abs(a.signed_distance(p)).max() < 1e-3
    outside = a.signed_distance(p + 0.005 * n) > 0
    inside = a.signed_distance(p - 0.002 * n) < 0
    assert outside.mean() >= 0.95, outside.mean()
    assert inside.mean() >= 0.95, inside.mean()


@pytest.mark.parametrize("oid", _subset_ids())
def test_convex_parts_cover_the_surface(oid: str, all_assets: dict[str, ObjectAsset]) -> None:
    a = all_assets[oid]
    p = a.points.astype(np.float64)
    # For a convex part, max over its face planes of the signed plane distance is <= 0 inside
    # and a lower bound of the distance outside; every surface point must lie on some part.
    best = np.full(len(p), np.inf)
    for part in a.convex_parts:
        nrm = part.face_normals
        off = np.einsum("ij,ij->i", nrm, part.triangles[:, 0])
        best = np.minimum(best, (p @ nrm.T - off).max(axis=1))
    assert best.max() < 2e-3, best.max()
    # ...and the parts do not stick out of the surface either.
    verts = np.concatenate([part.vertices for part in a.convex_parts])
    assert a.signed_distance(verts).max() < 1e-3


def test_signed_distance_sign_and_magnitude(all_assets: dict[str, ObjectAsset]) -> None:
    box = all_assets["box/000"]
    lo, hi = box.mesh.bounds
    far = np.array([[hi[0] + 1.0, 0.0, 0.0], [0.0, 0.0, hi[2] + 0.5]])
    d = box.signed_distance(np.vstack([[0.0, 0.0, 0.0], far]))
    assert d[0] < -0.05
    assert d[1] == pytest.approx(1.0, abs=2e-3) and d[2] == pytest.approx(0.5, abs=2e-3)
    assert box.signed_distance(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError):
        box.signed_distance(np.zeros((4, 2)))


def test_asset_pickles_after_sdf_use(all_assets: dict[str, ObjectAsset]) -> None:
    a = all_assets["lamp/000"]
    a.signed_distance(a.points[:10])  # builds the (unpicklable) raycasting scene
    b = pickle.loads(pickle.dumps(a))
    assert b.geometry_hash == a.geometry_hash
    np.testing.assert_allclose(b.signed_distance(a.points[:10]), a.signed_distance(a.points[:10]))


def test_load_with_extent_rescales() -> None:
    a = load_object("pot/000", extent=0.3)
    ref = load_object("pot/000")
    assert a.extent_m == pytest.approx(0.3, abs=1e-6)
    assert a.mass == ref.mass
    s = 0.3 / ref.extent_m
    np.testing.assert_allclose(a.inertia, ref.inertia * s * s, rtol=1e-9)
    assert a.geometry_hash != ref.geometry_hash


# --------------------------------------------------------------------------- library cache


def test_library_cache_roundtrip(monkeypatch: pytest.MonkeyPatch) -> None:
    first = load_object("crate/004")
    path = lib._cache_path("crate", 4)
    assert path.exists() and path.parent.parent == Path(lib.cache_root())

    def no_build(_: str) -> ObjectAsset:
        raise AssertionError("should have loaded from the cache")

    monkeypatch.setattr(lib, "build_object", no_build)
    t0 = time.perf_counter()
    second = load_object("crate/004")
    elapsed = time.perf_counter() - t0
    assert second.geometry_hash == first.geometry_hash
    np.testing.assert_array_equal(second.points, first.points)
    np.testing.assert_allclose(second.inertia, first.inertia)
    assert len(second.convex_parts) == len(first.convex_parts)
    assert second.mesh.is_watertight
    assert elapsed < 1.0  # generous; the budget (0.2 s) is measured by `bidex bench`


def test_build_all_warms_the_cache() -> None:
    ids = ["tray/002", "lamp/003"]
    assets = build_all(ids=ids, progress=False)
    assert [a.id for a in assets] == ids
    assert lib._cache_path("tray", 2).exists() and lib._cache_path("lamp", 3).exists()


def test_corrupt_library_cache_is_rebuilt() -> None:
    path = lib._cache_path("jug", 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"not an npz")
    with pytest.warns(UserWarning, match="rebuilding"):
        a = load_object("jug/001")
    assert a.geometry_hash == build_object("jug/001").geometry_hash


def test_unknown_id_raises_with_help() -> None:
    for bad in ["pot/014", "lamp/008", "teapot/000", "pot"]:
        with pytest.raises(UnknownObjectError) as exc:
            load_object(bad)
        assert isinstance(exc.value, KeyError)
        assert "list_objects" in str(exc.value) and bad in str(exc.value)


# --------------------------------------------------------------------------- user meshes


def test_user_meshes_load_normalise_and_cache(tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    ico = tmp_path / "ball.obj"
    trimesh.creation.icosphere(subdivisions=2, radius=3.0).export(ico)
    box = tmp_path / "brick.stl"
    trimesh.creation.box((1.0, 2.0, 3.0), transform=trimesh.transformations.translation_matrix(
        (5.0, 5.0, 5.0))).export(box)
    for path, extent in ((ico, 0.4), (box, 0.3)):
        a = load_object(str(path), extent=extent)
        assert a.split == "user" and a.category == "user" and a.id == f"user/{path.stem}"
        assert a.extent_m == pytest.approx(extent, abs=1e-6)
        np.testing.assert_allclose(a.mesh.bounds.mean(axis=0), 0.0, atol=1e-6)
        assert a.mesh.is_watertight and a.sdf_source == "mesh"
        assert 1 <= len(a.convex_parts) <= 16 and all(p.is_convex for p in a.convex_parts)
        assert 0.3 <= a.mass <= 3.0
        assert np.linalg.eigvalsh(a.inertia).min() > 0
        assert a.points.shape == (NUM_SURFACE_POINTS, 3)
    # The brick is 0.1 x 0.2 x 0.3 m now: exact signed distances.
    d = a.signed_distance(np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]))
    np.testing.assert_allclose(d, [-0.05, 0.95], atol=1e-4)

    cached = list((lib.cache_root() / "user_objects").glob("*.npz"))
    assert len(cached) >= 2

    def no_decompose(_: trimesh.Trimesh, name: str) -> tuple:
        raise AssertionError("should have loaded from the cache")

    monkeypatch.setattr(user_mod, "_decompose", no_decompose)
    again = load_object(str(box), extent=0.3)
    assert again.geometry_hash == a.geometry_hash
    # A different extent is a different cache entry (and is rebuilt).
    with pytest.raises(AssertionError, match="cache"):
        load_object(str(box), extent=0.35)


def test_user_mesh_nonconvex_gets_several_parts(tmp_path: Path) -> None:
    ring = tmp_path / "ring.ply"
    trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=0.5).export(ring)
    a = load_object(str(ring), extent=0.3, cache=False)
    assert len(a.convex_parts) >= 3
    assert a.signed_distance(np.zeros((1, 3)))[0] > 0  # the hole is outside


def test_parts_that_bulge_past_the_mesh_are_decomposed_again_finer(tmp_path: Path,
                                                                   monkeypatch) -> None:
    """A decomposition whose parts bulge past the mesh beyond the limit (two parts cannot
    follow a ring: they fill its hole) is redone with the next, finer setting, and the cache
    records which setting was kept and what each one tried measured."""
    from bidex_common.objects.asset import load_asset

    ring = tmp_path / "ring.ply"
    trimesh.creation.annulus(r_min=0.5, r_max=1.0, height=0.5).export(ring)
    monkeypatch.setattr(user_mod, "BULGE_LIMIT_MM", 8.0)
    monkeypatch.setattr(user_mod, "DECOMPOSITIONS", (
        user_mod.Decomposition(0.08, 2, "auto"), user_mod.Decomposition(0.05, 12, "off"),
        user_mod.Decomposition(0.02, 24, "off")))  # fmt: skip
    a = load_object(str(ring), extent=0.3)
    key = user_mod._cache_file_key(user_mod._cache_key(ring, 0.3))
    _, extra = load_asset(lib.cache_root() / "user_objects" / f"{key}.npz")
    record = json.loads(str(extra["decomposition"]))
    tried = record["tried"]
    assert tried[0]["parts"] <= 2 and tried[0]["bulge_max_mm"] > 8.0
    assert len(tried) == 2 and tried[1]["bulge_max_mm"] <= 8.0  # the third was not needed
    assert record["kept"] == {"threshold": 0.05, "max_hulls": 12, "preprocess": "off"}
    assert len(a.convex_parts) == tried[1]["parts"] > 2
    deviation = json.loads(str(extra["collision_vs_mesh"]))
    assert deviation["bulge_max_mm"] == tried[1]["bulge_max_mm"]
    assert a.signed_distance(np.zeros((1, 3)))[0] > 0  # the hole is outside


def test_open_user_mesh_falls_back_to_hull(tmp_path: Path) -> None:
    tube = trimesh.creation.cylinder(radius=0.5, height=2.0, sections=24)
    tube.update_faces(np.abs(tube.face_normals[:, 2]) < 0.5)  # drop both caps
    tube.remove_unreferenced_vertices()
    path = tmp_path / "tube.obj"
    tube.export(path)
    with pytest.warns(UserWarning, match="convex hull"):
        a = load_object(str(path), extent=0.4, cache=False)
    assert a.sdf_source == "convex_hull"
    assert a.signed_distance(np.zeros((1, 3)))[0] < 0


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


@pytest.mark.parametrize("case", ["missing", "garbage", "empty", "no_faces", "nan", "flat",
                                  "huge", "extent_small", "extent_large", "extent_missing"])
def test_user_mesh_errors_name_the_file(case: str, tmp_path: Path) -> None:
    extent: float | None = 0.3
    if case == "missing":
        path = tmp_path / "missing.obj"
    elif case == "garbage":
        path = _write(tmp_path / "garbage.obj", "hello world\nthis is not a mesh\n")
    elif case == "empty":
        path = _write(tmp_path / "empty.obj", "")
    elif case == "no_faces":
        path = _write(tmp_path / "points.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    elif case == "nan":
        path = _write(tmp_path / "nan.obj", TETRA.replace("v 1 0 0", "v nan 0 0"))
    elif case == "flat":
        path = _write(tmp_path / "flat.obj",
                      "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    elif case == "huge":
        path = _write(tmp_path / "huge.obj", TETRA.replace("v 1 0 0", "v 5000 0 0"))
    else:
        path = _write(tmp_path / "tetra.obj", TETRA)
        extent = {"extent_small": 0.01, "extent_large": 5.0, "extent_missing": None}[case]
    with pytest.raises(ObjectError) as exc:
        load_object(str(path), extent=extent)
    assert path.name in str(exc.value)


def test_valid_tetra_loads(tmp_path: Path) -> None:
    # The error cases above differ from this valid file only in the broken detail.
    a = load_object(str(_write(tmp_path / "tetra.obj", TETRA)), extent=0.3, cache=False)
    assert a.mesh.is_watertight and a.extent_m == pytest.approx(0.3)


# --------------------------------------------------------------------------- render


def test_render_contact_sheet(tmp_path: Path) -> None:
    from bidex_common.objects.render import render_contact_sheet

    out = tmp_path / "sheet.png"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. no interactive-backend warnings
        render_contact_sheet(str(out), ids=["pot/000", "lamp/001", "basket/002"],
                             points_per_object=300)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    with pytest.raises(ValueError):
        render_contact_sheet(str(tmp_path / "none.png"), ids=[])
