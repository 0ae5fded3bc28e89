"""The ``perception`` node: RGB-D -> the object's ``PointCloud2`` in the ``base`` frame.

Run: ``python -m bidex_perception.node [--ros-args --params-file config/graph.yaml]``.

A thin adapter over :func:`bidex_perception.cloud.object_cloud` (depth back-projection with
the camera info, the camera-to-base extrinsic, workspace crop, table removal, clustering,
the robot self-filter, 8192-point FPS, normals) and :mod:`bidex_common.pointcloud`.

Subscribes (sensor-data QoS): ``/camera/color/image_raw`` (rgb8/bgr8/rgba8/bgra8/mono8),
``/camera/depth/image_raw`` (32FC1 metres or 16UC1 millimetres), ``/camera/color/camera_info``
(K); reliable: ``/joint_states`` (the arm joints ``right_*``/``left_*`` feed the self-filter,
when ``use_self_filter`` and the state is at most ``joint_state_max_age_s`` old) and, with
``extrinsic_source: topic``, ``/camera/extrinsic`` (geometry_msgs/TransformStamped, transient
local: the sim's *reported* extrinsic, including its ``extrinsic_error_*``).

Publishes ``/object/cloud`` (sensor_msgs/PointCloud2, sensor-data QoS): ``n_points`` points,
fields ``x y z normal_x normal_y normal_z`` float32, frame ``base``, stamped with the images'
stamp, once per new colour/depth pair (paired by stamp within ``sync_slop_s``; only the newest
pair is processed, stale ones are skipped). A :class:`~bidex_perception.cloud.PerceptionError`
(no object on the table, an empty depth image, ...) or a malformed image is logged, throttled
to one line per ``log_throttle_s`` per reason, and nothing is published for that frame.

The extrinsic (``extrinsic_source: file``, default) is configuration: ``extrinsic_file``, the
YAML written by :func:`bidex_perception.calibration.save_extrinsic` (relative paths: from the
working directory, else from the repository root).

Prints ``BIDEX_READY perception`` once set up and warmed up (the launcher waits for it).
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
from geometry_msgs.msg import TransformStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import CameraInfo, Image, JointState, PointCloud2, PointField
from std_msgs.msg import Header, String

from bidex.paths import repo_path
from bidex_common import names
from bidex_common.arm import SIDES
from bidex_common.controllers import arm_joints, load_controllers
from bidex_common.pointcloud import pack_cloud, to_msg
from bidex_common.ros_node import (
    ManagedNode,
    declare_parameters,
    exit_process,
    spin_node,
    wait_idle,
)
from bidex_perception.calibration import load_extrinsic
from bidex_perception.cloud import N_POINTS, PerceptionError, object_cloud

NODE_NAME = "perception"
READY_LINE = f"BIDEX_READY {NODE_NAME}"
ROOT = Path(__file__).resolve().parents[1]

PARAMETERS: dict[str, tuple[object, str]] = {
    "extrinsic_source": ("file", "'file': read extrinsic_file; 'topic': use /camera/extrinsic"),
    "extrinsic_file": ("config/camera_extrinsic.yaml", "camera-to-base extrinsic YAML "
                       "(bidex_perception.calibration format)"),
    "n_points": (N_POINTS, "points per published cloud (farthest point sampling)"),
    "use_self_filter": (True, "remove the arms and hands using /joint_states"),
    "joint_state_max_age_s": (1.0, "ignore joint states older than this for the self-filter"),
    "table_height": (0.0, "table top z in the base frame [m]"),
    "normal_radius": (0.02, "normal estimation radius [m]"),
    "seed": (0, "farthest point sampling start index seed"),
    # above the default lift (0.15 m): at 1 cloud/s a whole lift can fall between two clouds
    "track_lifted_m": (0.3, "when no cluster stands on the table, publish the one within this "
                       "of the last cloud's centroid (an object the hands lifted) [m]; 0 = off"),
    "track_max_age_s": (5.0, "that last centroid counts for this long [s]"),
    "sync_slop_s": (0.01, "colour and depth stamps closer than this form a pair [s]"),
    "max_rate_hz": (0.0, "process at most this many pairs per second (0 = every new pair)"),
    "base_frame": ("base", "frame of the published cloud"),
    "controllers_file": ("", "the rig's controllers YAML (as the executor's), for its joint "
                             "names in /joint_states; '' = the model's names"),
    "log_throttle_s": (5.0, "log a repeated failure reason at most this often [s]"),
    "status_period_s": (60.0, "log clouds published and their cost this often (0 = off)"),
}  # fmt: skip

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)  # fmt: skip
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}


class FrameError(ValueError):
    """A malformed image or camera info."""


def _stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def decode_color(msg: Image) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a colour Image (rows may be padded)."""
    ch = _CHANNELS.get(msg.encoding)
    if ch is None:
        raise FrameError(f"unsupported colour encoding {msg.encoding!r}")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0 or step < w * ch or len(msg.data) != h * step:
        raise FrameError(f"colour image {w}x{h} step {step} with {len(msg.data)} bytes")
    img = np.frombuffer(msg.data, np.uint8).reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    return img[:, :, 2::-1] if msg.encoding.startswith("bgr") else img[:, :, :3]


def decode_depth(msg: Image) -> np.ndarray:
    """(H, W) float32 metres from a 32FC1 (metres) or 16UC1 (millimetres) Image."""
    kinds = {"32FC1": (np.float32, 1.0), "16UC1": (np.uint16, 1e-3), "mono16": (np.uint16, 1e-3)}
    if msg.encoding not in kinds:
        raise FrameError(f"unsupported depth encoding {msg.encoding!r} (32FC1 or 16UC1)")
    dtype, scale = kinds[msg.encoding]
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h == 0 or w == 0 or step < w * dt.itemsize or len(msg.data) != h * step:
        raise FrameError(f"depth image {w}x{h} step {step} with {len(msg.data)} bytes")
    rows = np.frombuffer(msg.data, np.uint8).reshape(h, step)[:, : w * dt.itemsize]
    depth = np.ascontiguousarray(rows).view(dt).reshape(h, w).astype(np.float32)
    return depth * np.float32(scale) if scale != 1.0 else depth


def intrinsics_of(msg: CameraInfo) -> dict:
    k = [float(v) for v in msg.k]
    if len(k) != 9 or k[0] <= 0 or k[4] <= 0:
        raise FrameError("camera info has no valid K")
    return {"fx": k[0], "fy": k[4], "cx": k[2], "cy": k[5], "width": int(msg.width),
            "height": int(msg.height)}  # fmt: skip


def transform_of(msg: TransformStamped) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    r, t = msg.transform.rotation, msg.transform.translation
    quat, pos = np.array([r.x, r.y, r.z, r.w]), np.array([t.x, t.y, t.z])
    if not (np.isfinite(quat).all() and np.isfinite(pos).all()):
        raise ValueError("the transform is not finite")
    if np.linalg.norm(quat) < 1e-6:
        raise ValueError("the rotation quaternion is zero")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat).as_matrix()
    T[:3, 3] = pos
    return T


class PerceptionNode(ManagedNode):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.p = p = declare_parameters(self, PARAMETERS)
        if p["extrinsic_source"] not in ("file", "topic"):
            raise ValueError(f"extrinsic_source must be 'file' or 'topic', "
                             f"got {p['extrinsic_source']!r}")  # fmt: skip
        self.T_base_camera: np.ndarray | None = None
        if p["extrinsic_source"] == "file":
            path = self._resolve(str(p["extrinsic_file"]))
            self.T_base_camera = load_extrinsic(path)
            self.get_logger().info(f"camera-to-base extrinsic from {path}")
        self._lock = threading.Lock()
        self._last_centroid: tuple[float, np.ndarray] | None = None  # (monotonic s, xyz)
        self._rgb: dict[float, Image] = {}
        self._depth: dict[float, Image] = {}
        self._info: CameraInfo | None = None
        self._arm_q: tuple[float, dict] | None = None
        self._last_stamp = -1.0
        self._last_run = 0.0
        self._log_times: dict[str, float] = {}
        self.published = 0
        self.stopping = False
        self.busy = threading.Lock()  # held while a frame is processed
        self.cloud_s: list[float] = []
        self._arm_names = {s: arm_joints(s) for s in SIDES}
        path = str(p["controllers_file"])  # a rig's joint names in /joint_states
        self.controllers = load_controllers(repo_path(path) if path else None)

        io = MutuallyExclusiveCallbackGroup()
        work = MutuallyExclusiveCallbackGroup()
        sd = qos_profile_sensor_data
        self.create_subscription(Image, names.COLOR_IMAGE,
                                 lambda m: self._store(self._rgb, m), sd, callback_group=io)
        self.create_subscription(Image, names.DEPTH_IMAGE,
                                 lambda m: self._store(self._depth, m), sd, callback_group=io)
        self.create_subscription(CameraInfo, names.CAMERA_INFO, self._on_info, sd,
                                 callback_group=io)
        self.create_subscription(JointState, names.JOINT_STATES, self._on_joints, RELIABLE,
                                 callback_group=io)
        if p["extrinsic_source"] == "topic":
            self.create_subscription(TransformStamped, names.CAMERA_EXTRINSIC, self._on_extrinsic,
                                     LATCHED, callback_group=io)
        self.pub = self.create_publisher(PointCloud2, names.OBJECT_CLOUD, sd)
        # why there is no cloud, for whoever waits for one (the executor puts it in its
        # failure reason); latched, and only sent when it changes
        self.pub_status = self.create_publisher(String, names.PERCEPTION_STATUS, LATCHED)
        self._last_status = ""
        # processing runs when a frame arrives (a guard condition), never in the I/O group
        self._new_frame = self.create_guard_condition(self._process, callback_group=work)
        if float(p["status_period_s"]) > 0:
            self.create_timer(float(p["status_period_s"]), self._status, callback_group=io)

    @staticmethod
    def _resolve(path: str) -> Path:
        p = Path(path).expanduser()
        if p.is_absolute() or p.exists():
            return p
        return ROOT / p

    def _status(self) -> None:
        recent = self.cloud_s[-100:]
        ms = 1e3 * float(np.mean(recent)) if recent else 0.0
        self.get_logger().info(f"{self.published} clouds published, {ms:.0f} ms per cloud "
                               f"(last {len(recent)})")  # fmt: skip

    # ------------------------------------------------------------------ inputs
    def _store(self, buf: dict, msg: Image) -> None:
        with self._lock:
            buf[_stamp_s(msg.header.stamp)] = msg
            while len(buf) > 4:
                del buf[min(buf)]
        self._new_frame.trigger()

    def _on_info(self, msg: CameraInfo) -> None:
        self._info = msg

    def _on_joints(self, msg: JointState) -> None:
        pos = dict(zip(self.controllers.to_model(msg.name), msg.position, strict=False))
        try:
            q = {s: np.array([pos[n] for n in names]) for s, names in self._arm_names.items()}
        except KeyError:
            return
        self._arm_q = (time.monotonic(), q)

    def _on_extrinsic(self, msg: TransformStamped) -> None:
        try:
            transform = transform_of(msg)
        except ValueError as exc:  # e.g. a zero quaternion: keep the last good extrinsic
            self.get_logger().warning(f"ignored a bad /camera/extrinsic: {exc}")
            return
        self.T_base_camera = transform
        self.get_logger().info("camera-to-base extrinsic from /camera/extrinsic")

    def _report(self, status: str) -> None:
        if status != self._last_status:
            self._last_status = status
            self.pub_status.publish(String(data=status))

    def _throttled(self, reason: str) -> None:
        self._report(f"no cloud: {reason}")
        now = time.monotonic()
        key = reason.split(":")[0]
        if now - self._log_times.get(key, -1e9) >= float(self.p["log_throttle_s"]):
            self._log_times[key] = now
            # Two call sites on purpose: rclpy remembers the severity of each call site and
            # raises ValueError (killing the node) when one site logs at a second severity.
            if reason.startswith("waiting"):
                self.get_logger().info(f"no cloud: {reason}")
            else:
                self.get_logger().warning(f"no cloud: {reason}")

    def _newest_pair(self) -> tuple[Image, Image] | None:
        slop = float(self.p["sync_slop_s"])
        with self._lock:
            for t in sorted(self._depth, reverse=True):
                if t <= self._last_stamp:
                    return None
                match = min(self._rgb, key=lambda s: abs(s - t), default=None)
                if match is not None and abs(match - t) <= slop:
                    return self._rgb[match], self._depth[t]
        return None

    # ------------------------------------------------------------------ work
    def _process(self) -> None:
        if self.stopping or not self.active or not self.busy.acquire(blocking=False):
            return
        try:
            self._process_newest()
        finally:
            self.busy.release()

    def _process_newest(self) -> None:
        rate = float(self.p["max_rate_hz"])
        if rate > 0 and time.monotonic() - self._last_run < 1.0 / rate:
            return
        pair = self._newest_pair()
        if pair is None:
            return
        rgb_msg, depth_msg = pair
        stamp = depth_msg.header.stamp
        self._last_stamp = _stamp_s(stamp)
        self._last_run = time.monotonic()
        if self._info is None:
            self._throttled("waiting for /camera/color/camera_info")
            return
        if self.T_base_camera is None:
            self._throttled("waiting for /camera/extrinsic")
            return
        t0 = time.perf_counter()
        try:
            rgb, depth = decode_color(rgb_msg), decode_depth(depth_msg)
            arm_q = None
            if self.p["use_self_filter"] and self._arm_q is not None:
                age = time.monotonic() - self._arm_q[0]
                if age <= float(self.p["joint_state_max_age_s"]):
                    arm_q = self._arm_q[1]
            near = None
            if self._last_centroid is not None and \
                    time.monotonic() - self._last_centroid[0] <= float(self.p["track_max_age_s"]):
                near = self._last_centroid[1]
            pts, nrm = object_cloud(rgb, depth, intrinsics_of(self._info), self.T_base_camera,
                                    n_points=int(self.p["n_points"]),
                                    table_height=float(self.p["table_height"]),
                                    normal_radius=float(self.p["normal_radius"]),
                                    seed=int(self.p["seed"]), arm_q=arm_q, near=near,
                                    near_radius=float(self.p["track_lifted_m"]))  # fmt: skip
            packed = pack_cloud(pts, normals=nrm)
        except (PerceptionError, FrameError, ValueError) as exc:
            self._throttled(str(exc))
            return
        hdr = Header(frame_id=str(self.p["base_frame"]), stamp=stamp)
        try:
            self.pub.publish(to_msg(packed, PointCloud2, PointField, header=hdr))
        except Exception:
            if self.stopping or not self.context.ok():  # shutting down (Ctrl-C mid-frame)
                return
            raise
        self.published += 1
        self._last_centroid = (time.monotonic(), pts.astype(np.float64).mean(0))
        self._report("publishing /object/cloud")
        self.cloud_s.append(time.perf_counter() - t0)
        del self.cloud_s[:-1000]
        if self.published == 1:
            self.get_logger().info(f"first cloud: {len(pts)} points in "
                                   f"{self.cloud_s[-1]:.3f} s")  # fmt: skip

    def warm_up(self) -> None:
        """Import the heavy libraries (open3d, fpsample, scipy) before the first frame."""
        import fpsample  # noqa: F401
        import open3d  # noqa: F401
        from scipy import ndimage  # noqa: F401


def _stop(node: PerceptionNode) -> None:
    node.stopping = True  # no new frame starts; the one in progress finishes
    wait_idle(node)


def main(argv: list[str] | None = None) -> int:
    return spin_node(PerceptionNode, NODE_NAME, READY_LINE,
                     start_errors=(OSError, ValueError),
                     before_stop=_stop,
                     argv=argv)


if __name__ == "__main__":
    exit_process(main())
