"""Heatmap metrics (3D AffordanceNet protocol): hand-made cases and brute-force references."""

import math

import numpy as np
import pytest

from bidex_affordance.metrics import (
    IOU_THRESHOLDS,
    aggregate,
    average_precision,
    heatmap_metrics,
    held_out_agreement,
    object_bootstrap_ci,
    roc_auc,
    second_neighbour_agreement,
    split_half_agreement,
    topk_iou,
)


def _gaussian_target(n=400, centre=37, sigma=6.0):
    i = np.arange(n)
    return np.exp(-((i - centre) ** 2) / (2 * sigma**2))


def _brute_auc(s, y):
    pos, neg = s[y], s[~y]
    diff = pos[:, None] - neg[None, :]
    return float(((diff > 0) + 0.5 * (diff == 0)).mean())


def _brute_ap(s, y):
    """sum over distinct thresholds (descending) of (R_n - R_{n-1}) * P_n."""
    ap, prev_r = 0.0, 0.0
    for thr in np.unique(s)[::-1]:
        sel = s >= thr
        tp = np.sum(sel & y)
        p, r = tp / sel.sum(), tp / y.sum()
        ap += (r - prev_r) * p
        prev_r = r
    return ap


def test_perfect_prediction():
    t = _gaussian_target()
    m = heatmap_metrics(t, t)
    assert m["ap"] == pytest.approx(1.0) and m["auc"] == pytest.approx(1.0)
    assert m["iou1"] == 1.0 and m["iou5"] == 1.0 and m["mse"] == 0.0
    # binary perfect prediction: every threshold in (0, 1] recovers the positives exactly;
    # t = 0 selects all points (IoU = positive fraction)
    y = (t >= 0.5).astype(float)
    mb = heatmap_metrics(y, t)
    frac = y.mean()
    assert mb["ap"] == 1.0 and mb["auc"] == 1.0
    assert mb["aiou"] == pytest.approx((19 + frac) / 20)


def test_inverted_prediction_is_bad():
    t = _gaussian_target()
    m = heatmap_metrics(1.0 - t, t)
    assert m["auc"] == pytest.approx(0.0)
    assert m["ap"] < 0.1
    assert m["iou1"] == 0.0 and m["iou5"] == 0.0
    assert m["mse"] > 0.5


def test_constant_prediction():
    t = _gaussian_target()
    y = t >= 0.5
    m = heatmap_metrics(np.full_like(t, 0.3), t)
    assert m["auc"] == pytest.approx(0.5)
    assert m["ap"] == pytest.approx(y.mean())  # one threshold: precision = prevalence
    n_low = int(np.sum(IOU_THRESHOLDS <= 0.3))  # thresholds that select every point
    assert n_low == 6
    assert m["aiou"] == pytest.approx(n_low / 20 * y.mean())
    assert m["mse"] == pytest.approx(np.mean((0.3 - t) ** 2))


def test_hand_computed_ap_auc():
    s = np.array([0.9, 0.8, 0.7, 0.6])
    y = np.array([1, 0, 1, 0], dtype=bool)
    assert average_precision(s, y) == pytest.approx(0.5 * 1.0 + 0.5 * 2 / 3)
    assert roc_auc(s, y) == pytest.approx(0.75)


def test_against_brute_force_with_ties():
    rng = np.random.default_rng(0)
    for _ in range(5):
        s = np.round(rng.random(300), 1)  # many ties
        y = rng.random(300) < 0.2
        assert average_precision(s, y) == pytest.approx(_brute_ap(s, y))
        assert roc_auc(s, y) == pytest.approx(_brute_auc(s, y))


def test_no_positives_gives_nan():
    t = _gaussian_target() * 0.4  # max 0.4 < 0.5
    m = heatmap_metrics(t, t)
    assert math.isnan(m["ap"]) and math.isnan(m["auc"]) and math.isnan(m["aiou"])
    assert m["mse"] == 0.0 and m["iou1"] == 1.0  # top-k of a non-constant target is defined
    m0 = heatmap_metrics(np.random.default_rng(1).random(50), np.zeros(50))
    assert math.isnan(m0["iou1"]) and math.isnan(m0["iou5"])  # constant target: no top-k


def test_all_positive():
    t = np.ones(20)
    m = heatmap_metrics(np.linspace(0, 1, 20), t)
    assert m["ap"] == 1.0 and math.isnan(m["auc"])


def test_topk_iou_hand_made():
    n = 100
    t = np.zeros(n)
    t[[3, 10, 20, 30, 40]] = [1.0, 0.9, 0.8, 0.7, 0.6]
    p = np.zeros(n)
    p[[3, 10, 20, 50, 60]] = [0.9, 0.8, 0.7, 0.6, 0.5]
    assert topk_iou(p, t, 1) == 1.0  # top-1: index 3 both
    assert topk_iou(p, t, 5) == pytest.approx(3 / 7)
    p2 = np.zeros(n)
    p2[99] = 1.0
    assert topk_iou(p2, t, 1) == 0.0


def test_input_validation():
    with pytest.raises(ValueError, match="equal length"):
        heatmap_metrics(np.zeros(3), np.zeros(4))
    with pytest.raises(ValueError, match="finite"):
        heatmap_metrics(np.array([0.1, np.nan]), np.array([0.0, 1.0]))
    with pytest.raises(ValueError, match="empty"):
        heatmap_metrics(np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="1-D"):
        heatmap_metrics(np.zeros((2, 2)), np.zeros((2, 2)))


def test_aggregate_nanmean_and_counts():
    rows = [{"ap": 1.0, "mse": 0.1}, {"ap": math.nan, "mse": 0.3}, {"ap": 0.5, "mse": 0.2}]
    out = aggregate(rows)
    assert out["ap"] == pytest.approx(0.75) and out["mse"] == pytest.approx(0.2)
    assert out["count"] == 3 and out["count_ap"] == 2 and "count_mse" not in out
    allnan = aggregate([{"ap": math.nan}, {"ap": math.nan}])
    assert math.isnan(allnan["ap"]) and allnan["count_ap"] == 0
    assert aggregate([]) == {"count": 0}


def test_split_half_agreement_of_consistent_and_of_scattered_labels():
    gen = np.random.default_rng(0)
    points = gen.normal(size=(2000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)  # a unit sphere
    # every grasp at the same two points: both halves give one map, AP 1
    same = split_half_agreement(points, np.tile([[3, 700]], (10, 1)), 0.1)
    assert same["ap"] == pytest.approx(1.0) and same["grasps_per_half"] == 5
    # grasps scattered anywhere: the halves disagree, AP far below 1 (near chance)
    scattered = split_half_agreement(points, gen.integers(0, 2000, (10, 2)), 0.1)
    assert scattered["ap"] < 0.6 and scattered["ap"] < scattered["chance_ap"] + 0.25
    assert split_half_agreement(points, np.array([[1, 2], [3, 4], [5, 6]]), 0.1) is None


def test_split_half_agreement_rises_with_the_grasps_per_half():
    """Grasps spread over a few regions: small halves miss some regions, large ones do not."""
    gen = np.random.default_rng(1)
    points = gen.normal(size=(2000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    centres = points[[0, 500, 1000, 1500, 1800]]
    near = [np.flatnonzero(np.linalg.norm(points - c, axis=1) < 0.1) for c in centres]
    keypoints = np.array([[gen.choice(near[gen.integers(5)]), gen.choice(near[gen.integers(5)])]
                          for _ in range(80)])  # fmt: skip
    curve = [split_half_agreement(points, keypoints, 0.1, repeats=32, per_half=k)["ap"]
             for k in (2, 10, 40)]  # fmt: skip
    assert curve[0] < curve[1] < curve[2] and curve[2] > 0.7, curve
    assert split_half_agreement(points, keypoints, 0.1, per_half=3)["grasps_per_half"] == 3
    assert split_half_agreement(points, keypoints, 0.1, per_half=41) is None  # 80 < 2 x 41
    with pytest.raises(ValueError, match="per_half must be >= 2"):
        split_half_agreement(points, keypoints, 0.1, per_half=1)
    # the rest of the grasps predict a k-grasp target better than k other grasps do
    for k in (2, 10):
        rest = held_out_agreement(points, keypoints, 0.1, k, repeats=32)
        half = split_half_agreement(points, keypoints, 0.1, repeats=32, per_half=k)
        assert rest["ap"] > half["ap"] and rest["predictor_grasps"] == 80 - k
    assert held_out_agreement(points, keypoints, 0.1, 41) is None
    with pytest.raises(ValueError, match="target_grasps must be >= 2"):
        held_out_agreement(points, keypoints, 0.1, 1)


def test_second_neighbour_agreement_of_fixed_and_of_ambiguous_partners():
    gen = np.random.default_rng(0)
    points = gen.normal(size=(2000, 3))
    points /= np.linalg.norm(points, axis=1, keepdims=True)
    # the partner of a first contact is always the same point: the neighbours predict it
    fixed = second_neighbour_agreement(points, np.tile([[3, 700]], (6, 1)), 0.1)
    assert fixed["ap"] == pytest.approx(1.0) and fixed["coverage"] == 1.0
    assert fixed["count"] == 12  # both orders of every grasp
    # one first contact, partners anywhere: the neighbours' partners miss this pair's
    scattered = np.c_[np.full(12, 3), gen.integers(0, 2000, 12)]
    ambiguous = second_neighbour_agreement(points, scattered, 0.1)
    assert ambiguous["ap"] < 0.5
    # a single grasp, or first contacts far apart, leaves no neighbour
    assert second_neighbour_agreement(points, np.array([[3, 700]]), 0.1) is None
    far = np.argsort(points[:, 0])[[0, -1]]  # the two ends of the sphere along x
    assert second_neighbour_agreement(points, np.array([[far[0], 5], [far[1], 6]]), 0.1) is None


def test_object_bootstrap_ci_resamples_objects_not_rows():
    # two objects: one with many rows at 1.0, one with a single row at 0.0
    rows = [{"object_id": "a", "ap": 1.0}] * 9 + [{"object_id": "b", "ap": 0.0}]
    lo, hi = object_bootstrap_ci(rows, n_boot=4000)
    # the pooled mean is 0.9; resampling objects gives means 0.0 (b, b), 0.9 (a, b), 1.0
    assert lo == pytest.approx(0.0) and hi == pytest.approx(1.0)
    # objects that agree give a tight interval around their mean; NaN values drop out
    same = [{"object_id": str(k % 5), "ap": 0.5 + 0.01 * (k % 2)} for k in range(40)]
    lo, hi = object_bootstrap_ci(same + [{"object_id": "x", "ap": math.nan}])
    assert 0.5 <= lo <= hi <= 0.51
    assert object_bootstrap_ci([{"object_id": "a", "ap": 0.3}] * 4) is None
    # it is seeded: the same rows give the same interval
    spread = [{"object_id": str(k), "ap": k / 10} for k in range(10)]
    assert object_bootstrap_ci(spread) == object_bootstrap_ci(spread)
    lo, hi = object_bootstrap_ci(spread)
    assert lo < 0.45 < hi and hi - lo < 0.45
