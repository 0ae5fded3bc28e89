"""The arms inside refinement (bidex_refine/reach.py): the reach term, ranked starts, and
ours-reach through refine_cloud and the pipeline's pair count."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from grasp_fixtures import BOX_ON_TABLE, box_cloud_on_table

from bidex.paths import ROOT
from bidex.pipeline import keypoint_oversample
from bidex_arm_ik.reach_field import REACH_FIELD, load_field_cached
from bidex_refine.energy import GraspEnergy
from bidex_refine.hand_pair import HandPair
from bidex_refine.methods import METHODS, get_method, method_fingerprint
from bidex_refine.object_model import CloudGeometry, ObjectModel
from bidex_refine.reach import ReachAwareEnergy, ReachConfig, rank_starts, start_reach_energy
from bidex_refine.refine import RefineConfig, RefineError, refine_cloud

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CENTRE = BOX_ON_TABLE


@pytest.fixture(scope="module")
def field():
    return load_field_cached(ROOT / REACH_FIELD)


@pytest.fixture(scope="module")
def prior():
    from bidex_affordance.defaults import GRASP_PRIOR
    from bidex_refine.grasp_prior import load_prior_cached

    return load_prior_cached(ROOT / GRASP_PRIOR)


@pytest.fixture(scope="module")
def cloud():
    return box_cloud_on_table()


def test_rank_starts_takes_each_option_once_before_any_twice_lowest_energy_first():
    energy = np.array([5.0, 1.0, 3.0, 0.5, 2.0, 0.1])
    option = np.array([0, 1, 2, 0, 1, 2])  # starts 3-5 repeat options 0-2
    np.testing.assert_array_equal(rank_starts(energy, option, 3), [1, 2, 0])
    np.testing.assert_array_equal(rank_starts(energy, option, 5), [1, 2, 0, 5, 3])
    assert rank_starts(np.array([np.nan, 1.0]), np.array([0, 1]), 1).tolist() == [1]
    with pytest.raises(ValueError):
        rank_starts(energy, option, 7)


def test_reach_config_is_checked():
    with pytest.raises(ValueError):
        ReachConfig(weight=-1)
    with pytest.raises(ValueError):
        ReachConfig(oversample=0)


def test_methods_without_the_arms_keep_their_fingerprint():
    # records of object-frame methods stay valid: the reach field is left out of their hash
    from dataclasses import asdict

    ours = METHODS["ours"]
    assert ours.reach is None and "reach" not in str(asdict(ours)["init_config"])
    reach = METHODS["ours-reach"]
    assert method_fingerprint(reach) != method_fingerprint(ours)
    same = get_method("ours", reach=ReachConfig(), init_config=reach.init_config)
    assert method_fingerprint(same) == method_fingerprint(reach)


def test_the_reach_term_joins_the_energy_with_a_gradient(field, cloud):
    pts, nrm = cloud
    obj = ObjectModel.from_geometry(CloudGeometry.build(pts, nrm, support_z=0.0), 32, 0.05)
    hands = HandPair()
    base = GraspEnergy(obj, get_method("ours").energy, hands)
    energy = ReachAwareEnergy(base, field, 2.0)
    rng = np.random.default_rng(0)
    pos = torch.as_tensor(CENTRE + rng.normal(0, 0.1, (3, 2, 3)), dtype=torch.float32)
    rot = torch.as_tensor(np.broadcast_to(np.eye(3), (3, 2, 3, 3)).copy(), dtype=torch.float32)
    q = (hands.lower + hands.upper).expand(3, 2, -1) / 2
    pose = HandPair.pack(pos, rot, q).requires_grad_(True)
    idx = torch.zeros(3, 2, 4, dtype=torch.long)
    terms = energy.terms(pose, idx)
    assert set(terms) == set(base.terms(pose, idx)) | {"reach"}
    rest = {k: v for k, v in terms.items() if k != "reach"}
    torch.testing.assert_close(energy.weighted(terms), base.weighted(rest) + 2.0 * terms["reach"])
    (grad,) = torch.autograd.grad(energy(pose, idx).sum(), pose)
    assert torch.isfinite(grad).all()


def test_ours_reach_needs_the_field_and_a_base_frame_cloud(cloud, prior):
    pts, nrm = cloud
    cfg = RefineConfig(method="ours-reach", steps=1, n_candidates=2, grid_resolution=24)
    kp = [pts[0]], [pts[-1]]
    with pytest.raises(RefineError, match="reachability field"):
        refine_cloud(pts, nrm, *kp, cfg, prior=prior)
    with pytest.raises(RefineError, match="base frame"):
        refine_cloud(pts, nrm, *kp, cfg, frame="object", prior=prior, reach_field=object())


def test_ours_reach_starts_are_more_reachable_than_ours_on_the_same_keypoints(cloud, prior,
                                                                              field):  # fmt: skip
    pts, nrm = cloud
    rng = np.random.default_rng(3)
    first, second = pts[rng.choice(len(pts), 16)], pts[rng.choice(len(pts), 16)]
    out = {}
    for method in ("ours", "ours-reach"):
        res = refine_cloud(pts, nrm, first, second,
                           RefineConfig(method=method, steps=0, n_candidates=8,
                                        grid_resolution=32),
                           prior=prior, reach_field=field)  # fmt: skip
        assert len(res) == 8
        out[method] = start_reach_energy(field, res.grasps.wrist_pos, res.grasps.wrist_rot)
    assert out["ours-reach"].mean() < out["ours"].mean(), out


def test_the_pipeline_asks_reach_methods_for_more_pairs():
    assert keypoint_oversample("ours-reach") == METHODS["ours-reach"].reach.oversample > 1
    assert keypoint_oversample("ours") == METHODS["ours"].init_config.start_pool
    assert keypoint_oversample("ours-ray") == 1
    assert keypoint_oversample("no-such-method") == 1
