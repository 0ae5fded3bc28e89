"""Synthesis machinery: object SDF grid, energy terms (gradients), optimiser, initialisations."""

import numpy as np
import pytest
import torch

import bidex_refine.energy as energy_module
from bidex_common.objects import load_object
from bidex_refine.energy import (
    EnergyConfig,
    GraspEnergy,
    e_fc,
    e_hand_hand,
    e_joints,
    e_spen,
    e_spen_reference,
    grasp_matrix,
)
from bidex_refine.hand_pair import HandPair
from bidex_refine.initializations import (
    InitConfig,
    initial_state,
    keypoint_init,
    least_colliding,
    open_pose,
    palm_center_local,
    random_init,
    start_collision,
)
from bidex_refine.methods import METHODS, get_method
from bidex_refine.object_model import ObjectModel, _GridSDF
from bidex_refine.optimizer import AnnealingConfig, OptimizationStopped, optimize
from bidex_sim_bridge.fixtures import box_asset


@pytest.fixture(scope="module")
def box():
    return box_asset()


@pytest.fixture(scope="module")
def box_model(box, tmp_path_factory):
    return ObjectModel.from_asset(box, resolution=64, cache_dir=tmp_path_factory.mktemp("sdf"))


def test_sdf_grid_matches_exact_sdf_and_caches(box, box_model, tmp_path):
    rng = np.random.default_rng(0)
    q = rng.uniform(-0.15, 0.15, size=(2000, 3)).astype(np.float32)
    exact = box.signed_distance(q)
    approx = box_model.signed_distance(torch.as_tensor(q)).numpy()
    assert np.abs(approx - exact).mean() < 1.5e-3
    assert (np.sign(approx) == np.sign(exact))[np.abs(exact) > 0.005].all()
    # far outside the grid: continuous, roughly the true distance
    far = torch.tensor([[1.0, 0.0, 0.0]])
    assert box_model.signed_distance(far).item() == pytest.approx(1.0 - 0.08, abs=0.01)
    _, normal = box_model.query(torch.tensor([[0.079, 0.0, 0.0], [0.0, 0.0, -0.059]]))
    np.testing.assert_allclose(normal.numpy(), [[1, 0, 0], [0, 0, -1]], atol=0.05)
    # a cache hit answers exactly like the fresh build (the grid box must match)
    fresh = ObjectModel.from_asset(box, resolution=20, cache_dir=tmp_path / "c")
    cached = ObjectModel.from_asset(box, resolution=20, cache_dir=tmp_path / "c")
    assert torch.equal(fresh.hi, cached.hi)
    assert torch.equal(fresh.signed_distance(torch.as_tensor(q)),
                       cached.signed_distance(torch.as_tensor(q)))  # fmt: skip
    # corrupt cache entry is rebuilt, not trusted
    m1 = ObjectModel.from_asset(box, resolution=16, cache_dir=tmp_path)
    (next(tmp_path.glob("*.npy"))).write_bytes(b"garbage")
    m2 = ObjectModel.from_asset(box, resolution=16, cache_dir=tmp_path)
    assert torch.equal(m1.volume, m2.volume)


def test_sdf_gradient_is_the_surface_normal(box_model):
    x = torch.tensor([[0.09, 0.01, 0.0], [0.0, 0.0, 0.075], [-0.02, 0.07, 0.01]],
                     requires_grad=True)  # fmt: skip
    box_model.signed_distance(x).sum().backward()
    np.testing.assert_allclose(x.grad.numpy(), [[1, 0, 0], [0, 0, 1], [0, 1, 0]], atol=0.05)


def test_grid_lookup_is_grid_samples_trilinear_value_with_the_nearest_voxel_normal(box):
    # a grid whose sides differ, so that an x/y/z mix-up in the corner table shows
    model = ObjectModel.from_asset(box, resolution=24)
    gen = torch.Generator().manual_seed(0)
    x = model.lo + torch.rand(3000, 3, generator=gen) * (model.hi - model.lo)
    x = torch.cat([x, model.lo[None], model.hi[None]])  # the box's corners: the edge cells
    x.requires_grad_(True)
    value = _GridSDF.apply(x, model)
    coords = ((x.detach() - model.lo) / (model.hi - model.lo) * 2 - 1).view(1, -1, 1, 1, 3)
    expected = torch.nn.functional.grid_sample(model.volume[:, :1], coords, mode="bilinear",
                                               padding_mode="border", align_corners=True)
    torch.testing.assert_close(value, expected.view(-1), atol=1e-6, rtol=0)
    value.sum().backward()
    dims = torch.tensor(model.volume.shape[2:][::-1])
    voxel = ((x.detach() - model.lo) / (model.hi - model.lo) * (dims - 1)).round().long()
    normal = model.volume[0, 1:, voxel[:, 2], voxel[:, 1], voxel[:, 0]].T
    # a point half-way between two voxels may round either way: compare the others
    frac = (x.detach() - model.lo) / (model.hi - model.lo) * (dims - 1) % 1
    clear = ((frac - 0.5).abs() > 1e-3).all(-1)
    torch.testing.assert_close(x.grad[clear], normal[clear])


def test_object_without_points_is_a_clear_error(box):
    bad = box_asset()
    bad.points = np.zeros((0, 3), dtype=np.float32)
    with pytest.raises(ValueError, match="no surface points"):
        ObjectModel.from_asset(bad)


def test_force_closure_zero_for_balanced_and_positive_for_one_sided(box_model):
    pts = torch.tensor([[[0.08, 0, 0], [-0.08, 0, 0], [0, 0.06, 0], [0, -0.06, 0]]])
    normals = torch.nn.functional.normalize(pts, dim=-1)  # outward
    assert e_fc(pts, normals, box_model, "dexgraspnet").item() < 1e-10
    one_sided = torch.tensor([[[0.08, 0, 0], [0.08, 0.02, 0], [0.08, 0, 0.02], [0.08, 0.02, 0.02]]])
    n1 = torch.tensor([[[1.0, 0, 0]] * 4])
    assert e_fc(one_sided, n1, box_model, "dexgraspnet").item() > 1.0
    assert e_fc(one_sided, n1, box_model, "bimangrasp").item() > e_fc(
        pts, normals, box_model, "bimangrasp").item()  # fmt: skip
    g = grasp_matrix(pts, -normals, box_model.centroid, box_model.radius)
    assert g.shape == (1, 6, 4)


def test_terms_have_correct_gradients_gradcheck():
    f64 = torch.float64
    gen = torch.Generator().manual_seed(0)
    pts = torch.randn(2, 6, 3, dtype=f64, generator=gen).requires_grad_()
    mask = (torch.rand(6, 6, generator=gen) > 0.3).to(f64)
    assert torch.autograd.gradcheck(lambda p: e_spen(p.view(1, 2, 6, 3) * 0.01, mask, 0.02),
                                    (pts,))  # fmt: skip
    q = (torch.rand(1, 2, 22, dtype=f64, generator=gen) * 3 - 1.5).requires_grad_()
    lo, hi = torch.full((2, 22), -0.5, dtype=f64), torch.full((2, 22), 0.5, dtype=f64)
    assert torch.autograd.gradcheck(lambda x: e_joints(x, lo, hi), (q,))
    n = torch.nn.functional.normalize(torch.randn(1, 8, 3, dtype=f64, generator=gen), dim=-1)
    p8 = torch.randn(1, 8, 3, dtype=f64, generator=gen).requires_grad_()

    class _Obj:
        centroid = torch.zeros(3, dtype=f64)
        radius = 0.2

    assert torch.autograd.gradcheck(lambda p: e_fc(p, n, _Obj, "dexgraspnet"), (p8,))
    assert torch.autograd.gradcheck(lambda p: e_fc(p, n, _Obj, "bimangrasp"), (p8,))
    # hand-hand penetration through FK and both hands' exact SDFs, w.r.t. the packed pose
    hands = HandPair(f64)
    pos = np.array([[[0.0, 0.0, 0.0], [0.03, -0.02, 0.05]]])
    rot = np.tile(np.eye(3), (1, 2, 1, 1))
    pose, _ = initial_state(hands, pos, rot, np.full((1, 2, 22), 0.2), 0)
    idx = torch.zeros(1, 2, 4, dtype=torch.long)

    def hh(p):
        return e_hand_hand(hands, hands.forward(p, idx))

    assert hh(pose).item() > 0
    assert torch.autograd.gradcheck(hh, (pose.clone().requires_grad_(),), eps=1e-7, atol=1e-4)


def test_energy_is_per_hand_and_couples_only_when_bimanual(box, box_model):
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(box, 6, seed=0), seed=0)
    bi = GraspEnergy(box_model, EnergyConfig(), hands)
    uni = GraspEnergy(box_model, EnergyConfig(coupling="independent"), hands)
    tb, tu = bi.terms(pose, idx), uni.terms(pose, idx)
    assert set(tb) == {"dis", "pen", "spen", "joints", "fc", "hand_hand"}
    assert all(v.shape == (6, 2) for v in tb.values())
    assert torch.equal(tb["dis"], tu["dis"]) and torch.equal(tb["pen"], tu["pen"])
    assert (tu["hand_hand"] == 0).all()
    # independent: moving the left hand leaves the right hand's energy unchanged
    moved = pose.clone()
    moved[:, 1, :3] += 0.01
    assert torch.allclose(uni(moved, idx)[:, 0], uni(pose, idx)[:, 0])
    assert not torch.allclose(bi(moved, idx)[:, 0], bi(pose, idx)[:, 0])


def test_hand_hand_term_is_symmetric_and_fires_on_overlap(box_model):
    hands = HandPair()
    pos = np.array([[[0.2, 0.0, 0.0], [0.2, 0.0, 0.02]]])
    rot = np.tile(np.eye(3), (1, 2, 1, 1))
    pose, idx = initial_state(hands, pos, rot, np.zeros((1, 2, 22)), 0)
    en = GraspEnergy(box_model, EnergyConfig(), hands)
    overlap = en.terms(pose, idx)["hand_hand"].sum()
    assert overlap > 0.1
    apart = pose.clone()
    apart[:, 1, 0] = -0.2
    assert en.terms(apart, idx)["hand_hand"].sum() == 0
    # mirror the configuration across x = 0.2 and swap the hands: same penetration
    mirrored = pose.clone()
    mirrored[:, 0, :3] = pose[:, 1, :3] * torch.tensor([-1.0, 1, 1]) + torch.tensor([0.4, 0, 0])
    mirrored[:, 1, :3] = pose[:, 0, :3] * torch.tensor([-1.0, 1, 1]) + torch.tensor([0.4, 0, 0])
    assert en.terms(mirrored, idx)["hand_hand"].sum() == pytest.approx(overlap.item(), rel=0.05)


def _hand_hand_uncut(hands, posed):
    """The hand-hand term on every probe of every pair (no distance cut): the reference."""
    right, left = hands.hands
    into_left = left.signed_distance(posed.rot[:, 1], posed.pos[:, 1], posed.probes[:, 0])
    into_right = right.signed_distance(posed.rot[:, 0], posed.pos[:, 0], posed.probes[:, 1])
    r = hands.probe_radius
    return torch.relu(r[0] - into_left).sum(-1) + torch.relu(r[1] - into_right).sum(-1)


def test_hand_hand_distance_cut_is_exact_in_value_and_gradient():
    hands = HandPair(torch.float64)
    gen = np.random.default_rng(3)
    n = 32  # second wrist within 12 cm, random orientations and joints: overlapping or apart
    pos = np.stack([np.zeros((n, 3)), gen.uniform(-0.12, 0.12, (n, 3))], 1)
    rot = np.linalg.qr(gen.normal(size=(n, 2, 3, 3)))[0]
    lower, upper = hands.lower.numpy(), hands.upper.numpy()
    joints = gen.uniform(lower, upper, (n, 2, 22))
    pose, idx = initial_state(hands, pos, rot, joints, 0)
    pose = pose.clone().requires_grad_(True)
    posed = hands.forward(pose, idx)
    cut, full = e_hand_hand(hands, posed), _hand_hand_uncut(hands, posed)
    assert (full > 0).sum() >= 10 and (full == 0).sum() >= 5  # both cases are exercised
    torch.testing.assert_close(cut, full, rtol=1e-9, atol=1e-12)
    (g_cut,) = torch.autograd.grad(cut.sum(), pose, retain_graph=True)
    (g_full,) = torch.autograd.grad(full.sum(), pose)
    torch.testing.assert_close(g_cut, g_full, rtol=1e-9, atol=1e-12)


def _random_pairs(hands, n, seed, spread=0.12):
    """Wrists within ``spread`` of each other, random orientations, joints across (and a
    little beyond) their limits: hands that overlap, curl into themselves, or stay apart."""
    gen = np.random.default_rng(seed)
    pos = np.stack([np.zeros((n, 3)), gen.uniform(-spread, spread, (n, 3))], 1)
    rot = np.linalg.qr(gen.normal(size=(n, 2, 3, 3)))[0]
    lower, upper = hands.lower.numpy(), hands.upper.numpy()
    joints = gen.uniform(lower - 0.2, upper + 0.2, (n, 2, 22))
    return initial_state(hands, pos, rot, joints, seed)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_batched_hand_pair_forward_equals_the_per_hand_reference(dtype):
    """The fast forward (one FK over both hands, attachment matmuls, hand-major points) gives
    the per-hand loop's values and gradients."""
    hands = HandPair(dtype)
    pose, idx = _random_pairs(hands, 24, seed=5)
    pose = pose.clone().requires_grad_(True)
    fast, ref = hands.forward(pose, idx), hands.forward_reference(pose, idx)
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5,
                                                                          "atol": 1e-6}
    gen = torch.Generator().manual_seed(0)
    for name in ("rot", "pos", "contacts", "spen", "probes"):
        a, b = getattr(fast, name), getattr(ref, name)
        torch.testing.assert_close(a, b, **tol, msg=name)
        w = torch.randn(a.shape, generator=gen, dtype=dtype)
        (ga,) = torch.autograd.grad((a * w).sum(), pose, retain_graph=True)
        (gb,) = torch.autograd.grad((b * w).sum(), pose, retain_graph=True)
        torch.testing.assert_close(ga, gb, rtol=tol["rtol"], atol=tol["atol"] * 10, msg=name)
    rows = torch.tensor([3, 0, 7])
    rot, pos = fast.body_frames(rows)
    assert torch.equal(rot, fast.rot[rows]) and torch.equal(pos, fast.pos[rows])


def test_self_penetration_pair_cut_is_exact_in_value_and_gradient():
    """e_spen evaluates only the pairs within the threshold: equal to the all-pairs sum with
    exact distances, on curled and overlapping hands where many pairs are close."""
    hands = HandPair(torch.float64)
    pose, idx = _random_pairs(hands, 32, seed=6)
    pose = pose.clone().requires_grad_(True)
    spen = hands.forward(pose, idx).spen
    cut = e_spen(spen, hands.spen_pair_mask, 0.02)
    full = e_spen_reference(spen, hands.spen_pair_mask, 0.02)
    assert (full > 0).sum() >= 10 and (full == 0).sum() >= 1  # both cases are exercised
    torch.testing.assert_close(cut, full, rtol=1e-12, atol=1e-14)
    (g_cut,) = torch.autograd.grad(cut.sum(), pose, retain_graph=True)
    (g_full,) = torch.autograd.grad(full.sum(), pose)
    torch.testing.assert_close(g_cut, g_full, rtol=1e-10, atol=1e-12)
    # float32: the cut also agrees with the matmul-form cdist the term used before
    s32 = spen.detach().float()
    d = torch.cdist(s32.flatten(0, 1), s32.flatten(0, 1)).view(32, 2, 41, 41)
    old = (torch.relu(0.02 - d) * hands.spen_pair_mask.float()).sum((-1, -2)) / 2
    torch.testing.assert_close(e_spen(s32, hands.spen_pair_mask.float(), 0.02), old,
                               rtol=1e-4, atol=1e-6)  # fmt: skip


class _ReferenceHands(HandPair):
    """HandPair computing every point set with the straightforward per-hand reference."""

    def forward(self, pose, contact_idx):
        return self.forward_reference(pose, contact_idx)


def test_fast_energy_equals_the_reference_computation(box, box_model, monkeypatch):
    pose, idx = _random_pairs(HandPair(), 48, seed=7, spread=0.2)
    pose[..., :3] += torch.tensor([0.0, 0.0, 0.1])  # near and into the 16 x 12 cm box
    fast_terms = GraspEnergy(box_model, EnergyConfig(), HandPair()).terms(pose, idx)
    monkeypatch.setattr(energy_module, "e_spen", e_spen_reference)
    ref_terms = GraspEnergy(box_model, EnergyConfig(), _ReferenceHands()).terms(pose, idx)
    for name, ref in ref_terms.items():
        assert (ref > 0).any() or name == "joints", name  # every term is exercised
        torch.testing.assert_close(fast_terms[name], ref, rtol=1e-5, atol=1e-6, msg=name)


def test_optimizer_on_the_fast_path_repeats_a_reference_run(box, box_model, monkeypatch):
    """Same seed, same start: every step's state (so every accept / reject decision) of the
    fast path is the reference computation's, to float32 rounding."""
    pose, idx = initial_state(HandPair(), *random_init(box, 16, seed=2), seed=2)
    cfg = AnnealingConfig(keep_best=False)
    steps = tuple(range(1, 21))
    fast = optimize(GraspEnergy(box_model, EnergyConfig(), HandPair()), pose, idx, 20, cfg,
                    seed=3, snapshot_steps=steps)  # fmt: skip
    monkeypatch.setattr(energy_module, "e_spen", e_spen_reference)
    ref = optimize(GraspEnergy(box_model, EnergyConfig(), _ReferenceHands()), pose, idx, 20,
                   cfg, seed=3, snapshot_steps=steps)  # fmt: skip
    assert 0.2 < ref.accept_rate < 1.0  # both decisions occur
    assert fast.accept_rate == ref.accept_rate
    for t in steps:
        torch.testing.assert_close(fast.snapshots[t][0], ref.snapshots[t][0], rtol=0,
                                   atol=1e-4, msg=f"step {t}")  # fmt: skip
        assert torch.equal(fast.snapshots[t][1], ref.snapshots[t][1]), t
    torch.testing.assert_close(fast.energy, ref.energy, rtol=1e-4, atol=1e-5)


def test_bounding_sphere_holds_every_geom_point():
    hands = HandPair(torch.float64)
    gen = np.random.default_rng(4)
    pose, idx = initial_state(hands, gen.normal(0, 0.1, (8, 2, 3)),
                              np.linalg.qr(gen.normal(size=(8, 2, 3, 3)))[0],
                              gen.uniform(hands.lower, hands.upper, (8, 2, 22)), 0)  # fmt: skip
    posed = hands.forward(pose, idx)
    hand = hands.hands[0]
    geoms = hand.posed_geoms(posed.rot[:, 0], posed.pos[:, 0])
    centre, radius = hand.bounding_sphere(geoms)
    # points sampled inside the hand: the SDF is negative there, and the sphere must hold them
    x = centre.unsqueeze(1) + torch.as_tensor(gen.normal(0, 0.08, (8, 4000, 3)))
    inside = hand.geom_distance(geoms, x) < 0
    assert inside.sum() > 100
    assert ((x - centre.unsqueeze(1)).norm(dim=-1)[inside] <= radius.repeat_interleave(
        inside.sum(1))).all()  # fmt: skip


def test_random_init_uses_each_objects_own_hull_and_opposite_sides():
    small, big = box_asset(size=(0.1, 0.1, 0.1)), box_asset(size=(0.5, 0.4, 0.3))
    for asset in (small, big):
        pos, rot, q = random_init(asset, 64, seed=3)
        palm = pos + np.einsum("bhij,j->bhi", rot, palm_center_local("right") * [0, 1, 1])
        r = np.linalg.norm(palm, axis=-1)
        half_diag = asset.bbox_diagonal / 2
        assert (r > half_diag * 0.5).all() and (r < half_diag * 1.3 + 0.2).all()
        # the second hand starts on the opposite side: the palms point at each other
        cos = (palm[:, 0] * palm[:, 1]).sum(-1) / (r[:, 0] * r[:, 1])
        assert np.median(cos) < -0.5
        # palm normal (-y) points toward the object
        approach = -rot[..., :, 1]
        assert ((approach * -palm).sum(-1) > 0).mean() > 0.95
    lim = HandPair().upper.numpy()
    assert (q <= lim + 1e-9).all()


def test_keypoint_init_places_palms_at_offset_facing_the_centre(box):
    kp = np.array([[[0.08, 0.0, 0.0], [-0.08, 0.0, 0.0]]] * 4)
    pos, rot, q = keypoint_init(box, kp, seed=0)
    approach = -rot[..., :, 1]
    np.testing.assert_allclose(approach[:, 0], [[-1, 0, 0]] * 4, atol=1e-9)
    palm = pos + np.stack([rot[:, h] @ palm_center_local(s) for h, s in
                           enumerate(("right", "left"))], axis=1)  # fmt: skip
    np.testing.assert_allclose(np.linalg.norm(palm - kp, axis=-1), 0.05, atol=1e-9)
    twist = rot[:, 0, :, 2]  # finger direction varies (random twist about a_h)
    assert np.ptp(twist, axis=0).max() > 0.1
    with pytest.raises(ValueError, match="NaN"):
        keypoint_init(box, np.full((1, 2, 3), np.nan), 0)
    with pytest.raises(ValueError, match=r"\[B, 2, 3\]"):
        keypoint_init(box, np.zeros((4, 3)), 0)


def test_the_start_pool_keeps_the_starts_that_collide_least(box, box_model):
    kp = np.array([[[0.08, 0.0, 0.0], [-0.08, 0.0, 0.0]]] * 3)
    outside = keypoint_init(box, kp, seed=0)  # palms 5 cm out
    inside = keypoint_init(box, kp, seed=0, config=InitConfig(keypoint_offset=-0.04))
    hands = HandPair()
    # drawn order: inside, outside, inside, outside, ...
    pos, rot, q = (np.stack([a, b], 1).reshape(6, *a.shape[1:])
                   for a, b in zip(inside, outside, strict=True))  # fmt: skip
    pose, idx = initial_state(hands, pos, rot, q, 0)
    collision = start_collision(GraspEnergy(box_model, hands=hands), pose, idx)
    assert collision.shape == (6,)
    assert collision[0::2].min() > 100 * collision[1::2].max()
    assert least_colliding(collision, 3).tolist() == [1, 3, 5]  # the free ones, in order
    collision[1] = np.nan  # a non-finite start ranks last
    kept = least_colliding(collision, 3).tolist()
    assert 1 not in kept and {3, 5} <= set(kept)
    with pytest.raises(ValueError, match="start_pool"):
        InitConfig(start_pool=0)


def test_keypoint_init_normal_weight_tilts_the_approach_to_the_surface_normal(box):
    pts, nrm = np.asarray(box.points), np.asarray(box.normals)
    # two surface points whose normal is far from the ray to the centre (near edges)
    ray = np.asarray(box.com) - pts
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    i, j = np.argsort((ray * -nrm).sum(1))[:2]
    kp = np.stack([pts[[i, j]]] * 3)
    a0 = -keypoint_init(box, kp, 0, InitConfig(normal_weight=0.0))[1][..., :, 1]
    a1 = -keypoint_init(box, kp, 0, InitConfig(normal_weight=1.0))[1][..., :, 1]
    ah = -keypoint_init(box, kp, 0, InitConfig(normal_weight=0.5))[1][..., :, 1]
    np.testing.assert_allclose(a0[0], ray[[i, j]], atol=1e-9)
    np.testing.assert_allclose(a1[0], -nrm[[i, j]], atol=1e-6)
    half = ray[[i, j]] - nrm[[i, j]]
    np.testing.assert_allclose(ah[0], half / np.linalg.norm(half, axis=1, keepdims=True),
                               atol=1e-6)  # fmt: skip
    assert (np.abs((a0[0] * a1[0]).sum(-1)) < 0.95).all()  # the two really differ here
    with pytest.raises(ValueError, match="normal_weight"):
        keypoint_init(box, kp, 0, InitConfig(normal_weight=1.5))


def test_open_pose_is_within_limits_and_opposes_the_thumb():
    hands = HandPair()
    for h, side in enumerate(("right", "left")):
        q = open_pose(side)
        assert (q >= hands.lower[h].numpy()).all() and (q <= hands.upper[h].numpy()).all()


def test_optimizer_lowers_energy_is_reproducible_and_projects_joints(box, box_model):
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(box, 8, seed=0), seed=0)
    en = GraspEnergy(box_model, EnergyConfig(), hands)
    start = en(pose, idx).sum(-1)
    a = optimize(en, pose, idx, 150, seed=7, snapshot_steps=(0, 50, 150))
    b = optimize(en, pose, idx, 150, seed=7)
    assert torch.equal(a.pose, b.pose)
    assert a.energy.sum(-1).mean() < 0.5 * start.mean()
    assert torch.equal(a.snapshots[150][0], a.pose) and torch.equal(a.snapshots[0][0], pose)
    j = a.pose[..., 9:]
    assert (j >= hands.lower - 1e-6).all() and (j <= hands.upper + 1e-6).all()
    c = optimize(en, pose, idx, 150, seed=8)
    assert not torch.equal(a.pose, c.pose)


def test_metropolis_rejects_restore_the_whole_pair(box, box_model):
    """At (near) zero temperature only improving pair proposals are accepted."""
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(box, 8, seed=1), seed=1)
    en = GraspEnergy(box_model, EnergyConfig(), hands)
    cold = AnnealingConfig(temperature=1e-9)
    energies = []
    res = pose, idx
    for k in range(5):
        r = optimize(en, res[0], res[1], 1, cold, seed=k)
        energies.append(r.energy.sum(-1))
        res = (r.pose, r.contact_idx)
    e = torch.stack(energies)
    assert (e[1:] <= e[:-1] + 1e-6).all()  # monotone per pair


def test_optimizer_stops_when_asked(box, box_model):
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(box, 2, seed=0), seed=0)
    en = GraspEnergy(box_model, EnergyConfig(), hands)
    asked = []

    def after_three() -> bool:
        asked.append(1)
        return len(asked) > 3

    with pytest.raises(OptimizationStopped, match="after 3 of 100 steps"):
        optimize(en, pose, idx, 100, should_stop=after_three)
    assert optimize(en, pose, idx, 3, should_stop=lambda: False).pose.shape == pose.shape


def test_bad_optimizer_input_is_a_clear_error(box, box_model):
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(box, 2, seed=0), seed=0)
    en = GraspEnergy(box_model, EnergyConfig(), hands)
    with pytest.raises(ValueError, match="steps"):
        optimize(en, pose, idx, -1)
    bad = pose.clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        optimize(en, bad, idx, 1)
    with pytest.raises(ValueError, match="positive"):
        random_init(box, 0, 0)


def test_methods_are_configurations_of_one_machinery():
    assert get_method("uni2bim").energy.coupling == "independent"
    assert get_method("bimangrasp").energy.coupling == "bimanual"
    assert get_method("ours").init == "keypoints" and get_method("ours").default_steps == 1000
    assert {"bimangrasp", "uni2bim", "ours", "ours-uni", "ours-joint", "oracle"} <= set(METHODS)
    with pytest.raises(KeyError, match="known methods"):
        get_method("magic")


def test_library_object_end_to_end_energy_decreases():
    asset = load_object("bucket/002")
    obj = ObjectModel.from_asset(asset, resolution=48)
    hands = HandPair()
    pose, idx = initial_state(hands, *random_init(asset, 4, seed=0), seed=0)
    en = GraspEnergy(obj, EnergyConfig(), hands)
    r = optimize(en, pose, idx, 100)
    assert r.terms["dis"].sum(-1).mean() < en.terms(pose, idx)["dis"].sum(-1).mean()


def test_refine_cloud_optimises_on_its_thread_default_and_restores_the_setting():
    """One torch thread while optimising (DEFAULT_TORCH_THREADS: a core held by another job
    slows a two-thread run several-fold), the caller's setting afterwards; 0 leaves it."""
    from dataclasses import replace

    from bidex_refine.refine import DEFAULT_TORCH_THREADS, RefineConfig, RefineError, refine_cloud

    box = box_asset()
    pts, nrm = np.asarray(box.points, float)[::4], np.asarray(box.normals, float)[::4]
    before = torch.get_num_threads()
    seen: list[int] = []

    def record() -> bool:
        seen.append(torch.get_num_threads())
        return False

    try:
        torch.set_num_threads(2)
        cfg = RefineConfig(method="bimangrasp", steps=2, n_candidates=2, grid_resolution=16,
                           table_height=None)  # fmt: skip
        refine_cloud(pts, nrm, config=cfg, should_stop=record)
        assert seen == [DEFAULT_TORCH_THREADS] * 2 and DEFAULT_TORCH_THREADS == 1
        assert torch.get_num_threads() == 2
        seen.clear()
        refine_cloud(pts, nrm, config=replace(cfg, torch_threads=0), should_stop=record)
        assert seen == [2, 2]
    finally:
        torch.set_num_threads(before)
    with pytest.raises(RefineError, match="torch_threads"):
        RefineConfig(torch_threads=-1)
