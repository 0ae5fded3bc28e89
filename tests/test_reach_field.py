"""The arms' reachability field (bidex_arm_ik/reach_field.py) and the single-arm check it
learns (ReachabilityChecker.check_arm)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bidex.paths import ROOT
from bidex_arm_ik.reach_field import (
    REACH_FIELD,
    ReachField,
    ReachFieldConfig,
    ReachFieldError,
    build_field,
    sample_pairs,
    sample_palm_poses,
    top_down_rotation,
)
from bidex_arm_ik.reachability import ReachabilityChecker, pairs_reachable
from bidex_common.arm import DualArmLayout


@pytest.fixture(scope="module")
def checker():
    return ReachabilityChecker()


def _pose(pos, rot) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, pos
    return T


def test_check_arm_is_the_single_arm_part_of_the_bimanual_check(checker):
    # a palm-down grasp of an object at the table centre, one hand on each side
    right = _pose([0.55, -0.12, 0.15], top_down_rotation(0.0))
    left = _pose([0.55, 0.12, 0.15], top_down_rotation(0.0))
    both = checker.check_bimanual(right, left)
    assert both.reachable, both.reason
    for side, pose in (("right", right), ("left", left)):
        one = checker.check_arm(side, pose)
        assert one.reachable, one.reason
        for phase, q in both.q[side].items():
            np.testing.assert_allclose(one.q[side][phase], q)


def test_check_arm_names_why_a_pose_fails(checker):
    behind = checker.check_arm("right", _pose([-0.3, -0.35, 0.2], top_down_rotation(0.0)))
    assert not behind.reachable and "outside the workspace" in behind.reason
    far = checker.check_arm("right", _pose([1.1, 0.6, 0.3], top_down_rotation(0.0)))
    assert not far.reachable and "unreachable" in far.reason
    # palm up, just above the table: the arm must come from under the table top
    up = np.diag([1.0, -1.0, -1.0]) @ top_down_rotation(0.0)
    under = checker.check_arm("right", _pose([0.5, -0.2, 0.03], up))
    assert not under.reachable, "a palm-up hand 3 cm above the table cannot be reached"


def test_uniform_rotations_are_rotations():
    _, rot = sample_palm_poses(500, ReachFieldConfig(), np.random.default_rng(0))
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-9)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    # uniform: the mean rotation matrix tends to zero (a biased sampler keeps a direction)
    assert np.abs(rot.mean(0)).max() < 0.1


@pytest.fixture(scope="module")
def small_field(tmp_path_factory):
    cfg = ReachFieldConfig(samples_per_arm=1500, pair_samples=400, train_steps=300, hidden=64,
                           layers=2)  # fmt: skip
    field, fit, data = build_field(cfg, workers=1)
    path = field.save(tmp_path_factory.mktemp("reach") / "field.pt", field.meta)
    return field, fit, data, path


def test_a_small_field_beats_guessing_the_majority(small_field):
    _, fit, data, _ = small_field
    for side in fit.accuracy:
        majority = max(fit.reachable_share[side], 1 - fit.reachable_share[side])
        assert fit.accuracy[side] > majority, (side, fit.accuracy[side], majority)
        assert 0.05 < fit.reachable_share[side] < 0.95
    assert len(data["labels"]["right"]) == 1500
    # the pairs are made of poses each arm reaches alone, a grasp's span apart
    pos, _ = data["poses"]["pair"]
    assert pos.shape == (400, 2, 3) and len(data["labels"]["pair"]) == 400
    gap = np.linalg.norm(pos[:, 0] - pos[:, 1], axis=-1)
    assert gap.min() >= 0.1 and gap.max() <= 0.8
    assert 0.05 < fit.reachable_share["pair"] < 0.95, "some pairs collide, some do not"


def test_a_saved_field_loads_with_the_same_logits_and_refuses_another_arm(small_field, tmp_path):
    field, _, _, path = small_field
    loaded = ReachField.load(path)
    pos, rot = (torch.as_tensor(a, dtype=torch.float32) for a in
                sample_palm_poses(64, field.config, np.random.default_rng(1)))  # fmt: skip
    pos2, rot2 = pos.view(32, 2, 3), rot.view(32, 2, 3, 3)
    torch.testing.assert_close(loaded.logit(pos2, rot2), field.logit(pos2, rot2))
    with pytest.raises(ReachFieldError, match="another arm"):
        ReachField.load(path, layout=DualArmLayout(right_base_pos=(0.0, -0.4, 0.0)))
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a field")
    with pytest.raises(ReachFieldError, match="cannot read"):
        ReachField.load(bad)
    with pytest.raises(ReachFieldError, match="bidex train --model reach"):
        ReachField.load(tmp_path / "missing.pt")


def test_the_field_energy_has_a_finite_gradient(small_field):
    field = small_field[0]
    pos = torch.tensor([[[0.55, -0.12, 0.15], [0.55, 0.12, 0.15]]], requires_grad=True)
    rot = torch.as_tensor(np.broadcast_to(top_down_rotation(0.0), (1, 2, 3, 3)).copy(),
                          dtype=torch.float32)  # fmt: skip
    e = field.energy(pos, rot)
    assert e.shape == (1, 2) and (e >= 0).all()
    (grad,) = torch.autograd.grad(e.sum(), pos)
    assert torch.isfinite(grad).all()


def test_the_pair_head_agrees_with_the_bimanual_check_on_grasps_it_never_saw(checker):
    field = ReachField.load(ROOT / REACH_FIELD)
    rng = np.random.default_rng(54321)
    poses = {s: sample_palm_poses(3000, field.config, rng) for s in ("right", "left")}
    with torch.no_grad():
        alone = {s: field.logit(*(torch.as_tensor(a, dtype=torch.float32) for a in poses[s]),
                                side=h).numpy() > 3  # fmt: skip
                 for h, s in enumerate(("right", "left"))}
    pos, rot = sample_pairs(poses, alone, 200, field.config, rng)
    truth = pairs_reachable(pos, rot, checker)
    with torch.no_grad():
        pred = field.pair_logit(torch.as_tensor(pos, dtype=torch.float32),
                                torch.as_tensor(rot, dtype=torch.float32)).numpy() > 0
    agree = float((pred == truth).mean())
    assert agree >= 0.8, f"the pair head agrees with the bimanual check on {agree:.0%}"


def test_the_shipped_field_agrees_with_the_ik_check_on_fresh_poses(checker):
    field = ReachField.load(ROOT / REACH_FIELD)
    rng = np.random.default_rng(12345)  # not the build's seed: poses it never saw
    for h, side in enumerate(("right", "left")):
        pos, rot = sample_palm_poses(300, field.config, rng)
        truth = np.array([checker.check_arm(side, _pose(p, r)).reachable
                          for p, r in zip(pos, rot, strict=True)])  # fmt: skip
        with torch.no_grad():
            pred = field.logit(torch.as_tensor(pos, dtype=torch.float32),
                               torch.as_tensor(rot, dtype=torch.float32), side=h).numpy() > 0
        agree = float((pred == truth).mean())
        assert agree >= 0.9, f"{side} arm: the field agrees with IK on {agree:.0%} of poses"
