"""train -> predict -> eval table2 through the CLI on a tiny hand-labelled dataset."""

import json

import pytest

from bidex.cli import main
from bidex_affordance.datagen import DatagenConfig, write_shard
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
    return root


def test_train_predict_eval_round_trip(tiny_dataset, tmp_path):
    out = tmp_path / "train"
    shipped = tmp_path / "models" / "affordance.pt"
    assert main(["train", "--data", str(tiny_dataset), "--out", str(out), "--steps", "3",
                 "--threads", "1", "--export", str(shipped)]) == 0  # fmt: skip
    assert (out / "last.pt").exists()
    # the exported file has no optimiser state: much smaller than the training state
    assert shipped.stat().st_size < 0.6 * (out / "last.pt").stat().st_size
    ckpt = shipped
    js = tmp_path / "p.json"
    png = tmp_path / "p.png"
    assert main(["predict", "--object", "box/000", "--checkpoint", str(ckpt), "--json", str(js),
                 "--png", str(png)]) == 0  # fmt: skip
    pred = json.loads(js.read_text())
    assert 0 <= pred["first_index"] < 8192 and png.stat().st_size > 5000
    t2 = tmp_path / "t2.json"
    assert main(["eval", "table2", "--data", str(tiny_dataset), "--checkpoint", str(ckpt),
                 "--json", str(t2)]) == 0  # fmt: skip
    rows = json.loads(t2.read_text())["rows"]
    (labels,) = [r for r in rows if r["setting"] == "first_split_half"]
    assert labels["count"] == 1 and labels["grasps_per_half"] == 2 and 0 <= labels["ap"] <= 1
    (partners,) = [r for r in rows if r["setting"] == "second_neighbours"]
    assert 0 <= partners["coverage"] <= 1 and partners["count"] >= 0
    rows = [r for r in rows if r is not labels and r is not partners]
    assert {r["setting"] for r in rows} == {"first", "second_gt", "second_pred",
                                            "second_pred_all"}  # fmt: skip
    assert all(("first_gap" in r) == (r["setting"] == "second_pred") for r in rows)
    assert {r["split"] for r in rows} == {"unseen"}
    assert all(0.0 <= r["ap"] <= 1.0 for r in rows)
    assert all(0.0 < r["chance_ap"] < 1.0 and r["count"] >= 1 for r in rows)
    assert "chance AP" in t2.with_suffix(".md").read_text()


def test_predict_without_a_checkpoint_or_with_a_corrupt_one(tmp_path):
    with pytest.raises(SystemExit, match="no affordance checkpoint"):
        main(["predict", "--object", "box/000", "--checkpoint", str(tmp_path / "none.pt")])
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="bad.pt"):
        main(["predict", "--object", "box/000", "--checkpoint", str(bad)])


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
