"""Keypoint pairing and failure-mode classification of the refinement evaluation."""

from pathlib import Path

import numpy as np
import pytest

from bidex_affordance.evaluation import FAILURE_MODES, aggregate, classify_failures
from bidex_affordance.inference import label_keypoint_pairs, model_keypoint_pairs, pairs_by_y
from bidex_affordance.model import AffordanceConfig, AffordanceNet
from bidex_common.objects import load_object


def test_right_hand_takes_the_lower_y_keypoint():
    pts = np.array([[0, -0.1, 0], [0, 0.1, 0], [0.1, 0, 0]], float)
    pairs = pairs_by_y(pts, [0, 1], [1, 0])
    np.testing.assert_allclose(pairs.keypoints[:, 0], pts[[0, 0]])  # right = y -0.1
    np.testing.assert_allclose(pairs.keypoints[:, 1], pts[[1, 1]])
    assert pairs.first_hand.tolist() == [0, 1]  # the 2nd candidate's first keypoint is left


def test_label_pairs_come_from_valid_grasps():
    asset = load_object("box/000")
    gt = np.array([[5, 900], [77, 4000]])
    pairs = label_keypoint_pairs(asset.points, gt, 16, seed=3)
    kp = pairs.keypoints
    ok = [any(np.allclose(k, asset.points[g]) for g in gt) for k in kp]
    assert all(ok)
    first = np.where(pairs.first_hand == 0, gt_index(kp[:, 0], asset), gt_index(kp[:, 1], asset))
    assert (first == pairs.first_index).all()
    with pytest.raises(ValueError, match="non-empty"):
        label_keypoint_pairs(asset.points, np.zeros((0, 2)), 4)


def gt_index(xyz, asset):
    return np.array([int(np.argmin(np.linalg.norm(asset.points - p, axis=1))) for p in xyz])


def test_model_pairs_shapes_and_bad_cloud():
    asset = load_object("box/000")
    model = AffordanceNet(AffordanceConfig())
    pairs = model_keypoint_pairs(model, asset.points, asset.normals, 3, seed=0)
    assert pairs.keypoints.shape == (3, 2, 3) and len(pairs) == 3
    with pytest.raises(ValueError, match="NaN"):
        pts = asset.points.copy()
        pts[0, 0] = np.nan
        model_keypoint_pairs(model, pts, asset.normals, 2)


def test_failure_modes_partition_the_failures():
    asset = load_object("box/000")
    gt = np.array([[10, 2000]])
    near = pairs_by_y(asset.points, [10, 10, 10, 10], [2000, 2000, 2000, 2000])
    far_idx = int(np.argmax(np.linalg.norm(asset.points - asset.points[10], axis=1)))
    reasons = ["", "slip:+z", "penetration", "energy_filter"]
    counts = classify_failures(asset, reasons, near, gt, 0.1)
    assert counts == {"wrong_region": 0, "collision": 2, "slip": 1}
    far = pairs_by_y(asset.points, [far_idx] * 4, [far_idx] * 4)
    counts = classify_failures(asset, reasons, far, gt, 0.1)
    assert counts == {"wrong_region": 3, "collision": 0, "slip": 0}
    assert set(counts) == set(FAILURE_MODES)


def test_aggregate_pools_counts():
    recs = [{"method": "m", "steps": 10, "split": "unseen", "category": "box", "n": 4,
             "n_success": 1, "diversity_m": 0.2, "cpu_s": 1.0},
            {"method": "m", "steps": 10, "split": "unseen", "category": "pot", "n": 4,
             "n_success": 3, "diversity_m": 0.4, "cpu_s": 3.0}]  # fmt: skip
    agg = aggregate(recs, "m", 10, split="unseen")
    assert agg["n"] == 8 and agg["n_success"] == 4 and agg["success_rate"] == 0.5
    assert agg["diversity_m"] == pytest.approx(0.3)
    assert aggregate(recs, "m", 100) is None


def test_label_pairs_are_read_from_the_objects_shards_and_a_bad_shard_is_named(tmp_path):
    import shutil

    from bidex_affordance.datagen import shard_path
    from bidex_affordance.evaluation import load_label_pairs

    src = shard_path(Path("data/affordance"), "box/000")
    dst = shard_path(tmp_path, "box/000")
    dst.parent.mkdir(parents=True)
    shutil.copy(src, dst)
    pairs = load_label_pairs(tmp_path, ["box/000", "box/000", "pot/999"])
    assert list(pairs) == ["box/000"] and pairs["box/000"].shape[1] == 2
    shutil.copy(src, shard_path(tmp_path, "tray/000"))  # a shard under another object's name
    with pytest.raises(ValueError, match="holds 'box/000', not 'tray/000'"):
        load_label_pairs(tmp_path, ["tray/000"])
    dst.write_bytes(b"truncated")
    with pytest.raises(ValueError, match="box_000.npz: unreadable"):
        load_label_pairs(tmp_path, ["box/000"])


def test_a_start_pool_draws_more_pairs_and_keeps_the_candidates():
    from bidex.paths import ROOT
    from bidex_affordance.checkpoint import load_checkpoint
    from bidex_affordance.defaults import AFFORDANCE_CHECKPOINT, GRASP_PRIOR
    from bidex_affordance.evaluation import EvalSettings, InitSources, prepare_run
    from bidex_refine.grasp_prior import load_prior_cached
    from bidex_refine.initializations import start_collision
    from bidex_refine.methods import get_method

    assert get_method("ours").init_config.start_pool > 1
    asset = load_object("box/000")
    sources = InitSources(model=load_checkpoint(ROOT / AFFORDANCE_CHECKPOINT)[0],
                          prior=load_prior_cached(ROOT / GRASP_PRIOR))  # fmt: skip
    run = prepare_run("ours", asset, EvalSettings(candidates=3), sources)
    assert run.pose.shape[0] == 3 and len(run.pairs) == 3 and len(run.first_hand) == 3
    # the same seed keeps the same three
    kept = start_collision(run.energy, run.pose, run.contact_idx).sum()
    raw = prepare_run("ours", asset, EvalSettings(candidates=3), sources)
    assert np.isclose(start_collision(raw.energy, raw.pose, raw.contact_idx).sum(), kept)
