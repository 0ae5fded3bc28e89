"""The ``refine`` node as a real process over real Fast DDS (loopback, its own domain), called
from a probe process: a keypoint refinement returns ranked base-frame grasps, the random-init
baseline needs no keypoints, the node answers its parameter service while it optimises, and
every bad request fails with a reason within the timeout.

Tiny budgets (20 steps x 4 candidates, a 40-sample SDF grid): this checks the contract, not
grasp quality. Skipped when ros_ws/install does not exist.
"""

from __future__ import annotations

import numpy as np
import pytest
from ros_harness import answered, domain_id, needs_ros_build, running_node, running_probe

pytestmark = needs_ros_build

DOMAIN = domain_id("test_refine_node")
SECOND_DOMAIN = domain_id("test_refine_node", 1)  # the timed-out-request test's own node
TIMEOUT = 60.0  # every request must be answered within this

PROBE = """
    from bidex_interfaces.srv import RefineGrasps
    from rcl_interfaces.srv import GetParameters
    from sensor_msgs.msg import PointCloud2, PointField
    from bidex_common.hand import finger_joint_names
    from bidex_common.pointcloud import FLOAT32, Field, PackedCloud, to_msg
    from bidex_common.ros_msgs import (header, keypoints_to_points, msgs_to_grasps,
                                       numpy_to_cloud)
    from bidex_sim_bridge.fixtures import box_asset

    box = box_asset()  # 0.16 x 0.12 x 0.12 m, resting on the table at (0.55, 0)
    pts = np.asarray(box.points, float) + [0.55, 0.0, 0.06]
    nrm = np.asarray(box.normals, float)
    seen = nrm[:, 2] > -0.5  # the camera never sees the bottom face
    POINTS, NORMALS = pts[seen][::3], nrm[seen][::3]
    PLUS_Y = POINTS[np.argmin(np.linalg.norm(POINTS - [0.55, 0.06, 0.07], axis=1))]
    MINUS_Y = POINTS[np.argmin(np.linalg.norm(POINTS - [0.55, -0.06, 0.07], axis=1))]

    def raw_cloud(names, values, frame="base"):
        fields = tuple(Field(n, 4 * i, FLOAT32) for i, n in enumerate(names))
        block = np.ascontiguousarray(values, dtype="<f4")
        packed = PackedCloud(fields, 4 * len(names), block.tobytes(), width=len(block))
        return to_msg(packed, PointCloud2, PointField, header=header(frame))

    def cloud(case):
        if case in ("good", "no_normals"):
            return numpy_to_cloud(POINTS, normals=None if case == "no_normals" else NORMALS,
                                  frame_id="base")
        if case == "empty":
            return PointCloud2(header=header("base"))
        if case == "nan":
            bad = POINTS.copy()
            bad[11, 0] = np.nan
            return raw_cloud("xyz", bad)
        if case == "wrong_fields":
            return raw_cloud("uvw", POINTS)
        if case == "camera_frame":
            return numpy_to_cloud(POINTS, normals=NORMALS, frame_id="camera")
        if case == "few_points":
            return numpy_to_cloud(POINTS[:50], normals=NORMALS[:50], frame_id="base")
        raise ValueError(case)

    def request(a):
        kp = {"good": ([PLUS_Y], [MINUS_Y]), "none": ([], []),
              "off_object": ([PLUS_Y + [0, 0.5, 0]], [MINUS_Y]),
              "unpaired": ([PLUS_Y, MINUS_Y], [MINUS_Y])}[a.get("keypoints", "good")]
        return RefineGrasps.Request(
            cloud=cloud(a.get("case", "good")), first_keypoints=keypoints_to_points(kp[0]),
            second_keypoints=keypoints_to_points(kp[1]), method=a.get("method", "ours"),
            steps=a.get("steps", 20), n_candidates=a.get("n_candidates", 4),
            seed=a.get("seed", 0), timeout_s=a.get("timeout_s", 0.0),
            requester=a.get("requester", ""))

    def refine(a):
        resp, dt = call(RefineGrasps, "/refine/grasps", request(a), a["timeout"])
        if resp is None:
            return {"answered": False, "seconds": dt}
        out = {"answered": True, "seconds": dt, "success": resp.success, "reason": resp.reason,
               "n": len(resp.grasps)}
        if resp.success:
            g = msgs_to_grasps(resp.grasps)
            m = resp.grasps
            out.update(
                frames=sorted({x.header.frame_id for x in m}
                              | {x.first_hand.wrist_pose.header.frame_id for x in m}
                              | {x.second_hand.wrist_pose.header.frame_id for x in m}),
                energy=[x.energy for x in m], score=[x.score for x in m],
                methods=sorted({x.method for x in m}),
                first_sides=[x.first_hand.side for x in m],
                names_ok=all(list(h.joint_names) == list(finger_joint_names(h.side))
                             for x in m for h in (x.first_hand, x.second_hand)),
                wrist_pos=g.wrist_pos.tolist(), problems=g.problems(),
                plus_y=PLUS_Y.tolist(), minus_y=MINUS_Y.tolist())
        return out

    def responsive(a):
        cli = node.create_client(RefineGrasps, "/refine/grasps")
        pcli = node.create_client(GetParameters, "/refine/get_parameters")
        spin_until(lambda: cli.service_is_ready() and pcli.service_is_ready(), 30.0)
        t0 = time.monotonic()
        fut = cli.call_async(request(a))
        spin_until(lambda: False, 1.0)  # the optimisation is under way
        pfut = pcli.call_async(GetParameters.Request(names=["steps"]))
        spin_until(pfut.done, 20.0)
        param_s = time.monotonic() - t0 if pfut.done() else None
        refine_done_first = fut.done()
        spin_until(fut.done, a["timeout"])
        return {"param_s": param_s, "refine_s": time.monotonic() - t0,
                "refine_done_before_param": refine_done_first,
                "steps_param": pfut.result().values[0].integer_value if pfut.done() else None,
                "success": fut.done() and fut.result().success}

    def set_param(a):
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        cli = node.create_client(SetParameters, "/refine/set_parameters")
        spin_until(cli.service_is_ready, 30.0)
        value = ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=a["value"])
        fut = cli.call_async(SetParameters.Request(
            parameters=[Parameter(name=a["name"], value=value)]))
        spin_until(fut.done, a["timeout"])
        r = fut.result().results[0]
        return {"successful": r.successful, "reason": r.reason}

    def abandon(a):
        # a request whose requester (a second node of this process) goes away after
        # after_s: the refine node must stop the job and answer at once
        doomed = rclpy.create_node("doomed_requester")
        spin_until(lambda: False, 2.0)  # the refine node discovers it (its /rosout writer)
        cli = node.create_client(RefineGrasps, "/refine/grasps")
        spin_until(cli.service_is_ready, 30.0)
        t0 = time.monotonic()
        fut = cli.call_async(request({**a, "requester": doomed.get_fully_qualified_name()}))
        spin_until(fut.done, a["after_s"])
        doomed.destroy_node()
        t_gone = time.monotonic()
        spin_until(fut.done, a["timeout"])
        if not fut.done():
            return {"answered": False, "seconds": time.monotonic() - t0}
        return {"answered": True, "seconds": time.monotonic() - t0,
                "after_gone_s": time.monotonic() - t_gone, "success": fut.result().success,
                "reason": fut.result().reason}

    HANDLERS = {"refine": refine, "responsive": responsive, "set_param": set_param,
                "abandon": abandon}
"""


@pytest.fixture(scope="module")
def node():
    with running_node("bidex_refine.node", "refine", DOMAIN,
                      {"grid_resolution": 40, "status_period_s": 0.0, "max_steps": 5000}) as n:
        yield n


@pytest.fixture(scope="module")
def probe(node):
    with running_probe(PROBE, DOMAIN) as p:
        yield p


def _answered(r: dict) -> dict:
    return answered(r, TIMEOUT)


def test_keypoint_refinement_returns_ranked_base_frame_grasps(probe):
    r = _answered(probe("refine", timeout=TIMEOUT))
    assert r["success"] is True, r["reason"]
    assert r["n"] == 4 and r["frames"] == ["base"] and r["methods"] == ["ours"]
    e = np.array(r["energy"])
    assert np.isfinite(e).all() and (np.diff(e) >= 0).all()  # best (lowest) first
    np.testing.assert_allclose(r["score"], 1.0 / (1.0 + e), rtol=1e-9)
    assert r["names_ok"] and r["problems"] == [None] * 4
    # the first keypoint is on the +y face, nearer the left arm (base at y = +0.35)
    assert r["first_sides"] == ["left"] * 4
    # (which side of the box each wrist then sits on is test_refine_cloud's: a retrieved
    # grasp may wrap a corner with its wrist past the centre)
    pos = np.array(r["wrist_pos"])  # [B, 2 (right, left), 3], base frame
    assert (np.linalg.norm(pos - [0.55, 0.0, 0.06], axis=-1) < 0.3).all()


def test_cloud_without_normals_is_refined(probe):
    r = _answered(probe("refine", timeout=TIMEOUT, case="no_normals", n_candidates=2))
    assert r["success"] is True and r["n"] == 2, r["reason"]


def test_the_node_serves_the_arms_in_generation(probe):
    """ours-reach through the node: its field is loaded at start, and the exact IK filter
    ranks its starts (the box at the table centre is held by reachable grasps)."""
    r = _answered(probe("refine", timeout=TIMEOUT, method="ours-reach", n_candidates=2))
    assert r["success"] is True and r["methods"] == ["ours-reach"], r["reason"]
    assert r["n"] == 2 and r["frames"] == ["base"]


def test_random_init_baseline_needs_no_keypoints(probe):
    r = _answered(probe("refine", timeout=TIMEOUT, method="bimangrasp", keypoints="none",
                        n_candidates=2))  # fmt: skip
    assert r["success"] is True and r["methods"] == ["bimangrasp"], r["reason"]


def test_node_answers_its_parameter_service_while_optimising(probe):
    r = probe("responsive", timeout=TIMEOUT, steps=400, n_candidates=4)
    assert r["param_s"] is not None and r["steps_param"] == 600
    assert not r["refine_done_before_param"], r  # it answered *during* the optimisation
    assert r["param_s"] < r["refine_s"] and r["success"]


def test_a_parameter_change_at_run_time_is_refused_with_the_reason(probe):
    r = probe("set_param", timeout=TIMEOUT, name="steps", value=50)
    assert r["successful"] is False and "read-only" in r["reason"], r
    # and the node still serves with its start-up value
    assert _answered(probe("refine", timeout=TIMEOUT))["success"] is True


@pytest.mark.parametrize("args, words", [
    ({"case": "empty"}, ["empty cloud"]),
    ({"case": "nan"}, ["NaN or inf"]),
    ({"case": "wrong_fields"}, ["missing fields"]),
    ({"case": "camera_frame"}, ["'camera'", "base frame"]),
    ({"case": "few_points"}, ["50 points", "at least 128"]),
    ({"keypoints": "none"}, ["needs matching first and second keypoints"]),
    ({"keypoints": "unpaired"}, ["2 and 1"]),
    ({"keypoints": "off_object"}, ["first keypoint 0", "from the cloud"]),
    ({"method": "nope"}, ["unknown method 'nope'"]),
    ({"method": "ddpm"}, ["ddpm", "prior"]),
    ({"steps": 100000}, ["max_steps"]),
    ({"seed": -3}, ["seed must be >= 0"]),
    ({"method": "x" * 5000}, ["unknown method 'xxxx", "(5000 characters)"]),
])  # fmt: skip
def test_bad_request_fails_with_a_reason(node, probe, args, words):
    r = _answered(probe("refine", timeout=TIMEOUT, **args))
    assert r["success"] is False and r["n"] == 0
    for w in words:
        assert w in r["reason"], (args, r["reason"])
    assert len(r["reason"]) < 400  # a quoted request string is bounded
    assert node.alive()


def test_the_requests_own_timeout_stops_the_job(probe):
    """``timeout_s`` in the request (the requester's own wait): the job stops then, not at
    the node's request_timeout_s (120 s), and the node serves the next request."""
    slow = _answered(probe("refine", timeout=TIMEOUT, steps=5000, n_candidates=16,
                           timeout_s=2.0))  # fmt: skip
    assert slow["success"] is False and "did not finish within 2 s" in slow["reason"], slow
    assert slow["seconds"] < 10.0
    assert _answered(probe("refine", timeout=TIMEOUT, steps=2, n_candidates=2))["success"]


def test_a_job_whose_requester_goes_away_stops(probe):
    r = probe("abandon", timeout=TIMEOUT, after_s=2.0, steps=5000, n_candidates=16)
    assert r["answered"], r
    assert r["success"] is False and "went away" in r["reason"], r
    assert r["after_gone_s"] < 5.0, r
    assert _answered(probe("refine", timeout=TIMEOUT, steps=2, n_candidates=2))["success"]


def test_a_timed_out_refinement_stops_and_frees_the_node():
    """With a 3 s request_timeout_s, a long request fails with the reason, and the
    optimisation stops there: the next request is served at once, not refused as 'an earlier
    refinement is still running'."""
    params = {"grid_resolution": 40, "status_period_s": 0.0, "max_steps": 100000,
              "request_timeout_s": 3.0}  # fmt: skip
    with running_node("bidex_refine.node", "refine", SECOND_DOMAIN, params) as n:
        with running_probe(PROBE, SECOND_DOMAIN) as p:
            slow = p("refine", timeout=TIMEOUT, steps=50000, n_candidates=8)
            assert slow["answered"] and slow["success"] is False, slow
            assert "did not finish within 3 s" in slow["reason"] and "stopped" in slow["reason"]
            fast = p("refine", timeout=TIMEOUT, steps=2, n_candidates=2)
            assert fast["answered"] and fast["success"] is True, fast
        assert n.alive()
