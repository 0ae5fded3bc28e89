"""ROS message <-> numpy / ``BimanualGrasp`` conversions shared by the graph's node adapters.

The one module of ``bidex_common`` that imports ROS messages. Only node adapters (``node.py``,
``*_node.py``) and the ``bidex`` face may import it (tests/test_architecture.py enforces
this): library code stays ROS-free, and the nodes share one copy of every conversion instead
of each writing its own.

Clouds (``sensor_msgs/PointCloud2``; the byte layout lives in :mod:`bidex_common.pointcloud`):

- :func:`cloud_to_numpy` (msg) -> (points (N, 3) float32, normals (N, 3) float32 or None)
- :func:`numpy_to_cloud` (points, intensity=None, normals=None, frame_id, stamp) -> msg

Grasps (``bidex_interfaces/BimanualGrasp``; the numpy side is :class:`BimanualGrasp`, hands in
(right, left) order with ``first_hand`` saying which one the message calls first):

- :func:`grasp_to_msg` (grasps, index, energy, score, method, stamp) -> msg;
  :func:`grasps_to_msgs` for a whole batch
- :func:`msg_to_grasp` (msg) -> BimanualGrasp of one grasp; :func:`msgs_to_grasps` for a list
  (``energy``/``score``/``method`` are plain message fields)

Joint names in a ``HandGrasp`` are the hand model's finger joint names
(:func:`bidex_common.hand.finger_joint_names`, unprefixed: the ``side`` field says which hand);
on the way back they may come in any order and are matched by name.

Points and poses: :func:`keypoints_to_points` / :func:`points_to_keypoints`
(geometry_msgs/Point lists <-> (K, 3)), :func:`keypoints_pose_array`, :func:`pose_to_msg` /
:func:`msg_to_pose`, :func:`stamp_to_s`.

Every ``*_to_numpy`` / ``msg_to_*`` raises ValueError (``PointCloudError``, ``GraspError``)
with a message that says what is wrong, so a node can answer ``success=false, reason=...``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from bidex_interfaces.msg import BimanualGrasp as BimanualGraspMsg
from bidex_interfaces.msg import HandGrasp
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseArray, PoseStamped
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from bidex_common.grasp import FRAMES, BimanualGrasp, GraspError
from bidex_common.hand import SIDES, finger_joint_names
from bidex_common.pointcloud import NORMALS, XYZ, PointCloudError, pack_cloud, to_msg, unpack_msg

QUAT_TOLERANCE = 1e-3  # |q| may differ from 1 by this much (float round-off), then normalised

__all__ = [
    "BimanualGraspMsg", "PointCloudError", "GraspError", "stamp_to_s", "header",
    "cloud_to_numpy", "numpy_to_cloud", "keypoints_to_points", "points_to_keypoints",
    "keypoints_pose_array", "pose_to_msg", "msg_to_pose", "grasp_to_msg", "grasps_to_msgs",
    "msg_to_grasp", "msgs_to_grasps",
]  # fmt: skip


def stamp_to_s(stamp) -> float:
    """builtin_interfaces/Time -> seconds."""
    return stamp.sec + stamp.nanosec * 1e-9


def header(frame_id: str, stamp: Time | None = None) -> Header:
    """A header with ``frame_id`` and ``stamp`` (zero time when None)."""
    return Header(frame_id=str(frame_id), stamp=stamp if stamp is not None else Time())


# ------------------------------------------------------------------ clouds


def cloud_to_numpy(msg: PointCloud2, require_normals: bool = False,
                   min_points: int = 1) -> tuple[np.ndarray, np.ndarray | None]:  # fmt: skip
    """(points (N, 3) float32, normals (N, 3) float32 or None) of a PointCloud2.

    Any field layout :func:`bidex_common.pointcloud.unpack_cloud` reads (order, padding,
    float32/64, either byte order). Raises :class:`PointCloudError` naming the problem for
    missing x/y/z (or normals with ``require_normals``), a malformed layout, NaN or inf in any
    point, and fewer than ``min_points`` points (an empty cloud included)."""
    try:
        empty = int(msg.width) * int(msg.height) == 0
    except (AttributeError, TypeError, ValueError) as exc:
        raise PointCloudError(f"not a PointCloud2: {exc}") from exc
    if empty:  # before the layout check, which would complain about a zero point_step
        raise PointCloudError("empty cloud: no points")
    require = XYZ + (NORMALS if require_normals else ())
    cloud = unpack_msg(msg, require=require, nan="raise")
    n = len(cloud.points)
    if n < min_points:
        raise PointCloudError(f"cloud has {n} points, need at least {min_points}")
    return cloud.points, cloud.normals


def numpy_to_cloud(points, intensity=None, normals=None, frame_id: str = "base",
                   stamp: Time | None = None) -> PointCloud2:  # fmt: skip
    """A PointCloud2 with float32 fields ``x y z [intensity] [normal_x normal_y normal_z]``
    (one row, dense). Raises :class:`PointCloudError` for wrong shapes or NaN/inf values."""
    packed = pack_cloud(points, normals=normals, intensity=intensity, allow_empty=True)
    return to_msg(packed, PointCloud2, PointField, header=header(frame_id, stamp))


# ------------------------------------------------------------------ points and poses


def keypoints_to_points(keypoints) -> list[Point]:
    """(K, 3) (or (3,)) array -> K geometry_msgs/Point."""
    a = np.asarray(keypoints, dtype=float).reshape(-1, 3)
    return [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in a]


def points_to_keypoints(points: Sequence[Point]) -> np.ndarray:
    """K geometry_msgs/Point -> (K, 3) float64 (K may be 0)."""
    return np.array([[p.x, p.y, p.z] for p in points], dtype=float).reshape(-1, 3)


def pose_to_msg(pos, rot) -> Pose:
    """Position (3,) and rotation matrix (3, 3) -> geometry_msgs/Pose."""
    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in np.asarray(pos))
    x, y, z, w = Rotation.from_matrix(np.asarray(rot, dtype=float)).as_quat()
    if w < 0:  # one of the two equal quaternions, w >= 0, for stable messages
        x, y, z, w = -x, -y, -z, -w
    o = pose.orientation
    o.x, o.y, o.z, o.w = float(x), float(y), float(z), float(w)
    return pose


def msg_to_pose(pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """geometry_msgs/Pose -> (position (3,), rotation matrix (3, 3)); ValueError for NaN/inf or
    a quaternion that is not of unit length (within ``QUAT_TOLERANCE``)."""
    p, o = pose.position, pose.orientation
    pos = np.array([p.x, p.y, p.z], dtype=float)
    quat = np.array([o.x, o.y, o.z, o.w], dtype=float)
    if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
        raise ValueError("pose holds NaN or inf")
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > QUAT_TOLERANCE:
        raise ValueError(f"pose orientation is not a unit quaternion (|q| = {norm:.4g})")
    return pos, Rotation.from_quat(quat / norm).as_matrix()


def keypoints_pose_array(keypoints, frame_id: str = "base",
                         stamp: Time | None = None) -> PoseArray:  # fmt: skip
    """Keypoints (K, 3) as a PoseArray (identity orientations: keypoints are positions)."""
    out = PoseArray(header=header(frame_id, stamp))
    for pt in keypoints_to_points(keypoints):
        pose = Pose()
        pose.position = pt
        out.poses.append(pose)
    return out


# ------------------------------------------------------------------ grasps


def _hand_msg(grasps: BimanualGrasp, b: int, h: int, stamp: Time | None) -> HandGrasp:
    side = SIDES[h]
    msg = HandGrasp(side=side, joint_names=list(finger_joint_names(side)),
                    joint_positions=[float(v) for v in grasps.joints[b, h]])  # fmt: skip
    msg.wrist_pose = PoseStamped(header=header(grasps.frame, stamp),
                                 pose=pose_to_msg(grasps.wrist_pos[b, h], grasps.wrist_rot[b, h]))
    return msg


def grasp_to_msg(grasps: BimanualGrasp, index: int = 0, energy: float = math.nan,
                 score: float = math.nan, method: str = "",
                 stamp: Time | None = None) -> BimanualGraspMsg:  # fmt: skip
    """Grasp ``index`` of a batch as a ``bidex_interfaces/BimanualGrasp``: ``first_hand`` is
    the batch's first hand of that grasp, frames are ``grasps.frame`` everywhere."""
    b = int(index)
    if not 0 <= b < len(grasps):
        raise IndexError(f"grasp index {index} out of range for {len(grasps)} grasps")
    first = int(grasps.first_hand[b])
    return BimanualGraspMsg(
        header=header(grasps.frame, stamp),
        first_hand=_hand_msg(grasps, b, first, stamp),
        second_hand=_hand_msg(grasps, b, 1 - first, stamp),
        energy=float(energy), score=float(score), method=str(method),
    )  # fmt: skip


def grasps_to_msgs(grasps: BimanualGrasp, energy=None, score=None, method: str = "",
                   stamp: Time | None = None) -> list[BimanualGraspMsg]:  # fmt: skip
    """Every grasp of a batch, in batch order; ``energy``/``score`` per grasp (B,) or None."""
    n = len(grasps)
    e = np.full(n, math.nan) if energy is None else np.asarray(energy, dtype=float).reshape(n)
    s = np.full(n, math.nan) if score is None else np.asarray(score, dtype=float).reshape(n)
    return [grasp_to_msg(grasps, b, e[b], s[b], method, stamp) for b in range(n)]


def _hand_from_msg(hand: HandGrasp, which: str) -> tuple[str, str, np.ndarray, np.ndarray,
                                                          np.ndarray]:  # fmt: skip
    side = str(hand.side)
    if side not in SIDES:
        raise GraspError(f"{which} hand: side must be one of {SIDES}, got {side!r}")
    frame = str(hand.wrist_pose.header.frame_id)
    try:
        pos, rot = msg_to_pose(hand.wrist_pose.pose)
    except ValueError as exc:
        raise GraspError(f"{which} ({side}) hand wrist pose: {exc}") from exc
    names = list(finger_joint_names(side))
    got = [str(n) for n in hand.joint_names]
    values = np.asarray(hand.joint_positions, dtype=float)
    if len(got) != len(values):
        raise GraspError(f"{which} ({side}) hand: {len(got)} joint names but {len(values)} "
                         "positions")  # fmt: skip
    if sorted(got) != sorted(names):
        missing = sorted(set(names) - set(got))
        extra = sorted(set(got) - set(names))
        raise GraspError(f"{which} ({side}) hand: joint names do not match the hand model "
                         f"(missing {missing[:4]}, unknown {extra[:4]})")  # fmt: skip
    if not np.isfinite(values).all():
        raise GraspError(f"{which} ({side}) hand: joint positions hold NaN or inf")
    by_name = dict(zip(got, values, strict=True))
    return side, frame, pos, rot, np.array([by_name[n] for n in names])


def msg_to_grasp(msg: BimanualGraspMsg) -> BimanualGrasp:
    """A ``bidex_interfaces/BimanualGrasp`` -> :class:`BimanualGrasp` of one grasp (hands in
    (right, left) order, ``first_hand`` from the message, frame from the wrist poses). Raises
    :class:`GraspError` for unknown or repeated sides, mixed or unknown frames, bad poses and
    joint names or values that do not fit the hand model (joint limits are not checked here:
    ``BimanualGrasp.problems()`` does that)."""
    first = _hand_from_msg(msg.first_hand, "first")
    second = _hand_from_msg(msg.second_hand, "second")
    if first[0] == second[0]:
        raise GraspError(f"both hands are {first[0]!r}: one must be right, the other left")
    frames = {first[1], second[1]} | ({str(msg.header.frame_id)} if msg.header.frame_id else set())
    if len(frames) != 1:
        raise GraspError(f"grasp mixes frames {sorted(frames)}")
    frame = frames.pop()
    if frame not in FRAMES:
        raise GraspError(f"grasp frame must be one of {FRAMES}, got {frame!r}")
    right, left = (first, second) if first[0] == "right" else (second, first)
    return BimanualGrasp(
        np.stack([right[2], left[2]])[None], np.stack([right[3], left[3]])[None],
        np.stack([right[4], left[4]])[None], np.array([SIDES.index(first[0])]), frame,
    )  # fmt: skip


def msgs_to_grasps(msgs: Sequence[BimanualGraspMsg]) -> BimanualGrasp:
    """A list of messages -> one batch (all must share a frame); GraspError names the index."""
    if not msgs:
        raise GraspError("no grasps")
    parts = []
    for i, m in enumerate(msgs):
        try:
            parts.append(msg_to_grasp(m))
        except GraspError as exc:
            raise GraspError(f"grasp {i}: {exc}") from exc
    frames = {p.frame for p in parts}
    if len(frames) != 1:
        raise GraspError(f"grasps come in different frames {sorted(frames)}")
    return BimanualGrasp.concatenate(parts)


# ------------------------------------------------------------------ RViz markers

#: marker colours (r, g, b, a) per hand side and for the keypoints
SIDE_RGBA = {"right": (0.9, 0.2, 0.2, 1.0), "left": (0.2, 0.4, 0.9, 1.0)}
KEYPOINT_RGBA = {"first": (0.1, 0.8, 0.2, 1.0), "second": (0.8, 0.2, 0.8, 1.0)}
PALM_BOX_M = (0.09, 0.02, 0.10)  # the ShadowHand palm, palm frame x (width), y (normal), z
MAX_CANDIDATE_MARKERS = 64


def grasp_markers(chosen: BimanualGrasp | None, candidates: BimanualGrasp | None,
                  first_keypoints=None, second_keypoints=None, frame_id: str = "base",
                  stamp: Time | None = None):  # fmt: skip
    """``visualization_msgs/MarkerArray`` of one grasp request for RViz, in ``frame_id``: a
    DELETEALL first (the last request's markers go), then namespace ``grasp`` (the chosen
    grasp: each palm as a box and an arrow along its normal, right red, left blue),
    ``keypoints`` (first green, second magenta, spheres) and ``candidates`` (every refined
    grasp's palms as thin grey arrows, at most :data:`MAX_CANDIDATE_MARKERS` grasps)."""
    from visualization_msgs.msg import Marker, MarkerArray

    hdr = header(frame_id, stamp)
    out = MarkerArray(markers=[Marker(header=hdr, action=Marker.DELETEALL)])

    def marker(ns: str, mid: int, kind: int, rgba, scale) -> Marker:
        m = Marker(header=hdr, ns=ns, id=mid, type=kind, action=Marker.ADD)
        m.scale.x, m.scale.y, m.scale.z = (float(v) for v in scale)
        m.color.r, m.color.g, m.color.b, m.color.a = (float(v) for v in rgba)
        m.pose.orientation.w = 1.0
        return m

    def arrow(ns: str, mid: int, pos, rot, rgba, length: float, width: float) -> Marker:
        m = marker(ns, mid, Marker.ARROW, rgba, (width, 2 * width, 2 * width))
        start = np.asarray(pos, dtype=float)
        end = start - length * np.asarray(rot, dtype=float)[:, 1]  # the palm normal is -y
        m.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in (start, end)]
        return m

    if chosen is not None and len(chosen):
        for h in range(2):
            side = str(SIDES[h])
            pos, rot = chosen.wrist_pos[0, h], chosen.wrist_rot[0, h]
            box = marker("grasp", 2 * h, Marker.CUBE, SIDE_RGBA[side], PALM_BOX_M)
            box.pose = pose_to_msg(pos, rot)
            out.markers += [box, arrow("grasp", 2 * h + 1, pos, rot, SIDE_RGBA[side], 0.08,
                                       0.01)]  # fmt: skip
    for k, (name, pts) in enumerate((("first", first_keypoints), ("second", second_keypoints))):
        pts = np.asarray(pts if pts is not None else np.zeros((0, 3)), dtype=float).reshape(-1, 3)
        if len(pts):
            m = marker("keypoints", k, Marker.SPHERE_LIST, KEYPOINT_RGBA[name], (0.015,) * 3)
            m.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in pts]
            out.markers.append(m)
    if candidates is not None:
        for g in range(min(len(candidates), MAX_CANDIDATE_MARKERS)):
            for h in range(2):
                out.markers.append(arrow("candidates", 2 * g + h, candidates.wrist_pos[g, h],
                                         candidates.wrist_rot[g, h], (0.6, 0.6, 0.6, 0.5),
                                         0.05, 0.005))  # fmt: skip
    return out
