"""Heatmap metrics per object (the 3D AffordanceNet protocol; paper Table II).

For one object, ``pred`` are the predicted per-point scores in [0, 1] and ``target`` the soft
ground-truth heatmap; the ground truth is binarised at ``target >= 0.5``.

* ``ap``: average precision of the scores (step-wise, as ``sklearn.metrics.
  average_precision_score``: sum over distinct score thresholds of (R_n - R_{n-1}) P_n).
* ``auc``: ROC AUC (Mann-Whitney U with average ranks for tied scores).
* ``aiou``: mean IoU of ``pred >= t`` against the binarised target over 20 thresholds
  ``t = linspace(0, 1, 20)``.
* ``mse``: mean squared error against the soft target.
* ``chance_ap``: the fraction of positive points, the expected AP of scores that carry no
  information (a map is only informative as far as its ``ap`` exceeds this).
* ``iou1``, ``iou5`` (the paper's IoU@k%): the top-k% points of the prediction and the top-k%
  points of the target (k% of N, at least one point; ties broken by the lower index), IoU.

Degenerate cases, explicitly: with no positive point (``target.max() < 0.5``) ``ap``, ``auc``
and ``aiou`` are NaN (as the 3D AffordanceNet evaluation does); with no negative point
``auc`` is NaN (``ap`` is 1 and ``aiou`` is defined). A constant target has no top-k%, so
``iou1``/``iou5`` are NaN then. ``aggregate`` averages with ``nanmean``, so such objects drop
out of the affected means only.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Sequence

import numpy as np

THRESHOLD = 0.5
IOU_THRESHOLDS = np.linspace(0.0, 1.0, 20)
TOPK_PERCENTS = (1, 5)


def _check(pred, target) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(pred, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    if p.ndim != 1 or t.ndim != 1 or p.shape != t.shape:
        raise ValueError(f"pred and target must be 1-D arrays of equal length, got {p.shape} "
                         f"and {t.shape}")
    if p.size == 0:
        raise ValueError("pred and target are empty")
    if not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise ValueError("pred and target must be finite (found NaN or inf)")
    return p, t


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float:
    """AP of ``scores`` for boolean ``labels``; NaN without positives."""
    y = np.asarray(labels, dtype=bool)
    npos = int(y.sum())
    if npos == 0:
        return math.nan
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    s, y = np.asarray(scores, dtype=np.float64)[order], y[order]
    # last position of each distinct score: the thresholds
    ends = np.r_[np.flatnonzero(np.diff(s) != 0), s.size - 1]
    tps = np.cumsum(y)[ends].astype(np.float64)
    precision = tps / (ends + 1)
    recall = tps / npos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def _average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks with ties given their average rank."""
    order = np.argsort(x, kind="stable")
    xs = x[order]
    starts = np.r_[0, np.flatnonzero(np.diff(xs) != 0) + 1]
    ends = np.r_[starts[1:], xs.size]
    avg = (starts + ends + 1) / 2.0  # mean of 1-based ranks starts+1 .. ends
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = np.repeat(avg, ends - starts)
    return ranks


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC AUC; NaN unless there are both positives and negatives."""
    y = np.asarray(labels, dtype=bool)
    npos, nneg = int(y.sum()), int((~y).sum())
    if npos == 0 or nneg == 0:
        return math.nan
    ranks = _average_ranks(np.asarray(scores, dtype=np.float64))
    return float((ranks[y].sum() - npos * (npos + 1) / 2.0) / (npos * nneg))


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else math.nan


def _topk_mask(x: np.ndarray, percent: float) -> np.ndarray:
    k = max(1, int(round(x.size * percent / 100.0)))
    mask = np.zeros(x.size, dtype=bool)
    mask[np.argsort(-x, kind="stable")[:k]] = True
    return mask


def topk_iou(pred: np.ndarray, target: np.ndarray, percent: float) -> float:
    """IoU of the top-``percent``% points of pred and of target; NaN for a constant target."""
    p, t = _check(pred, target)
    if t.max() == t.min():
        return math.nan
    return _iou(_topk_mask(p, percent), _topk_mask(t, percent))


def heatmap_metrics(pred: np.ndarray, target: np.ndarray, threshold: float = THRESHOLD) -> dict:
    """ap, auc, aiou, mse, iou1, iou5 of one object's predicted heatmap (see module doc)."""
    p, t = _check(pred, target)
    y = t >= threshold
    if y.any():
        aiou = float(np.mean([_iou(p >= thr, y) for thr in IOU_THRESHOLDS]))
    else:
        aiou = math.nan
    out = {
        "ap": average_precision(p, y),
        "auc": roc_auc(p, y),
        "aiou": aiou,
        "mse": float(np.mean((p - t) ** 2)),
        "chance_ap": float(y.mean()),
    }
    for k in TOPK_PERCENTS:
        out[f"iou{k}"] = topk_iou(p, t, k)
    return out


def aggregate(results: Iterable[dict], keys: Sequence[str] | None = None) -> dict:
    """Means over objects (``nanmean``: NaN entries are skipped; all-NaN -> NaN).

    Numeric keys of the first dict (or ``keys``) are averaged; ``count`` is the number of
    dicts and ``count_<key>`` the number of finite values behind each mean when it differs.
    """
    rows = list(results)
    out: dict = {"count": len(rows)}
    if not rows:
        return out
    if keys is None:
        keys = [k for k, v in rows[0].items() if isinstance(v, int | float | np.number)
                and not isinstance(v, bool)]
    for k in keys:
        vals = np.array([float(r.get(k, math.nan)) for r in rows], dtype=np.float64)
        finite = int(np.isfinite(vals).sum())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=RuntimeWarning)  # all-NaN slice
            out[k] = float(np.nanmean(vals)) if finite else math.nan
        if finite != len(rows):
            out[f"count_{k}"] = finite
    return out


def object_bootstrap_ci(rows: Sequence[dict], key: str = "ap", n_boot: int = 2000,
                        level: float = 0.95, seed: int = 0) -> tuple[float, float] | None:
    """Percentile interval of the mean of ``key`` over ``rows`` when whole objects are
    resampled (rows carry ``object_id``; the rows of one object are not independent, so
    objects, not rows, are the unit). The statistic is the same pooled mean as ``aggregate``
    takes (NaN values dropped). None with fewer than two objects."""
    vals = np.array([float(r.get(key, math.nan)) for r in rows], dtype=np.float64)
    ids = np.array([str(r["object_id"]) for r in rows])
    keep = np.isfinite(vals)
    objects, cluster = np.unique(ids[keep], return_inverse=True)
    if len(objects) < 2:
        return None
    sums = np.bincount(cluster, weights=vals[keep], minlength=len(objects))
    counts = np.bincount(cluster, minlength=len(objects)).astype(np.float64)
    draws = np.random.default_rng(seed).integers(0, len(objects), (n_boot, len(objects)))
    means = sums[draws].sum(1) / counts[draws].sum(1)
    alpha = (1.0 - level) / 2
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def split_half_agreement(points: np.ndarray, keypoints: np.ndarray, sigma: float,
                         repeats: int = 8, seed: int = 0, per_half: int | None = None
                         ) -> dict | None:  # fmt: skip
    """How far an object's first-hand target reproduces itself: its valid grasps (keypoint
    index pairs [G, 2]) split at random into two disjoint halves, the multi-centre map of one
    half scored (:func:`heatmap_metrics`) against the map of the other, averaged over
    ``repeats`` splits; None below 4 grasps. It says how much an object's first-hand target
    depends on which grasps were sampled: a reference for the ``first`` row of Table II, not
    a ceiling, since each half is a noisier density than the full target the model is scored
    against (a model pooling many objects can agree with the full target better).

    ``per_half``: halves of exactly that many grasps (>= 2; None when the object has fewer
    than twice as many), so objects with different numbers of grasps can be compared. With
    one seed the halves of different ``per_half`` are drawn from the same permutations."""
    keypoints = np.asarray(keypoints).reshape(-1, 2)
    if per_half is not None and per_half < 2:
        raise ValueError(f"per_half must be >= 2, got {per_half}")
    half = len(keypoints) // 2 if per_half is None else per_half
    if half < 2 or len(keypoints) < 2 * half:
        return None
    scores = _target_agreement(points, keypoints, sigma, half, half, repeats, seed)
    return {**aggregate(scores), "count": 1, "grasps_per_half": half}


def held_out_agreement(points: np.ndarray, keypoints: np.ndarray, sigma: float,
                       target_grasps: int, repeats: int = 8, seed: int = 0) -> dict | None:
    """The first-hand target of ``target_grasps`` random valid grasps of an object, scored
    against as a prediction: the target of all its *other* grasps (keypoint index pairs
    [G, 2]); None when G < 2 x target_grasps. With many other grasps the prediction is close
    to the object's grasp density itself, so this approximates what a model that knew that
    density could score against a target of ``target_grasps`` grasps (an estimate of the
    ceiling that sampling noise in the target puts on the ``first`` row of Table II)."""
    keypoints = np.asarray(keypoints).reshape(-1, 2)
    if target_grasps < 2:
        raise ValueError(f"target_grasps must be >= 2, got {target_grasps}")
    if len(keypoints) < 2 * target_grasps:
        return None
    rest = len(keypoints) - target_grasps
    scores = _target_agreement(points, keypoints, sigma, target_grasps, rest, repeats, seed)
    return {**aggregate(scores), "count": 1, "target_grasps": target_grasps,
            "predictor_grasps": rest}  # fmt: skip


def _target_agreement(points: np.ndarray, keypoints: np.ndarray, sigma: float, n_target: int,
                      n_pred: int, repeats: int, seed: int) -> list[dict]:  # fmt: skip
    """heatmap_metrics of the first-hand target of n_pred random grasps (the prediction)
    against that of n_target others, once per random split."""
    from bidex_affordance.labels import first_hand_target

    rng = np.random.default_rng(seed)
    scores = []
    for _ in range(repeats):
        order = rng.permutation(len(keypoints))
        pred = keypoints[order[:n_pred]]
        target = keypoints[order[n_pred:n_pred + n_target]]
        scores.append(heatmap_metrics(first_hand_target(points, pred, sigma),
                                      first_hand_target(points, target, sigma)))  # fmt: skip
    return scores


def second_neighbour_agreement(points: np.ndarray, keypoints: np.ndarray, sigma: float,
                               radius: float = 1.0, return_rows: bool = False
                               ) -> dict | None:  # fmt: skip
    """How far a first contact fixes its partner in the labels themselves. Every valid grasp
    (keypoint index pairs [G, 2]) gives two ordered (first, second) pairs, as in training.
    For each pair, the *other* grasps' pairs whose first keypoint lies within
    ``radius * sigma`` of its own are its neighbours; the multi-centre map of the neighbours'
    second keypoints is scored (:func:`heatmap_metrics`) against the pair's own second-hand
    map. A model conditioned on that first keypoint sees the same evidence, so this reads as
    a reference for the ``second_gt`` row of Table II: where nearby first contacts were
    completed by second hands in different places, no conditional map can pick the one the
    pair used. Means over the pairs that have a neighbour (``count``); ``coverage`` = their
    share of all pairs; ``rows``, with ``return_rows``, the per-pair scores; None when no
    pair has one."""
    from bidex_affordance.labels import gaussian_heatmap, ordered_pairs

    first, second, _ = ordered_pairs(keypoints)
    grasp = np.repeat(np.arange(len(first) // 2), 2)  # both orders of a grasp are adjacent
    xyz = np.asarray(points)[first]
    near = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1) <= radius * sigma
    near &= grasp[:, None] != grasp[None]  # the pair's own grasp (either order) is no evidence
    scores = []
    for i in np.flatnonzero(near.any(axis=1)):
        pred = gaussian_heatmap(points, points[second[near[i]]], sigma)
        scores.append(heatmap_metrics(pred, gaussian_heatmap(points, points[second[i]], sigma)))
    if not scores:
        return None
    out = {**aggregate(scores), "coverage": len(scores) / len(first)}
    return out | {"rows": scores} if return_rows else out
