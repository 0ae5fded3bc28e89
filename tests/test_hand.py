"""ShadowHand pair: MJCF mirror, torch FK parity with MuJoCo, point sets, analytic SDF."""

import mujoco
import numpy as np
import pytest
import torch

from bidex_common.hand import MIRROR, SIDES, finger_joint_limits, finger_joint_names, hand_model
from bidex_common.hand_kinematics import (
    CONTACTS_PER_LINK,
    N_SPEN_KEYPOINTS,
    HandKinematics,
    StackedHandsFK,
    hand_kinematics,
)
from bidex_common.rotations import random_rotations


def _random_config(side: str, n: int, seed: int):
    rng = np.random.default_rng(seed)
    lim = finger_joint_limits(side)
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(n, lim.shape[0]))
    pos = rng.normal(scale=0.3, size=(n, 3))
    rot = random_rotations(n, torch.Generator().manual_seed(seed)).numpy()
    return pos, rot, q


def test_each_hand_has_22_finger_joints_in_shadowhand_order():
    for side in SIDES:
        names = finger_joint_names(side)
        assert len(names) == 22
        assert names[:4] == ("FFJ3", "FFJ2", "FFJ1", "FFJ0")
        assert names[-5:] == ("THJ4", "THJ3", "THJ2", "THJ1", "THJ0")
        assert hand_model(side).nu == 22  # one position servo per joint, no coupling tendons


def test_left_limits_equal_right_limits_including_thj0():
    right, left = finger_joint_limits("right"), finger_joint_limits("left")
    np.testing.assert_array_equal(right, left)
    thj0 = finger_joint_names("left").index("THJ0")
    assert left[thj0, 0] < -1.5 and left[thj0, 1] == 0.0


@pytest.mark.parametrize("side", SIDES)
def test_torch_fk_matches_mujoco(side):
    m = hand_model(side)
    d = mujoco.MjData(m)
    pos, rot, q = _random_config(side, 16, seed=1)
    hk = HandKinematics(side, torch.float64)
    r_t, p_t = hk.forward(torch.tensor(pos), torch.tensor(rot), torch.tensor(q))
    for b in range(16):
        d.qpos[:] = q[b]
        mujoco.mj_kinematics(m, d)
        # MuJoCo's palm sits at the origin; compose with the wrist pose by hand.
        xpos = d.xpos[1:] @ rot[b].T + pos[b]
        xmat = np.einsum("ij,njk->nik", rot[b], d.xmat[1:].reshape(-1, 3, 3))
        assert np.abs(p_t[b].numpy() - xpos).max() < 1e-5
        assert np.abs(r_t[b].numpy() - xmat).max() < 1e-5
        # geoms too: capsule endpoints posed by torch vs MuJoCo geom frames
        p0 = hk.transform(r_t[b : b + 1], p_t[b : b + 1], hk.cap_body, hk.cap_p0)[0].numpy()
        p1 = hk.transform(r_t[b : b + 1], p_t[b : b + 1], hk.cap_body, hk.cap_p1)[0].numpy()
        caps = [g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_CAPSULE
                and m.geom_contype[g]]  # fmt: skip
        centers = d.geom_xpos[caps] @ rot[b].T + pos[b]
        assert np.abs((p0 + p1) / 2 - centers).max() < 1e-5


def test_fk_is_batched_and_float32_close():
    hk32 = hand_kinematics("right")
    hk64 = hand_kinematics("right", torch.float64)
    pos, rot, q = _random_config("right", 64, seed=2)
    _, p32 = hk32.forward(*(torch.tensor(a, dtype=torch.float32) for a in (pos, rot, q)))
    _, p64 = hk64.forward(*(torch.tensor(a) for a in (pos, rot, q)))
    assert p32.shape == (64, hk32.n_bodies, 3)
    assert (p32.double() - p64).abs().max() < 1e-5


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_stacked_fk_of_both_hands_equals_each_hands_own_fk(dtype):
    """The batched two-hand FK (constant Rodrigues coefficients, one matmul per tree level)
    against HandKinematics.forward, itself checked against MuJoCo above; joints also beyond
    their limits (the energy sees such proposals before projection)."""
    hands = tuple(hand_kinematics(side, dtype) for side in SIDES)
    fk = StackedHandsFK(hands)
    configs = [_random_config(side, 32, seed=4 + h) for h, side in enumerate(SIDES)]
    pos, rot, q = (torch.tensor(np.stack([c[k] for c in configs], 1), dtype=dtype)
                   for k in range(3))  # fmt: skip
    q = q * 1.3
    r, p = fk.forward(pos, rot, q)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    for h, hk in enumerate(hands):
        r_ref, p_ref = hk.forward(pos[:, h], rot[:, h], q[:, h])
        torch.testing.assert_close(r[:, h], r_ref, rtol=0, atol=tol)
        torch.testing.assert_close(p[:, h], p_ref, rtol=0, atol=tol)
    with pytest.raises(ValueError, match="joints must be"):
        fk.forward(pos, rot, q[..., :21])


def test_left_hand_is_the_mirror_of_the_right():
    """Same joints, mirrored wrist pose -> every point of the left hand is M * right point."""
    pos, rot, q = _random_config("right", 8, seed=3)
    right, left = HandKinematics("right", torch.float64), HandKinematics("left", torch.float64)
    mir = torch.tensor(MIRROR)
    r_r, p_r = right.forward(torch.tensor(pos), torch.tensor(rot), torch.tensor(q))
    r_l, p_l = left.forward(torch.tensor(pos) @ mir.T, mir @ torch.tensor(rot) @ mir,
                            torch.tensor(q))  # fmt: skip
    for name in ("contact", "spen", "surface"):
        body, local = getattr(right, f"{name}_body"), getattr(right, f"{name}_local")
        pts_r = right.transform(r_r, p_r, body, local)
        pts_l = left.transform(r_l, p_l, getattr(left, f"{name}_body"),
                               getattr(left, f"{name}_local"))  # fmt: skip
        assert torch.allclose(pts_l, pts_r @ mir.T, atol=1e-9), name
    # capsules read from the left MJCF agree with mirrored right ones (mesh/axes/frames)
    assert torch.allclose(left.cap_p0, right.cap_p0 @ mir.T, atol=1e-9)
    # a left hand is not merely a copy: the thumb sits on the other side of the palm
    th = right.body_names.index("thdistal")
    assert p_r[:, th, :].sub(torch.tensor(pos)).ne(p_l[:, th, :].sub(torch.tensor(pos))).any()


def test_point_set_counts_and_placement():
    hk = hand_kinematics("right")
    assert hk.n_contacts == 14 * CONTACTS_PER_LINK  # 14 finger links, none on the palm
    names = {hk.body_names[b] for b in hk.contact_body.tolist()}
    assert "palm" not in names and "thproximal" not in names and len(names) == 14
    assert hk.spen_body.numel() == N_SPEN_KEYPOINTS
    # contact candidates lie on the hand surface and their normals point outward
    r, p = hk.forward(torch.zeros(1, 3), torch.eye(3)[None], torch.zeros(1, 22))
    pts = hk.transform(r, p, hk.contact_body, hk.contact_local)
    nrm = hk.rotate(r, hk.contact_body, hk.contact_normal_local)
    # on the surface (points where links overlap at a joint lie inside the neighbour)
    sd = hk.signed_distance(r, p, pts)
    assert sd.max() < 1e-4 and (sd.abs() < 1e-4).float().mean() > 0.85
    # Outward: 3 mm along the normal leaves the hand (a few rows sit where a thinner link
    # meets the wider neighbouring capsule, so those stay closer than 3 mm, but outside).
    off = hk.signed_distance(r, p, pts + 0.003 * nrm)
    assert (off > 0.001).all() and (off > 0.0025).float().mean() > 0.8
    surf = hk.transform(r, p, hk.surface_body, hk.surface_local)
    sd = hk.signed_distance(r, p, surf)
    assert sd.max() < 2e-4 and (sd.abs() < 2e-4).float().mean() > 0.8
    # finger pads face the palm side (-y) in the rest pose, thumb pads face the fingers
    finger = [i for i, b in enumerate(hk.contact_body.tolist())
              if not hk.body_names[b].startswith("th")]  # fmt: skip
    assert (nrm[0, finger, 1] < 0).all()


def test_sdf_sign_and_gradient():
    hk = HandKinematics("right", torch.float64)
    f64 = torch.float64
    r, p = hk.forward(torch.zeros(1, 3, dtype=f64), torch.eye(3, dtype=f64)[None],
                      torch.zeros(1, 22, dtype=f64))  # fmt: skip
    caps_mid = hk.transform(r, p, hk.cap_body, (hk.cap_p0 + hk.cap_p1) / 2)
    sd_in = hk.signed_distance(r, p, caps_mid)
    assert (sd_in < 0).all()
    np.testing.assert_allclose(sd_in[0].numpy(), -hk.cap_radius.numpy(), atol=1e-6)
    far = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64)
    assert hk.signed_distance(r, p, far).item() > 0.8
    # gradient w.r.t. query points is a unit vector (an SDF is 1-Lipschitz, |grad| = 1)
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, 200, 3, dtype=torch.float64, generator=gen) * 0.06
    x = x + torch.tensor([0, 0, 0.1])
    x.requires_grad_()
    sd = hk.signed_distance(r, p, x)
    (g,) = torch.autograd.grad(sd.sum(), x)
    np.testing.assert_allclose(g.norm(dim=-1).numpy(), 1.0, atol=1e-4)
    # and it is correct: finite differences
    def fn(pts):
        return hk.signed_distance(r, p, pts)
    xs = x.detach()[:, :5].clone().requires_grad_()
    assert torch.autograd.gradcheck(fn, (xs,), eps=1e-7, atol=1e-5)
    # differentiable w.r.t. joints as well (energies optimise joints through FK + SDF)
    q = torch.full((1, 22), 0.3, dtype=torch.float64, requires_grad=True)
    def via_joints(joints):
        rr, pp = hk.forward(torch.zeros(1, 3, dtype=torch.float64),
                            torch.eye(3, dtype=torch.float64)[None], joints)  # fmt: skip
        return hk.signed_distance(rr, pp, x.detach()[:, :4])
    assert torch.autograd.gradcheck(via_joints, (q,), eps=1e-7, atol=1e-5)
