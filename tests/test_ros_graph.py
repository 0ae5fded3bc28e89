"""The ROS 2 graph end to end: ``sim`` + ``perception`` started by bidex.launcher as real
processes over real Fast DDS (loopback only, a domain of their own), checked from a probe
process that runs bidex.client (this test process need not have the ROS environment).

Skipped only when ros_ws/install does not exist (the ROS set-up has not been run). The tests
share one graph and run in file order; the last one shuts it down.
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from ros_harness import Probe, domain_id, needs_ros_build

DOMAIN = domain_id("test_ros_graph")
OBJECT = "pot/003"  # config/graph.yaml's default object

pytestmark = needs_ros_build

CLIENT_PRELUDE = """
    import json, sys, time
    import numpy as np
    from bidex.client import BidexClient

    bx = BidexClient("bidex_test_probe")
    close_probe = bx.close
"""

PROBE = """
    def cloud(a):
        c = bx.get_object_cloud(timeout=a.get("timeout", 30.0), newer_than=a.get("newer_than"))
        p = bx.get_object_pose(timeout=10.0)
        d = np.linalg.norm(c.points.astype(np.float64) - p.position, axis=1)
        n = np.linalg.norm(c.normals, axis=1)
        return {"n": len(c.points), "frame": c.frame_id, "fields": list(c.fields),
                "dtype": str(c.points.dtype), "finite": bool(np.isfinite(c.points).all()),
                "normal_norm": [float(n.min()), float(n.max())], "stamp": c.stamp_s,
                "latency_s": c.latency_s, "distinct": int(len(np.unique(c.points, axis=0))),
                "dist_max": float(d.max()), "dist_median": float(np.median(d)),
                "centroid": c.points.mean(0).tolist(), "pose": p.position.tolist(),
                "pose_frame": p.frame_id}

    def graph(a):
        g = bx.wait_for_graph(timeout=a["timeout"])
        return {"waited_s": g.waited_s, "nodes": g.nodes, "topics": g.topics,
                "services": g.services}

    def rate(a):
        r = bx.topic_rate(a["topic"], a["duration"])
        return {"count": r.count, "hz": r.hz}

    def spawn(a):
        pose = (a["pos"], a.get("quat", [1.0, 0.0, 0.0, 0.0])) if "pos" in a else None
        r = bx.spawn_object(a["object_id"], pose, timeout=a.get("timeout", 60.0),
                            extent=a.get("extent", 0.0))
        return {"success": r.success, "reason": r.reason, "seconds": r.seconds}

    def trajectory(a):
        from sensor_msgs.msg import JointState
        from bidex_common.arm import ARM_PREFIX, arm_joint_names

        name = ARM_PREFIX["right"] + arm_joint_names()[0]

        def q_now():
            _, m = bx.wait_for_message("/joint_states", JointState, timeout=5.0)
            return float(m.position[list(m.name).index(name)])

        q0 = q_now()
        t0 = time.monotonic()
        bx.send_joint_trajectory([name], [[q0 + a["amplitude"]], [q0]], [2.0, 4.0])
        samples = []
        while time.monotonic() - t0 < 5.5:
            samples.append((time.monotonic() - t0, q_now() - q0))
        return {"samples": samples}

    def rosout_nodes(a):
        return {"names": sorted({i.node_name
                                 for i in bx.node.get_publishers_info_by_topic("/rosout")})}

    HANDLERS = {"graph": graph, "rate": rate, "cloud": cloud, "spawn": spawn,
                "trajectory": trajectory, "rosout_nodes": rosout_nodes,
                "now": lambda a: {"now": bx.now_s()}}
"""


def _rss_mb(pid: int | None) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError):
        return None
    return None


def _processes_in_domain(domain: int) -> list[int]:
    """Pids of live processes whose environment has ROS_DOMAIN_ID=domain."""
    needle = f"ROS_DOMAIN_ID={domain}".encode()
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            if (d / "stat").read_text().split(") ")[-1].startswith("Z"):
                continue  # a zombie is not running
            if needle in (d / "environ").read_bytes().split(b"\0"):
                found.append(int(d.name))
        except OSError:
            continue
    return found


@pytest.fixture(scope="module")
def stats():
    out: dict = {}
    yield out
    print("\nROS graph measurements: " + json.dumps(out, indent=1, default=str))


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """A mesh file in a directory the sim may open (``mesh_dirs``) and one outside it."""
    import trimesh

    root = tmp_path_factory.mktemp("meshes")
    allowed, outside = root / "allowed", root / "outside"
    allowed.mkdir()
    outside.mkdir()
    box = trimesh.creation.box(extents=(0.12, 0.10, 0.08))
    for d in (allowed, outside):
        box.export(d / "box.obj")
    return {"allowed": allowed, "inside": allowed / "box.obj", "outside": outside / "box.obj"}


@pytest.fixture(scope="module")
def graph(stats, meshes):
    from bidex.launcher import launch

    lines: list[str] = []
    t0 = time.monotonic()
    g = launch(["sim", "perception"], domain_id=DOMAIN, respawn=True, log=lines.append,
               parameters={"sim": {"mesh_dirs": str(meshes["allowed"])}})  # fmt: skip
    g.test_lines = lines
    try:
        stats["ready_s"] = round(g.wait_ready(timeout=120.0), 2)
        stats["launch_to_ready_s"] = round(time.monotonic() - t0, 2)
        yield g
    finally:
        g.shutdown()


@pytest.fixture(scope="module")
def probe(graph):
    from bidex.ros_env import ros_env

    p = Probe(PROBE, ros_env(DOMAIN), prelude=CLIENT_PRELUDE)
    yield p
    p.close()


EXPECTED_TOPICS = {
    "/camera/color/image_raw": "sensor_msgs/msg/Image",
    "/camera/depth/image_raw": "sensor_msgs/msg/Image",
    "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
    "/camera/extrinsic": "geometry_msgs/msg/TransformStamped",
    "/joint_states": "sensor_msgs/msg/JointState",
    "/object/pose_gt": "geometry_msgs/msg/PoseStamped",
    "/object/cloud": "sensor_msgs/msg/PointCloud2",
    "/arm_hand/command": "trajectory_msgs/msg/JointTrajectory",
}
EXPECTED_SERVICES = {
    "/sim/spawn_object": "bidex_interfaces/srv/SpawnObject",
    "/sim/reset": "std_srvs/srv/Trigger",
}


def test_graph_is_up_with_typed_topics_and_services(graph, probe, stats):
    g = probe("graph", timeout=60.0)
    stats["client_graph_wait_s"] = round(g["waited_s"], 2)
    assert {"sim", "perception"} <= set(g["nodes"])
    for topic, typ in EXPECTED_TOPICS.items():
        assert g["topics"].get(topic) == [typ], (topic, g["topics"].get(topic))
    for srv, typ in EXPECTED_SERVICES.items():
        assert g["services"].get(srv) == [typ], (srv, g["services"].get(srv))
    stats["rss_mb"] = {n: _rss_mb(graph.pid(n)) for n in graph.nodes}


def test_camera_and_joint_states_publish_at_sane_rates(probe, stats):
    cam = probe("rate", topic="/camera/color/image_raw", duration=3.0)
    joints = probe("rate", topic="/joint_states", duration=2.0)
    stats["camera_hz"], stats["joint_states_hz"] = round(cam["hz"], 2), round(joints["hz"], 2)
    assert cam["count"] >= 3 and cam["hz"] > 1.0, cam
    assert joints["hz"] > 5.0, joints


def test_cloud_is_the_object_in_the_base_frame(probe, stats):
    from bidex_common.objects import load_object

    c = probe("cloud", timeout=30.0)
    stats["cloud_latency_s"] = round(c["latency_s"], 3)
    assert c["n"] == 8192 and c["frame"] == "base" and c["pose_frame"] == "base"
    assert c["fields"] == ["x", "y", "z", "normal_x", "normal_y", "normal_z"]
    assert c["dtype"] == "float32" and c["finite"]
    assert c["normal_norm"][0] > 0.999 and c["normal_norm"][1] < 1.001
    assert c["distinct"] > 1000  # a real view of the object, not one point repeated
    # every point lies on the object: within its radius about the true pose (+ 1.5 cm for
    # calibration error, depth edges and the object settling)
    radius = float(np.linalg.norm(np.asarray(load_object(OBJECT).mesh.vertices), axis=1).max())
    assert c["dist_max"] < radius + 0.015, (c["dist_max"], radius, c["pose"])
    assert np.linalg.norm(np.subtract(c["centroid"], c["pose"])) < radius
    # 1 Hz at most, and one cloud costs up to a second or two of a loaded core: a window of
    # several periods so that a slow frame is not read as a stopped stream
    cloud_rate = probe("rate", topic="/object/cloud", duration=6.0)
    stats["cloud_hz"] = round(cloud_rate["hz"], 2)
    assert cloud_rate["count"] >= 1, cloud_rate


def test_unknown_object_fails_with_a_reason_and_the_graph_keeps_publishing(probe):
    now = probe("now")["now"]
    r = probe("spawn", object_id="pot/999", timeout=30.0)
    assert r["success"] is False
    assert "pot/999" in r["reason"] and "unknown" in r["reason"], r["reason"]
    c = probe("cloud", timeout=30.0, newer_than=now)  # the same world, still perceived
    assert c["n"] == 8192 and c["stamp"] > now and c["dist_max"] < 0.2


def test_spawn_requests_are_bounded_and_open_only_allow_listed_meshes(probe, meshes, stats):
    """What a spawn request may make the sim do: a 100 k-character id is refused at once with
    a bounded reason (it never reaches the filesystem: no "File name too long"), a pose 1e9 m
    away is refused, a mesh outside ``mesh_dirs`` (even an existing file) is never opened,
    and one inside it is spawned at the requested extent."""
    huge = probe("spawn", object_id="x" * 100_000, timeout=30.0)
    assert huge["success"] is False and len(huge["reason"]) < 400, huge["reason"][:500]
    assert "100000 characters" in huge["reason"] and "too long" not in huge["reason"]
    assert huge["seconds"] < 5.0
    far = probe("spawn", object_id=OBJECT, pos=[1e9, 0.0, 0.3], timeout=30.0)
    assert far["success"] is False and "outside the workspace" in far["reason"], far
    out = probe("spawn", object_id=str(meshes["outside"]), extent=0.2, timeout=30.0)
    assert out["success"] is False and "outside the allowed mesh_dirs" in out["reason"], out
    sneaky = str(meshes["allowed"] / ".." / "outside" / "box.obj")
    out = probe("spawn", object_id=sneaky, extent=0.2, timeout=30.0)
    assert out["success"] is False and "outside the allowed mesh_dirs" in out["reason"], out
    ok = probe("spawn", object_id=str(meshes["inside"]), extent=0.2, timeout=60.0)
    stats["user_mesh_spawn_s"] = round(ok["seconds"], 2)
    assert ok["success"] is True, ok["reason"]
    assert probe("spawn", object_id=OBJECT, timeout=60.0)["success"]


def _inet_sockets(pid: int) -> list[tuple[str, str]]:
    """(protocol, local address) of every IPv4/IPv6 socket process ``pid`` holds."""
    import psutil

    out = []
    for c in psutil.Process(pid).net_connections(kind="inet"):
        proto = "udp" if c.type == 2 else "tcp"  # socket.SOCK_DGRAM == 2
        out.append((proto, c.laddr.ip))
    return out


def test_no_node_socket_is_bound_beyond_loopback(graph, stats):
    """The Fast DDS profile (bidex.ros_env) lets the nodes bind only loopback: no socket of
    sim or perception listens on 0.0.0.0, :: or an outward interface's address."""
    found = {name: _inet_sockets(graph.pid(name)) for name in ("sim", "perception")}
    stats["sockets"] = {n: sorted(set(v)) for n, v in found.items()}
    for name, socks in found.items():
        assert socks, f"{name} holds no socket at all: is it a DDS participant?"
        beyond = [(p, ip) for p, ip in socks if not (ip.startswith("127.") or ip == "::1")]
        assert not beyond, f"{name} binds beyond loopback: {sorted(set(beyond))}"


def test_the_sim_follows_a_whole_timed_trajectory(probe, stats):
    """A JointTrajectory with two timed points (out 0.3 rad at 2 s, back at 4 s), as a
    ros2_control trajectory controller takes it: the joint goes out and comes back (the sim
    took only the last point, which is where the joint already was)."""
    r = probe("trajectory", timeout=30.0, amplitude=0.3)
    t, dq = np.array(r["samples"]).T
    peak = int(np.argmax(dq))
    stats["trajectory_peak"] = {"rad": round(float(dq[peak]), 3), "at_s": round(float(t[peak]), 2)}
    assert dq[peak] > 0.2, stats["trajectory_peak"]
    assert 1.2 < t[peak] < 3.2, stats["trajectory_peak"]
    assert abs(dq[-1]) < 0.05, dq[-1]  # back at the last point


def test_killed_perception_is_respawned_and_the_cloud_resumes(graph, probe, stats):
    old = graph.pid("perception")
    assert graph.starts("perception") == 1
    now = probe("now")["now"]
    from bidex.ros_env import LEASE_S

    assert "perception" in probe("rosout_nodes")["names"]
    t0 = time.monotonic()
    os.kill(old, signal.SIGKILL)
    # Peers drop the dead process within the DDS lease, before its successor starts: a client
    # never sees the dead server beside the new one (a request to the dead one only is lost).
    starts_when_dropped = None
    while time.monotonic() - t0 < 30.0:
        if "perception" not in probe("rosout_nodes")["names"]:
            starts_when_dropped = graph.starts("perception")
            break
        time.sleep(0.1)
    stats["kill_to_dropped_by_peers_s"] = round(time.monotonic() - t0, 2)
    assert starts_when_dropped == 1, (starts_when_dropped, stats["kill_to_dropped_by_peers_s"])
    assert stats["kill_to_dropped_by_peers_s"] < LEASE_S + 1.0
    deadline = time.monotonic() + 90.0
    while graph.starts("perception") < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert graph.starts("perception") == 2, graph.output("perception")[-20:]
    graph.wait_ready(timeout=max(1.0, deadline - time.monotonic()), names=["perception"])
    new = graph.pid("perception")
    assert new != old and graph.is_alive("perception") and graph.is_alive("sim")
    assert not Path(f"/proc/{old}").exists()
    c = probe("cloud", timeout=60.0, newer_than=now)
    stats["respawn_to_cloud_s"] = round(time.monotonic() - t0, 2)
    assert c["n"] == 8192 and c["frame"] == "base" and c["stamp"] > now
    assert any("respawning" in ln for ln in graph.test_lines)
    assert all(ln.startswith("[") for ln in graph.test_lines)  # every line is prefixed


RIG_PRELUDE = CLIENT_PRELUDE.replace('BidexClient("bidex_test_probe")',
                                     'BidexClient("bidex_test_rig_probe", namespace="/rig")')
RIG_PROBE = PROBE.replace('    HANDLERS = {', """    def param(a):
        from rclpy.parameter_client import AsyncParameterClient

        c = AsyncParameterClient(bx.node, a["node"])
        if not c.wait_for_services(timeout_sec=10.0):
            return {"error_": "no parameter services"}
        fut = c.get_parameters([a["name"]])
        bx._spin_until(fut.done, 10.0)
        return {"value": fut.result().values[0].string_value}

    HANDLERS = {"param": param,""")


def test_a_namespaced_graph_runs_beside_the_root_one_with_its_config(graph, stats, tmp_path):
    """Every name is relative: `bidex launch --namespace /rig` puts the nodes, their topics and
    services under /rig, the parameter file's sections still apply, and a client in /rig
    talks to that graph only."""
    import yaml

    from bidex.launcher import DEFAULT_CONFIG, launch
    from bidex.paths import repo_path
    from bidex.ros_env import ros_env

    cfg = yaml.safe_load(repo_path(DEFAULT_CONFIG).read_text())
    cfg["sim"]["ros__parameters"]["object_id"] = "box/000"  # not the root graph's pot/003
    path = tmp_path / "rig.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rig = launch(["sim", "perception"], domain_id=DOMAIN, config=path, namespace="/rig",
                 log=lambda line: None)  # fmt: skip
    try:
        stats["rig_ready_s"] = round(rig.wait_ready(timeout=120.0), 2)
        p = Probe(RIG_PROBE, ros_env(DOMAIN), prelude=RIG_PRELUDE)
        try:
            # both graphs' endpoints are discovered independently, topics and services
            # apart: wait for the two clouds and the two spawn services
            want = ("/rig/object/cloud", "/object/cloud")
            services = ("/rig/sim/spawn_object", "/sim/spawn_object")
            deadline = time.monotonic() + 60.0
            while True:
                g = p("graph", timeout=60.0)
                found = all(t in g["topics"] for t in want) and \
                    all(s in g["services"] for s in services)  # fmt: skip
                if found or time.monotonic() > deadline:
                    break
                time.sleep(0.5)
            assert g["topics"].get("/rig/object/cloud") == ["sensor_msgs/msg/PointCloud2"], g
            assert g["topics"].get("/object/cloud") == ["sensor_msgs/msg/PointCloud2"], g
            assert "/rig/sim/spawn_object" in g["services"] and "/sim/spawn_object" in \
                g["services"]  # fmt: skip
            got = p("param", timeout=20.0, node="/rig/sim", name="object_id")
            assert got.get("value") == "box/000", got
            c = p("cloud", timeout=60.0)
            assert c["n"] == 8192 and c["frame"] == "base", c
            stats["rig_cloud_centroid"] = c["centroid"]
            r = p("spawn", timeout=60.0, object_id="bucket/000")
            assert r["success"], r
        finally:
            p.close()
    finally:
        rig.shutdown()


def test_shutdown_leaves_no_processes(graph, probe, stats):
    probe.close()
    pids = [p for p in graph.pids().values() if p]
    t0 = time.monotonic()
    codes = graph.shutdown()
    stats["shutdown_s"] = round(time.monotonic() - t0, 2)
    stats["exit_codes"] = codes
    assert set(codes) == {"sim", "perception"}
    assert all(c in (0, -signal.SIGINT, 130) for c in codes.values()), (  # SIGINT sufficed
        codes, graph.test_lines[-30:])  # the nodes' last output says why one failed
    for pid in pids:
        assert not Path(f"/proc/{pid}").exists(), f"pid {pid} still exists"
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)  # nothing left in the node's process group
    assert _processes_in_domain(DOMAIN) == []
    assert graph.shutdown() == codes  # idempotent
