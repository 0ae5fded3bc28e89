"""The real-object set: committed manifest, attribution, meshes, loading, splits and the CLI.

Uses only the committed files (no Debian package); a handful of objects is loaded.
"""

import importlib.util
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bidex_common.objects import UnknownObjectError, list_objects, load_object
from bidex_common.objects.real import (
    MESH_DIR,
    REAL_DIR,
    list_real_objects,
    real_manifest,
    real_records,
)

REPO = Path(__file__).resolve().parents[1]
LICENCES = {"CC0-1.0", "CC-BY-3.0", "CC-BY-3.0-US"}
ID_RE = re.compile(r"^real/([a-z_]+)/(\d{3})$")
# One seen, one unseen and one novel instance (small meshes: quick to load).
LOAD_IDS = ("real/tray/003", "real/box/000", "real/lamp/006")


def _build_script():
    spec = importlib.util.spec_from_file_location(
        "build_real_objects", REPO / "scripts" / "build_real_objects.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def test_manifest_is_complete():
    recs = real_records()
    assert len(recs) >= 60 and real_manifest()["num_objects"] == len(recs)
    ids = [r["id"] for r in recs]
    assert len(set(ids)) == len(ids)
    by_cat: dict[str, set[str]] = {}
    for r in recs:
        m = ID_RE.match(r["id"])
        assert m and m.group(1) == r["category"], r["id"]
        assert r["licence"] in LICENCES and r["licence_url"].startswith("https://")
        assert r["author"].strip() and r["credit"].strip(), r["id"]
        src = r["source"]
        assert src["library"].endswith(".sh3f") and src["model"].endswith(".obj")
        assert src["catalog_id"].strip()
        assert 0.2 - 1e-3 <= r["extent_m"] <= 0.7 + 1e-3, r["id"]
        assert abs(max(r["size_m"]) - r["extent_m"]) < 1e-3
        assert 0.3 <= r["mass_kg"] <= 3.0, r["id"]
        assert r["watertight"] and r["repair"], r["id"]
        by_cat.setdefault(r["category"], set()).add(r["split"])
    assert len(by_cat) >= 10
    novel = {c for c, s in by_cat.items() if s == {"novel"}}
    assert len(novel) >= 2 and novel == set(real_manifest()["novel_categories"])
    for c, splits in by_cat.items():
        if c not in novel:
            assert splits == {"seen", "unseen"}, (c, splits)


def test_attribution_credits_every_model():
    text = (REAL_DIR / "ATTRIBUTION.md").read_text()
    for r in real_records():
        line = next((ln for ln in text.splitlines() if ln.startswith(f"| {r['id']} |")), None)
        assert line is not None, r["id"]
        assert r["author"] in line and r["licence"] in line and r["source"]["model"] in line


def test_meshes_are_closed_small_and_as_recorded():
    recs = real_records()
    files = {p.name for p in MESH_DIR.glob("*.ply")}
    assert files == {Path(r["mesh"]).name for r in recs}  # none missing, none stray
    assert sum((REAL_DIR / r["mesh"]).stat().st_size for r in recs) < 15e6
    for r in recs:
        raw = trimesh.load(str(REAL_DIR / r["mesh"]), force="mesh", process=False)
        # Read the way the user-mesh loader reads it: nothing may be dropped or welded open.
        mesh = trimesh.Trimesh(raw.vertices, raw.faces, process=True, validate=True)
        assert len(mesh.faces) == len(raw.faces) == r["faces"] <= 4000, r["id"]
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0, r["id"]
        np.testing.assert_allclose(mesh.extents, r["size_m"], atol=2e-4, err_msg=r["id"])
        np.testing.assert_allclose(0.5 * (mesh.bounds[0] + mesh.bounds[1]), 0.0, atol=1e-4)


def test_splits_are_the_seeded_rule():
    build = _build_script()
    by_cat: dict[str, list[dict]] = {}
    for r in real_records():
        by_cat.setdefault(r["category"], []).append(
            {"source": {"catalog_id": r["source"]["catalog_id"]}})
    build.assign_splits(by_cat)
    recomputed = {(r["source"]["catalog_id"], r["id"], r["split"])
                  for recs in by_cat.values() for r in recs}
    assert recomputed == {(r["source"]["catalog_id"], r["id"], r["split"])
                          for r in real_records()}


def test_list_objects_sets():
    library = list_objects()
    real = list_objects(object_set="real")
    assert not any(o.id.startswith("real/") for o in library)
    assert [o.id for o in real] == [r["id"] for r in real_records()]
    assert [o.id for o in list_objects(object_set="all")] == [o.id for o in library + real]
    assert {o.split for o in list_real_objects("novel")} == {"novel"}
    with pytest.raises(ValueError, match="object set"):
        list_objects(object_set="shapenet")


def test_real_objects_load_and_compile(tmp_path, monkeypatch):
    from bidex_sim_bridge.validator import GraspValidator

    monkeypatch.setenv("BIDEX_CACHE_DIR", str(tmp_path))
    recs = {r["id"]: r for r in real_records()}
    assert {recs[i]["split"] for i in LOAD_IDS} == {"seen", "unseen", "novel"}
    for oid in LOAD_IDS:
        asset = load_object(oid)
        rec = recs[oid]
        assert (asset.id, asset.category, asset.split) == (oid, rec["category"], rec["split"])
        assert asset.mass == pytest.approx(rec["mass_kg"])
        assert asset.sdf_source == "mesh"  # closed: the exact mesh, not a hull stand-in
        assert asset.extent_m == pytest.approx(rec["extent_m"], abs=1e-4)
        assert np.all(np.linalg.eigvalsh(asset.inertia) > 0)
        validator = GraspValidator(asset)
        assert validator.model.body_mass[validator.scene.object_body] == pytest.approx(
            rec["mass_kg"], rel=1e-6)
        assert len(validator.scene.object_geoms) == len(asset.convex_parts)
    assert load_object(LOAD_IDS[0], extent=0.3).extent_m == pytest.approx(0.3)


def test_a_mesh_that_crashes_the_decomposition_is_an_error_not_an_abort(tmp_path, monkeypatch):
    # CoACD fails an assertion in its C++ code on real/box/002's mesh with its remeshing on
    # ("auto") and aborts its process: before the decomposition ran in a child process, this
    # test's process died with it. With only that setting to try it is an ObjectError; the
    # set's other settings decompose the mesh.
    import bidex_common.objects.user as user_mod
    from bidex_common.objects import ObjectError
    from bidex_common.objects.real import real_mesh_path

    monkeypatch.setenv("BIDEX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(user_mod, "DECOMPOSITIONS", user_mod.DECOMPOSITIONS[:1])
    with pytest.raises(ObjectError, match=r"box_002.ply.*CoACD\) crashed .* every one of its 1"):
        load_object(str(real_mesh_path("real/box/002")), extent=0.6)
    _, _, record = user_mod.load_parts(REAL_DIR / "parts" / "box_002.npz", "real/box/002")
    assert record["tried"][0] == {**user_mod.DECOMPOSITIONS[0].to_dict(),
                                  "error": "CoACD aborted"}  # fmt: skip
    assert "parts" in record["tried"][-1]


def test_every_real_object_ships_its_collision_parts_and_loads_them(tmp_path, monkeypatch):
    """Each object has a parts file (or a recorded reason why not), and loading takes the
    shipped parts without running the decomposition; a corrupt parts file is an error that
    names it."""
    import bidex_common.objects.user as user_mod
    from bidex_common.objects import ObjectError
    from bidex_common.objects.real import PARTS_DIR, real_parts_path
    from bidex_common.objects.user import BULGE_LIMIT_MM, load_parts

    failed = json.loads((PARTS_DIR / "failed.json").read_text())
    for rec in real_records():
        assert real_parts_path(rec["id"]).is_file() != (rec["id"] in failed), rec["id"]
    assert set(failed) <= {r["id"] for r in real_records()}
    parts, deviation, record = load_parts(real_parts_path("real/bowl/003"), "bowl")
    assert len(parts) == 32 and deviation["bulge_max_mm"] <= BULGE_LIMIT_MM  # redone finer
    assert record["kept"]["max_hulls"] == 32 and record["tried"][0]["bulge_max_mm"] > 20

    def no_decompose(*_):
        raise AssertionError("the real set's parts are shipped, not decomposed")

    monkeypatch.setenv("BIDEX_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(user_mod, "_decompose", no_decompose)
    asset = load_object(LOAD_IDS[0])
    shipped, _, _ = load_parts(real_parts_path(LOAD_IDS[0]), LOAD_IDS[0])
    assert len(asset.convex_parts) == len(shipped)
    for a, b in zip(asset.convex_parts, shipped, strict=True):
        np.testing.assert_allclose(a.vertices, b.vertices)
    import warnings

    with warnings.catch_warnings():  # shipped parts within the limit load without a warning
        warnings.simplefilter("error")
        assert len(load_object("real/bowl/003").convex_parts) == 32
    with pytest.warns(UserWarning, match=r"real/cup/004: .* bulge up to 26.2 mm"):
        load_object("real/cup/004")  # the finest setting left it beyond the limit
    broken = tmp_path / "broken.npz"
    broken.write_bytes(b"PK\x03\x04 not a zip")
    monkeypatch.setattr("bidex_common.objects.real.real_parts_path", lambda _: broken)
    with pytest.raises(ObjectError, match="unreadable collision parts file .*broken.npz"):
        load_object(LOAD_IDS[1])
    # parts made for another mesh (or extent) are refused, not collided with
    other = real_parts_path(LOAD_IDS[0])
    monkeypatch.setattr("bidex_common.objects.real.real_parts_path", lambda _: other)
    with pytest.raises(ObjectError, match="made for another mesh file or extent"):
        load_object(LOAD_IDS[1])


def test_unknown_real_id_says_what_exists():
    with pytest.raises(UnknownObjectError, match="bidex objects --set real"):
        load_object("real/vase/999")


def test_cli_lists_real_ids(tmp_path, capsys):
    from bidex.cli import main

    path = tmp_path / "real.json"
    assert main(["objects", "--set", "real", "--json", str(path)]) == 0
    rows = json.loads(path.read_text())
    assert [r["id"] for r in rows] == [r["id"] for r in real_records()]
    assert f"{len(rows)} objects" in capsys.readouterr().out
    assert main(["objects", "--set", "real", "--split", "novel", "--json", str(path)]) == 0
    assert {r["split"] for r in json.loads(path.read_text())} == {"novel"}
