"""bidex_interfaces, built by scripts/setup_ros.sh: types import, serialize, and a real
GraspRequest service call between two processes over Fast DDS on loopback.

Skipped only when ros_ws/install does not exist (the ROS set-up has not been run).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from ros_harness import ROOT, domain_id, needs_ros_build, ros_test_env

pytestmark = needs_ros_build


def ros_env() -> dict[str, str]:
    """The project's environment for a ROS child process (bidex.ros_env), in this module's
    own domain."""
    return ros_test_env(domain_id("test_ros_interfaces"))


def run_py(code: str, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


def test_types_import_and_serialize():
    code = """
        import json
        from rclpy.serialization import deserialize_message, serialize_message
        from bidex_interfaces.msg import AffordanceResult, BimanualGrasp, HandGrasp, PhaseTiming
        from bidex_interfaces.srv import (FilterReachable, GraspRequest, PredictAffordance,
                                          RefineGrasps, SpawnObject)
        from bidex_interfaces.action import ExecuteGrasp

        g = BimanualGrasp()
        g.header.frame_id = "base"
        g.first_hand = HandGrasp(side="right", joint_names=["rh_FFJ1"], joint_positions=[0.5])
        g.second_hand.side = "left"
        g.second_hand.wrist_pose.pose.position.x = 0.25
        g.energy, g.score, g.method = 1.5, 0.9, "ours"
        back = deserialize_message(serialize_message(g), BimanualGrasp)
        assert back == g, (back, g)
        fields = {
            "AffordanceResult": sorted(AffordanceResult.get_fields_and_field_types()),
            "PhaseTiming": PhaseTiming.get_fields_and_field_types(),
            "PredictAffordance.Request":
                sorted(PredictAffordance.Request.get_fields_and_field_types()),
            "RefineGrasps.Response": sorted(RefineGrasps.Response.get_fields_and_field_types()),
            "FilterReachable.Response":
                sorted(FilterReachable.Response.get_fields_and_field_types()),
            "GraspRequest.Request": sorted(GraspRequest.Request.get_fields_and_field_types()),
            "SpawnObject.Request": SpawnObject.Request.get_fields_and_field_types(),
            "ExecuteGrasp.Goal": sorted(ExecuteGrasp.Goal.get_fields_and_field_types()),
            "ExecuteGrasp.Feedback": ExecuteGrasp.Feedback.get_fields_and_field_types(),
        }
        print("FIELDS " + json.dumps(fields))
    """
    p = run_py(code, ros_env(), timeout=30)
    assert p.returncode == 0, p.stdout + p.stderr
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("FIELDS "))
    f = json.loads(line[len("FIELDS ") :])
    assert f["AffordanceResult"] == sorted(
        [
            "header",
            "first_heatmap",
            "second_heatmap",
            "first_keypoint",
            "second_keypoint",
            "first_index",
            "second_index",
            "first_keypoints",
            "second_keypoints",
        ]
    )
    assert f["PhaseTiming"] == {"phase": "string", "seconds": "double"}
    assert f["PredictAffordance.Request"] == sorted(
        ["cloud", "selection", "temperature", "seed", "num_pairs"]
    )
    assert f["RefineGrasps.Response"] == ["grasps", "reason", "success"]
    assert "arm_joint_solutions" in f["FilterReachable.Response"]
    assert f["GraspRequest.Request"] == sorted(
        ["object_id", "object_extent", "method", "steps", "n_candidates", "seed", "execute"]
    )
    assert f["SpawnObject.Request"] == {"object_id": "string", "extent": "double",
                                        "pose": "geometry_msgs/Pose"}  # fmt: skip
    assert f["ExecuteGrasp.Goal"] == sorted(
        ["grasp", "arm_joint_solutions", "lift_height_m", "hold_s"]
    )
    assert f["ExecuteGrasp.Feedback"] == {"phase": "string", "progress": "double"}


SERVER = """
    import sys, time
    import rclpy
    from bidex_interfaces.msg import PhaseTiming
    from bidex_interfaces.srv import GraspRequest

    served = []

    def handle(req, resp):
        resp.success = True
        resp.reason = f"planned {req.object_id or 'table'} with {req.method}"
        g = resp.grasp
        g.header.frame_id = "base"
        g.first_hand.side, g.second_hand.side = "right", "left"
        g.first_hand.wrist_pose.header.frame_id = "base"
        g.first_hand.wrist_pose.pose.position.z = 0.3
        g.first_hand.joint_names = ["rh_FFJ3", "rh_FFJ2"]
        g.first_hand.joint_positions = [0.1, 0.2]
        g.energy, g.score, g.method = float(req.steps) * 0.5, 0.75, req.method
        resp.timings = [PhaseTiming(phase="affordance", seconds=0.25),
                        PhaseTiming(phase="refine", seconds=float(req.n_candidates))]
        resp.lift_height_m = 0.15 if req.execute else 0.0
        served.append(req.seed)
        return resp

    rclpy.init()
    node = rclpy.create_node("bidex_test_grasp_server")
    node.create_service(GraspRequest, "bidex_test/grasp_request", handle)
    print("READY", flush=True)
    deadline = time.monotonic() + 25.0
    while not served and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    for _ in range(5):  # let the response go out
        rclpy.spin_once(node, timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()
    sys.exit(0 if served == [7] else 3)
"""

CLIENT = """
    import json, sys
    import rclpy
    from bidex_interfaces.srv import GraspRequest

    rclpy.init()
    node = rclpy.create_node("bidex_test_grasp_client")
    cli = node.create_client(GraspRequest, "bidex_test/grasp_request")
    if not cli.wait_for_service(timeout_sec=15.0):
        print("NO SERVICE", flush=True)
        sys.exit(2)
    req = GraspRequest.Request(object_id="mug", method="ours", steps=40, n_candidates=4,
                               seed=7, execute=True)
    fut = cli.call_async(req)
    rclpy.spin_until_future_complete(node, fut, timeout_sec=10.0)
    r = fut.result()
    if r is None:
        print("NO RESPONSE", flush=True)
        sys.exit(4)
    out = {
        "success": r.success, "reason": r.reason, "lift": r.lift_height_m,
        "frame": r.grasp.header.frame_id,
        "sides": [r.grasp.first_hand.side, r.grasp.second_hand.side],
        "z": r.grasp.first_hand.wrist_pose.pose.position.z,
        "joint_names": list(r.grasp.first_hand.joint_names),
        "joint_positions": list(r.grasp.first_hand.joint_positions),
        "energy": r.grasp.energy, "score": r.grasp.score, "method": r.grasp.method,
        "timings": [[t.phase, t.seconds] for t in r.timings],
    }
    print("RESULT " + json.dumps(out), flush=True)
    node.destroy_node()
    rclpy.shutdown()
"""


def test_grasp_request_service_between_processes():
    env = ros_env()
    server = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(SERVER)],
        env=env,
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        ready = server.stdout.readline()
        assert ready.strip() == "READY", ready + server.stdout.read()
        client = run_py(CLIENT, env, timeout=25)
        assert client.returncode == 0, client.stdout + client.stderr
        line = next(ln for ln in client.stdout.splitlines() if ln.startswith("RESULT "))
        r = json.loads(line[len("RESULT ") :])
        assert r["success"] is True
        assert r["reason"] == "planned mug with ours"
        assert r["lift"] == pytest.approx(0.15)
        assert r["frame"] == "base"
        assert r["sides"] == ["right", "left"]
        assert r["z"] == pytest.approx(0.3)
        assert r["joint_names"] == ["rh_FFJ3", "rh_FFJ2"]
        assert r["joint_positions"] == pytest.approx([0.1, 0.2])
        assert r["energy"] == pytest.approx(20.0)
        assert r["score"] == pytest.approx(0.75)
        assert r["method"] == "ours"
        assert r["timings"] == [["affordance", 0.25], ["refine", 4.0]]
        assert server.wait(timeout=10) == 0
    finally:
        if server.poll() is None:
            server.kill()
            server.wait(timeout=5)
        server.stdout.close()
