"""Refining a sensed cloud into ranked base-frame grasps (bidex_refine/refine.py), without ROS.

Tiny budgets (20 steps, 4 candidates, coarse grids): the contract, not grasp quality."""

from __future__ import annotations

import numpy as np
import pytest
from grasp_fixtures import BOX_ON_TABLE, box_cloud_on_table

from bidex_common.arm import DEFAULT_LAYOUT
from bidex_refine.object_model import CloudGeometry
from bidex_refine.refine import RefineConfig, RefineError, assign_hands, refine_cloud

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CENTRE = BOX_ON_TABLE  # the 0.12 m high box resting on the table (z = 0)
SMALL = RefineConfig(steps=20, n_candidates=4, grid_resolution=40)



@pytest.fixture(scope="module")
def cloud():
    return box_cloud_on_table()


def _nearest(points, target):
    return points[np.argmin(np.linalg.norm(points - target, axis=1))]


@pytest.fixture(scope="module")
def keypoints(cloud):
    pts, _ = cloud
    return _nearest(pts, CENTRE + [0, 0.06, 0.01]), _nearest(pts, CENTRE + [0, -0.06, 0.01])


@pytest.fixture(scope="module")
def prior():
    """The shipped grasp prior (models/grasp_prior.npz) of ours' grasp-ready start."""
    from bidex.paths import ROOT
    from bidex_affordance.defaults import GRASP_PRIOR
    from bidex_refine.grasp_prior import load_prior_cached

    return load_prior_cached(ROOT / GRASP_PRIOR)


@pytest.fixture(scope="module")
def result(cloud, keypoints, prior):
    pts, nrm = cloud
    plus_y, minus_y = keypoints
    return refine_cloud(pts, nrm, [plus_y], [minus_y], SMALL, prior=prior)


def test_the_grasp_ready_start_needs_the_prior_and_the_ray_start_does_not(cloud, keypoints):
    from dataclasses import replace

    pts, nrm = cloud
    plus_y, minus_y = keypoints
    with pytest.raises(RefineError, match="grasp prior"):
        refine_cloud(pts, nrm, [plus_y], [minus_y], SMALL)
    res = refine_cloud(pts, nrm, [plus_y], [minus_y], replace(SMALL, method="ours-ray", steps=2))
    assert res.method == "ours-ray" and len(res) == 4


def test_refine_returns_ranked_base_frame_grasps_with_finite_energies(result):
    assert len(result) == 4 and result.n_candidates == 4
    assert result.grasps.frame == "base" and result.method == "ours" and result.steps == 20
    assert np.isfinite(result.energy).all() and (np.diff(result.energy) >= 0).all()
    np.testing.assert_allclose(result.score, 1 / (1 + result.energy))
    assert result.grasps.problems() == [None] * 4
    assert set(result.terms) >= {"dis", "pen", "fc", "hand_hand", "table"}
    assert all(v.shape == (4, 2) for v in result.terms.values())
    # the energies are the optimiser's weighted sums of those terms, table included
    assert (result.terms["table"] >= 0).all()
    pos = result.grasps.wrist_pos  # [B, 2, 3] (right, left), base frame
    assert (np.linalg.norm(pos - CENTRE, axis=-1) < 0.3).all()
    assert set(result.timings) == {"grid_s", "optimize_s", "total_s"}


def test_nearest_arm_gives_each_keypoint_to_the_nearer_arm(result, cloud, keypoints):
    from dataclasses import replace

    # first keypoint on the +y face: the left arm's base is at y = +0.35
    assert (result.grasps.first_hand == 1).all()
    # where each hand then sits: the ray start puts each wrist on its keypoint's side (a
    # retrieved grasp may wrap a corner, its wrist past the centre, so ours is not used here)
    pts, nrm = cloud
    plus_y, minus_y = keypoints
    ray = refine_cloud(pts, nrm, [plus_y], [minus_y], replace(SMALL, method="ours-ray"))
    assert (ray.grasps.first_hand == 1).all()
    pos = ray.grasps.wrist_pos
    assert (pos[:, 0, 1] < 0).all() and (pos[:, 1, 1] > 0).all()


def test_assign_hands_modes():
    a, b = np.array([[0.5, 0.1, 0.1]]), np.array([[0.5, -0.1, 0.1]])
    kp, first = assign_hands(a, b, "nearest_arm", DEFAULT_LAYOUT)
    assert first.tolist() == [1]
    np.testing.assert_array_equal(kp[0], [b[0], a[0]])  # (right, left)
    kp, first = assign_hands(b, a, "nearest_arm")
    assert first.tolist() == [0]
    np.testing.assert_array_equal(kp[0], [b[0], a[0]])
    kp, first = assign_hands(a, b, "first_right")
    assert first.tolist() == [0]
    np.testing.assert_array_equal(kp[0], [a[0], b[0]])
    kp, first = assign_hands(a, b, "first_left")
    assert first.tolist() == [1]
    np.testing.assert_array_equal(kp[0], [b[0], a[0]])


def test_keypoint_pairs_are_cycled_and_results_truncated(cloud, keypoints, prior):
    pts, nrm = cloud
    plus_y, minus_y = keypoints
    cfg = RefineConfig(steps=2, n_candidates=3, grid_resolution=24,
                       hand_assignment="first_right", max_grasps=2)  # fmt: skip
    geo = CloudGeometry.build(pts, nrm)
    res = refine_cloud(None, None, [plus_y, minus_y], [minus_y, plus_y], cfg, geometry=geo,
                       prior=prior)  # fmt: skip
    assert len(res) == 2 and res.n_candidates == 3
    assert (res.grasps.first_hand == 0).all()


def test_random_init_baseline_runs_on_the_cloud_hull(cloud):
    pts, nrm = cloud
    cfg = RefineConfig(method="bimangrasp", steps=5, n_candidates=2, grid_resolution=24,
                       table_height=None)  # fmt: skip
    res = refine_cloud(pts, nrm, config=cfg)
    assert len(res) == 2 and res.method == "bimangrasp" and "table" not in res.terms
    assert np.isfinite(res.energy).all()


def test_object_frame_clouds_need_an_explicit_hand_assignment(cloud, keypoints, prior):
    pts, nrm = cloud
    kp1, kp2 = keypoints
    with pytest.raises(RefineError, match="base frame"):
        refine_cloud(pts, nrm, [kp1], [kp2], SMALL, frame="object", prior=prior)
    cfg = RefineConfig(steps=1, n_candidates=1, grid_resolution=16, hand_assignment="first_left")
    res = refine_cloud(pts - CENTRE, nrm, [kp1 - CENTRE], [kp2 - CENTRE], cfg, frame="object",
                       prior=prior)  # fmt: skip
    assert res.grasps.frame == "object"
    with pytest.raises(RefineError, match="frame must be one of"):
        refine_cloud(pts, nrm, [kp1], [kp2], cfg, frame="camera")


@pytest.mark.parametrize("kwargs, words", [
    ({"config": RefineConfig(method="nope")}, "unknown method 'nope'"),
    ({"config": RefineConfig(method="ddpm")}, "grasp prior"),
    ({"first": [], "second": []}, "needs matching first and second keypoints"),
    ({"second": []}, "got 1 and 0"),
    ({"first": [[0.55, 0.6, 0.06]]}, "first keypoint 0 is 0.5"),
    ({"first": [[np.nan, 0.0, 0.0]]}, "NaN or inf"),
    ({"points": np.zeros((3, 3))}, "bad cloud"),
])  # fmt: skip
def test_bad_requests_are_refine_errors(cloud, keypoints, prior, kwargs, words):
    pts, nrm = cloud
    args = {"points": pts, "normals": nrm, "first": [keypoints[0]], "second": [keypoints[1]],
            "config": SMALL}  # fmt: skip
    args.update(kwargs)
    if "points" in kwargs:
        args["normals"] = None
    with pytest.raises(RefineError, match=words.replace("(", r"\(")):
        refine_cloud(args["points"], args["normals"], args["first"], args["second"],
                     args["config"], prior=prior)  # fmt: skip


def test_bad_configs_are_refine_errors():
    with pytest.raises(RefineError, match="hand_assignment"):
        RefineConfig(hand_assignment="random")
    with pytest.raises(RefineError, match="n_candidates"):
        RefineConfig(n_candidates=0)
    with pytest.raises(RefineError, match="steps"):
        RefineConfig(steps=-1)


def test_a_start_pool_refines_the_candidates_from_more_pairs(cloud, keypoints, prior):
    from bidex_refine.methods import METHODS

    pts, nrm = cloud
    plus_y, minus_y = keypoints
    assert METHODS["ours"].init_config.start_pool > 1
    cfg = RefineConfig(steps=2, n_candidates=2, grid_resolution=24, hand_assignment="by_y")
    res = refine_cloud(pts, nrm, [plus_y] * 5, [minus_y] * 5, cfg, prior=prior,
                       frame="object")  # fmt: skip
    assert res.n_candidates == 2 and len(res) == 2
