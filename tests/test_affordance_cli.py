"""train -> predict -> eval table2 through the CLI on a tiny hand-labelled dataset."""

import hashlib
import json

import numpy as np
import pytest

from bidex.cli import main
from bidex_affordance.datagen import DatagenConfig, write_manifest, write_shard
from bidex_common.objects import load_object
from bidex_sim_bridge.fixtures import palm_clamp


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    """Palm-clamp grasps (labelled as if valid) on one seen and one unseen library box."""
    root = tmp_path_factory.mktemp("data")
    for oid, n in (("box/000", 2), ("box/010", 4)):  # 4: enough for the split-half row
        asset = load_object(oid)
        size = tuple(asset.mesh.extents)
        write_shard(root, asset, DatagenConfig(steps=0, candidates=n),
                    palm_clamp(n=n, size=size), n, {"success": n}, 0.0)  # fmt: skip
    write_manifest(root, DatagenConfig(steps=0, candidates=4), ["box/000", "box/010"])
    return root


def test_train_predict_eval_round_trip(tiny_dataset, tmp_path):
    out = tmp_path / "train"
    shipped = tmp_path / "models" / "affordance.pt"
    assert main(["train", "--data", str(tiny_dataset), "--out", str(out), "--steps", "3",
                 "--threads", "1", "--export", str(shipped)]) == 0  # fmt: skip
    assert (out / "last.pt").exists()
    with pytest.raises(SystemExit, match=r"error: .*other settings \(steps 3 -> 4\).*--fresh"):
        main(["train", "--data", str(tiny_dataset), "--out", str(out), "--steps", "4",
              "--threads", "1"])  # fmt: skip
    # the exported file has no optimiser state: much smaller than the training state
    assert shipped.stat().st_size < 0.6 * (out / "last.pt").stat().st_size
    ckpt = shipped
    js = tmp_path / "p.json"
    png = tmp_path / "p.png"
    assert main(["predict", "--object", "box/000", "--checkpoint", str(ckpt), "--json", str(js),
                 "--png", str(png)]) == 0  # fmt: skip
    pred = json.loads(js.read_text())
    assert 0 <= pred["first_index"] < 8192 and png.stat().st_size > 5000
    sampled = []
    for _ in range(2):  # sampling is seeded: the same seed draws the same keypoints
        assert main(["predict", "--object", "box/000", "--checkpoint", str(ckpt), "--selection",
                     "sample", "--seed", "5", "--json", str(js)]) == 0  # fmt: skip
        sampled.append(json.loads(js.read_text())["first_index"])
    assert sampled[0] == sampled[1]
    with pytest.raises(SystemExit, match="temperature must be positive"):
        main(["predict", "--object", "box/000", "--checkpoint", str(ckpt), "--selection",
              "sample", "--temperature", "0"])  # fmt: skip
    t2 = tmp_path / "t2.json"
    assert main(["eval", "table2", "--data", str(tiny_dataset), "--checkpoint", str(ckpt),
                 "--json", str(t2)]) == 0  # fmt: skip
    rows = json.loads(t2.read_text())["rows"]
    (labels,) = [r for r in rows if r["setting"] == "first_split_half"]
    assert labels["count"] == 1 and labels["grasps_per_half"] == 2 and 0 <= labels["ap"] <= 1
    (partners,) = [r for r in rows if r["setting"] == "second_neighbours"]
    # the four palm clamps of box/010 share their keypoints: every one of the 8 ordered pairs
    # has neighbours, and the neighbours' second map is the pair's own
    assert partners["coverage"] == 1.0 and partners["count"] == 8
    assert partners["ap"] == pytest.approx(1.0)
    rows = [r for r in rows if r is not labels and r is not partners]
    assert {r["setting"] for r in rows} == {"first", "second_gt", "second_pred",
                                            "second_pred_all"}  # fmt: skip
    assert all(("first_gap" in r) == (r["setting"] == "second_pred") for r in rows)
    assert {r["split"] for r in rows} == {"unseen"}
    assert all(0.0 <= r["ap"] <= 1.0 for r in rows)
    assert all(r["ap_ci95"] is None for r in rows)  # one unseen object: no interval
    assert all(0.0 < r["chance_ap"] < 1.0 and r["count"] >= 1 for r in rows)
    assert "chance AP" in t2.with_suffix(".md").read_text()
    assert json.loads(t2.read_text())["second_target"] == "pair"
    # provenance: the checkpoint (not in the repository: apart, its path as given) and its sha256
    block = json.loads(t2.read_text())["provenance"]
    assert block["checkpoints"] == {}
    assert block["untracked_checkpoints"] == {
        str(ckpt): hashlib.sha256(ckpt.read_bytes()).hexdigest()}
    manifest = (tiny_dataset / "manifest.json").read_bytes()
    assert block["data_manifest_sha256"] == hashlib.sha256(manifest).hexdigest()
    # the second rows against the compatible targets: at least as broad, so chance is not lower
    assert main(["eval", "table2", "--data", str(tiny_dataset), "--checkpoint", str(ckpt),
                 "--second-target", "compatible", "--json", str(t2)]) == 0  # fmt: skip
    compatible = json.loads(t2.read_text())
    assert compatible["second_target"] == "compatible"
    assert "target of the second_gt / second_pred rows: compatible" in \
        t2.with_suffix(".md").read_text()
    chance = {(r["setting"], r["split"]): r["chance_ap"] for r in rows}
    for r in compatible["rows"]:
        if r["setting"] == "second_gt":
            assert r["chance_ap"] >= chance[("second_gt", r["split"])] - 1e-9


def test_predict_without_a_checkpoint_or_with_a_corrupt_one(tmp_path):
    with pytest.raises(SystemExit, match="no affordance checkpoint"):
        main(["predict", "--object", "box/000", "--checkpoint", str(tmp_path / "none.pt")])
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(SystemExit, match="error: checkpoint .*bad.pt: not a readable"):
        main(["predict", "--object", "box/000", "--checkpoint", str(bad)])


def test_labels_renders_a_shard_and_says_why_it_cannot(tiny_dataset, tmp_path, capsys):
    png, js = tmp_path / "labels.png", tmp_path / "labels.json"
    assert main(["labels", "--object", "box/010", "--data", str(tiny_dataset), "--png",
                 str(png), "--json", str(js)]) == 0  # fmt: skip
    assert "4 validated grasps of 4 candidates, 8 (first, second) samples" in (
        capsys.readouterr().out)  # fmt: skip
    assert png.stat().st_size > 5000
    record = json.loads(js.read_text())
    assert record["n_valid"] == 4 and len(record["keypoints"]) == 4
    compatible_png = tmp_path / "compatible.png"
    assert main(["labels", "--object", "box/010", "--data", str(tiny_dataset), "--png",
                 str(compatible_png), "--second-target", "compatible"]) == 0  # fmt: skip
    assert compatible_png.stat().st_size > 5000
    with pytest.raises(SystemExit, match="no shard for tray/000"):
        main(["labels", "--object", "tray/000", "--data", str(tiny_dataset)])
    with pytest.raises(SystemExit, match="unknown object"):
        main(["labels", "--object", "nosuch/000", "--data", str(tiny_dataset)])
    empty = tmp_path / "empty"
    write_shard(empty, load_object("box/000"), DatagenConfig(steps=0, candidates=2), None, 2,
                {"penetration": 2}, 0.0)  # fmt: skip
    with pytest.raises(SystemExit, match="none of its 2 candidates is a validated grasp"):
        main(["labels", "--object", "box/000", "--data", str(empty)])


def test_train_without_data_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="no training samples"):
        main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "o"), "--steps", "1"])


def test_ddpm_baseline_trains_samples_and_refines(tiny_dataset, tmp_path):
    out = tmp_path / "ddpm"
    assert main(["train", "--model", "ddpm", "--data", str(tiny_dataset), "--out", str(out),
                 "--steps", "2", "--threads", "1"]) == 0  # fmt: skip
    js = tmp_path / "s.json"
    assert main(["synth", "--object", "box/000", "--method", "ddpm", "--checkpoint",
                 str(out / "last.pt"), "--steps", "5", "--batch", "3", "--out", str(tmp_path),
                 "--json", str(js)]) == 0  # fmt: skip
    report = json.loads(js.read_text())
    assert report["method"] == "ddpm" and report["n_candidates"] == 3
    with pytest.raises(SystemExit, match="no DDPM checkpoint"):
        main(["synth", "--object", "box/000", "--method", "ddpm", "--checkpoint",
              str(tmp_path / "missing.pt"), "--steps", "1", "--out", str(tmp_path)])  # fmt: skip


def test_eval_labels_curve_of_consistent_and_of_scattered_labels(tmp_path):
    """Grasps on the same two points reproduce themselves at every k, scattered ones do not;
    objects with fewer than 2k grasps leave the k rows, and the fixed set stays one set."""
    data = tmp_path / "data"
    gen = np.random.default_rng(0)
    same = np.tile([[5, 4000]], (20, 1))
    shards = {"box/000": same, "tray/000": gen.integers(0, 8192, (20, 2)), "pot/000": same,
              "jug/000": same, "crate/000": same, "basin/000": np.tile([[9, 90]], (40, 1)),
              "bucket/000": same[:9]}  # fmt: skip
    for oid, keypoints in shards.items():
        write_shard(data, load_object(oid), DatagenConfig(steps=0, candidates=len(keypoints)),
                    palm_clamp(n=len(keypoints)), len(keypoints), {}, 0.0,
                    keypoints=keypoints)  # fmt: skip
    out = tmp_path / "curve.json"
    assert main(["eval", "labels", "--data", str(data), "--splits", "seen",
                 "--json", str(out)]) == 0  # fmt: skip
    curve = json.loads(out.read_text())
    rows = {r["grasps_per_half"]: r for r in curve["rows"]}
    assert sorted(rows) == [4, 8, 16]  # 32 per half needs 64 grasps
    assert [rows[k]["objects"] for k in (4, 8, 16)] == [7, 6, 1]
    # the fixed set: the 6 objects that reach k = 8, the largest k with >= 5 objects
    assert [rows[k]["fixed_objects"] for k in (4, 8, 16)] == [6, 6, 0]
    assert rows[16]["fixed_ap"] is None and rows[16]["ap"] == pytest.approx(1.0)
    assert rows[8]["ap"] < rows[8]["fixed_ap"] + 1e-9 < 1.0  # tray/000's disagreement
    assert curve["grasps_per_object"]["bucket/000"] == 9
    assert out.with_suffix(".png").stat().st_size > 5000
    with pytest.raises(SystemExit, match="no object with >= 8 validated grasps"):
        main(["eval", "labels", "--data", str(tmp_path / "none"), "--splits", "seen",
              "--json", str(out)])  # fmt: skip
    with pytest.raises(SystemExit, match="--splits 'seen,nope'"):
        main(["eval", "labels", "--data", str(data), "--splits", "seen,nope"])
