"""DDPM grasp prior (bidex_baselines.ddpm): data, sampler, training, checkpoints.

The training test uses a synthetic task whose answer is known: two boxes with the same bbox
diagonal and centre (so the normalised frames coincide and only the encoder can tell them
apart), each with two grasp modes of its own (wrist positions, palm-facing rotations, joint
poses); a model that ignores the object embedding puts about half its samples on the other
box's modes and fails the 80% test (checked when this test was written).
"""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from bidex_affordance import datagen
from bidex_baselines.ddpm import (
    POSE_DIM,
    DDPMConfig,
    DDPMTrainConfig,
    GraspDiffusion,
    grasp_entry,
    joint_limits,
    load_ddpm,
    load_grasp_dataset,
    pose_stats,
    pose_vector,
    sample_grasps,
    save_ddpm,
    split_pose_vector,
    train_ddpm,
)
from bidex_common.grasp import BimanualGrasp
from bidex_refine.initializations import rotation_from_approach
from bidex_sim_bridge.fixtures import box_asset

pytestmark = pytest.mark.usefixtures("one_torch_thread")

LIM = joint_limits()  # [2, 22, 2]
SIZES = {"box": (0.16, 0.12, 0.12), "long_box": (0.10, 0.10, 0.1868)}  # equal diagonals
# per object: modes of (right wrist, left wrist, joint position as a fraction of the range)
MODES = {
    "box": [((0.13, 0, 0), (-0.13, 0, 0), 0.2), ((0, 0.11, 0), (0, -0.11, 0), 0.6)],
    "long_box": [((0, 0, 0.16), (0, 0, -0.16), 0.4), ((-0.10, 0, 0), (0.10, 0, 0), 0.8)],
}
SMALL = DDPMConfig(hidden=256, depth=3, embed_dim=128, time_dim=64,
                   encoder_widths=(32, 64, 128), object_points=256)  # fmt: skip


def make_asset(name: str):
    asset = box_asset(size=SIZES[name])
    asset.id = f"synthetic/{name}"
    return asset


def mode_pose(mode):
    pos = np.array([mode[0], mode[1]], dtype=float)
    rot = np.stack([rotation_from_approach(-p[None] / np.linalg.norm(p), np.zeros(1))[0]
                    for p in pos])  # palms face the object centre
    q = LIM[..., 0] + mode[2] * (LIM[..., 1] - LIM[..., 0])
    return pos, rot, q


def small_rotations(rng, n: int, deg: float) -> np.ndarray:
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ang = np.deg2rad(deg) * rng.normal(size=(n, 1, 1))
    k = np.zeros((n, 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k = k - k.transpose(0, 2, 1)
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k


def mode_samples(name: str, per_mode: int, rng):
    pos, rot, q = [], [], []
    for m in MODES[name]:
        mp, mr, mq = mode_pose(m)
        pos.append(mp + 0.005 * rng.normal(size=(per_mode, 2, 3)))
        noise = small_rotations(rng, 2 * per_mode, 3.0).reshape(per_mode, 2, 3, 3)
        rot.append(np.einsum("nhij,hjk->nhik", noise, mr))
        q.append(np.clip(mq + 0.03 * rng.normal(size=(per_mode, 2, 22)), LIM[..., 0],
                         LIM[..., 1]))  # fmt: skip
    return np.concatenate(pos), np.concatenate(rot), np.concatenate(q)


def near_mode(pos, rot, q, mode, tol_m=0.03, tol_deg=20.0, tol_q=0.1) -> np.ndarray:
    """Per sample: both wrists within tol_m and tol_deg, joints within tol_q (mean abs)."""
    mp, mr, mq = mode_pose(mode)
    dp = np.linalg.norm(pos - mp, axis=-1).max(-1)
    cos = (np.einsum("nhij,hij->nh", rot, mr) - 1) / 2
    dr = np.degrees(np.arccos(np.clip(cos, -1, 1))).max(-1)
    dq = np.abs(q - mq).mean((-1, -2))
    return (dp < tol_m) & (dr < tol_deg) & (dq < tol_q)


def assert_valid(pos, rot, q, n):
    assert pos.shape == (n, 2, 3) and rot.shape == (n, 2, 3, 3) and q.shape == (n, 2, 22)
    assert np.isfinite(pos).all() and np.isfinite(rot).all() and np.isfinite(q).all()
    rtr = np.einsum("nhji,nhjk->nhik", rot, rot)
    assert np.abs(rtr - np.eye(3)).max() < 1e-9
    assert np.allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    assert (q >= LIM[None, ..., 0]).all() and (q <= LIM[None, ..., 1]).all()
    assert all(p is None for p in BimanualGrasp(pos, rot, q).problems())



@pytest.fixture(scope="module")
def assets():
    return {k: make_asset(k) for k in MODES}


@pytest.fixture(scope="module")
def trained(assets, tmp_path_factory):
    rng = np.random.default_rng(0)
    dataset = [grasp_entry(assets[k], *mode_samples(k, 200, rng)) for k in MODES]
    torch.manual_seed(0)
    model = GraspDiffusion(SMALL)
    out = tmp_path_factory.mktemp("ddpm")
    cfg = DDPMTrainConfig(steps=400, lr=3e-3, batch=256, warmup_steps=30, seed=0,
                          checkpoint_every=200, log_every=50)  # fmt: skip
    result = train_ddpm(model, dataset, cfg, out, resume=False, progress=False)
    return SimpleNamespace(model=model, dataset=dataset, result=result, out=out, cfg=cfg)


# ----------------------------------------------------------------------------- units


def test_config_round_trip_and_validation():
    cfg = DDPMConfig(timesteps=50, schedule="cosine", encoder_widths=(16, 32), clip_denoised=4)
    assert DDPMConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="schedule"):
        DDPMConfig(schedule="quadratic")
    with pytest.raises(ValueError, match="unknown DDPMConfig keys"):
        DDPMConfig.from_dict({**cfg.to_dict(), "width": 3})
    with pytest.raises(ValueError):
        DDPMTrainConfig(batch=0)


def test_pose_vector_round_trip(assets):
    asset = assets["long_box"]
    pos, rot, q = mode_samples("long_box", 5, np.random.default_rng(1))
    com, scale = np.asarray(asset.com), asset.bbox_diagonal / 2
    vec = pose_vector(pos + com, rot, q, com, scale)
    assert vec.shape == (10, POSE_DIM) and vec.dtype == np.float32
    assert np.allclose(vec[:, :3], pos[:, 0] / scale, atol=1e-6)  # (t - com) / scale
    assert np.allclose(vec[:, 31:34], pos[:, 1] / scale, atol=1e-6)
    p2, r2, q2 = split_pose_vector(vec, com, scale)
    assert np.allclose(p2, pos + com, atol=1e-6) and np.allclose(q2, q, atol=1e-6)
    assert np.allclose(r2, rot, atol=1e-6)
    # projection: a sheared 6D vector still gives a rotation; out-of-range joints are clipped
    bad = vec.copy()
    bad[:, 3:9] = [2.0, 0.1, 0.0, 1.0, 1.0, 0.0]
    bad[:, 9:31] = 10.0
    bad[0, 34:40] = 0.0  # degenerate 6D: both columns zero
    p3, r3, q3 = split_pose_vector(bad, com, scale)
    assert_valid(p3, r3, q3, 10)
    assert np.allclose(q3[:, 0], LIM[0, :, 1])


def test_stats_are_per_dimension_mean_and_std(assets):
    rng = np.random.default_rng(2)
    data = [grasp_entry(assets[k], *mode_samples(k, 20, rng)) for k in MODES]
    stats = pose_stats(data, min_std=1e-2)
    allp = np.concatenate([d["poses"] for d in data])
    assert np.allclose(stats["mean"], allp.mean(0), atol=1e-5)
    assert np.allclose(stats["std"], np.maximum(allp.std(0), 1e-2), atol=1e-5)
    assert (stats["std"] >= 1e-2).all()


@pytest.mark.parametrize("schedule", ["linear", "cosine"])
def test_sampler_recovers_a_point_mass_with_the_exact_noise(schedule):
    """With the analytic eps of a point mass at x*, ancestral sampling (full and respaced)
    must land on x*: checks the posterior coefficients and the respacing."""
    model = GraspDiffusion(DDPMConfig(schedule=schedule, hidden=8, depth=1, embed_dim=4))
    target = torch.randn(POSE_DIM, generator=torch.Generator().manual_seed(3))
    abar = model.alphas_cumprod

    def exact_eps(x, t, emb):
        a = abar[t].unsqueeze(-1)
        return (x - a.sqrt() * target) / (1 - a).sqrt()

    model.eps = exact_eps
    for steps in (None, 10):
        x = model.sample_standardised(torch.zeros(1, 4), 16, torch.Generator().manual_seed(0),
                                      steps)  # fmt: skip
        assert (x - target).abs().max() < 1e-4, steps
    assert abar[-1] < 1e-3  # the schedule destroys the signal


def test_load_grasp_dataset_reads_datagen_shards(assets, tmp_path, monkeypatch):
    # the real shard writer, with the (slow, here irrelevant) keypoint labelling stubbed out
    monkeypatch.setattr(datagen, "label_object", lambda asset, grasps, cfg: SimpleNamespace(
        keypoints=np.zeros((len(grasps), 2), dtype=np.int64), sigma=0.01))
    cfg = datagen.DatagenConfig(steps=0, candidates=8)
    rng = np.random.default_rng(4)
    box, long_box = assets["box"], assets["long_box"]
    pos, rot, q = mode_samples("box", 3, rng)
    datagen.write_shard(tmp_path, box, cfg, BimanualGrasp(pos, rot, q, object_id=box.id), 8,
                        {"success": 6}, 0.0)  # fmt: skip
    datagen.write_shard(tmp_path, long_box, cfg, None, 8, {"penetration": 8}, 0.0)
    loader = {a.id: a for a in (box, long_box)}.__getitem__
    data = load_grasp_dataset(tmp_path, loader=loader)
    assert [d["object_id"] for d in data] == [box.id]  # no valid grasps: skipped
    d = data[0]
    assert d["poses"].shape == (6, POSE_DIM) and d["points"].shape == (8192, 3)
    assert np.isclose(d["scale"], box.bbox_diagonal / 2)
    assert np.allclose(d["poses"], pose_vector(pos, rot, q, box.com, d["scale"]), atol=1e-6)
    assert load_grasp_dataset(tmp_path, object_ids=[long_box.id], loader=loader) == []
    bad = datagen.shard_path(tmp_path, "synthetic/zz_broken")
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="zz_broken"):
        load_grasp_dataset(tmp_path, loader=loader)


def test_resume_continues_like_an_uninterrupted_run(assets, tmp_path):
    rng = np.random.default_rng(5)
    data = [grasp_entry(assets[k], *mode_samples(k, 10, rng)) for k in MODES]
    tiny = DDPMConfig(hidden=32, depth=1, embed_dim=16, time_dim=16, encoder_widths=(16,),
                      object_points=64)  # fmt: skip
    cfg = DDPMTrainConfig(steps=6, batch=16, warmup_steps=2, checkpoint_every=100)
    torch.manual_seed(0)
    a = GraspDiffusion(tiny)
    train_ddpm(a, data, cfg, tmp_path / "a", progress=False)
    torch.manual_seed(0)
    b = GraspDiffusion(tiny)
    first = train_ddpm(b, data, cfg, tmp_path / "b", progress=False, stop_after=3)
    assert first["step"] == 3
    b = GraspDiffusion(tiny)  # a fresh process: everything comes from last.pt
    second = train_ddpm(b, data, cfg, tmp_path / "b", progress=False)
    assert second["start_step"] == 3 and second["step"] == 6
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.allclose(va, vb, atol=1e-6), k
    with pytest.raises(ValueError, match="last.pt.*config differs"):
        train_ddpm(GraspDiffusion(DDPMConfig(hidden=48, depth=1, embed_dim=16, time_dim=16,
                                             encoder_widths=(16,), object_points=64)),
                   data, cfg, tmp_path / "b", progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="last.pt.*another dataset"):
        train_ddpm(GraspDiffusion(tiny), data[:1], cfg, tmp_path / "b", progress=False)


# ----------------------------------------------------------------------------- trained model


def test_training_recovers_the_modes_of_each_object(trained, assets):
    hist = trained.result["history"]
    assert trained.result["step"] == 400 and hist[-1]["loss"] < 0.5 * hist[0]["loss"]
    means = {}
    for name in MODES:
        pos, rot, q = sample_grasps(trained.model, assets[name], 128, seed=1)
        own = np.stack([near_mode(pos, rot, q, m) for m in MODES[name]])
        other = np.stack([near_mode(pos, rot, q, m) for k in MODES if k != name
                          for m in MODES[k]])  # fmt: skip
        assert own.any(0).mean() > 0.8, (name, own.mean(1))
        assert (own.mean(1) > 0.2).all(), (name, own.mean(1))  # both modes, no collapse
        assert other.any(0).mean() < 0.1, (name, other.mean(1))  # the conditioning matters
        means[name] = np.abs(pos[:, 0]).mean(0)
    assert np.abs(means["box"] - means["long_box"]).max() > 0.05


def test_samples_are_valid_grasps(trained, assets):
    for n, steps in ((64, None), (5, 10), (1, 1)):
        pos, rot, q = sample_grasps(trained.model, assets["box"], n, seed=7, steps=steps)
        assert_valid(pos, rot, q, n)
    with pytest.raises(ValueError):
        sample_grasps(trained.model, assets["box"], 0)


def test_checkpoint_round_trip_gives_identical_samples(trained, assets, tmp_path):
    model, config, stats = load_ddpm(trained.out / "last.pt")
    assert config == SMALL and not model.training
    assert np.array_equal(stats["mean"], trained.model.pose_mean.numpy())
    assert np.array_equal(stats["std"], trained.model.pose_std.numpy())
    a = sample_grasps(trained.model, assets["long_box"], 16, seed=11)
    b = sample_grasps(model, assets["long_box"], 16, seed=11)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    c = sample_grasps(model, assets["long_box"], 16, seed=12)
    assert not np.allclose(a[0], c[0])
    again = load_ddpm(save_ddpm(tmp_path / "copy.pt", model))[0]
    d = sample_grasps(again, assets["long_box"], 16, seed=11)
    assert all(np.array_equal(x, y) for x, y in zip(a, d, strict=True))


def test_corrupt_or_foreign_checkpoints_raise_naming_the_file(trained, tmp_path):
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not a checkpoint" * 10)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((trained.out / "last.pt").read_bytes()[:2000])
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "bidex-affordance", "format_version": 1}, foreign)
    old = tmp_path / "old.pt"
    payload = torch.load(trained.out / "last.pt", weights_only=True)
    torch.save({**payload, "format_version": 99}, old)
    shape = tmp_path / "shape.pt"
    cfg = json.loads(payload["config"])
    torch.save({**payload, "config": json.dumps({**cfg, "hidden": 128})}, shape)
    for path, what in ((garbage, "corrupt"), (truncated, "corrupt"), (foreign, "not a"),
                       (old, "version"), (shape, "do not match"),
                       (tmp_path / "missing.pt", "not found")):  # fmt: skip
        with pytest.raises(ValueError, match=what) as err:
            load_ddpm(path)
        assert str(path) in str(err.value)


def test_sampling_is_batched_and_fast(trained, assets):
    t0 = time.perf_counter()
    pos, _, _ = sample_grasps(trained.model, assets["box"], 64, seed=3)
    assert time.perf_counter() - t0 < 5.0 and len(pos) == 64
