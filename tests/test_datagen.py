"""Affordance labels and resumable dataset generation."""

import json
from dataclasses import replace

import numpy as np
import pytest

from bidex_affordance.datagen import (
    DatagenConfig,
    generate_shard,
    load_samples,
    run_datagen,
    shard_is_done,
    shard_path,
    write_shard,
)
from bidex_affordance.labels import (
    contact_keypoints,
    first_hand_target,
    gaussian_heatmap,
    label_object,
    second_hand_targets,
)
from bidex_sim_bridge.fixtures import box_asset, palm_clamp


def _edit_header(path, edit):
    """Rewrite a shard's header as ``edit`` (header -> header) makes it; the old header."""
    with np.load(path) as data:
        arrays = dict(data)
    header = json.loads(str(arrays["header"]))
    arrays["header"] = np.array(json.dumps(edit(dict(header))))
    np.savez_compressed(path, **arrays)
    return header


def test_keypoints_sit_under_the_palms():
    asset = box_asset()
    kp = contact_keypoints(asset.points, asset.bbox_diagonal, palm_clamp(n=1))
    right, left = asset.points[kp[0]]
    assert right[0] == pytest.approx(0.08, abs=1e-3) and left[0] == pytest.approx(-0.08, abs=1e-3)
    # under the palm's front face: 4.5 cm toward -y, near the palm box's centre height
    assert -0.06 < right[1] < 0.0 and -0.03 < right[2] < 0.06


def test_far_hand_falls_back_to_nearest_points_and_heatmaps_peak_at_keypoints():
    asset = box_asset()
    kp = contact_keypoints(asset.points, asset.bbox_diagonal, palm_clamp(gap=0.2))
    assert kp.shape == (1, 2)
    heat = gaussian_heatmap(asset.points, asset.points[kp[0]], 0.02)
    assert heat.max() == pytest.approx(1.0) and heat.min() >= 0
    assert set(np.argsort(-heat)[:2]) <= set(np.flatnonzero(heat > 0.999))


def test_keypoints_do_not_depend_on_the_labelling_batch():
    asset = box_asset()
    grasps = palm_clamp(n=7)
    grasps.wrist_pos[:, :, 2] += np.linspace(-0.04, 0.04, 7)[:, None]  # seven distinct grasps
    one_batch = contact_keypoints(asset.points, asset.bbox_diagonal, grasps, batch=100)
    assert one_batch.shape == (7, 2) and len(np.unique(one_batch[:, 0])) == 7
    for batch in (1, 3):
        np.testing.assert_array_equal(
            contact_keypoints(asset.points, asset.bbox_diagonal, grasps, batch=batch), one_batch)


def test_first_hand_target_weighs_regions_by_how_often_grasps_touch_them():
    asset = box_asset()
    pts = np.asarray(asset.points, dtype=np.float64)
    a, b = int(np.argmax(pts[:, 0])), int(np.argmin(pts[:, 0]))  # opposite faces
    sigma = 0.02
    often = np.array([[a, a]] * 5 + [[b, a]])  # side a touched by 11 hands, side b by 1
    target = first_hand_target(pts, often, sigma)
    assert target.max() == pytest.approx(1.0) and target[a] == pytest.approx(1.0)
    assert target[b] == pytest.approx(1 / 11, abs=0.01)  # the max over Gaussians gives 1 here
    assert gaussian_heatmap(pts, pts[often.reshape(-1)], sigma)[b] == pytest.approx(1.0)
    # more grasps of the same distribution leave the map as it is: it does not fill the object
    np.testing.assert_allclose(first_hand_target(pts, np.r_[often, often, often], sigma), target,
                               rtol=1e-5, atol=1e-6)  # fmt: skip


def test_label_object_both_hand_orders():
    asset = box_asset()
    labels = label_object(asset, palm_clamp(n=3))
    samples = labels.second_samples(asset.points)
    assert len(samples) == 6 and {s["first_side"] for s in samples} == {"right", "left"}
    s = samples[0]
    assert s["second_heatmap"][s["second_index"]] == pytest.approx(1.0)
    assert labels.first_heatmap.max() == pytest.approx(1.0)
    assert labels.first_heatmap[labels.keypoints.ravel()].min() > 0.9  # symmetric clamps
    with pytest.raises(ValueError, match="no valid grasps"):
        label_object(asset, palm_clamp(n=1)[np.array([], dtype=int)])


def test_compatible_second_targets_gather_the_partners_of_nearby_first_contacts():
    asset = box_asset()
    pts = np.asarray(asset.points, dtype=np.float64)
    a, b, c = int(np.argmax(pts[:, 0])), int(np.argmin(pts[:, 0])), int(np.argmax(pts[:, 1]))
    sigma = 0.02
    # first contact a is completed at b twice and at c once; b and c are far from a
    keypoints = np.array([[a, b], [a, b], [a, c]])
    pair = second_hand_targets(pts, keypoints, sigma, "pair")
    compatible = second_hand_targets(pts, keypoints, sigma, "compatible")
    assert pair.shape == compatible.shape == (6, 8192)
    np.testing.assert_allclose(pair[4], gaussian_heatmap(pts, pts[c], sigma), atol=1e-6)
    # rows 0, 2, 4 are the (a -> partner) orders: all three see both partners, b the stronger
    for row in (0, 2, 4):
        assert compatible[row, b] == pytest.approx(1.0)
        assert compatible[row, c] == pytest.approx(0.5, abs=0.01)
    # from b, only a completes it: the compatible map of (b -> a) is the pair map
    np.testing.assert_allclose(compatible[1], pair[1], atol=1e-6)
    # a pair-only sample list is what it was; an unknown kind is refused
    labels = label_object(asset, palm_clamp(n=2))
    for sample, row in zip(labels.second_samples(pts, "pair"),
                           second_hand_targets(pts, labels.keypoints, labels.sigma),
                           strict=True):  # fmt: skip
        np.testing.assert_array_equal(sample["second_heatmap"], row)
    with pytest.raises(ValueError, match="choose from"):
        second_hand_targets(pts, keypoints, sigma, "nearest")


def test_datagen_is_resumable_and_writes_a_manifest(tmp_path):
    config = DatagenConfig(steps=20, candidates=4, chunk=2)
    ids = ["box/000", "tray/001"]
    seen_headers = []
    manifest = run_datagen(tmp_path, config, ids, workers=1, progress=False,
                           on_shard=seen_headers.append)  # fmt: skip
    assert manifest["objects_done"] == 2 and manifest["n_candidates"] == 8
    assert json.loads((tmp_path / "manifest.json").read_text())["config_hash"] == config.hash()
    assert all(shard_is_done(tmp_path, oid, config) for oid in ids)
    # a rerun generates nothing; a corrupt shard is regenerated; a new config redoes all
    before = shard_path(tmp_path, "box/000").stat().st_mtime_ns
    run_datagen(tmp_path, config, ids, workers=1, progress=False, on_shard=seen_headers.append)
    assert len(seen_headers) == 2
    assert shard_path(tmp_path, "box/000").stat().st_mtime_ns == before
    shard_path(tmp_path, "tray/001").write_bytes(b"truncated")
    run_datagen(tmp_path, config, ids, workers=1, progress=False, on_shard=seen_headers.append)
    assert len(seen_headers) == 3 and shard_is_done(tmp_path, "tray/001", config)
    assert not shard_is_done(tmp_path, "box/000", DatagenConfig(steps=21, candidates=4))
    # a run over another object list keeps the earlier shards in the manifest
    manifest = run_datagen(tmp_path, config, ["tray/001"], workers=1, progress=False)
    assert [r["object_id"] for r in manifest["shards"]] == ["tray/001", "box/000"]
    assert manifest["objects_done"] == manifest["objects_planned"] == 2


def test_an_object_that_cannot_be_loaded_is_recorded_and_the_run_goes_on(tmp_path,
                                                                          monkeypatch):
    """An object whose geometry cannot be built (an ObjectError, e.g. a mesh CoACD aborts on)
    is recorded with the reason, tried once, not once per round, and the other objects are
    finished."""
    import bidex_common.objects as objects
    from bidex_common.objects import ObjectError

    real_load = objects.load_object

    def load(object_id, *args, **kwargs):
        if object_id == "real/box/002":
            raise ObjectError("real/box/002: the convex decomposition (CoACD) crashed")
        return real_load(object_id, *args, **kwargs)

    monkeypatch.setattr(objects, "load_object", load)
    config = DatagenConfig(steps=20, candidates=4, chunk=2)
    seen = []
    manifest = run_datagen(tmp_path, config, ["real/box/002", "box/000"], workers=1,
                           progress=False, order="breadth", on_shard=seen.append)  # fmt: skip
    assert manifest["objects_done"] == 1 and manifest["objects_failed"] == 1
    assert [f["object_id"] for f in manifest["failed"]] == ["real/box/002"]
    assert "CoACD" in manifest["failed"][0]["reason"]
    assert sum("error" in h for h in seen) == 1
    assert not shard_path(tmp_path, "real/box/002").exists()
    # a later run over other objects keeps the record of the failure
    manifest = run_datagen(tmp_path, config, ["box/000"], workers=1, progress=False)
    assert [f["object_id"] for f in manifest["failed"]] == ["real/box/002"]


def test_shards_with_valid_grasps_load_as_training_samples(tmp_path):
    """A shard of known-valid grasps (the palm clamp on the fixture box) goes through the same
    labelling and loading path as a generated one."""
    asset = box_asset()
    config = DatagenConfig(steps=0, candidates=3)
    header = write_shard(tmp_path, asset, config, palm_clamp(n=3), 3, {"success": 3}, 0.0)
    assert header["n_valid"] == 3
    samples = load_samples(tmp_path, loader=lambda oid: asset)
    assert len(samples) == 6
    for s in samples:
        assert s["points"].shape == (8192, 3) and s["first_heatmap"].shape == (8192,)
        assert s["second_heatmap"][s["second_index"]] == pytest.approx(1.0)
        assert s["points"][s["first_index"]][0] == pytest.approx(
            0.08 if s["first_side"] == "right" else -0.08, abs=1e-3)  # fmt: skip
    compatible = load_samples(tmp_path, loader=lambda oid: asset, second_target="compatible")
    assert [s["second_target"] for s in compatible] == ["compatible"] * 6
    # three identical clamps: every first contact's partners are one place, its own
    for s, t in zip(samples, compatible, strict=True):
        np.testing.assert_allclose(t["second_heatmap"], s["second_heatmap"], atol=1e-5)
    # an object whose candidates all failed contributes a shard but no samples
    write_shard(tmp_path, box_asset(), DatagenConfig(steps=1), None, 3, {"penetration": 3}, 0)
    assert load_samples(tmp_path, loader=lambda oid: asset) == []


def test_load_samples_refuses_what_it_cannot_trust(tmp_path):
    """Unreadable shards, mixed generations and keypoints beyond the cloud are errors that
    name the file, not silently skipped or mixed into training."""
    from dataclasses import replace as replace_asset

    asset = box_asset()
    config = DatagenConfig(steps=0, candidates=3)
    write_shard(tmp_path, asset, config, palm_clamp(n=3), 3, {"success": 3}, 0.0)
    moved = replace_asset(asset, points=asset.points + 1e-3)
    with pytest.raises(ValueError, match="another point cloud of fixture/box"):
        load_samples(tmp_path, loader=lambda oid: moved)
    # a shard from before the fingerprint: the index range is still checked
    _edit_header(shard_path(tmp_path, asset.id),
                 lambda h: {k: v for k, v in h.items() if k != "points_hash"})  # fmt: skip
    assert len(load_samples(tmp_path, loader=lambda oid: moved)) == 6
    small = replace_asset(asset, points=asset.points[:64], normals=asset.normals[:64])
    with pytest.raises(ValueError, match="keypoint indices up to .* 64 points"):
        load_samples(tmp_path, loader=lambda oid: small)
    other = replace_asset(asset, id="fixture/box2")
    write_shard(tmp_path, other, DatagenConfig(steps=1), None, 3, {"penetration": 3}, 0)
    with pytest.raises(ValueError, match="different dataset generations"):
        load_samples(tmp_path, loader=lambda oid: asset)
    assert len(load_samples(tmp_path, ["fixture/box"], loader=lambda oid: asset)) == 6
    shard_path(tmp_path, "fixture/box2").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(ValueError, match=r"box2.*unreadable"):
        load_samples(tmp_path, loader=lambda oid: asset)


def test_a_shard_made_on_other_collision_parts_is_redone_and_not_trained_on(tmp_path):
    """A redone decomposition (other convex parts, same surface sample) makes the object's
    grasps stale: datagen starts its shard over and training refuses it, naming the file;
    a shard from before the parts' record is taken as it is."""
    from dataclasses import replace as replace_asset

    from bidex_affordance.datagen import _resume_point

    asset = box_asset()
    config = DatagenConfig(steps=0, candidates=4, chunk=4)
    header = write_shard(tmp_path, asset, config, palm_clamp(n=4), 4, {"success": 4}, 1.0,
                         np.zeros(4, np.float32))  # fmt: skip
    assert header["collision_hash"] == asset.parts_hash
    finer = replace_asset(asset, convex_parts=[p.copy() for p in asset.convex_parts])
    finer.convex_parts[0].apply_translation([0.0, 0.0, 1e-3])
    assert finer.parts_hash != asset.parts_hash
    more = replace(config, candidates=8)
    assert len(_resume_point(tmp_path, asset, more).energy) == 4
    assert len(_resume_point(tmp_path, finer, more).energy) == 0
    assert len(load_samples(tmp_path, loader=lambda oid: asset)) == 8
    with pytest.raises(ValueError, match=r"box\.npz.*other collision parts of fixture/box"):
        load_samples(tmp_path, loader=lambda oid: finer)
    _edit_header(shard_path(tmp_path, asset.id),
                 lambda h: {k: v for k, v in h.items() if k != "collision_hash"})  # fmt: skip
    assert len(load_samples(tmp_path, loader=lambda oid: finer)) == 8
    assert len(_resume_point(tmp_path, finer, more).energy) == 4


def test_a_finished_shard_made_on_other_parts_is_made_again(tmp_path):
    """A shard that has all its candidates but was made on other collision parts than the
    object's current ones is not done: the run makes it again on the current parts."""
    from bidex_common.objects import load_object

    config = DatagenConfig(steps=2, candidates=2, chunk=2)
    run_datagen(tmp_path, config, ["box/000"], workers=1, progress=False)
    header = _edit_header(shard_path(tmp_path, "box/000"),
                          lambda h: {**h, "collision_hash": "0" * 16})  # fmt: skip
    assert header["collision_hash"] == load_object("box/000").parts_hash
    assert shard_is_done(tmp_path, "box/000", config)  # no parts to compare with
    assert not shard_is_done(tmp_path, "box/000", config,
                             lambda oid: load_object(oid).parts_hash)  # fmt: skip
    seen = []
    run_datagen(tmp_path, config, ["box/000"], workers=1, progress=False, on_shard=seen.append)
    assert len(seen) == 1 and seen[0]["collision_hash"] == header["collision_hash"]


def test_parallel_workers_give_the_same_shards_as_serial(tmp_path):
    config = DatagenConfig(steps=10, candidates=2, chunk=2)
    ids = ["box/000", "pot/001"]
    run_datagen(tmp_path / "a", config, ids, workers=1, progress=False)
    run_datagen(tmp_path / "b", config, ids, workers=2, progress=False)
    for oid in ids:
        with np.load(shard_path(tmp_path / "a", oid)) as a, np.load(
            shard_path(tmp_path / "b", oid)
        ) as b:  # fmt: skip
            ha, hb = json.loads(str(a["header"])), json.loads(str(b["header"]))
            assert ha["reasons"] == hb["reasons"] and ha["n_valid"] == hb["n_valid"]


def test_ray_backend_gives_the_same_shards_as_serial(tmp_path):
    """A real local Ray instance (raylet, workers in their own processes), loopback only."""
    config = DatagenConfig(steps=10, candidates=2, chunk=2)
    ids = ["box/000", "pot/001"]
    serial = run_datagen(tmp_path / "a", config, ids, workers=1, progress=False)
    headers, addresses = [], set()

    def on_shard(header):  # runs while Ray is up: where do its nodes listen?
        import ray

        headers.append(header)
        addresses.update(n["NodeManagerAddress"] for n in ray.nodes())

    manifest = run_datagen(tmp_path / "b", config, ids, backend="ray", address="local",
                           progress=False, on_shard=on_shard)  # fmt: skip
    assert sorted(h["object_id"] for h in headers) == sorted(ids)
    assert addresses == {"127.0.0.1"}  # the network rule: loopback only
    assert manifest["n_candidates"] == serial["n_candidates"] == 4
    for oid in ids:
        with np.load(shard_path(tmp_path / "a", oid)) as a, np.load(
            shard_path(tmp_path / "b", oid)
        ) as b:  # fmt: skip
            np.testing.assert_allclose(a["candidate_energy"], b["candidate_energy"], atol=1e-6)


def test_runs_add_up_a_smaller_shard_is_extended_not_redone(tmp_path, monkeypatch):
    """--candidates 2 then 4 gives the same shard as 4 at once (chunk k is seeded k), and the
    extension only synthesizes the missing chunk."""
    small = DatagenConfig(steps=15, candidates=2, chunk=2)
    full = DatagenConfig(steps=15, candidates=4, chunk=2)
    assert small.generation() == full.generation() and small.hash() != full.hash()
    run_datagen(tmp_path / "grown", small, ["box/000"], workers=1, progress=False)
    assert shard_is_done(tmp_path / "grown", "box/000", small)
    with np.load(shard_path(tmp_path / "grown", "box/000")) as g:
        first_chunk = g["candidate_energy"].copy()
    assert not shard_is_done(tmp_path / "grown", "box/000", full)
    manifest = run_datagen(tmp_path / "grown", full, [], workers=1, progress=False)
    assert manifest["objects_partial"] == 1 and manifest["objects_done"] == 0
    import bidex_affordance.synthesis as synthesis

    seeds = []
    real = synthesis.synthesize
    def counted(*args, seed, **kwargs):
        seeds.append(seed)
        return real(*args, seed=seed, **kwargs)

    monkeypatch.setattr(synthesis, "synthesize", counted)
    manifest = run_datagen(tmp_path / "grown", full, ["box/000"], workers=1, progress=False)
    assert manifest["objects_done"] == 1 and manifest["n_candidates"] == 4
    assert seeds == [1]  # only the missing second chunk was synthesized
    monkeypatch.undo()
    with np.load(shard_path(tmp_path / "grown", "box/000")) as g:
        assert np.array_equal(g["candidate_energy"][:2], first_chunk)
    run_datagen(tmp_path / "direct", full, ["box/000"], workers=1, progress=False)
    with np.load(shard_path(tmp_path / "grown", "box/000")) as g, np.load(
        shard_path(tmp_path / "direct", "box/000")
    ) as d:  # fmt: skip
        hg, hd = json.loads(str(g["header"])), json.loads(str(d["header"]))
        assert hg["config_hash"] == hd["config_hash"] == full.hash()
        assert hg["reasons"] == hd["reasons"] and hg["n_valid"] == hd["n_valid"]
        assert sorted(g.files) == sorted(d.files) and len(g["candidate_energy"]) == 4
        for key in g.files:
            if key != "header":
                np.testing.assert_allclose(g[key], d[key], atol=1e-6)
    # another generation (other steps) is redone from scratch, not extended
    other = DatagenConfig(steps=16, candidates=4, chunk=2)
    assert other.generation() != full.generation()
    assert not shard_is_done(tmp_path / "grown", "box/000", other)


def test_a_shard_with_valid_grasps_keeps_energies_and_resumes_with_its_keypoints(tmp_path):
    from bidex_affordance.datagen import _resume_point

    asset = box_asset()
    grasps = palm_clamp(n=4)
    config = DatagenConfig(steps=0, candidates=4, chunk=4)
    energy = np.arange(4, dtype=np.float32)
    header = write_shard(tmp_path, asset, config, grasps, 4, {"success": 4}, 1.0, energy)
    assert header["n_valid"] == 4
    state = _resume_point(tmp_path, asset, replace(config, candidates=8))
    np.testing.assert_array_equal(state.energy, energy)
    np.testing.assert_array_equal(state.keypoints, label_object(asset, grasps).keypoints)
    assert len(state.grasps) == 4 and state.reasons == {"success": 4} and state.wall_s == 1.0
    with pytest.raises(ValueError, match="3 keypoint pairs for 4 valid grasps"):
        write_shard(tmp_path, asset, config, grasps, 4, {}, 0.0, energy, state.keypoints[:3])


def test_a_deadline_stops_between_chunks_and_a_rerun_continues(tmp_path, monkeypatch,
                                                                 capsys):  # fmt: skip
    """No chunk starts after the deadline; the chunk in progress is kept, objects not yet
    started get no shard (the progress bar counts neither as done), and a run
    without a deadline completes the partial shard."""
    import bidex_affordance.datagen as datagen
    import bidex_affordance.synthesis as synthesis

    config = DatagenConfig(steps=5, candidates=4, chunk=2)
    now = [0.0]
    monkeypatch.setattr(datagen, "_clock", lambda: now[0])
    real = synthesis.synthesize
    seeds = []

    def slow(*args, seed, **kwargs):  # each chunk "takes" 10 s of the fake clock
        seeds.append(seed)
        now[0] += 10.0
        return real(*args, seed=seed, **kwargs)

    monkeypatch.setattr(synthesis, "synthesize", slow)
    reported = []
    manifest = run_datagen(tmp_path, config, ["box/000", "tray/001"], workers=1,
                           progress=True, deadline=5.0, on_shard=reported.append)  # fmt: skip
    assert seeds == [0]  # box/000's first chunk started before the deadline, nothing after
    bar = capsys.readouterr().err.split("\r")[-1]
    assert " 0/2 " in bar and "untouched=1" in bar and "partial=1" in bar, bar
    assert manifest["objects_partial"] == 1 and manifest["objects_done"] == 0
    assert manifest["n_candidates"] == 2 and not shard_path(tmp_path, "tray/001").exists()
    assert [(h["object_id"], h["n_candidates"]) for h in reported] == [("box/000", 2)]
    # a second sitting whose budget runs out during tray/001's first chunk: box/000's
    # partial shard is left as it was, and not reported as if it had grown
    run_datagen(tmp_path, config, ["tray/001", "box/000"], workers=1, progress=False,
                deadline=now[0] + 5.0, on_shard=reported.append)  # fmt: skip
    assert seeds == [0, 0]
    assert [(h["object_id"], h["n_candidates"]) for h in reported[1:]] == [("tray/001", 2)]
    assert generate_shard("box/000", config, tmp_path, deadline=now[0] - 1.0) is None
    manifest = run_datagen(tmp_path, config, ["box/000", "tray/001"], workers=1,
                           progress=False)  # fmt: skip
    assert seeds == [0, 0, 1, 1] and manifest["objects_done"] == 2
    header = generate_shard("box/000", config, tmp_path)  # finished: its header, no work
    assert header["n_candidates"] == 4 and seeds == [0, 0, 1, 1]


@pytest.mark.parametrize("order, expected", [
    ("depth", [("box/000", 0), ("box/000", 1), ("tray/001", 0)]),
    ("breadth", [("box/000", 0), ("tray/001", 0), ("box/000", 1)]),
])  # fmt: skip
def test_breadth_first_order_keeps_a_cut_run_balanced(tmp_path, monkeypatch, order, expected):
    import bidex_affordance.datagen as datagen
    import bidex_affordance.synthesis as synthesis

    config = DatagenConfig(steps=3, candidates=4, chunk=2)
    now = [0.0]
    monkeypatch.setattr(datagen, "_clock", lambda: now[0])
    real = synthesis.synthesize
    chunks = []

    def slow(asset, *args, seed, **kwargs):
        chunks.append((asset.id, seed))
        now[0] += 10.0
        return real(asset, *args, seed=seed, **kwargs)

    monkeypatch.setattr(synthesis, "synthesize", slow)
    ids = ["box/000", "tray/001"]
    planned = []  # the manifest written after each object speaks of the whole run

    def record(header):
        planned.append(json.loads((tmp_path / "manifest.json").read_text())["config"])

    manifest = run_datagen(tmp_path, config, ids, workers=1, progress=False, deadline=25.0,
                           order=order, on_shard=record)  # fmt: skip
    assert chunks == expected and manifest["n_candidates"] == 6
    assert planned and all(c["candidates"] == 4 for c in planned)
    manifest = run_datagen(tmp_path, config, ids, workers=1, progress=False, order=order)
    assert manifest["objects_done"] == 2 and len(chunks) == 4
    with pytest.raises(ValueError, match="order"):
        run_datagen(tmp_path, config, ids, workers=1, progress=False, order="random")


def test_datagen_cli_time_budget(tmp_path, capsys):
    from bidex.cli import main

    base = ["datagen", "--objects", "box/000", "--candidates", "2", "--steps", "1",
            "--workers", "1", "--out", str(tmp_path)]  # fmt: skip
    with pytest.raises(SystemExit, match="--hours must be positive"):
        main([*base, "--hours", "0"])
    with pytest.raises(SystemExit, match="unknown object id.s. box/999, nosuch"):
        main([*base[:2], "box/000", "box/999", "nosuch", *base[3:]])
    with pytest.raises(SystemExit, match="chunk must be >= 1, got 0"):
        main([*base, "--chunk", "0"])
    with pytest.raises(SystemExit, match="unknown method 'nosuch'"):
        main([*base, "--method", "nosuch"])
    with pytest.raises(SystemExit, match="'ours' starts from keypoints"):
        main([*base, "--method", "ours"])
    assert main([*base, "--plan"]) == 0  # says what is left, generates nothing
    assert "chunks_left: 1" in capsys.readouterr().out
    assert not shard_path(tmp_path, "box/000").exists()
    assert main([*base, "--hours", "1e-9"]) == 0  # spent before the first chunk
    assert not shard_path(tmp_path, "box/000").exists()
    assert "1 object(s) unfinished" in capsys.readouterr().out
    assert main([*base, "--hours", "1"]) == 0
    assert shard_path(tmp_path, "box/000").exists()
    assert "objects_done: 1" in capsys.readouterr().out


def test_plan_counts_the_chunks_left_and_prices_them_from_the_recorded_timings(tmp_path):
    from bidex_affordance.datagen import plan_datagen

    config = DatagenConfig(steps=3, candidates=2, chunk=2)
    ids = ["box/000", "tray/001"]
    before = plan_datagen(tmp_path, config, ids)
    assert before["chunks_left"] == 2 and before["s_per_chunk"] is None
    assert before["wall_hours_left"] is None and before["cost_from"] is None
    run_datagen(tmp_path, config, ids[:1], workers=1, progress=False)
    header = json.loads(str(np.load(shard_path(tmp_path, "box/000"))["header"]))
    assert len(header["chunk_s"]) == 1 and header["chunk_s"][0] > 0
    target = replace(config, candidates=6)
    plan = plan_datagen(tmp_path, target, ids, workers=2)
    # box/000 has 1 of 3 chunks; tray/001 none
    assert plan["chunks_left"] == 2 + 3 and plan["objects_started"] == 1
    assert plan["candidates"] == 2 and plan["candidates_planned"] == 12
    assert plan["cost_from"] == "chunk timings"
    assert plan["s_per_chunk"] == pytest.approx(header["chunk_s"][0], abs=0.05)
    assert plan["wall_hours_left"] == pytest.approx(5 * plan["s_per_chunk"] / 3600 / 2, abs=0.01)
    run_datagen(tmp_path, replace(config, candidates=4), ids[:1], workers=1, progress=False)
    header = json.loads(str(np.load(shard_path(tmp_path, "box/000"))["header"]))
    assert len(header["chunk_s"]) == 2  # a resumed shard keeps its earlier chunks' timings
    # a shard that ends inside a chunk cannot be extended: all its chunks are left
    run_datagen(tmp_path / "odd", replace(config, candidates=3), ids[:1], workers=1,
                progress=False)  # fmt: skip
    odd = plan_datagen(tmp_path / "odd", target, ids[:1])
    assert odd["chunks_left"] == 3 and odd["objects_started"] == 0
    assert odd["cost_from"] == "chunk timings"  # its chunks were still timed


def test_a_split_of_the_real_set_is_planned(tmp_path, capsys):
    from bidex.cli import main
    from bidex_common.objects import list_objects

    seen = list_objects("seen", object_set="real")
    assert main(["datagen", "--set", "real", "--split", "seen", "--candidates", "64",
                 "--plan", "--out", str(tmp_path)]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert f"objects: {len(seen)}" in out and f"candidates_planned: {64 * len(seen)}" in out


def test_ctrl_c_stops_a_parallel_run_at_once_and_keeps_its_chunks(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) ends a two-worker
    run within seconds, not after every queued object has run (which the pool's shutdown
    waited for), says how to continue, and leaves a manifest of the chunks written so far;
    the same command then continues."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    ids = ["box/000", "tray/001", "bucket/000", "pot/000", "jug/000", "crate/000"]
    cmd = [sys.executable, "-m", "bidex", "datagen", "--objects", *ids, "--candidates", "16",
           "--chunk", "2", "--steps", "60", "--workers", "2", "--out", str(tmp_path)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env=env)  # fmt: skip
    try:
        t0 = time.monotonic()
        while not list((tmp_path / "shards").glob("*.npz")) and time.monotonic() - t0 < 300:
            assert proc.poll() is None, proc.communicate()
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=60)  # the whole run takes minutes
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted; every finished chunk is kept" in err
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    written = {p.name for p in (tmp_path / "shards").glob("*.npz")}
    assert {shard_path(tmp_path, r["object_id"]).name for r in manifest["shards"]} == written
    assert 0 < manifest["n_candidates"] < 16 * len(ids)
    config = DatagenConfig(steps=60, candidates=16, chunk=2)
    manifest = run_datagen(tmp_path, config, ids[:1], workers=1, progress=False)
    assert shard_is_done(tmp_path, ids[0], config)
