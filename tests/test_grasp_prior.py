"""The grasp prior of the grasp-ready start: surface frames, patch descriptors, pose transfer."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bidex_refine.grasp_prior import (
    GraspPrior,
    PatchConfig,
    load_prior_cached,
    patch_descriptors,
    surface_frames,
)


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sphere(n: int = 4000, radius: float = 0.1, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * radius, d


def _box_cloud(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    mesh = trimesh.creation.box((0.3, 0.2, 0.12))
    pts, face = trimesh.sample.sample_surface(mesh, 6000, seed=seed)
    return np.asarray(pts), np.asarray(mesh.face_normals[face])


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(n, 3, 3)))
    return q * np.sign(np.linalg.det(q))[:, None, None]


def test_surface_frames_are_rotations_with_z_along_the_normal():
    normals = np.random.default_rng(1).normal(size=(50, 3))
    normals = np.vstack([normals, [[0, 0, 1.0], [0, 0, -1.0]]])  # vertical: the x fallback
    f = surface_frames(normals)
    unit = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    np.testing.assert_allclose(f[:, :, 2], unit, atol=1e-12)
    np.testing.assert_allclose(np.einsum("mji,mjk->mik", f, f), np.broadcast_to(np.eye(3), f.shape),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(f), 1.0, atol=1e-12)
    # a tilted normal's x axis points up along the surface; a vertical one's along x
    tilted = np.abs(unit[:, 2]) < 0.95
    assert tilted.sum() > 30 and (f[tilted, 2, 0] > 0).all()
    assert (f[~tilted, 0, 0] > 0).all()


def test_patch_descriptors_tell_flat_from_curved_from_edge():
    cfg = PatchConfig(radii=(0.03, 0.06), neighbours=96, coarse_points=6000)
    pts, nrm = _box_cloud()
    face = np.array([[0.0, 0.0, 0.06]])  # centre of the top face
    edge = np.array([[0.15, 0.0, 0.06]])  # on the top face's edge
    flat = patch_descriptors(pts, face, [[0, 0, 1.0]], cfg)[0]
    at_edge = patch_descriptors(pts, edge, [[0, 0, 1.0]], cfg)[0]
    sph, sph_n = _sphere(radius=0.05)
    curved = patch_descriptors(sph, sph[:1], sph_n[:1], cfg)[0]
    fine = slice(0, 16)
    assert np.abs(flat[fine]).max() < 0.05  # every cell of a flat face at height 0
    assert curved[fine].mean() < -0.2  # a 5 cm sphere falls away under a 3 cm patch
    assert (at_edge[fine] < -0.5).sum() >= 4  # the cells beyond the edge read "fallen away"
    assert flat[-1] == pytest.approx(2.0)  # the up component of a vertical normal, weighted


def _synthetic_prior(pts, nrm, n_grasps: int = 6, seed: int = 0, object_id: str = "box/000"):
    rng = np.random.default_rng(seed)
    kp = rng.choice(len(pts), size=(n_grasps, 2), replace=False)
    rot = _random_rotations(n_grasps * 2, rng).reshape(n_grasps, 2, 3, 3)
    pos = pts[kp] + rng.normal(scale=0.05, size=(n_grasps, 2, 3))
    joints = rng.uniform(-0.2, 0.8, size=(n_grasps, 2, 22))
    prior = GraspPrior.from_grasps(object_id, pts, nrm, kp, pos, rot, joints)
    return prior, kp, pos, rot, joints


def test_retrieval_at_a_stored_keypoint_returns_the_stored_pose():
    pts, nrm = _box_cloud()
    prior, kp, pos, rot, joints = _synthetic_prior(pts, nrm)
    got_pos, got_rot, got_q = prior.retrieve(pts, nrm, pts[kp[2:3]], seed=0, top_k=1)
    np.testing.assert_allclose(got_pos[0], pos[2], atol=1e-9)
    np.testing.assert_allclose(got_rot[0], rot[2], atol=1e-9)
    np.testing.assert_allclose(got_q[0], joints[2], atol=1e-12)


def test_retrieval_follows_the_object_when_it_turns_about_up_and_moves():
    """The same object yawed and shifted: the retrieved hands are the stored ones, yawed and
    shifted with it (the surface frames use the up axis, so yaw is not a guess)."""
    pts, nrm = _box_cloud()
    turn, shift = _rotation_z(0.7), np.array([0.5, -0.2, 0.1])
    pts2, nrm2 = pts @ turn.T + shift, nrm @ turn.T
    top = []
    for seed in range(6):  # one grasp a prior: no ties
        prior, kp, pos, rot, joints = _synthetic_prior(pts, nrm, n_grasps=1, seed=seed)
        got_pos, got_rot, _ = prior.retrieve(pts2, nrm2, pts2[kp], seed=0, top_k=1)
        np.testing.assert_allclose(got_pos[0], pos[0] @ turn.T + shift, atol=1e-6)
        np.testing.assert_allclose(got_rot[0], turn @ rot[0], atol=1e-6)
        top.append(np.abs(nrm[kp.reshape(-1), 2]) > 0.95)
    assert np.any(top) and not np.all(top)  # both a top/bottom face and a side face seen


def test_exclude_object_never_retrieves_that_objects_records():
    pts, nrm = _box_cloud()
    own, kp, *_ = _synthetic_prior(pts, nrm, object_id="box/000")
    other, *_ = _synthetic_prior(pts, nrm, seed=3, object_id="box/001")
    prior = GraspPrior.concatenate([own, other])
    _, _, q_own = prior.retrieve(pts, nrm, pts[kp[:1]], seed=0, top_k=1)
    _, _, q_ex = prior.retrieve(pts, nrm, pts[kp[:1]], seed=0, top_k=1, exclude_object="box/000")
    np.testing.assert_allclose(q_own[0], own.joints[:2], atol=1e-12)
    assert any(np.allclose(q_ex[0, h], other.joints[other.side == h], atol=1e-12) or
               (np.abs(other.joints[other.side == h] - q_ex[0, h]).sum(-1) < 1e-9).any()
               for h in (0, 1))  # fmt: skip
    only_own = GraspPrior.concatenate([own])
    with pytest.raises(ValueError, match="no right-hand records left"):
        only_own.retrieve(pts, nrm, pts[kp[:1]], seed=0, exclude_object="box/000")


def test_save_load_round_trip_and_bad_files(tmp_path):
    pts, nrm = _box_cloud()
    prior, kp, *_ = _synthetic_prior(pts, nrm)
    path = prior.save(tmp_path / "prior.npz", {"command": "test"})
    loaded = load_prior_cached(path)
    assert len(loaded) == len(prior) and loaded.config == prior.config
    assert load_prior_cached(path) is loaded  # one copy per file and mtime
    a = prior.retrieve(pts, nrm, pts[kp[:2]], seed=5)
    b = loaded.retrieve(pts, nrm, pts[kp[:2]], seed=5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, atol=1e-5)  # stored as float32
    with pytest.raises(ValueError, match="no grasp prior at"):
        GraspPrior.load(tmp_path / "missing.npz")
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="unreadable"):
        GraspPrior.load(tmp_path / "bad.npz")


def test_a_prior_needs_records_of_both_hands():
    pts, nrm = _box_cloud()
    prior, *_ = _synthetic_prior(pts, nrm)
    right = prior.side == 0
    with pytest.raises(ValueError, match="no left-hand records"):
        GraspPrior(prior.descriptors[right], prior.side[right], prior.local_rot[right],
                   prior.local_pos[right], prior.joints[right], prior.object_ids[right])


def _box_keypoints_facing_in(n: int):
    """box/000, n random keypoint pairs on it, and at each a wrist rotation whose palm (-y)
    faces the surface (the surface frame's z turned onto -y)."""
    from bidex_common.objects import load_object

    box = load_object("box/000")
    kp_idx = np.random.default_rng(0).choice(len(box.points), size=(n, 2), replace=False)
    frames = surface_frames(box.normals[kp_idx.reshape(-1)]).reshape(n, 2, 3, 3)
    face_in = np.stack([frames[..., 0], -frames[..., 2], np.cross(frames[..., 0],
                        -frames[..., 2])], axis=-1)  # fmt: skip
    return box, kp_idx, face_in


def test_prior_start_places_hands_and_nearest_contacts_face_the_surface():
    from bidex_refine.hand_pair import N_ACTIVE_CONTACTS, HandPair
    from bidex_refine.initializations import InitConfig, initial_state, keypoint_init
    from bidex_refine.object_model import ObjectModel

    # records: hands 2 cm out along the normal, palm (-y) facing the surface, fingers bent
    box, kp_idx, face_in = _box_keypoints_facing_in(4)
    pos = box.points[kp_idx] + 0.02 * box.normals[kp_idx]
    prior = GraspPrior.from_grasps("box/000", box.points, box.normals, kp_idx, pos, face_in,
                                   np.full((4, 2, 22), 0.3))  # fmt: skip
    cfg = InitConfig(start="prior", contacts="nearest", prior_backoff=0.01)
    with pytest.raises(ValueError, match="needs a grasp prior"):
        keypoint_init(box, box.points[kp_idx], 0, cfg)
    p, r, q = keypoint_init(box, box.points[kp_idx], 0, cfg, prior)
    np.testing.assert_allclose(p, pos + 0.01 * box.normals[kp_idx], atol=1e-6)
    np.testing.assert_allclose(q, 0.3)
    hands = HandPair()
    obj = ObjectModel.from_asset(box)
    pose, idx = initial_state(hands, p, r, q, 0, obj.signed_distance)
    assert idx.shape == (4, 2, N_ACTIVE_CONTACTS)
    body = hands.hands[0].contact_body[idx]  # [4, 2, K]: one contact per link
    for links_of_hand in body.reshape(-1, N_ACTIVE_CONTACTS):
        assert len(set(links_of_hand.tolist())) == N_ACTIVE_CONTACTS
    _, random_idx = initial_state(hands, p, r, q, 0)
    near = obj.signed_distance(hands.forward(pose, idx).contacts).abs()  # [4, 2, K]
    rand = obj.signed_distance(hands.forward(pose, random_idx).contacts).abs()
    assert float(near.mean()) < 0.75 * float(rand.mean())
    # the chosen ones are the K nearest links' nearest candidates
    every = torch.arange(hands.n_contact_candidates).expand(4, 2, -1)
    dist = obj.signed_distance(hands.forward(pose, every).contacts).abs()  # [4, 2, 140]
    links = hands.hands[0].contact_body
    per_link = torch.stack([dist[..., links == b].min(-1).values for b in torch.unique(links)], -1)
    expected = per_link.sort(-1).values[..., :N_ACTIVE_CONTACTS]
    torch.testing.assert_close(near.sort(-1).values, expected)
    assert torch.isfinite(pose).all()


def test_rerank_takes_the_least_penetrating_of_the_top_k_records():
    """Two records per hand match the keypoint's patch equally (the same patch): one 2 cm out
    along the normal, one 2 cm inside the box. A random draw takes either; the rerank always
    takes the one outside, and the depth it ranks by is E_pen's."""
    from bidex_refine.initializations import InitConfig, keypoint_init, penetration_depths

    box, kp_idx, face_in = _box_keypoints_facing_in(6)
    out = box.points[kp_idx] + 0.02 * box.normals[kp_idx]
    inside = box.points[kp_idx] - 0.02 * box.normals[kp_idx]
    joints = np.full((6, 2, 22), 0.3)
    prior = GraspPrior.concatenate([
        GraspPrior.from_grasps("box/000", box.points, box.normals, kp_idx, out, face_in, joints),
        GraspPrior.from_grasps("box/001", box.points, box.normals, kp_idx, inside, face_in,
                               joints)])  # fmt: skip
    keypoints = box.points[kp_idx]
    top = prior.retrieve_top(box.points, box.normals, keypoints, top_k=2)
    assert top[0].shape == (6, 2, 2, 3)
    depth = penetration_depths(*top, box.signed_distance)  # [6, 2, 2]
    assert depth.shape == (6, 2, 2) and (depth >= 0).all()
    depth_pick = depth.argmin(-1)
    chosen = np.take_along_axis(top[0], depth_pick[..., None, None], axis=2)[:, :, 0]
    np.testing.assert_allclose(chosen, out, atol=1e-6)
    p, _, _ = keypoint_init(box, keypoints, 0, InitConfig(start="prior", prior_top_k=2,
                                                          prior_rerank=True), prior)  # fmt: skip
    np.testing.assert_allclose(p, out, atol=1e-6)
    drawn = [keypoint_init(box, keypoints, s, InitConfig(start="prior", prior_top_k=2), prior)[0]
             for s in range(4)]  # fmt: skip
    # the random draw does take the inside records for some hands
    assert any((np.abs(d - inside).max(-1) < 1e-6).any() for d in drawn)
    # a pick of its own (the arms' reachability, bidex_refine.reach) overrides the depth
    p, _, _ = keypoint_init(box, keypoints, 0, InitConfig(start="prior", prior_top_k=2,
                                                          prior_rerank=True), prior,
                            pick=lambda pos, rot, q, d: d.argmax(-1))  # fmt: skip
    np.testing.assert_allclose(p, inside, atol=1e-6)
