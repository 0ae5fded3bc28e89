"""bidex_common/ros_msgs.py, the ROS message conversions the node adapters share: clouds,
keypoints, poses and grasps round-trip, and malformed messages are ValueErrors naming the
problem. The checks run in a child process with the ROS environment (bidex.ros_env), since
this test process need not have it. Skipped when ros_ws/install does not exist."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from ros_harness import ROOT, needs_ros_build, ros_test_env

pytestmark = needs_ros_build

CHECKS = r"""
import math
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2

from bidex_common.grasp import BimanualGrasp, GraspError
from bidex_common.hand import SIDES, finger_joint_limits, finger_joint_names
from bidex_common.pointcloud import PointCloudError, unpack_msg
from bidex_common.ros_msgs import (
    cloud_to_numpy, grasp_to_msg, grasps_to_msgs, header, keypoints_pose_array,
    keypoints_to_points, msg_to_grasp, msg_to_pose, msgs_to_grasps, numpy_to_cloud,
    points_to_keypoints, pose_to_msg, stamp_to_s,
)
from builtin_interfaces.msg import Time

rng = np.random.default_rng(0)
pts = rng.normal(size=(50, 3))
nrm = rng.normal(size=(50, 3))
nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
heat = rng.uniform(size=50)

# clouds
stamp = Time(sec=12, nanosec=500_000_000)
msg = numpy_to_cloud(pts, intensity=heat, normals=nrm, frame_id="base", stamp=stamp)
assert msg.header.frame_id == "base" and stamp_to_s(msg.header.stamp) == 12.5
assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "normal_x", "normal_y",
                                        "normal_z"]
p, n = cloud_to_numpy(msg, require_normals=True)
assert p.dtype == np.float32 and np.allclose(p, pts, atol=1e-6) and np.allclose(n, nrm, atol=1e-6)
assert np.allclose(unpack_msg(msg).intensity, heat, atol=1e-6)
p, n = cloud_to_numpy(numpy_to_cloud(pts))
assert n is None and p.shape == (50, 3)
for bad, words in ((PointCloud2(), "empty cloud"),
                   (numpy_to_cloud(np.zeros((0, 3))), "empty cloud")):
    with pytest.raises(PointCloudError, match=words):
        cloud_to_numpy(bad)
with pytest.raises(PointCloudError, match="missing fields"):
    cloud_to_numpy(numpy_to_cloud(pts), require_normals=True)
with pytest.raises(PointCloudError, match="at least 64"):
    cloud_to_numpy(numpy_to_cloud(pts), min_points=64)
raw = numpy_to_cloud(pts)
data = np.frombuffer(bytes(raw.data), dtype="<f4").copy()
data[4] = np.nan
raw.data = data.tobytes()
with pytest.raises(PointCloudError, match="NaN or inf"):
    cloud_to_numpy(raw)
with pytest.raises(PointCloudError, match="NaN or inf"):
    numpy_to_cloud(np.full((2, 3), np.inf))

# keypoints and poses
kp = rng.normal(size=(3, 3))
assert np.allclose(points_to_keypoints(keypoints_to_points(kp)), kp)
assert points_to_keypoints([]).shape == (0, 3)
arr = keypoints_pose_array(kp[:2], "base", stamp)
assert arr.header.frame_id == "base" and len(arr.poses) == 2 and arr.poses[1].orientation.w == 1
rot = Rotation.random(random_state=1).as_matrix()
pos, back = msg_to_pose(pose_to_msg([0.1, 0.2, 0.3], rot))
assert np.allclose(pos, [0.1, 0.2, 0.3]) and np.allclose(back, rot, atol=1e-12)
bad = pose_to_msg(pos, rot)
bad.orientation.w = 0.0
bad.orientation.x = bad.orientation.y = bad.orientation.z = 0.0
with pytest.raises(ValueError, match="unit quaternion"):
    msg_to_pose(bad)

# grasps
B = 3
lim = np.stack([finger_joint_limits(s) for s in SIDES])
joints = rng.uniform(lim[..., 0], lim[..., 1], size=(B, 2, 22))
g = BimanualGrasp(rng.normal(size=(B, 2, 3)), Rotation.random(B * 2, random_state=2)
                  .as_matrix().reshape(B, 2, 3, 3), joints, np.array([0, 1, 1]), "base")
msgs = grasps_to_msgs(g, energy=[1.0, 2.0, 3.0], score=[0.5, 0.3, 0.2], method="ours",
                      stamp=stamp)
m = msgs[1]
assert m.first_hand.side == "left" and m.second_hand.side == "right"
assert list(m.first_hand.joint_names) == list(finger_joint_names("left"))
assert m.energy == 2.0 and m.score == 0.3 and m.method == "ours"
assert m.header.frame_id == m.first_hand.wrist_pose.header.frame_id == "base"
assert np.allclose(m.first_hand.joint_positions, joints[1, 1])
back = msgs_to_grasps(msgs)
assert back.frame == "base" and back.first_hand.tolist() == [0, 1, 1]
for k in ("wrist_pos", "wrist_rot", "joints"):
    assert np.allclose(getattr(back, k), getattr(g, k), atol=1e-9), k
one = msg_to_grasp(grasp_to_msg(g, 2))
assert len(one) == 1 and np.allclose(one.joints, g.joints[2:3])
assert math.isnan(grasp_to_msg(g, 0).energy)
# joints may come in any order: matched by name
m = grasp_to_msg(g, 0)
names, q = list(m.first_hand.joint_names), list(m.first_hand.joint_positions)
m.first_hand.joint_names, m.first_hand.joint_positions = names[::-1], q[::-1]
assert np.allclose(msg_to_grasp(m).joints, g.joints[:1])
# malformed
def broken(edit):
    m = grasp_to_msg(g, 0)
    edit(m)
    return m
cases = [
    (lambda m: setattr(m.first_hand, "side", "middle"), "side must be one of"),
    (lambda m: setattr(m.second_hand, "side", m.first_hand.side), "both hands are"),
    (lambda m: setattr(m.first_hand.wrist_pose.header, "frame_id", "object"), "mixes frames"),
    (lambda m: setattr(m.first_hand, "joint_names", ["rh_" + n for n in names]),
     "joint names do not match"),
    (lambda m: setattr(m.first_hand, "joint_positions", q[:-1]), "22 joint names but 21"),
    (lambda m: setattr(m.first_hand.wrist_pose.pose.position, "x", float("nan")),
     "NaN or inf"),
]
for edit, words in cases:
    with pytest.raises(GraspError, match=words):
        msg_to_grasp(broken(edit))
def camera(m):
    for h in (m.first_hand, m.second_hand):
        h.wrist_pose.header.frame_id = "camera"
    m.header.frame_id = "camera"
with pytest.raises(GraspError, match="frame must be one of"):
    msg_to_grasp(broken(camera))
with pytest.raises(GraspError, match="grasp 1: "):
    msgs_to_grasps([msgs[0], broken(lambda m: setattr(m.first_hand, "side", "x"))])
with pytest.raises(GraspError, match="no grasps"):
    msgs_to_grasps([])
print("ALL CONVERSIONS OK")
"""


def test_conversions_round_trip_and_reject_malformed_messages():
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(CHECKS)], cwd=ROOT,
                          env=ros_test_env(0), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "ALL CONVERSIONS OK" in proc.stdout


MARKERS = r"""
import numpy as np
from visualization_msgs.msg import Marker
from bidex_common.grasp import BimanualGrasp
from bidex_common.ros_msgs import MAX_CANDIDATE_MARKERS, grasp_markers

def grasps(n):
    pos = np.tile([[0.5, -0.1, 0.2], [0.5, 0.1, 0.2]], (n, 1, 1))
    rot = np.tile(np.eye(3), (n, 2, 1, 1))
    return BimanualGrasp(pos, rot, np.zeros((n, 2, 22)), np.zeros(n, dtype=int), "base")

ma = grasp_markers(grasps(1), grasps(100), np.zeros((3, 3)), np.ones((2, 3)), "base")
ms = ma.markers
assert ms[0].action == Marker.DELETEALL
by_ns = {}
for m in ms[1:]:
    by_ns.setdefault(m.ns, []).append(m)
    assert m.header.frame_id == "base" and m.action == Marker.ADD
assert [m.type for m in by_ns["grasp"]] == [Marker.CUBE, Marker.ARROW] * 2
arrow = by_ns["grasp"][1]  # the right palm's normal (-y of the palm frame), 8 cm long
start, end = ([p.x, p.y, p.z] for p in arrow.points)
assert np.allclose(np.subtract(end, start), [0, -0.08, 0])
assert [len(m.points) for m in by_ns["keypoints"]] == [3, 2]
assert len(by_ns["candidates"]) == 2 * MAX_CANDIDATE_MARKERS
assert len({(m.ns, m.id) for m in ms[1:]}) == len(ms) - 1  # ids unique per namespace
assert len(grasp_markers(None, None).markers) == 1  # a failed request clears the display
print("MARKERS OK")
"""


def test_grasp_markers_show_the_chosen_grasp_keypoints_and_candidates():
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(MARKERS)], cwd=ROOT,
                          env=ros_test_env(0), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "MARKERS OK" in proc.stdout
