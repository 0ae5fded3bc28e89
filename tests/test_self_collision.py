"""Finger-finger penetration from capsule axes matches MuJoCo's own capsule distances."""

import itertools

import mujoco
import numpy as np
import torch

from bidex_common.hand import finger_group, finger_joint_limits, hand_model
from bidex_common.hand_kinematics import hand_kinematics
from bidex_refine.self_collision import FingerCollision, segment_distance


def test_segment_distance_on_known_cases():
    z = torch.zeros(3)
    x = torch.tensor([1.0, 0, 0])
    cases = [  # (a0, a1, b0, b1, distance)
        (z, x, torch.tensor([0.5, 1.0, 0]), torch.tensor([0.5, 2.0, 0]), 1.0),  # T, apart
        (z, x, torch.tensor([0.5, -1.0, 0.3]), torch.tensor([0.5, 1.0, 0.3]), 0.3),  # crossing
        (z, x, torch.tensor([2.0, 0, 0]), torch.tensor([3.0, 0, 0]), 1.0),  # collinear
        (z, x, torch.tensor([0.0, 0.2, 0]), torch.tensor([1.0, 0.2, 0]), 0.2),  # parallel
    ]
    for a0, a1, b0, b1, want in cases:
        got = segment_distance(a0, a1, b0, b1).item()
        assert abs(got - want) < 1e-5, (a0, a1, b0, b1, got)


def test_deepest_finger_overlap_matches_mujoco():
    side = "right"
    m = hand_model(side)
    d = mujoco.MjData(m)
    caps = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
            and (m.geom_contype[g] or m.geom_conaffinity[g])]  # fmt: skip
    pairs = [(a, b) for a, b in itertools.combinations(caps, 2)
             if finger_group(m.body(m.geom_bodyid[a]).name)
             != finger_group(m.body(m.geom_bodyid[b]).name)]  # fmt: skip
    hk = hand_kinematics(side)
    term = FingerCollision(hk)
    assert len(pairs) == term.first.numel()
    lim = finger_joint_limits(side)
    rng = np.random.default_rng(0)
    q = rng.uniform(lim[:, 0], lim[:, 1], (40, 22))
    rot, pos = hk.forward(torch.zeros(40, 3), torch.eye(3).expand(40, 3, 3),
                          torch.as_tensor(q, dtype=torch.float32))
    ours = term.depths(rot, pos).max(-1).values.numpy()
    fromto = np.zeros(6)
    theirs = []
    for qi in q:
        d.qpos[:] = qi
        mujoco.mj_forward(m, d)
        theirs.append(max(-mujoco.mj_geomDistance(m, d, a, b, 0.05, fromto) for a, b in pairs))
    theirs = np.array(theirs)
    assert (theirs > 0.001).sum() >= 5  # the sample does contain self-collisions
    np.testing.assert_allclose(ours, theirs, atol=2e-4)


def test_rest_pose_has_no_finger_overlap_and_gradients_flow():
    hk = hand_kinematics("right")
    term = FingerCollision(hk)
    q = torch.zeros(1, 22, requires_grad=True)
    rot, pos = hk.forward(torch.zeros(1, 3), torch.eye(3)[None], q)
    assert term(rot, pos).item() == 0.0
    q2 = torch.zeros(1, 22)
    q2[0, 0], q2[0, 4] = 0.3, -0.3  # two fingers abducted into their neighbours
    q2.requires_grad_(True)
    rot, pos = hk.forward(torch.zeros(1, 3), torch.eye(3)[None], q2)
    energy = term(rot, pos)
    assert energy.item() > 0.01
    energy.backward()
    step = q2.detach() - 0.02 * q2.grad / q2.grad.norm()  # a small step down the gradient
    rot, pos = hk.forward(torch.zeros(1, 3), torch.eye(3)[None], step)
    assert term(rot, pos).item() < energy.item() - 1e-3


def test_energy_term_is_off_by_default_and_weighted_when_on():
    from bidex_common.objects import load_object
    from bidex_refine.energy import EnergyConfig, GraspEnergy
    from bidex_refine.initializations import initial_state, random_init
    from bidex_refine.object_model import ObjectModel

    asset = load_object("box/000")
    model = ObjectModel.from_asset(asset)
    off = GraspEnergy(model)
    on = GraspEnergy(model, EnergyConfig(w_fingers=100.0), hands=off.hands)
    pos, rot, joints = random_init(asset, 8, 0)[:3]
    pose, idx = initial_state(off.hands, pos, rot, joints, 0)
    assert "fingers" not in off.terms(pose, idx)
    terms = on.terms(pose, idx)
    assert terms["fingers"].shape == (8, 2) and terms["fingers"].max() > 0
    base = {k: v for k, v in terms.items() if k != "fingers"}
    torch.testing.assert_close(on.weighted(terms), off.weighted(base) + 100.0 * terms["fingers"])
