"""The whole grasp graph (sim, perception, affordance, refine, ik_filter, executor) started by
bidex.launcher as real processes over real Fast DDS (loopback, a domain of its own, respawn
on), driven from a probe process through bidex.client and raw service/action clients.

- every node's topics and services exist with the right types; joint states, camera and cloud
  publish at sane rates;
- the affordance node, pointed (by parameter) at a small *untrained* checkpoint written with
  the real checkpoint code, answers the live cloud with heatmap intensities in [0, 1];
- malformed grasp requests (unknown object, unknown or unserved method, negative budget) fail
  fast with a reason naming the step;
- a grasp request without execution (``ours`` on that checkpoint, tiny budget) answers with a
  grasp or a clear failure of a named step, with per-step timings;
- the execution action lifts box/000 with a validated synthesized grasp
  (tests/data/box000_grasp.json, the box spawned on its side): success from the ground truth;
- killing ``refine`` mid-request fails the request in time, and the launcher respawns it;
- shutdown leaves no process.

Tests share one graph and run in file order. Skipped only when ros_ws/install does not exist.
"""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest
from grasp_fixtures import fixture_grasp, placed_pose
from ros_harness import domain_id, needs_ros_build, running_probe

from bidex.paths import repo_path

pytestmark = needs_ros_build

DOMAIN = domain_id("test_grasp_graph")
TINY = {"steps": 10, "n_candidates": 4}
REFINE_TIMEOUT_S = 40.0  # the executor's refine_timeout_s in this graph
EXECUTE_TIMEOUT_S = 30.0  # its execute_timeout_s (an execution of the fixture grasp: ~12 s)

PROBE = """
    import math
    from bidex_interfaces.action import ExecuteGrasp
    from bidex_interfaces.srv import GraspRequest, PredictAffordance
    from rclpy.action import ActionClient
    from sensor_msgs.msg import PointCloud2
    from bidex.client import GRAPH_NODES, BidexClient
    from bidex_common.grasp import BimanualGrasp
    from bidex_common.pointcloud import unpack_msg
    from bidex_common.ros_msgs import grasp_to_msg

    bx = BidexClient("bidex_test_grasp_probe")
    clouds = collect(PointCloud2, "/object/cloud", qos_profile_sensor_data)
    heat = collect(PointCloud2, "/affordance/first_heatmap", qos_profile_sensor_data)
    grasp_cli = node.create_client(GraspRequest, "/bidex/grasp")
    action = ActionClient(node, ExecuteGrasp, "/executor/execute_grasp")
    pending = {}

    def joint_names(a):
        from sensor_msgs.msg import JointState

        _, m = bx.wait_for_message("/joint_states", JointState, timeout=10.0)
        return {"names": list(m.name)}

    def graph(a):
        g = bx.wait_for_graph(timeout=a["timeout"], nodes=GRAPH_NODES)
        return {"waited_s": g.waited_s, "nodes": g.nodes, "topics": g.topics,
                "services": g.services}

    def rate(a):
        r = bx.topic_rate(a["topic"], a["duration"])
        return {"count": r.count, "hz": r.hz}

    def heatmap(a):
        n0 = len(clouds)
        spin_until(lambda: len(clouds) > n0, a["timeout"])
        if len(clouds) == n0:
            return {"error_": "no /object/cloud"}
        h0 = len(heat)
        r, dt = call(PredictAffordance, "/affordance/predict",
                     PredictAffordance.Request(cloud=clouds[-1], selection="argmax"), a["timeout"])
        if r is None:
            return {"answered": False, "seconds": dt}
        spin_until(lambda: len(heat) > h0, 5.0)
        out = {"answered": True, "success": r.success, "reason": r.reason, "seconds": dt,
               "published": len(heat) - h0, "n_cloud": clouds[-1].width}
        if r.success:
            maps = [unpack_msg(m, require=("x", "y", "z", "intensity"))
                    for m in (r.result.first_heatmap, r.result.second_heatmap)]
            out.update(n=[len(m.points) for m in maps],
                       fields=[f.name for f in r.result.first_heatmap.fields],
                       intensity=[[float(m.intensity.min()), float(m.intensity.max())]
                                  for m in maps],
                       frame=r.result.first_heatmap.header.frame_id,
                       index=[r.result.first_index, r.result.second_index])
        if len(heat) > h0:
            pub = unpack_msg(heat[-1], require=("x", "y", "z", "intensity"))
            out["published_intensity"] = [float(pub.intensity.min()), float(pub.intensity.max())]
        return out

    def grasp(a):
        r = bx.request_grasp(object_id=a.get("object_id", ""), method=a.get("method", ""),
                             steps=a.get("steps", 0), n_candidates=a.get("n_candidates", 0),
                             seed=0, execute=a.get("execute", False), timeout=a["timeout"])
        return r.to_dict()

    def lifecycle(a):
        changed = bx.set_lifecycle(a["node"], a["transition"]) if a.get("transition") else None
        return {"changed": changed, "state": bx.lifecycle_state(a["node"])}

    def grasp_action(a):
        cancel_at, after = a.get("cancel_at"), a.get("cancel_after_s", 0.0)
        since = {}

        def cancel_when(step, detail):
            if step != cancel_at:
                return False
            return time.monotonic() - since.setdefault(step, time.monotonic()) >= after

        r = bx.request_grasp_action(
            object_id=a.get("object_id", ""), method=a.get("method", ""),
            steps=a.get("steps", 0), n_candidates=a.get("n_candidates", 0), seed=0,
            execute=a.get("execute", False), timeout=a["timeout"],
            cancel_when=cancel_when if cancel_at else None)
        return r.to_dict()

    def grasp_start(a):
        spin_until(grasp_cli.service_is_ready, 10.0)
        req = GraspRequest.Request(object_id=a.get("object_id", ""), method=a["method"],
                                   steps=a.get("steps", 0),
                                   n_candidates=a.get("n_candidates", 0),
                                   seed=a.get("seed", 0),
                                   object_extent=a.get("object_extent", 0.0),
                                   execute=a.get("execute", False))
        pending["fut"], pending["t0"] = grasp_cli.call_async(req), time.monotonic()
        return {}

    def grasp_finish(a):
        fut = pending["fut"]
        spin_until(fut.done, a["timeout"])
        if not fut.done():
            return {"answered": False, "seconds": time.monotonic() - pending["t0"]}
        r = fut.result()
        return {"answered": True, "success": r.success, "reason": r.reason,
                "seconds": time.monotonic() - pending["t0"],
                "timings": {t.phase: t.seconds for t in r.timings}}

    def spawn(a):
        pose = (a["pos"], a["quat"]) if "pos" in a else None  # None: resting at the centre
        r = bx.spawn_object(a["object_id"], pose, timeout=a["timeout"])
        return {"success": r.success, "reason": r.reason}

    def pose(a):
        p = bx.get_object_pose(timeout=a["timeout"])
        return {"position": p.position.tolist()}

    other_actions = {}

    def send_goal(a):
        g = BimanualGrasp(np.array([a["wrist_pos"]]), np.array([a["wrist_rot"]]),
                          np.array([a["joints"]]), np.array([0]), "base")
        goal = ExecuteGrasp.Goal(grasp=grasp_to_msg(g), arm_joint_solutions=a["solutions"],
                                 hold_s=float(a.get("hold_s", 0.0)),
                                 lift_height_m=float(a.get("lift_height_m", 0.0)))
        cli = action
        if a.get("action"):  # another executor's execution action
            if a["action"] not in other_actions:
                other_actions[a["action"]] = ActionClient(node, ExecuteGrasp, a["action"])
            cli = other_actions[a["action"]]
        if not cli.wait_for_server(timeout_sec=10.0):
            return None, "no action server"
        phases = []
        def fb(m):
            if not phases or phases[-1] != m.feedback.phase:
                phases.append(m.feedback.phase)
        gf = cli.send_goal_async(goal, feedback_callback=fb)
        spin_until(gf.done, 10.0)
        if not gf.done() or not gf.result().accepted:
            return None, "goal rejected"
        pending["goal"], pending["phases"] = gf.result(), phases
        return gf.result(), ""

    def execute(a):
        t0 = time.monotonic()
        handle, why = send_goal(a)
        if handle is None:
            return {"error_": why}
        phases = pending["phases"]
        rf = handle.get_result_async()
        spin_until(rf.done, a["timeout"])
        if not rf.done():
            return {"error_": "no result", "phases": phases}
        r = rf.result().result
        return {"success": r.success, "reason": r.reason, "lift_height_m": r.lift_height_m,
                "phases": phases, "seconds": time.monotonic() - t0}

    def execute_start(a):
        handle, why = send_goal(a)
        if handle is None:
            return {"error_": why}
        spin_until(lambda: a["until_phase"] in pending["phases"], a["timeout"])
        return {"phases": list(pending["phases"])}

    def execute_cancel(a):
        handle, t0 = pending["goal"], time.monotonic()
        handle.cancel_goal_async()
        rf = handle.get_result_async()
        spin_until(rf.done, a["timeout"])
        if not rf.done():
            return {"error_": "no result after the cancel"}
        r = rf.result()
        return {"status": r.status, "success": r.result.success, "reason": r.result.reason,
                "seconds": time.monotonic() - t0, "phases": list(pending["phases"])}

    def execute_result(a):
        handle, t0 = pending["goal"], time.monotonic()
        rf = handle.get_result_async()
        spin_until(rf.done, a["timeout"])
        if not rf.done():
            return {"error_": "no result", "phases": list(pending["phases"])}
        r = rf.result()
        return {"status": r.status, "success": r.result.success, "reason": r.result.reason,
                "seconds": time.monotonic() - t0, "phases": list(pending["phases"])}

    def set_param(a):
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        value = ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=a["value"])
        r, dt = call(SetParameters, f"/{a['node']}/set_parameters",
                     SetParameters.Request(parameters=[Parameter(name=a["name"], value=value)]),
                     a["timeout"])
        if r is None:
            return {"answered": False}
        return {"answered": True, "successful": r.results[0].successful,
                "reason": r.results[0].reason}

    from rclpy.qos import DurabilityPolicy
    from visualization_msgs.msg import MarkerArray

    markers = collect(MarkerArray, "/bidex/markers",
                      QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def last_markers(a):
        spin_until(lambda: len(markers) > a.get("after", 0), a["timeout"])
        if not markers:
            return {"n": 0}
        m = markers[-1].markers
        by_ns = {}
        for x in m[1:]:
            by_ns[x.ns] = by_ns.get(x.ns, 0) + 1
        return {"n": len(markers), "first_action": m[0].action, "by_ns": by_ns,
                "frames": sorted({x.header.frame_id for x in m})}

    HANDLERS = {"execute_start": execute_start, "execute_cancel": execute_cancel,
                "markers": last_markers,
                "execute_result": execute_result, "set_param": set_param,
                "graph": graph, "rate": rate, "heatmap": heatmap, "grasp": grasp,
                "grasp_start": grasp_start, "grasp_finish": grasp_finish, "spawn": spawn,
                "grasp_action": grasp_action, "lifecycle": lifecycle,
                "pose": pose, "execute": execute, "joint_names": joint_names}
"""


def _tiny_checkpoint(path):
    """A small untrained AffordanceNet saved with the project's checkpoint code."""
    import torch

    from bidex_affordance.checkpoint import save_checkpoint
    from bidex_affordance.model import AffordanceConfig, AffordanceNet

    torch.manual_seed(0)
    model = AffordanceNet(AffordanceConfig(
        sa_npoints=(64, 16), sa_mlps=((16, 16, 32), (32, 32, 64)), global_mlp=(64, 128),
        fp_mlps=((64,), (64,), (32,)), feature_dim=32, head_hidden=32))  # fmt: skip
    save_checkpoint(path, model)
    return path


@pytest.fixture(scope="module")
def stats():
    out: dict = {}
    yield out
    import json

    print("\ngrasp graph measurements: " + json.dumps(out, indent=1, default=str))


@pytest.fixture(scope="module")
def graph(tmp_path_factory, stats):
    from bidex.launcher import DEFAULT_NODES, launch

    ckpt = _tiny_checkpoint(tmp_path_factory.mktemp("grasp_graph") / "untrained.pt")
    params = {
        "sim": {"object_id": "box/000", "status_period_s": 0.0},
        "affordance": {"checkpoint": str(ckpt), "status_period_s": 0.0},
        "refine": {"grid_resolution": 48, "status_period_s": 0.0},
        "executor": {"refine_timeout_s": REFINE_TIMEOUT_S, "server_gone_s": 2.0,
                     "execute_timeout_s": EXECUTE_TIMEOUT_S},
    }
    lines: list[str] = []
    t0 = time.monotonic()
    g = launch(DEFAULT_NODES, domain_id=DOMAIN, respawn=True, parameters=params,
               log=lines.append, controllers=CONTROLLERS)  # fmt: skip
    g.test_lines = lines
    try:
        stats["ready_s"] = round(g.wait_ready(timeout=180.0), 1)
        stats["launch_to_ready_s"] = round(time.monotonic() - t0, 1)
        yield g
    finally:
        g.shutdown()


@pytest.fixture(scope="module")
def probe(graph):
    with running_probe(PROBE, DOMAIN) as p:
        yield p


#: the graph runs as on a rig with one trajectory controller per arm and per hand, the arms'
#: joints under the rig's names (config/graph.yaml's single arm_hand/command: test_graph_lift)
CONTROLLERS = "config/controllers_split.yaml"
CONTROLLER_TOPICS = tuple(f"{side}_{part}_controller/joint_trajectory"
                          for side in ("right", "left") for part in ("arm", "hand"))

EXPECTED_TOPICS = {
    "/camera/color/image_raw": "sensor_msgs/msg/Image",
    "/camera/depth/image_raw": "sensor_msgs/msg/Image",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/object/pose_gt": "geometry_msgs/msg/PoseStamped",
    "/object/cloud": "sensor_msgs/msg/PointCloud2",
    "/perception/status": "std_msgs/msg/String",
    **{f"/{t}": "trajectory_msgs/msg/JointTrajectory" for t in CONTROLLER_TOPICS},
    "/affordance/first_heatmap": "sensor_msgs/msg/PointCloud2",
    "/affordance/second_heatmap": "sensor_msgs/msg/PointCloud2",
    "/affordance/keypoints": "geometry_msgs/msg/PoseArray",
    "/refine/cancel": "std_msgs/msg/String",
}
EXPECTED_SERVICES = {
    "/sim/spawn_object": "bidex_interfaces/srv/SpawnObject",
    "/affordance/predict": "bidex_interfaces/srv/PredictAffordance",
    "/refine/grasps": "bidex_interfaces/srv/RefineGrasps",
    "/ik_filter/filter": "bidex_interfaces/srv/FilterReachable",
    "/bidex/grasp": "bidex_interfaces/srv/GraspRequest",
    "/executor/execute_grasp/_action/send_goal": "bidex_interfaces/action/ExecuteGrasp_SendGoal",
    "/executor/execute_grasp/_action/get_result":
        "bidex_interfaces/action/ExecuteGrasp_GetResult",
    "/bidex/grasp_action/_action/send_goal": "bidex_interfaces/action/Grasp_SendGoal",
    "/bidex/grasp_action/_action/cancel_goal": "action_msgs/srv/CancelGoal",
    **{f"/{n}/{srv}": f"lifecycle_msgs/srv/{typ}"
       for n in ("sim", "perception", "affordance", "refine", "ik_filter", "executor")
       for srv, typ in (("get_state", "GetState"), ("change_state", "ChangeState"))},
}  # fmt: skip


def test_every_node_is_up_with_typed_topics_and_services(graph, probe, stats):
    g = probe("graph", timeout=60.0)
    stats["client_graph_wait_s"] = round(g["waited_s"], 2)
    assert set(graph.nodes) <= set(g["nodes"])
    for topic, typ in EXPECTED_TOPICS.items():
        assert g["topics"].get(topic) == [typ], (topic, g["topics"].get(topic))
    assert "/arm_hand/command" not in g["topics"]  # the controllers file's topics instead
    for srv, typ in EXPECTED_SERVICES.items():
        assert g["services"].get(srv) == [typ], (srv, g["services"].get(srv))


def test_joint_states_use_the_rig_names_of_the_controllers_file(probe):
    """With a controllers file that renames the arms' joints, /joint_states carries the rig's
    names (the hands keep the model's): the executor, which moves the arms in every execution
    test below, and the perception's self-filter read them through the same file."""
    import yaml

    spec = yaml.safe_load(repo_path(CONTROLLERS).read_text())["controllers"]
    rig = spec["right_arm_controller"]["rig_joints"] + spec["left_arm_controller"]["rig_joints"]
    got = probe("joint_names", timeout=20.0)["names"]
    assert len(got) == 56 and set(rig) <= set(got), got[:12]
    assert not any(n.startswith(("right_", "left_")) for n in got), got[:12]
    assert "rh_FFJ3" in got and "lh_THJ0" in got


def test_joint_states_camera_and_cloud_rates(probe, stats):
    joints = probe("rate", topic="/joint_states", duration=2.0)
    cam = probe("rate", topic="/camera/color/image_raw", duration=3.0)
    cloud = probe("rate", topic="/object/cloud", duration=6.0)  # several periods of a 1 Hz stream
    stats["hz"] = {"joint_states": round(joints["hz"], 1), "camera": round(cam["hz"], 1),
                   "cloud": round(cloud["hz"], 1)}  # fmt: skip
    assert joints["hz"] > 5.0, joints
    assert cam["count"] >= 3 and cam["hz"] > 1.0, cam
    assert cloud["count"] >= 1, cloud


def test_affordance_heatmaps_of_the_live_cloud_are_in_unit_range(probe, stats):
    r = probe("heatmap", timeout=60.0)
    assert r["answered"], r
    assert r["success"], r["reason"]
    stats["affordance_s"] = round(r["seconds"], 2)
    assert r["fields"] == ["x", "y", "z", "intensity"] and r["frame"] == "base"
    assert r["n"] == [r["n_cloud"]] * 2 == [8192, 8192]
    for lo, hi in r["intensity"]:
        assert 0.0 <= lo <= hi <= 1.0, r["intensity"]
    assert r["intensity"][0][1] > r["intensity"][0][0]  # a map, not a constant
    assert r["published"] >= 1 and 0.0 <= r["published_intensity"][0] <= 1.0
    assert all(0 <= i < 8192 for i in r["index"])


@pytest.mark.parametrize("request_, words", [
    ({"object_id": "pot/999", "method": "bimangrasp"}, ("request:", "object_id", "'pot/999'")),
    ({"method": "teleport"}, ("request:", "method 'teleport' is unknown or not served")),
    ({"method": "oracle"}, ("request:", "'oracle'")),
    ({"method": "bimangrasp", "steps": -5}, ("request:", "steps = -5 is out of range")),
    ({"method": "bimangrasp", "steps": 30000}, ("request:", "steps = 30000", "20000")),
    ({"method": "ours", "n_candidates": 300}, ("request:", "n_candidates = 300", "256")),
    ({"method": "ours", "seed": -1}, ("request:", "seed = -1 is out of range")),
    ({"method": "ours", "object_id": "x" * 100_000},
     ("request:", "object_id is 100000 characters long", "xxx")),
    ({"method": "ours", "object_id": "/etc/passwd"}, ("request:", "object_id '/etc/passwd'")),
    ({"method": "ours", "object_id": "pot/003", "object_extent": 1e9},
     ("request:", "object_extent")),
], ids=["unknown-object", "unknown-method", "unserved-method", "negative-steps", "too-many-steps",
        "too-many-candidates", "negative-seed", "huge-object-id", "a-path", "huge-extent",
        ])  # fmt: skip
def test_malformed_requests_fail_at_once_naming_the_field(graph, probe, request_, words):
    """The whole request is checked before any work: no spawn, no cloud, no refine, within a
    second of the executor's own time; the reason names the field and quotes the input only
    up to 80 characters (a 100 k-character id gave a 200 KB reason and 300 KB log lines)."""
    mark = len(graph.output("executor"))
    probe("grasp_start", timeout=15.0, execute=True, **request_)  # the raw service request
    r = probe("grasp_finish", timeout=30.0)
    assert r["answered"], r
    assert r["success"] is False
    for w in words:
        assert w in r["reason"], r["reason"][:500]
    assert len(r["reason"]) < 400, len(r["reason"])
    assert set(r["timings"]) == {"total"}, r["timings"]  # failed before any step ran
    assert r["timings"]["total"] < 1.0, r["timings"]
    assert r["seconds"] < 10.0
    time.sleep(0.5)  # the executor's log line of this request
    assert all(len(ln) < 1000 for ln in graph.output("executor")[mark:])


def test_the_client_rejects_a_negative_budget_before_sending():
    from bidex.client import BidexClient

    with pytest.raises(ValueError, match="steps must be >= 0"):
        BidexClient.request_grasp(None, steps=-1)


def _log(graph, name: str, n: int = 25) -> str:
    return f"\n{name} output:\n  " + "\n  ".join(graph.output(name)[-n:])


def test_grasp_request_without_execution_answers_with_a_grasp_or_a_clear_failure(graph, probe,
                                                                                  stats):
    before = probe("markers", timeout=0.5)["n"]
    r = probe("grasp", timeout=120.0, object_id="box/000", method="ours", execute=False, **TINY)
    # RViz sees the request: the keypoints and the refined candidates (and the chosen grasp)
    m = probe("markers", timeout=10.0, after=before)
    stats["markers"] = m
    assert m["n"] > before and m["first_action"] == 3, m  # DELETEALL, then this request's
    assert m["frames"] == ["base"], m
    assert m["by_ns"].get("keypoints") == 2, m
    if "refine" in r["timings"]:
        assert m["by_ns"].get("candidates") == 2 * TINY["n_candidates"], m
    if r["success"]:
        assert m["by_ns"].get("grasp") == 4, m
    stats["plan_only"] = {k: r[k] for k in ("success", "reason", "timings", "seconds")}
    t = r["timings"]
    assert {"spawn", "perception", "affordance", "total"} <= set(t), (r, _log(graph, "executor"))
    assert t["total"] < 120.0
    if r["success"]:
        assert r["reason"] == "" and r["grasp"]["frame"] == "base"
        assert {"refine", "ik"} <= set(t)
        assert np.isfinite(r["energy"]) and len(r["grasp"]["joints"]) == 2
        assert "pre-grasp" not in t  # nothing executed
    else:
        assert r["reason"].split(":")[0] in ("refine", "ik", "plan"), r["reason"]
        assert len(r["reason"]) > len("ik: ") + 10


def test_more_candidates_than_the_affordance_node_serves_pairs_for(graph, probe):
    """65 candidates > the affordance node's max_pairs (64): the executor asks for 64 pairs
    (refine cycles them) instead of failing the request in the affordance step."""
    r = probe("grasp", timeout=120.0, object_id="", method="ours", execute=False, steps=1,
              n_candidates=65)  # fmt: skip
    assert "affordance" in r["timings"], (r, _log(graph, "executor"))
    assert not r["reason"].startswith("affordance"), r["reason"]
    assert "refine" in r["timings"] or r["reason"].startswith("refine"), r


def _spawn_fixture_grasp(probe, spawn: bool = True) -> dict:
    """Spawn (unless not ``spawn``) the validated fixture grasp's object at its placement; the
    action goal's fields for that grasp in the base frame, with its arm solutions."""
    from bidex_arm_ik.execution import palm_poses_of, transform_grasp
    from bidex_arm_ik.reachability import ReachabilityChecker, flatten_solutions
    from bidex_common.objects import load_object

    g, placement = fixture_grasp()
    T, quat = placed_pose(load_object(g.object_id), placement)
    if spawn:
        s = probe("spawn", timeout=60.0, object_id=g.object_id, pos=T[:3, 3].tolist(),
                  quat=quat.tolist())  # fmt: skip
        assert s["success"], s["reason"]
        time.sleep(0.5)  # let it settle
    gb = transform_grasp(g, T)
    palms = palm_poses_of(gb)
    reach = ReachabilityChecker().check_bimanual(palms["right"], palms["left"])
    assert reach.reachable, reach.reason
    return {"wrist_pos": gb.wrist_pos[0].tolist(), "wrist_rot": gb.wrist_rot[0].tolist(),
            "joints": gb.joints[0].tolist(), "solutions": flatten_solutions([reach]).tolist()}


#: a second executor that sees no ground truth: in its own namespace, the sim's and the
#: perception's topics remapped in, /object/pose_gt remapped to a topic nobody publishes
BLIND_EXECUTOR_ARGS = ["-r", "__ns:=/blind"] + [
    a for name in ("joint_states", "object/cloud", "perception/status", *CONTROLLER_TOPICS)
    for a in ("-r", f"{name}:=/{name}")] + ["-r", "object/pose_gt:=/blind/no_pose_gt"]


def test_without_ground_truth_the_execution_is_judged_from_the_cloud(probe, stats):
    """A rig has no /object/pose_gt: the executor (object_tracking auto) follows the object in
    /object/cloud instead, and the lift it measures there agrees with the sim's truth."""
    from ros_harness import running_node

    goal = _spawn_fixture_grasp(probe)
    start = probe("pose", timeout=10.0)["position"]
    with running_node("bidex_arm_ik.executor_node", "executor", DOMAIN,
                      params={"execute_timeout_s": 90.0,
                              "controllers_file": str(repo_path(CONTROLLERS))},
                      ros_args=BLIND_EXECUTOR_ARGS) as blind:  # fmt: skip
        r = probe("execute", timeout=120.0, action="/blind/executor/execute_grasp", **goal)
        log = "\n".join(blind.lines[-20:])
    end = probe("pose", timeout=10.0)["position"]  # the truth the blind executor never saw
    gt_lift = end[2] - start[2]
    stats["blind_execution"] = {**{k: r.get(k) for k in ("success", "reason", "lift_height_m",
                                                         "seconds")}, "gt_lift_m": gt_lift}
    assert "error_" not in r, r
    assert "following the object in /object/cloud" in log, log
    assert r["success"], f"{r}, truth: {gt_lift:.3f} m\n{log}"
    assert gt_lift >= 0.10, (gt_lift, r)
    assert abs(r["lift_height_m"] - gt_lift) < 0.03, (r["lift_height_m"], gt_lift)


def test_a_deactivated_node_refuses_with_a_reason_and_serves_again_once_activated(probe):
    """Every node is a lifecycle node: `ros2 lifecycle set /refine deactivate` takes it out of
    service (a request fails at its step, saying so), activate brings it back."""
    assert probe("lifecycle", node="refine")["state"] == "active"
    off = probe("lifecycle", timeout=30.0, node="refine", transition="deactivate")
    assert off == {**off, "changed": True, "state": "inactive"}, off
    try:
        r = probe("grasp", timeout=120.0, object_id="box/000", method="bimangrasp",
                  execute=False, **TINY)  # fmt: skip
        assert r["reason"].startswith("refine: node /refine is not active"), r["reason"]
        assert "lifecycle set /refine activate" in r["reason"]
    finally:
        on = probe("lifecycle", timeout=30.0, node="refine", transition="activate")
    assert on == {**on, "changed": True, "state": "active"}, on
    again = probe("grasp", timeout=120.0, method="bimangrasp", execute=False, **TINY)
    assert "refine" in again["timings"], again


def test_the_grasp_action_reports_each_step_and_answers_like_the_service(probe, stats):
    r = probe("grasp_action", timeout=120.0, object_id="box/000", method="bimangrasp",
              execute=False, **TINY)  # fmt: skip
    steps = [f[0] for f in r["feedback"]]
    stats["grasp_action"] = {k: r[k] for k in ("success", "reason", "timings", "feedback")}
    assert steps[:2] == ["spawn", "perception"], r
    assert "affordance" not in steps  # a random-start baseline skips it, as in the service
    assert steps.index("refine") < steps.index("ik"), r
    elapsed = [f[2] for f in r["feedback"]]
    assert elapsed == sorted(elapsed)
    assert r["cancelled"] is False
    assert "refine" in r["timings"], r
    assert r["success"] or r["reason"].startswith(("ik:", "plan:")), r["reason"]
    if r["success"]:
        assert r["grasp"]["frame"] == "base"


def test_cancelling_the_grasp_action_inside_refine_stops_its_job(graph, probe, stats):
    """A cancel lands inside the longest step: the action ends cancelled at once, the refine
    job stops (it would run on to its timeout), and the next request is served."""
    mark = len(graph.output("refine"))
    r = probe("grasp_action", timeout=REFINE_TIMEOUT_S + 30.0, object_id="box/000",
              method="bimangrasp", steps=20000, n_candidates=64, cancel_at="refine",
              cancel_after_s=3.0)  # fmt: skip
    at_refine = next(f[2] for f in r["feedback"] if f[0] == "refine")
    stats["grasp_action_cancel"] = {"reason": r["reason"], "seconds": r["seconds"],
                                    "refine_began_s": at_refine}  # fmt: skip
    assert r["cancelled"] is True and r["success"] is False, r
    assert r["reason"].startswith("refine: cancelled"), r["reason"]
    assert 3.0 <= r["seconds"] - at_refine < 10.0, r  # far from the 20000 steps' minutes
    stopped = None
    deadline = time.monotonic() + 15.0
    while stopped is None and time.monotonic() < deadline:
        stopped = next((ln for ln in graph.output("refine")[mark:] if "cancelled it" in ln), None)
        time.sleep(0.2)
    assert stopped is not None, "the refine job ran on:" + _log(graph, "refine")
    again = probe("grasp", timeout=120.0, method="bimangrasp", execute=False, **TINY)
    assert "refine" in again["timings"], str(again) + _log(graph, "refine")


def test_execution_action_lifts_box000_with_a_validated_grasp(probe, stats):
    goal = _spawn_fixture_grasp(probe)
    start = probe("pose", timeout=10.0)["position"]
    r = probe("execute", timeout=90.0, **goal)
    stats["execute"] = r
    assert "error_" not in r, r
    assert r["phases"] == ["pre-grasp", "approach", "close", "lift", "hold"], r["phases"]
    assert r["success"], r["reason"]
    assert r["lift_height_m"] >= 0.10
    end = probe("pose", timeout=10.0)["position"]
    assert end[2] - start[2] >= 0.10  # still up, from the ground truth after the action


def test_a_cancelled_execution_stops_and_grasp_requests_meanwhile_are_refused(probe, stats):
    """What the executor relies on when an execution outlasts execute_timeout_s: a cancel
    stops the arms between waypoints and ends the goal as cancelled; while the action runs, a
    grasp request is refused (it would spawn an object under moving arms)."""
    goal = _spawn_fixture_grasp(probe)
    started = probe("execute_start", timeout=60.0, until_phase="pre-grasp", **goal)
    assert "error_" not in started, started
    try:
        assert started["phases"][:1] == ["pre-grasp"], started
        busy = probe("grasp", timeout=30.0, object_id="box/000", method="bimangrasp",
                     execute=False, **TINY)  # fmt: skip
        assert busy["success"] is False, busy
        assert busy["reason"].startswith("busy: the arms are executing"), busy["reason"]
    finally:  # stop the arms whatever happened, or the next tests would meet them moving
        r = probe("execute_cancel", timeout=30.0)
    stats["cancel"] = r
    assert "error_" not in r, r
    assert r["status"] == 5, r  # action_msgs/GoalStatus STATUS_CANCELED
    assert r["success"] is False and "cancelled" in r["reason"], r
    assert "lift" not in r["phases"], r  # it stopped before lifting
    assert r["seconds"] < 15.0, r  # within a waypoint (the executor's cancel_wait_s)


@pytest.mark.parametrize("field, value, words", [
    ("hold_s", 1e9, ("goal field hold_s", "out of range")),
    ("hold_s", math.inf, ("goal field hold_s", "finite")),
    ("hold_s", math.nan, ("goal field hold_s", "finite")),
    ("lift_height_m", 50.0, ("goal field lift_height_m", "out of range")),
    ("hold_s", 29.0, ("the plan takes", "execute_timeout_s")),
], ids=["hold-1e9", "hold-inf", "hold-nan", "lift-50m", "longer-than-the-timeout"])  # fmt: skip
def test_execution_goals_out_of_bounds_are_refused_at_once(probe, field, value, words):
    """A goal sent straight to the action with hold_s 1e9 kept the executor busy forever, and
    inf raised OverflowError: every field is bounded, and a plan that cannot finish within
    execute_timeout_s is refused before anything moves."""
    goal = _spawn_fixture_grasp(probe, spawn=False)
    r = probe("execute", timeout=30.0, **goal, **{field: value})
    assert "error_" not in r, r
    assert r["success"] is False, r
    for w in words:
        assert w in r["reason"], r["reason"]
    assert r["phases"] == [] and r["seconds"] < 10.0, r


def test_use_sim_time_is_refused_by_the_executor(probe):
    """Nothing publishes /clock: with use_sim_time the executor's ROS-clock waits froze."""
    r = probe("set_param", timeout=30.0, node="executor", name="use_sim_time", value=True)
    assert r["answered"], r
    assert r["successful"] is False and "/clock" in r["reason"], r


def test_a_cancel_lands_inside_a_long_hold(probe, stats):
    """The hold is a loop of short waits that look at the cancel (it was one 20 s wait)."""
    goal = _spawn_fixture_grasp(probe)
    started = probe("execute_start", timeout=60.0, until_phase="hold", hold_s=20.0, **goal)
    assert "error_" not in started, started
    try:
        assert "hold" in started["phases"], started
        time.sleep(1.0)  # well inside the hold
    finally:
        r = probe("execute_cancel", timeout=30.0)
    stats["cancel_in_hold"] = r
    assert r["status"] == 5 and "cancelled" in r["reason"], r  # STATUS_CANCELED
    assert r["seconds"] < 3.0, r


def test_a_direct_goal_is_stopped_at_execute_timeout_s(graph, probe, stats):
    """A goal sent straight to the action (no grasp request around it) obeys
    execute_timeout_s too. The plan fits (7 s of motion + a 22 s hold < 30 s); at the lift
    the sim is frozen (SIGSTOP) for 3.5 s, less than joint_state_timeout_s (5 s), so the run
    takes that much longer than its plan and outlasts execute_timeout_s + 1 s whatever this
    machine's speed, and the goal must be stopped at the timeout, in the hold."""
    goal = _spawn_fixture_grasp(probe)
    t0 = time.monotonic()
    started = probe("execute_start", timeout=60.0, until_phase="lift", hold_s=22.0, **goal)
    assert "error_" not in started and "lift" in started["phases"], started
    sim = graph.pid("sim")
    os.kill(sim, signal.SIGSTOP)
    try:
        time.sleep(3.5)
    finally:
        os.kill(sim, signal.SIGCONT)
    r = probe("execute_result", timeout=EXECUTE_TIMEOUT_S + 30.0)
    seconds = time.monotonic() - t0
    stats["direct_goal_timeout"] = {**{k: r.get(k) for k in ("reason", "phases")},
                                    "seconds": round(seconds, 1)}
    assert "error_" not in r, r
    assert r["success"] is False and "execute_timeout_s" in r["reason"], r
    assert seconds < EXECUTE_TIMEOUT_S + 10.0, (seconds, r)


def test_killing_refine_mid_request_fails_in_time_and_it_respawns(graph, probe, stats):
    old = graph.pid("refine")
    starts = graph.starts("refine")
    mark = len(graph.output("executor"))
    probe("grasp_start", timeout=15.0, object_id="box/000", method="bimangrasp", steps=20000,
          n_candidates=64)  # fmt: skip
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # the executor has sent the refine request
        if any("calling refine" in ln for ln in graph.output("executor")[mark:]):
            break
        time.sleep(0.2)
    else:
        pytest.fail("the executor never called refine: " + "\n".join(graph.output("executor")))
    # meanwhile the execution action takes no goal: the request's spawn and cloud would meet
    # moving arms
    direct = probe("execute_start", timeout=10.0, until_phase="pre-grasp",
                   **_spawn_fixture_grasp(probe, spawn=False))  # fmt: skip
    assert direct.get("error_") == "goal rejected", direct
    time.sleep(1.0)
    t_kill = time.monotonic()
    os.kill(old, signal.SIGKILL)
    r = probe("grasp_finish", timeout=REFINE_TIMEOUT_S + 30.0)
    stats["kill_to_failure_s"] = round(time.monotonic() - t_kill, 1)
    stats["kill_reason"] = r.get("reason")
    assert r["answered"], "no answer after refine died"
    assert r["success"] is False
    assert r["reason"].startswith("refine"), r["reason"]
    assert "restarted" in r["reason"] or "went away" in r["reason"], r["reason"]
    assert time.monotonic() - t_kill < REFINE_TIMEOUT_S + 10.0
    # the launcher brings refine back, and the graph serves requests again
    respawn_deadline = time.monotonic() + 90.0
    while graph.starts("refine") == starts and time.monotonic() < respawn_deadline:
        time.sleep(0.2)
    assert graph.starts("refine") == starts + 1
    graph.wait_ready(timeout=max(1.0, respawn_deadline - time.monotonic()), names=["refine"])
    assert graph.pid("refine") != old and graph.is_alive("executor")
    stats["kill_to_respawned_s"] = round(time.monotonic() - t_kill, 1)
    again = probe("grasp", timeout=120.0, method="bimangrasp", execute=False, **TINY)
    stats["after_respawn"] = {k: again[k] for k in ("success", "reason", "timings")}
    assert "refine" in again["timings"], again  # refine answered this time
    assert again["success"] or again["reason"].startswith(("ik:", "plan:")), again["reason"]


def test_killing_the_executor_mid_request_stops_its_refine_job_and_it_respawns(graph, probe,
                                                                              stats):
    """The requester of a refine job dies: the job stops (it ran on for 63 s, slowing the next
    request), the launcher brings the executor back, and the graph serves again."""
    old = graph.pid("executor")
    starts = graph.starts("executor")
    mark_e, mark_r = len(graph.output("executor")), len(graph.output("refine"))
    probe("grasp_start", timeout=15.0, object_id="box/000", method="bimangrasp", steps=20000,
          n_candidates=64)  # fmt: skip
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        if any("calling refine" in ln for ln in graph.output("executor")[mark_e:]):
            break
        time.sleep(0.2)
    else:
        pytest.fail("the executor never called refine: " + _log(graph, "executor"))
    time.sleep(1.0)
    t_kill = time.monotonic()
    os.kill(old, signal.SIGKILL)
    stopped = None
    while stopped is None and time.monotonic() < t_kill + 30.0:
        stopped = next((ln for ln in graph.output("refine")[mark_r:]
                        if "refinement stopped after" in ln), None)  # fmt: skip
        time.sleep(0.2)
    stats["executor_kill_to_refine_stop_s"] = round(time.monotonic() - t_kill, 1)
    assert stopped is not None, "the refine job ran on:" + _log(graph, "refine")
    assert "the requester /executor" in stopped, stopped
    respawn_deadline = time.monotonic() + 90.0
    while graph.starts("executor") == starts and time.monotonic() < respawn_deadline:
        time.sleep(0.2)
    assert graph.starts("executor") == starts + 1
    graph.wait_ready(timeout=max(1.0, respawn_deadline - time.monotonic()), names=["executor"])
    again = probe("grasp", timeout=120.0, method="bimangrasp", execute=False, **TINY)
    stats["after_executor_respawn"] = {k: again[k] for k in ("success", "reason", "timings")}
    assert "refine" in again["timings"], (str(again) + _log(graph, "executor")
                                          + _log(graph, "refine"))
    assert again["success"] or again["reason"].startswith(("ik:", "plan:")), again["reason"]


def _processes_in_domain(domain: int) -> list[int]:
    """Pids of live processes whose environment has ROS_DOMAIN_ID=domain."""
    needle = f"ROS_DOMAIN_ID={domain}".encode()
    found = []
    for d in os.scandir("/proc"):
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            with open(f"/proc/{d.name}/stat") as f:
                if f.read().split(") ")[-1].startswith("Z"):
                    continue  # a zombie is not running
            with open(f"/proc/{d.name}/environ", "rb") as f:
                if needle in f.read().split(b"\0"):
                    found.append(int(d.name))
        except OSError:
            continue
    return found


def test_a_request_without_a_cloud_says_what_perception_sees(graph, probe):
    """An empty table: perception publishes no cloud and says why on /perception/status; the
    grasp request's failure passes that on instead of guessing the node is down."""
    assert probe("spawn", timeout=60.0, object_id="")["success"]
    time.sleep(3.0)  # past cloud_max_age_s (2 s): no cloud of the box counts any more
    try:
        r = probe("grasp", timeout=90.0, object_id="", method="bimangrasp", execute=False,
                  **TINY)  # fmt: skip
        assert not r["success"] and r["reason"].startswith("perception: no /object/cloud"), r
        assert "the perception node says: no cloud:" in r["reason"], r["reason"]
    finally:
        assert probe("spawn", timeout=60.0, object_id="box/000")["success"]


def test_no_socket_of_any_node_is_bound_beyond_loopback(graph, stats):
    """Fast DDS restricted to loopback for sending and receiving (bidex.ros_env's profile):
    every socket of every node of the graph is bound to 127.0.0.1 (it was 0.0.0.0 and the
    outward interface's address)."""
    import psutil

    seen = {}
    for name in graph.nodes:
        ips = {c.laddr.ip for c in psutil.Process(graph.pid(name)).net_connections(kind="inet")}
        seen[name] = sorted(ips)
    stats["bound_addresses"] = seen
    for name, ips in seen.items():
        assert ips, f"{name} has no socket"
        assert all(ip.startswith("127.") or ip == "::1" for ip in ips), (name, ips)


def test_shutdown_leaves_no_processes(graph, probe, stats):
    probe.close()
    pids = [p for p in graph.pids().values() if p]
    t0 = time.monotonic()
    codes = graph.shutdown()
    stats["shutdown_s"] = round(time.monotonic() - t0, 1)
    stats["exit_codes"] = codes
    assert set(codes) == set(graph.nodes)
    for pid in pids:
        assert not os.path.exists(f"/proc/{pid}"), f"pid {pid} still exists"
    assert _processes_in_domain(DOMAIN) == []
