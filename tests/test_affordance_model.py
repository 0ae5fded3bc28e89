"""Collaborative affordance model: PointNet++ ops, heads, predict(), checkpoints, training.

The learning test trains a small configuration of the same code on procedural spheres and
boxes (first target: a Gaussian at the max-x point; second target: a Gaussian at the point
farthest from the first keypoint) and checks held-out AP and that the conditioning matters.
"""

import dataclasses
import json
import time

import numpy as np
import pytest
import torch

from bidex_affordance.checkpoint import (
    FORMAT,
    FORMAT_VERSION,
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from bidex_affordance.model import (
    AffordanceConfig,
    AffordanceNet,
    ball_query,
    count_parameters,
    farthest_point_sample,
    normalize_cloud,
    select_keypoint,
    three_nn_interpolate,
)
from bidex_affordance.train import TrainConfig, evaluate, point_weights, train

torch.set_num_threads(1)

SMALL = AffordanceConfig(
    train_points=512, sa_npoints=(128, 32), sa_radii=(0.25, 0.5), sa_nsamples=(16, 16),
    sa_mlps=((32, 32, 64), (64, 64, 128)), global_mlp=(128, 256),
    fp_mlps=((128, 128), (128, 64), (64,)), feature_dim=64, head_hidden=64, dropout=0.0,
)
TINY = dataclasses.replace(
    SMALL, train_points=128, sa_npoints=(32, 8), sa_nsamples=(8, 8),
    sa_mlps=((16, 16), (16, 32)), global_mlp=(32,), fp_mlps=((32,), (32,), ()), feature_dim=32,
    head_hidden=16,
)


# ----------------------------------------------------------------------------- synthetic data


def _rotation(rng):
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _cloud(rng, n, kind):
    """Surface points and normals of a random sphere or rotated box (metres)."""
    if kind == "sphere":
        p = rng.normal(size=(n, 3))
        p /= np.linalg.norm(p, axis=1, keepdims=True)
        nrm = p.copy()
        p *= rng.uniform(0.1, 0.3)
    else:
        ext = rng.uniform(0.05, 0.3, size=3)
        areas = np.repeat([ext[1] * ext[2], ext[0] * ext[2], ext[0] * ext[1]], 2)
        face = rng.choice(6, size=n, p=areas / areas.sum())
        p = rng.uniform(-1, 1, size=(n, 3))
        nrm = np.zeros((n, 3))
        ax, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
        p[np.arange(n), ax] = sign
        nrm[np.arange(n), ax] = sign
        p *= ext
        # a rotation whose max-x corner is unique by a margin (else "max-x point" is ill-posed)
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T * ext
        while True:
            rot = _rotation(rng)
            xs = np.sort((corners @ rot.T)[:, 0])
            if xs[-1] - xs[-2] > 0.25 * ext.max():
                break
        p, nrm = p @ rot.T, nrm @ rot.T
    return (p + rng.uniform(-0.5, 0.5, 3)).astype(np.float32), nrm.astype(np.float32)


def _gauss(p, c, sigma):
    return np.exp(-((p - c) ** 2).sum(1) / (2 * sigma**2)).astype(np.float32)


def _farthest(p, i):
    return int(np.linalg.norm(p - p[i], axis=1).argmax())


def synthetic_samples(seed, n_clouds, pairs_per_cloud, n=1024):
    rng = np.random.default_rng(seed)
    out = []
    for c in range(n_clouds):
        p, nrm = _cloud(rng, n, "sphere" if c % 2 == 0 else "box")
        sigma = 0.05 * np.linalg.norm(p.max(0) - p.min(0))
        i_max = int(p[:, 0].argmax())
        first = _gauss(p, p[i_max], sigma)
        for k in range(pairs_per_cloud):
            fi = i_max if k == 0 else int(rng.integers(n))
            out.append({"points": p, "normals": nrm, "first_heatmap": first, "first_index": fi,
                        "second_heatmap": _gauss(p, p[_farthest(p, fi)], sigma),
                        "object_id": f"{seed}-{c}"})
    return out


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """SMALL model trained 150 steps (batch 4 x 512 points) on 32 clouds; held-out metrics."""
    torch.manual_seed(0)
    model = AffordanceNet(SMALL)
    train_set, test_set = synthetic_samples(1, 32, 4), synthetic_samples(2, 8, 4)
    cfg = TrainConfig(steps=150, batch_size=4, lr=3e-3, warmup_steps=10, checkpoint_every=100,
                      log_every=25)
    t0 = time.perf_counter()
    result = train(model, train_set, cfg, tmp_path_factory.mktemp("syn"), progress=False)
    seconds = time.perf_counter() - t0
    gt, pred = evaluate(model, test_set, "gt"), evaluate(model, test_set, "pred")
    print(f"\nsynthetic: 150 steps in {seconds:.1f} s; held-out first {gt['first']}; "
          f"second|GT {gt['second']}; second|pred {pred['second']}")
    return {"model": model, "result": result, "gt": gt, "pred": pred, "test": test_set}


# ----------------------------------------------------------------------------- ops


def test_fps_indices_unique_and_spread():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 2000, 3, generator=g)
    idx = farthest_point_sample(xyz, 256)
    assert idx.shape == (2, 256) and idx.dtype == torch.long
    for b in range(2):
        assert len(set(idx[b].tolist())) == 256
    sel = xyz[0, idx[0]]
    rnd = xyz[0, torch.randperm(2000, generator=g)[:256]]

    def min_gap(p):
        return torch.cdist(p, p).add(torch.eye(len(p)) * 9).min()

    assert min_gap(sel) > 2 * min_gap(rnd)  # FPS spreads its points out
    assert torch.equal(farthest_point_sample(xyz[:, :10], 16), torch.arange(10).expand(2, 10))


def test_ball_query_toy_cloud():
    xyz = torch.tensor([[[0.1 * i, 0.0, 0.0] for i in range(10)]])
    centres = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [5.0, 0.0, 0.0]]])
    idx = ball_query(0.25, 5, xyz, centres)
    assert idx[0, 0].tolist() == [0, 1, 2, 0, 0]  # 3 inside, padded with the first
    assert sorted(idx[0, 1].tolist()) == [3, 4, 5, 6, 7]  # 5 inside (0.3 .. 0.7)
    assert idx[0, 2].tolist() == [9] * 5  # empty ball: nearest point
    # priority decides which in-ball points are kept (and their order)
    prio = torch.arange(10, 0, -1).float()
    assert idx.shape == (1, 3, 5)
    assert ball_query(0.25, 2, xyz, centres, prio)[0, 1].tolist() == [7, 6]
    # random priorities: always inside the ball
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(1, 500, 3, generator=g)
    ctr = pts[:, :20]
    ids = ball_query(0.2, 16, pts, ctr, torch.rand(500, generator=g))
    d = (pts[0, ids[0]] - ctr[0, :, None]).norm(dim=-1)
    assert (d <= 0.2 + 1e-6).all()


def test_three_nn_interpolation_exact_at_known_points():
    g = torch.Generator().manual_seed(2)
    known = torch.rand(1, 20, 3, generator=g)
    feat = torch.rand(1, 20, 4, generator=g)
    out = three_nn_interpolate(known, known, feat)
    assert torch.allclose(out, feat, atol=1e-5)


def test_normalize_cloud():
    p = torch.rand(1, 100, 3) * torch.tensor([0.7, 0.2, 0.3]) + 5.0
    q, c, s = normalize_cloud(p)
    assert torch.allclose(q.mean(1), torch.zeros(1, 3), atol=1e-5)
    ext = q.amax(1) - q.amin(1)
    assert ext.norm().item() == pytest.approx(2.0, rel=1e-5)  # half-diagonal = 1


# ----------------------------------------------------------------------------- model


def test_default_model_shapes_range_and_size(tmp_path):
    torch.manual_seed(0)
    model = AffordanceNet()
    n_params = count_parameters(model)
    print(f"\ndefault AffordanceNet: {n_params} parameters")
    assert n_params < 1_500_000
    pts = torch.randn(2, 1024, 3) * 0.2
    nrm = pts / pts.norm(dim=-1, keepdim=True)
    model.eval()
    with torch.no_grad():
        f = model.encode(pts, nrm)
        h1 = model.first_heatmap(f)
        h2 = model.second_heatmap(f, pts, pts[:, 0])
    assert f.shape == (2, 1024, model.config.feature_dim) and f.dtype == torch.float32
    assert h1.shape == h2.shape == (2, 1024)
    assert ((h1 >= 0) & (h1 <= 1)).all() and ((h2 >= 0) & (h2 <= 1)).all()
    path = save_checkpoint(tmp_path / "m.pt", model)
    assert path.stat().st_size < 20 * 2**20


def test_encode_invariant_to_translation_and_scale():
    torch.manual_seed(0)
    model = AffordanceNet(TINY).eval()
    pts = torch.randn(1, 300, 3) * 0.2
    nrm = pts / pts.norm(dim=-1, keepdim=True)
    with torch.no_grad():
        a = model.encode(pts, nrm)
        b = model.encode(pts * 2.5 + torch.tensor([1.0, -2.0, 0.5]), nrm)
    assert torch.allclose(a, b, atol=2e-3)  # float32 round-off through Fourier features


def test_joint_mode_ignores_first_keypoint():
    torch.manual_seed(0)
    model = AffordanceNet(dataclasses.replace(TINY, mode="joint")).eval()
    pts = torch.randn(1, 200, 3) * 0.2
    with torch.no_grad():
        f = model.encode(pts, pts)
        j = model.joint_logits(f)
        s_a = model.second_logits(f, pts, pts[:, 0])
        s_b = model.second_logits(f, pts, pts[:, 7])
    assert j.shape == (1, 200, 2)
    assert torch.equal(s_a, s_b) and torch.equal(s_a, j[..., 1])
    assert torch.equal(model.first_logits(f), j[..., 0])
    with pytest.raises(RuntimeError):
        AffordanceNet(TINY).joint_logits(f)


def test_sequential_second_depends_on_first_keypoint():
    torch.manual_seed(0)
    model = AffordanceNet(TINY).eval()
    pts = torch.randn(1, 200, 3) * 0.2
    with torch.no_grad():
        f = model.encode(pts, pts)
        assert not torch.equal(model.second_logits(f, pts, pts[:, 0]),
                               model.second_logits(f, pts, pts[:, 7]))


def test_config_validation_and_dict_round_trip():
    cfg = AffordanceConfig(mode="joint")
    assert AffordanceConfig.from_dict(cfg.to_dict()) == cfg
    assert AffordanceConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="mode"):
        AffordanceConfig(mode="pairs")
    with pytest.raises(ValueError, match="unknown"):
        AffordanceConfig.from_dict({"mode": "joint", "wings": 2})


def test_select_keypoint():
    h = torch.tensor([0.1, 0.9, 0.3, 0.85])
    assert select_keypoint(h) == 1
    hb = torch.stack([h, h.flip(0)])
    assert select_keypoint(hb).tolist() == [1, 2]
    draws = [select_keypoint(h, "sample", 0.1, torch.Generator().manual_seed(5)) for _ in range(3)]
    assert len(set(draws)) == 1  # same seed, same draw
    g = torch.Generator().manual_seed(0)
    many = {select_keypoint(h, "sample", 1.0, g) for _ in range(200)}
    assert many == {0, 1, 2, 3}  # high temperature: diverse
    g = torch.Generator().manual_seed(0)
    assert {select_keypoint(h, "sample", 1e-3, g) for _ in range(50)} == {1}  # ~argmax
    with pytest.raises(ValueError, match="temperature"):
        select_keypoint(h, "sample", 0.0)
    with pytest.raises(ValueError, match="mode"):
        select_keypoint(h, "best")


# ----------------------------------------------------------------------------- predict()


@pytest.mark.parametrize("kw", [{}, {"second_first_feature": True}, {"mode": "joint"}])
def test_second_maps_of_one_cloud_equal_the_batched_ones(kw):
    # the inference path (first layer's feature part once, a few conditionings per pass)
    # gives the numbers of the batched head, for an odd count across chunk boundaries; and
    # configurations it does not cover take the batched path
    model = _tiny_model(**kw).eval()
    pts = torch.randn(1, 300, 3) * 0.2
    first = pts[0, [0, 7, 19, 55, 123]]
    with torch.no_grad():
        f = model.encode(pts, pts)
        batched = model.second_heatmap(f.expand(5, -1, -1), pts.expand(5, -1, -1), first)
        fast = model.second_heatmaps_one_cloud(f, pts, first)
    assert fast.shape == (5, 300)
    torch.testing.assert_close(fast, batched, atol=1e-6, rtol=1e-5)
    assert not torch.equal(fast[0], fast[1]) or kw.get("mode") == "joint"


def _sphere(n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return (0.2 * p).astype(np.float32), p.astype(np.float32)


def test_predict_pairs_samples_distinct_pairs_and_predict_is_pair_zero():
    import torch

    model = AffordanceNet(TINY).eval()
    pts, nrm = _sphere(512)
    out = model.predict_pairs(pts, nrm, 8, "sample", 0.05, torch.Generator().manual_seed(2))
    assert out["first_indices"].shape == out["second_indices"].shape == (8,)
    np.testing.assert_array_equal(out["first_points"], pts[out["first_indices"]])
    assert len(set(out["first_indices"].tolist())) > 1
    # each second keypoint comes from the map conditioned on its own first keypoint
    one = model.predict(pts, nrm, first_index=int(out["first_indices"][3]))
    again = model.predict_pairs(pts, nrm, 1, "argmax", first_index=int(out["first_indices"][3]))
    assert one["second_index"] == int(again["second_indices"][0])
    argmax = model.predict_pairs(pts, nrm, 3, "argmax")
    assert len(set(argmax["first_indices"].tolist())) == 1
    with pytest.raises(ValueError, match="positive"):
        model.predict_pairs(pts, nrm, 0)


def test_predict_rejects_bad_input():
    model = AffordanceNet(TINY)
    pts, nrm = _sphere(100)
    with pytest.raises(ValueError, match="empty"):
        model.predict(np.zeros((0, 3)), np.zeros((0, 3)))
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="points contains NaN"):
        model.predict(bad, nrm)
    bad[3, 1] = np.inf
    with pytest.raises(ValueError, match="NaN or inf"):
        model.predict(bad, nrm)
    with pytest.raises(ValueError, match="normals contains NaN"):
        model.predict(pts, np.where(np.arange(100)[:, None] == 5, np.nan, nrm))
    with pytest.raises(ValueError, match=r"shape \[N, 3\]"):
        model.predict(pts[:, :2], nrm[:, :2])
    with pytest.raises(ValueError, match=r"shape \[N, 3\]"):
        model.predict(pts.ravel(), nrm.ravel())
    with pytest.raises(ValueError, match="differ"):
        model.predict(pts, nrm[:50])
    with pytest.raises(ValueError, match="numeric"):
        model.predict([["a", "b", "c"]], nrm[:1])
    with pytest.raises(ValueError, match="out of range"):
        model.predict(pts, nrm, first_index=100)


def test_predict_8192_deterministic_sampling_and_its_reported_time():
    """Latency is measured by `bidex bench predict`, not asserted here (the machine is
    shared); the ``seconds`` predict reports must be the time of the call itself."""
    torch.manual_seed(0)
    model = AffordanceNet()  # default size, full 8192-point cloud
    pts, nrm = _sphere(8192)
    model.train()
    a = model.predict(pts, nrm)
    assert model.training  # mode restored
    t0 = time.perf_counter()
    b = model.predict(pts, nrm)
    wall = time.perf_counter() - t0
    assert 0 < b["seconds"] <= wall
    assert a["first_heatmap"].shape == a["second_heatmap"].shape == (8192,)
    assert a["first_heatmap"].dtype == np.float32
    assert 0 <= a["first_heatmap"].min() and a["second_heatmap"].max() <= 1
    assert a["first_index"] == b["first_index"] and a["second_index"] == b["second_index"]
    assert np.array_equal(a["first_heatmap"], b["first_heatmap"])
    assert a["first_index"] == int(np.argmax(a["first_heatmap"]))
    s1 = model.predict(pts, nrm, "sample", 0.05, torch.Generator().manual_seed(3))
    s2 = model.predict(pts, nrm, "sample", 0.05, torch.Generator().manual_seed(3))
    assert (s1["first_index"], s1["second_index"]) == (s2["first_index"], s2["second_index"])
    assert np.array_equal(s1["second_heatmap"], s2["second_heatmap"])


# ----------------------------------------------------------------------------- learning


def test_synthetic_learning_first_and_second(trained):
    gt, pred = trained["gt"], trained["pred"]
    assert trained["result"]["step"] == 150
    hist = trained["result"]["history"]
    assert hist[-1]["loss"] < 0.6 * hist[0]["loss"]
    assert gt["first"]["ap"] > 0.7, gt["first"]
    assert gt["second"]["ap"] > 0.6, gt["second"]
    assert gt["first"]["count"] == 8 and gt["second"]["count"] == 32
    # predicted conditioning is scored against each pair's own target: random first
    # keypoints there, so it must be clearly worse than GT conditioning
    assert pred["second"]["ap"] < gt["second"]["ap"]


def test_synthetic_second_map_follows_the_first_keypoint(trained):
    model, moved = trained["model"], []
    for s in trained["test"][::4]:  # one per held-out object
        p, n = s["points"], s["normals"]
        diag = np.linalg.norm(p.max(0) - p.min(0))
        i_a, i_b = int(p[:, 0].argmax()), int(p[:, 0].argmin())
        out_a = model.predict(p, n, first_index=i_a)
        out_b = model.predict(p, n, first_index=i_b)
        moved.append(np.linalg.norm(out_a["second_point"] - out_b["second_point"]) / diag)
        # and the second argmax lands near the GT farthest point of that first keypoint
        err = np.linalg.norm(out_a["second_point"] - p[_farthest(p, i_a)]) / diag
        assert err < 0.15, err
        assert np.abs(out_a["second_heatmap"] - out_b["second_heatmap"]).mean() > 0.01
    assert np.median(moved) > 0.4, moved


def test_untrained_model_fails_the_learning_bar(trained):
    """The AP thresholds above are not met by chance."""
    torch.manual_seed(1)
    fresh = AffordanceNet(SMALL)
    ev = evaluate(fresh, trained["test"], "gt")
    assert ev["first"]["ap"] < 0.3 and ev["second"]["ap"] < 0.3


# ----------------------------------------------------------------------------- checkpoints


def _tiny_model(seed=0, **kw):
    torch.manual_seed(seed)
    return AffordanceNet(dataclasses.replace(TINY, **kw))


def test_checkpoint_round_trip(tmp_path):
    model = _tiny_model()
    extra = {"step": 7, "metrics": {"ap": np.float32(0.5)}, "command": "bidex train",
             "arr": np.arange(3), "path": tmp_path}
    path = save_checkpoint(tmp_path / "c.pt", model, model.config, extra)
    assert [p.name for p in tmp_path.iterdir()] == ["c.pt"]  # no temp file left
    loaded, cfg, ex = load_checkpoint(path)
    assert cfg == model.config and not loaded.training
    assert ex["step"] == 7 and ex["metrics"]["ap"] == pytest.approx(0.5)
    assert ex["command"] == "bidex train" and ex["arr"].tolist() == [0, 1, 2]
    pts, nrm = _sphere(300)
    a, b = model.predict(pts, nrm), loaded.predict(pts, nrm)
    assert np.array_equal(a["first_heatmap"], b["first_heatmap"])
    assert np.array_equal(a["second_heatmap"], b["second_heatmap"])
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == FORMAT and raw["format_version"] == FORMAT_VERSION
    assert isinstance(raw["config"], str)
    with pytest.raises(TypeError, match="cannot store"):
        save_checkpoint(tmp_path / "d.pt", model, extra={"bad": object()})
    assert not (tmp_path / "d.pt").exists()


def test_checkpoint_errors_name_the_file(tmp_path):
    model = _tiny_model()
    good = save_checkpoint(tmp_path / "good.pt", model)
    data = good.read_bytes()

    def expect(path, match):
        with pytest.raises(CheckpointError, match=match) as ei:
            load_checkpoint(path)
        assert str(path) in str(ei.value)
        assert isinstance(ei.value, ValueError)

    expect(tmp_path / "missing.pt", "not found")
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    expect(tmp_path / "trunc.pt", "truncated or corrupt")
    (tmp_path / "noise.pt").write_bytes(np.random.default_rng(0).bytes(5000))
    expect(tmp_path / "noise.pt", "truncated or corrupt")
    raw = torch.load(good, weights_only=True)
    torch.save({**raw, "format_version": 99}, tmp_path / "v99.pt")
    expect(tmp_path / "v99.pt", "format version 99")
    torch.save({"weights": raw["state_dict"]}, tmp_path / "foreign.pt")
    expect(tmp_path / "foreign.pt", "not a bidex-affordance checkpoint")
    other = _tiny_model(head_hidden=24)  # same keys, other shapes
    torch.save({**raw, "state_dict": other.state_dict()}, tmp_path / "shapes.pt")
    expect(tmp_path / "shapes.pt", "do not match")
    joint = _tiny_model(mode="joint")  # other keys
    torch.save({**raw, "state_dict": joint.state_dict()}, tmp_path / "keys.pt")
    expect(tmp_path / "keys.pt", "do not match")
    cfg = {**model.config.to_dict(), "wings": 2}
    torch.save({**raw, "config": json.dumps(cfg)}, tmp_path / "cfg.pt")
    expect(tmp_path / "cfg.pt", "invalid model config")


# ----------------------------------------------------------------------------- training


def test_point_weights_balance_hot_and_cold():
    t = torch.zeros(1, 100)
    t[0, :2] = 1.0
    w = point_weights(t)
    assert w.sum().item() == pytest.approx(1.0)
    assert w[0, :2].sum().item() == pytest.approx(0.5)
    assert torch.allclose(point_weights(t, "none"), torch.full((1, 100), 0.01))


def test_train_resume_continues_exactly(tmp_path):
    samples = synthetic_samples(3, 4, 2, n=256)
    cfg = TrainConfig(steps=6, batch_size=2, lr=3e-3, warmup_steps=2, checkpoint_every=4,
                      log_every=2)
    full = _tiny_model()
    r_full = train(full, samples, cfg, tmp_path / "a", progress=False)
    assert r_full["step"] == 6 and r_full["start_step"] == 0
    part = _tiny_model()
    r1 = train(part, samples, cfg, tmp_path / "b", progress=False, stop_after=3)
    assert r1["step"] == 3
    assert load_checkpoint(tmp_path / "b" / "last.pt")[2]["step"] == 3
    resumed = _tiny_model(seed=123)  # other init: everything must come from the checkpoint
    r2 = train(resumed, samples, cfg, tmp_path / "b", progress=False, command="test")
    assert r2["start_step"] == 3 and r2["step"] == 6
    for (k, v), v2 in zip(full.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.allclose(v, v2, atol=1e-6), k
    _, _, extra = load_checkpoint(tmp_path / "b" / "last.pt")
    assert extra["step"] == 6 and extra["command"] == "test" and "optimizer" in extra
    assert [h["step"] for h in extra["history"]] == [2, 4, 6]
    # finished: a further call does nothing
    assert train(resumed, samples, cfg, tmp_path / "b", progress=False)["start_step"] == 6
    # another architecture cannot resume this run, nor can other settings or other data
    with pytest.raises(CheckpointError, match="differs"):
        train(_tiny_model(head_hidden=24), samples, cfg, tmp_path / "b", progress=False)
    with pytest.raises(CheckpointError, match=r"other settings \(lr 0.003 -> 0.001\)"):
        train(_tiny_model(), samples, dataclasses.replace(cfg, lr=1e-3), tmp_path / "b",
              progress=False)
    with pytest.raises(CheckpointError, match="num_samples 8 -> 6"):
        train(_tiny_model(), samples[:6], cfg, tmp_path / "b", progress=False)
    # as many samples, other labels (a changed first-hand target): not the same run either
    relabelled = [s | {"first_heatmap": np.sqrt(s["first_heatmap"])} for s in samples]
    with pytest.raises(CheckpointError, match="training samples"):
        train(_tiny_model(), relabelled, cfg, tmp_path / "b", progress=False)
    # nor can the same pairs with the other second-hand target definition
    compatible = [s | {"second_target": "compatible"} for s in samples]
    with pytest.raises(CheckpointError, match="training samples"):
        train(_tiny_model(), compatible, cfg, tmp_path / "b", progress=False)
    # the cadence of logs and checkpoints may change on resume
    assert train(_tiny_model(), samples, dataclasses.replace(cfg, log_every=1), tmp_path / "b",
                 progress=False)["start_step"] == 6  # fmt: skip


def test_a_fresh_run_removes_the_old_state_and_a_nan_loss_stops_training(tmp_path):
    samples = synthetic_samples(3, 4, 2, n=256)
    cfg = TrainConfig(steps=4, batch_size=2, warmup_steps=1, checkpoint_every=2)
    train(_tiny_model(), samples, cfg, tmp_path, progress=False)
    assert (tmp_path / "last.pt").exists()
    broken = _tiny_model()
    with torch.no_grad():
        next(broken.parameters()).fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="loss is nan at step 0 .nothing saved"):
        train(broken, samples, cfg, tmp_path, resume=False, progress=False)
    # the interrupted fresh run left no old state behind that a later run would resume
    assert not (tmp_path / "last.pt").exists()
    bad = [dict(samples[0], first_heatmap=np.full(256, np.nan, np.float32))]
    with pytest.raises(ValueError, match="sample 0: first_heatmap is not finite"):
        train(_tiny_model(), bad, cfg, tmp_path, progress=False)


def test_train_joint_mode_and_evaluate(tmp_path):
    samples = synthetic_samples(4, 2, 2, n=256)
    model = _tiny_model(mode="joint")
    r = train(model, samples, TrainConfig(steps=2, batch_size=2, log_every=1), tmp_path,
              progress=False)
    assert np.isfinite(r["loss"]) and r["step"] == 2
    ev = evaluate(model, samples, "pred", pred_target="nearest")
    assert ev["num_objects"] == 2 and ev["second"]["count"] == 2
    assert 0.0 <= ev["second"]["first_gap"] <= 1.0
    assert set(ev["first"]) >= {"ap", "auc", "aiou", "mse", "iou1", "iou5"}
    with pytest.raises(ValueError, match="conditioning"):
        evaluate(model, samples, "oracle")
    with pytest.raises(ValueError, match="missing keys"):
        train(model, [{"points": samples[0]["points"]}], TrainConfig(steps=1), tmp_path)
