"""The ``affordance`` node as a real process over real Fast DDS (loopback, its own domain),
called from a probe process: missing and corrupt checkpoints, a prediction with heatmaps and
keypoints (response and topics), and every kind of bad cloud answered with a reason.

The model is real but untrained: a small config saved with the checkpoint helper into a temp
folder (weights do not change the node's contract). Tests run in file order on one node: the
checkpoint does not exist at first, then is corrupt, then valid (the node retries loading on
every request while it has no model). Skipped when ros_ws/install does not exist.
"""

from __future__ import annotations

import numpy as np
import pytest
from ros_harness import answered, domain_id, needs_ros_build, running_node, running_probe

pytestmark = needs_ros_build

DOMAIN = domain_id("test_affordance_node")
TIMEOUT = 30.0  # every request must be answered within this

PROBE = """
    from bidex_interfaces.srv import PredictAffordance
    from geometry_msgs.msg import PoseArray
    from sensor_msgs.msg import PointCloud2
    from bidex_common.pointcloud import FLOAT32, Field, PackedCloud, to_msg, unpack_msg
    from bidex_common.ros_msgs import numpy_to_cloud, header
    from sensor_msgs.msg import PointField

    rng = np.random.default_rng(0)
    d = rng.normal(size=(2048, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    AXES = np.array([0.12, 0.08, 0.06])
    POINTS = d * AXES + [0.55, 0.0, 0.06]  # an ellipsoid resting on the table at z = 0
    NORMALS = d / AXES
    NORMALS /= np.linalg.norm(NORMALS, axis=1, keepdims=True)
    inbox = {"first": collect(PointCloud2, "/affordance/first_heatmap", qos_profile_sensor_data),
             "second": collect(PointCloud2, "/affordance/second_heatmap",
                               qos_profile_sensor_data),
             "keypoints": collect(PoseArray, "/affordance/keypoints",
                                  QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))}

    def raw_cloud(names, values, frame="base"):
        fields = tuple(Field(n, 4 * i, FLOAT32) for i, n in enumerate(names))
        block = np.ascontiguousarray(values, dtype="<f4")
        packed = PackedCloud(fields, 4 * len(names), block.tobytes(), width=len(block))
        return to_msg(packed, PointCloud2, PointField, header=header(frame))

    def cloud(case):
        if case == "good":
            return numpy_to_cloud(POINTS, normals=NORMALS, frame_id="base")
        if case == "no_normals":
            return numpy_to_cloud(POINTS, frame_id="base")
        if case == "empty":
            return PointCloud2(header=header("base"))
        if case == "nan":
            bad = POINTS.copy()
            bad[7, 1] = np.nan
            return raw_cloud("xyz", bad)
        if case == "inf":
            bad = POINTS.copy()
            bad[3, 2] = np.inf
            return raw_cloud("xyz", bad)
        if case == "wrong_fields":
            return raw_cloud("abc", POINTS)
        if case == "missing_z":
            return raw_cloud("xy", POINTS[:, :2])
        if case == "camera_frame":
            return numpy_to_cloud(POINTS, normals=NORMALS, frame_id="camera")
        if case == "few_points":
            return numpy_to_cloud(POINTS[:20], normals=NORMALS[:20], frame_id="base")
        raise ValueError(case)

    def predict(a):
        req = PredictAffordance.Request(cloud=cloud(a["case"]), selection=a.get("selection", ""),
                                        seed=a.get("seed", 0), num_pairs=a.get("num_pairs", 0))
        before = {k: len(v) for k, v in inbox.items()}
        resp, dt = call(PredictAffordance, "/affordance/predict", req, a["timeout"])
        if resp is None:
            return {"answered": False, "seconds": dt}
        out = {"answered": True, "seconds": dt, "success": resp.success, "reason": resp.reason}
        if not resp.success:
            return out
        r = resp.result
        heat = {k: unpack_msg(getattr(r, k + "_heatmap"), require=("x", "y", "z", "intensity"))
                for k in ("first", "second")}
        spin_until(lambda: all(len(v) > before[k] for k, v in inbox.items()), 10.0)
        kp = inbox["keypoints"][-1] if len(inbox["keypoints"]) > before["keypoints"] else None
        out.update(
            frames=[r.header.frame_id, r.first_heatmap.header.frame_id,
                    r.second_heatmap.header.frame_id],
            fields=[f.name for f in r.first_heatmap.fields],
            datatypes=sorted({f.datatype for f in r.first_heatmap.fields}),
            n=[len(h.points) for h in heat.values()],
            same_points=bool(np.allclose(heat["first"].points, POINTS, atol=1e-6)),
            intensity=[[float(h.intensity.min()), float(h.intensity.max())]
                       for h in heat.values()],
            index=[r.first_index, r.second_index],
            keypoints=[[r.first_keypoint.x, r.first_keypoint.y, r.first_keypoint.z],
                       [r.second_keypoint.x, r.second_keypoint.y, r.second_keypoint.z]],
            pairs=[[[p.x, p.y, p.z] for p in r.first_keypoints],
                   [[p.x, p.y, p.z] for p in r.second_keypoints]],
            pair_gap=float(max(np.linalg.norm(POINTS - [p.x, p.y, p.z], axis=1).min()
                               for p in [*r.first_keypoints, *r.second_keypoints])),
            published={k: len(v) - before[k] for k, v in inbox.items()},
            published_keypoints=None if kp is None else
                [[p.position.x, p.position.y, p.position.z] for p in kp.poses],
            published_frame=None if kp is None else kp.header.frame_id,
        )
        return out

    HANDLERS = {"predict": predict}
"""


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return tmp_path_factory.mktemp("affordance_node") / "affordance.pt"


@pytest.fixture(scope="module")
def node(checkpoint):
    with running_node("bidex_affordance.node", "affordance", DOMAIN,
                      {"checkpoint": str(checkpoint), "status_period_s": 0.0}) as n:  # fmt: skip
        yield n


@pytest.fixture(scope="module")
def probe(node):
    with running_probe(PROBE, DOMAIN) as p:
        yield p


def _answered(r: dict) -> dict:
    return answered(r, TIMEOUT)


def test_missing_checkpoint_fails_with_the_path_and_the_node_stays_up(node, probe, checkpoint):
    r = _answered(probe("predict", timeout=TIMEOUT, case="good"))
    assert r["success"] is False
    assert str(checkpoint) in r["reason"] and "not found" in r["reason"], r["reason"]
    assert "bidex train" in r["reason"]
    assert node.alive()


def test_corrupt_checkpoint_gives_the_checkpoint_error(node, probe, checkpoint):
    checkpoint.write_bytes(b"not a torch file")
    r = _answered(probe("predict", timeout=TIMEOUT, case="good"))
    assert r["success"] is False
    assert str(checkpoint) in r["reason"] and "not a readable torch checkpoint" in r["reason"]
    assert node.alive()


def _tiny_model():
    import torch

    from bidex_affordance.model import AffordanceConfig, AffordanceNet

    torch.manual_seed(0)
    return AffordanceNet(AffordanceConfig(
        sa_npoints=(64, 16), sa_mlps=((16, 16, 32), (32, 32, 64)), global_mlp=(64, 128),
        fp_mlps=((64,), (64,), (32,)), feature_dim=32, head_hidden=32))  # fmt: skip


def test_prediction_returns_heatmaps_and_keypoints_and_publishes_them(node, probe, checkpoint):
    from bidex_affordance.checkpoint import save_checkpoint

    save_checkpoint(checkpoint, _tiny_model())  # picked up by the next request
    r = _answered(probe("predict", timeout=TIMEOUT, case="good"))
    assert r["success"] is True, r["reason"]
    assert r["frames"] == ["base"] * 3
    assert r["fields"] == ["x", "y", "z", "intensity"] and r["datatypes"] == [7]  # FLOAT32
    assert r["n"] == [2048, 2048] and r["same_points"]
    for lo, hi in r["intensity"]:
        assert 0.0 <= lo <= hi <= 1.0
    i1, i2 = r["index"]
    assert 0 <= i1 < 2048 and 0 <= i2 < 2048
    assert r["published"] == {"first": 1, "second": 1, "keypoints": 1}, r["published"]
    assert r["published_frame"] == "base"
    np.testing.assert_allclose(r["published_keypoints"], r["keypoints"], atol=1e-6)


def test_cloud_without_normals_gets_estimated_normals(probe):
    r = _answered(probe("predict", timeout=TIMEOUT, case="no_normals"))
    assert r["success"] is True, r["reason"]


def test_sampled_keypoints_are_reproducible_with_a_seed(probe):
    a = _answered(probe("predict", timeout=TIMEOUT, case="good", selection="sample", seed=3))
    b = _answered(probe("predict", timeout=TIMEOUT, case="good", selection="sample", seed=3))
    assert a["success"] and b["success"]
    assert a["index"] == b["index"]


@pytest.mark.parametrize("case, words", [
    ("empty", ["empty cloud"]),
    ("nan", ["NaN or inf"]),
    ("inf", ["NaN or inf"]),
    ("wrong_fields", ["missing fields", "'x'"]),
    ("missing_z", ["missing fields", "'z'"]),
    ("camera_frame", ["'camera'", "base frame"]),
    ("few_points", ["20 points", "at least 128"]),
])  # fmt: skip
def test_bad_cloud_fails_with_a_reason(node, probe, case, words):
    r = _answered(probe("predict", timeout=TIMEOUT, case=case))
    assert r["success"] is False
    for w in words:
        assert w in r["reason"], (case, r["reason"])
    assert node.alive()


def test_several_sampled_pairs_come_back_with_pair_zero_first(probe):
    r = _answered(probe("predict", timeout=TIMEOUT, case="good", selection="sample", seed=5,
                        num_pairs=6))  # fmt: skip
    assert r["success"] is True, r["reason"]
    first, second = (np.asarray(p) for p in r["pairs"])
    assert first.shape == second.shape == (6, 3)
    np.testing.assert_allclose([first[0], second[0]], r["keypoints"], atol=1e-6)
    assert r["pair_gap"] < 1e-5  # every keypoint is a point of the request cloud
    assert len({tuple(p) for p in first}) > 1  # sampling draws different first keypoints
    one = _answered(probe("predict", timeout=TIMEOUT, case="good"))
    assert np.asarray(one["pairs"]).shape == (2, 1, 3)  # num_pairs 0: one pair


def test_too_many_pairs_fail_with_a_reason(probe):
    r = _answered(probe("predict", timeout=TIMEOUT, case="good", num_pairs=65))
    assert r["success"] is False and "max_pairs" in r["reason"]


def test_bad_selection_fails_with_a_reason(probe):
    r = _answered(probe("predict", timeout=TIMEOUT, case="good", selection="best"))
    assert r["success"] is False and "selection" in r["reason"]
