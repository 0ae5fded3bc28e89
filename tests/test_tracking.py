"""bidex_perception.tracking and the lifted-object rule of segment_object."""

from __future__ import annotations

import numpy as np
import pytest

from bidex_perception.cloud import PerceptionError, segment_object
from bidex_perception.tracking import CloudTracker, TrackingError


def _box_surface(n: int = 6000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.uniform(-1, 1, (n, 3))
    d /= np.abs(d).max(1, keepdims=True)
    return d * [0.15, 0.10, 0.12] + [0.55, 0.0, 0.12]


def test_the_tracker_follows_a_lift_through_partial_occlusion():
    ref = _box_surface()
    tracker = CloudTracker(ref)
    rng = np.random.default_rng(1)
    for k in range(1, 6):
        shift = np.array([0.0, 0.0, 0.03 * k])
        now = ref + shift
        seen = now[now[:, 0] < 0.62]  # a hand covers one end
        p = tracker.position(seen + rng.normal(0, 0.001, seen.shape))
        assert abs((p - tracker.start)[2] - shift[2]) < 0.005
        # the centroid of what is seen is off by centimetres along x; the registration much
        # less (flat faces along x leave it some slide)
        assert abs((p - tracker.start)[0]) < 0.5 * abs((seen.mean(0) - ref.mean(0))[0])


def test_the_tracker_says_when_it_lost_the_object():
    tracker = CloudTracker(_box_surface())
    far = _box_surface(seed=2) + [0.0, 0.6, 0.0]
    with pytest.raises(TrackingError, match="lost"):
        tracker.position(far)
    with pytest.raises(TrackingError, match="finite"):
        tracker.position(np.full((20, 3), np.nan))


def test_a_lifted_object_is_kept_only_near_where_it_was_seen():
    lifted = _box_surface() + [0.0, 0.0, 0.15]  # 15 cm up: nothing stands on the table
    with pytest.raises(PerceptionError, match="stands on the table"):
        segment_object(lifted)
    near = lifted.mean(0) - [0.0, 0.0, 0.05]
    kept = segment_object(lifted, near=near, near_radius=0.15)
    assert len(kept) > 0.9 * len(lifted)
    with pytest.raises(PerceptionError, match="last seen"):
        segment_object(lifted, near=near + [0.5, 0.0, 0.0], near_radius=0.15)
