"""RGB-D -> object cloud (bidex_perception.cloud) and extrinsic calibration, on sim renders."""

import math

import numpy as np
import pytest

from bidex_common.arm import SIDES
from bidex_perception.calibration import (
    CalibrationError,
    Checkerboard,
    calibrate_extrinsic,
    extrinsic_error,
    load_extrinsic,
    save_extrinsic,
)
from bidex_perception.cloud import (
    PerceptionError,
    depth_to_points,
    estimate_normals,
    object_cloud,
    sample_points,
    segment_object,
    transform_points,
)
from bidex_sim_bridge.robot_scene import BoardConfig
from bidex_sim_bridge.robot_sim import RobotSim

INTR = {"fx": 400.0, "fy": 410.0, "cx": 31.5, "cy": 23.5}


def _view(sim: RobotSim) -> dict:
    rgb, depth = sim.render_rgbd()
    return {"rgb": rgb, "depth": depth, "K": sim.camera_info(), "T": sim.camera_extrinsic(),
            "T_true": sim.true_camera_extrinsic(), "arm_q": {s: sim.arm_q(s) for s in SIDES},
            "T_obj": sim.object_transform() if sim.asset is not None else None,
            "asset": sim.asset, "sim": sim}  # fmt: skip


@pytest.fixture(scope="module")
def views():
    """One sim, several worlds: a pot, a crate close to the left arm, an empty table, a board."""
    sim = RobotSim("pot/003", seed=0)
    out = {"pot": _view(sim)}
    sim.spawn("crate/010")
    out["crate"] = _view(sim)
    sim.spawn(None)
    out["empty"] = _view(sim)
    sim.close()
    board = BoardConfig(yaw_deg=25.0, pos=(0.52, 0.06))
    bsim = RobotSim(None, board=board)
    out["board"] = _view(bsim)
    out["board"]["pose"] = bsim.scene.board_pose
    out["board"]["config"] = board
    bsim.close()
    return out


def _surface_distance(view: dict, pts: np.ndarray) -> np.ndarray:
    T = view["T_obj"]
    local = (pts.astype(np.float64) - T[:3, 3]) @ T[:3, :3]
    return np.abs(view["asset"].signed_distance(local))


def test_depth_to_points_back_projects_and_drops_invalid_pixels():
    depth = np.full((48, 64), 2.0, dtype=np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3] = 0.0, np.nan, np.inf, -1.0
    pts, idx = depth_to_points(depth, INTR, return_index=True)
    assert pts.shape == (48 * 64 - 4, 3) and pts.dtype == np.float32
    assert np.isfinite(pts).all() and (pts[:, 2] == 2.0).all()
    k = np.flatnonzero(idx == 10 * 64 + 40)[0]  # row 10, column 40
    np.testing.assert_allclose(pts[k], [(40 - 31.5) * 2 / 400, (10 - 23.5) * 2 / 410, 2.0],
                               rtol=1e-6)  # fmt: skip
    K = np.array([[400.0, 0, 31.5], [0, 410.0, 23.5], [0, 0, 1]])
    np.testing.assert_allclose(depth_to_points(depth, K), pts)
    with pytest.raises(ValueError):
        depth_to_points(np.zeros((0, 0)), INTR)
    with pytest.raises(ValueError):
        depth_to_points(depth, {"fx": 1.0})


def test_transform_points_matches_matrix_product():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3)).astype(np.float32)
    T = np.eye(4)
    c, s = math.cos(0.3), math.sin(0.3)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(transform_points(p, T), p @ T[:3, :3].T + T[:3, 3], atol=1e-5)


def test_object_cloud_lies_on_the_true_surface(views):
    v = views["pot"]
    pts, nrm = object_cloud(v["rgb"], v["depth"], v["K"], v["T"])
    assert pts.shape == (8192, 3) and nrm.shape == (8192, 3)
    assert pts.dtype == np.float32 and np.isfinite(pts).all() and np.isfinite(nrm).all()
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-4)
    dist = _surface_distance(v, pts)
    assert np.median(dist) < 0.005 and np.percentile(dist, 95) < 0.015
    assert dist.max() < 0.02  # no table, hand or arm points at all
    assert pts[:, 2].min() > 0.004  # nothing on the table plane
    # the pot's view holds fewer than 8192 points: all of them, padded by resampling
    assert 3000 < len(np.unique(pts, axis=0)) < 8192
    centroid = np.unique(pts, axis=0).astype(np.float64).mean(0)  # of the distinct points
    assert (np.einsum("ij,ij->i", nrm, pts - centroid) > -1e-6).all()  # oriented away


def test_object_cloud_with_noise_and_a_small_extrinsic_error():
    sim = RobotSim("pot/003", depth_noise_std_m=0.001, extrinsic_error=(0.3, 0.003), seed=1)
    try:
        v = _view(sim)
    finally:
        sim.close()
    pts, _ = object_cloud(v["rgb"], v["depth"], v["K"], v["T"])
    dist = _surface_distance(v, pts)
    assert np.median(dist) < 0.005 and np.percentile(dist, 95) < 0.015


def test_self_filter_removes_an_arm_next_to_a_big_object(views):
    v = views["crate"]
    pts, _ = object_cloud(v["rgb"], v["depth"], v["K"], v["T"], arm_q=v["arm_q"])
    dist = _surface_distance(v, pts)
    assert pts.shape == (8192, 3) and len(np.unique(pts, axis=0)) == 8192  # FPS, no padding
    assert np.median(dist) < 0.005 and dist.max() < 0.02
    # without the joint states the left wrist, within 2 cm of the crate's rim, merges with it
    raw, _ = object_cloud(v["rgb"], v["depth"], v["K"], v["T"])
    assert _surface_distance(v, raw).max() > 0.05


def test_farthest_point_sampling_spreads_points():
    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(20000, 3)).astype(np.float32)
    pts[:10000] *= 0.01  # half the points in one tiny corner
    idx = sample_points(pts, 1000)
    assert len(idx) == 1000 and len(np.unique(idx)) == 1000
    assert (idx < 10000).mean() < 0.05  # FPS does not follow the density
    idx = sample_points(pts[:10], 1000)
    assert len(idx) == 1000 and set(idx.tolist()) == set(range(10))


def test_normals_are_unit_and_point_away_from_the_centroid():
    rng = np.random.default_rng(1)
    d = rng.normal(size=(3000, 3))
    pts = 0.1 * d / np.linalg.norm(d, axis=1, keepdims=True) + [0.5, 0.0, 0.1]
    nrm = estimate_normals(pts, radius=0.02)
    radial = (pts - [0.5, 0.0, 0.1]) / 0.1
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-5)
    assert np.einsum("ij,ij->i", nrm, radial).min() > 0.95
    cam = estimate_normals(pts, radius=0.02, orient="camera", viewpoint=[0.5, 0.0, 1.0])
    assert (np.einsum("ij,ij->i", cam, [0.5, 0.0, 1.0] - pts) >= 0).all()


def test_invalid_inputs_raise_clear_errors(views):
    v = views["pot"]
    with pytest.raises(ValueError, match="depth"):
        object_cloud(None, np.zeros((0, 0)), v["K"], v["T"])
    for bad in (np.zeros((480, 640)), np.full((480, 640), np.nan), np.full((480, 640), np.inf)):
        with pytest.raises(ValueError, match="empty depth"):
            object_cloud(None, bad, v["K"], v["T"])
    with pytest.raises(ValueError, match="differ"):
        object_cloud(v["rgb"][:10], v["depth"], v["K"], v["T"])
    # NaN pixels sprinkled over a real view are dropped, not propagated
    depth = v["depth"].copy()
    depth[::7, ::5] = np.nan
    pts, nrm = object_cloud(None, depth, v["K"], v["T"])
    assert np.isfinite(pts).all() and np.isfinite(nrm).all()
    e = views["empty"]
    with pytest.raises(ValueError, match="no object"):
        object_cloud(e["rgb"], e["depth"], e["K"], e["T"])
    with pytest.raises(PerceptionError, match="no object"):
        segment_object(np.zeros((0, 3)))


def test_calibration_recovers_the_extrinsic(views, tmp_path):
    b = views["board"]
    board = Checkerboard(b["config"].squares, b["config"].square_m)
    res = calibrate_extrinsic(b["rgb"], b["K"], board, b["pose"])
    report = res.report(b["T_true"])
    assert report["n_corners"] == 40
    assert report["reprojection_rms_px"] < 0.5
    assert report["translation_error_mm"] < 10.0 and report["rotation_error_deg"] < 1.0
    # the calibrated extrinsic gives as good a cloud as the true one
    v = views["pot"]
    pts, _ = object_cloud(v["rgb"], v["depth"], v["K"], res.T_base_camera)
    assert np.median(_surface_distance(v, pts)) < 0.005
    # YAML round trip
    path = save_extrinsic(tmp_path / "camera.yaml", res.T_base_camera, extra=report)
    np.testing.assert_allclose(load_extrinsic(path), res.T_base_camera, atol=1e-12)
    text = path.read_text()
    assert "parent: base" in text and "child: camera" in text and "rotation_quat_wxyz" in text
    assert extrinsic_error(load_extrinsic(path), b["T_true"])["rotation_error_deg"] < 1.0


def test_calibration_failures_are_reported(views, tmp_path):
    e = views["empty"]
    with pytest.raises(CalibrationError, match="not found"):
        calibrate_extrinsic(e["rgb"], e["K"], Checkerboard(), np.eye(4))
    with pytest.raises(ValueError, match="odd"):
        Checkerboard((8, 6))
    bad = tmp_path / "bad.yaml"
    bad.write_text("parent: base\nchild: camera\ntranslation: [0, 0, 1]\n"
                   "rotation_quat_wxyz: [1, 1, 0, 0]\n")  # fmt: skip
    with pytest.raises(ValueError, match="unit quaternion"):
        load_extrinsic(bad)
    bad.write_text("parent: world\nchild: camera\ntranslation: [0, 0, 1]\n"
                   "rotation_quat_wxyz: [1, 0, 0, 0]\n")  # fmt: skip
    with pytest.raises(ValueError, match="expected base <- camera"):
        load_extrinsic(bad)
    with pytest.raises(ValueError):
        save_extrinsic(tmp_path / "x.yaml", np.diag([1.0, 1.0, -1.0, 1.0]))
