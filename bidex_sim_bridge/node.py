"""The ``sim`` node: :class:`~bidex_sim_bridge.robot_sim.RobotSim` behind ROS 2 topics.

Run: ``python -m bidex_sim_bridge.node [--ros-args --params-file config/graph.yaml]``
(``bidex launch`` does this with the right environment, see :mod:`bidex.ros_env`).

A thin adapter: physics, rendering and spawning are the library's; this file only converts.

Publishes (frames in every header):

=============================  ==============================  =============  ===========
topic                          type                            frame          QoS
=============================  ==============================  =============  ===========
``/camera/color/image_raw``    sensor_msgs/Image ``rgb8``      ``camera``     sensor data
``/camera/depth/image_raw``    sensor_msgs/Image ``32FC1`` m   ``camera``     sensor data
``/camera/color/camera_info``  sensor_msgs/CameraInfo (K, P)   ``camera``     sensor data
``/camera/extrinsic``          geometry_msgs/TransformStamped  ``base``       reliable,
                               base <- camera as *reported*                   transient
                               (with ``extrinsic_error_*``)                   local
``/joint_states``              sensor_msgs/JointState (56)     ``base``       reliable
``/object/pose_gt``            geometry_msgs/PoseStamped       ``base``       reliable
=============================  ==============================  =============  ===========

The colour image, the depth image and the camera info of one render carry the same stamp
(wall-clock ROS time of the render), which is what the perception node pairs them by. The
camera frame is the OpenCV optical frame (x right, y down, z forward); depth is z in metres,
0 = no return. Joint states list the arm joints (right, left) then the finger joints
(right, left), as :meth:`RobotSim.joint_state`.

Subscribes ``/arm_hand/command`` (trajectory_msgs/JointTrajectory, reliable): any subset of
the 56 joint names and one or more timed points, as ros2_control's joint trajectory
controllers take them (with ``controllers_file``, one such topic per controller of the file,
each taking its own joints under the rig's names, which ``/joint_states`` then uses too:
:mod:`bidex_common.controllers`): the servo targets (clipped to the limits) follow the whole
trajectory, piecewise linear from the current targets through each point at its
``time_from_start`` (simulated seconds from the message's arrival; ``interpolate_commands``),
and stay at the last point; a single point at time 0 (or ``interpolate_commands`` false)
jumps to the last point. A
new command takes its joints off any trajectory they were following. Unknown names, a length
mismatch, NaN or times that do not increase reject the whole message (logged).

Services (reliable):

- ``~/spawn_object`` (bidex_interfaces/SpawnObject): rebuild the world with ``object_id`` (a
  library id, or a mesh file scaled to the request's ``extent``, else ``object_extent``;
  empty = an empty table) at ``pose``: position all zero = resting at the table centre
  (0.55, 0); z == 0 = resting on the table at (x, y) turned by the quaternion's yaw; else
  that exact pose, which must lie inside the layout's workspace box. A mesh path is opened
  only when it lies under one of the ``mesh_dirs`` (default none: library ids only); no other
  request string ever reaches the filesystem. An unknown id, a path outside them, a bad mesh
  or a pose out of bounds answers ``success: false`` with the reason (quoting at most 80
  characters of the id) and keeps the old world.
- ``~/reset`` (std_srvs/Trigger): arms home, hands open, the object back at its spawn pose.

Parameters (all declared with descriptions; see ``config/graph.yaml``): ``object_id``,
``object_extent``, ``seed``, ``physics_rate_hz``, ``realtime_factor``, ``camera_rate_hz``,
``joint_state_rate_hz``, ``pose_rate_hz``, ``depth_noise_std_m``, ``extrinsic_error_deg``,
``extrinsic_error_m``, ``interpolate_commands``, ``base_frame``, ``camera_frame``,
``controllers_file``, ``status_period_s``.

Prints ``BIDEX_READY sim`` on stdout once everything is advertised and the first frame is
out (the launcher waits for it).
"""

from __future__ import annotations

import array
import faulthandler
import math
import os
import queue
import sys
import threading
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import rclpy  # noqa: E402
from geometry_msgs.msg import PoseStamped, TransformStamped  # noqa: E402
from rclpy.exceptions import ParameterException  # noqa: E402
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor  # noqa: E402
from rclpy.qos import (  # noqa: E402
    DurabilityPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import CameraInfo, Image, JointState  # noqa: E402
from std_msgs.msg import Header  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from bidex.paths import repo_path  # noqa: E402
from bidex_common import names
from bidex_common.arm import SIDES  # noqa: E402
from bidex_common.controllers import Controller, load_controllers  # noqa: E402
from bidex_common.objects import ObjectError, UnknownObjectError, load_object  # noqa: E402
from bidex_common.objects.library import all_ids  # noqa: E402
from bidex_common.objects.user import MESH_SUFFIXES  # noqa: E402
from bidex_common.ros_node import (  # noqa: E402
    EXIT_BAD_PARAMETERS,
    ManagedNode,
    declare_parameters,
    ended_by_shutdown,
    exit_process,
    loopback_only,
    start_managed,
)
from bidex_common.text import clip, quote  # noqa: E402
from bidex_sim_bridge.robot_scene import resting_pose  # noqa: E402
from bidex_sim_bridge.robot_sim import RobotSim  # noqa: E402

NODE_NAME = "sim"
_LIBRARY_IDS: frozenset[str] = frozenset()


def _library_ids() -> frozenset[str]:
    global _LIBRARY_IDS
    if not _LIBRARY_IDS:
        _LIBRARY_IDS = frozenset(all_ids())
    return _LIBRARY_IDS

READY_LINE = f"BIDEX_READY {NODE_NAME}"

#: name -> (default, description)
PARAMETERS: dict[str, tuple[object, str]] = {
    "object_id": ("pot/003", "object at start: library id (bidex objects) or mesh path; "
                  "empty = an empty table"),
    "object_extent": (0.0, "largest extent [m] a mesh path is scaled to (0 = the library's)"),
    "mesh_dirs": ("", "directories (separated by ':') whose mesh files a spawn request may "
                  "name; empty = none, library ids only"),
    "max_object_id_chars": (256, "spawn requests with a longer object_id are refused"),
    "seed": (0, "seed of the depth noise and the extrinsic error draw"),
    "physics_rate_hz": (100.0, "physics timer rate; each tick steps as many 2 ms steps as the "
                        "realtime factor asks"),
    "realtime_factor": (1.0, "simulated seconds per wall second (>1 faster than real time); "
                        "0 = as fast as the CPU allows"),
    "camera_rate_hz": (5.0, "RGB-D render + publish rate (0 = no camera)"),
    "joint_state_rate_hz": (50.0, "/joint_states rate (0 = off)"),
    "pose_rate_hz": (10.0, "/object/pose_gt rate (0 = off)"),
    "depth_noise_std_m": (0.0, "Gaussian depth noise per valid pixel [m]"),
    "extrinsic_error_deg": (0.0, "rotation error of the reported extrinsic [deg]"),
    "extrinsic_error_m": (0.0, "translation error of the reported extrinsic [m]"),
    "interpolate_commands": (True, "ramp command targets over the last point's "
                             "time_from_start (else jump)"),
    "base_frame": ("base", "frame of poses and joint states"),
    "camera_frame": ("camera", "optical frame of the images"),
    "controllers_file": ("", "YAML of the rig's trajectory controllers, as the executor's: "
                             "one command topic per controller and the rig's joint names in "
                             "/joint_states; '' = every joint on arm_hand/command"),
    "status_period_s": (60.0, "log simulated vs wall time and render cost this often (0 = off)"),
}  # fmt: skip

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)  # fmt: skip


def _quat_xyzw(q_wxyz) -> tuple[float, float, float, float]:
    w, x, y, z = (float(v) for v in q_wxyz)
    return x, y, z, w


def _rot_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).ravel())
    return q if q[0] >= 0 else -q


def image_msg(arr: np.ndarray, encoding: str, header) -> Image:
    """sensor_msgs/Image of an (H, W, 3) uint8 ``rgb8`` or (H, W) float32 ``32FC1`` array."""
    arr = np.ascontiguousarray(arr)
    msg = Image(header=header, height=arr.shape[0], width=arr.shape[1], encoding=encoding)
    msg.is_bigendian = 0
    msg.step = arr.strides[0]
    msg.data = array.array("B", arr.tobytes())
    return msg


class Ramp:
    """Servo targets of some actuators following a timed trajectory: piecewise linear through
    ``pos[k]`` at ``t0 + times[k]`` (simulated seconds), held at the last point after it."""

    def __init__(self, idx: np.ndarray, t0: float, times: np.ndarray, pos: np.ndarray) -> None:
        self.idx, self.t0, self.times, self.pos = idx, t0, times, pos

    def at(self, t: float) -> np.ndarray:
        s = t - self.t0
        if s >= self.times[-1]:
            return self.pos[-1]
        if s <= self.times[0]:
            return self.pos[0]
        j = int(np.searchsorted(self.times, s, side="right")) - 1
        a = (s - self.times[j]) / (self.times[j + 1] - self.times[j])
        return self.pos[j] + a * (self.pos[j + 1] - self.pos[j])

    def drop(self, idx: np.ndarray) -> None:
        keep = ~np.isin(self.idx, idx)
        self.idx, self.pos = self.idx[keep], self.pos[:, keep]


class SimNode(ManagedNode):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.p = p = declare_parameters(self, PARAMETERS)
        self.base_frame, self.camera_frame = str(p["base_frame"]), str(p["camera_frame"])
        path = str(p["controllers_file"])
        self.controllers = load_controllers(repo_path(path) if path else None)
        self.extent = float(p["object_extent"]) or None
        t0 = time.perf_counter()
        obj = str(p["object_id"]).strip() or None
        self.sim = RobotSim(obj, depth_noise_std_m=float(p["depth_noise_std_m"]),
                            extrinsic_error=(float(p["extrinsic_error_deg"]),
                                             float(p["extrinsic_error_m"])),
                            seed=int(p["seed"]), extent=self.extent)  # fmt: skip
        self.get_logger().info(f"world with {obj or 'an empty table'} built in "
                               f"{time.perf_counter() - t0:.2f} s")  # fmt: skip
        self._index_joints()
        self._clear_ramps()
        self._anchor()
        # Threads. The "render" thread owns the renderer (MuJoCo's GL context stays with the
        # thread that made it): it renders and publishes the camera frames at their rate and
        # runs the world changes (spawn, reset, close) between frames, while the executor
        # thread waits for them; so physics never steps during a spawn or a reset. Physics and
        # a render never overlap either (``_world_lock``): both use the MjData's stack and
        # contact arena, and a render that read the scene while mj_step rewrote them crashed
        # the node (SIGSEGV, seen while the hands touched the object); physics catches up on
        # the frame's time afterwards (the realtime factor holds on average).
        self._world_lock = threading.Lock()
        self.stopping = False
        self.first_frame = threading.Event()
        self.render_error: BaseException | None = None
        self._jobs: queue.Queue = queue.Queue()

        self.pub_rgb = self.create_publisher(Image, names.COLOR_IMAGE,
                                             qos_profile_sensor_data)  # fmt: skip
        self.pub_depth = self.create_publisher(Image, names.DEPTH_IMAGE,
                                               qos_profile_sensor_data)  # fmt: skip
        self.pub_info = self.create_publisher(CameraInfo, names.CAMERA_INFO,
                                              qos_profile_sensor_data)  # fmt: skip
        self.pub_extr = self.create_publisher(TransformStamped, names.CAMERA_EXTRINSIC, LATCHED)
        self.pub_joints = self.create_publisher(JointState, names.JOINT_STATES, RELIABLE)
        self.pub_pose = self.create_publisher(PoseStamped, names.OBJECT_POSE_GT, RELIABLE)
        for ctrl in self.controllers.controllers:  # one trajectory topic per controller
            self.create_subscription(JointTrajectory, ctrl.topic,
                                     lambda m, c=ctrl: self._on_command(m, c), RELIABLE)
        from bidex_interfaces.srv import SpawnObject

        self.create_service(SpawnObject, "~/spawn_object", self._on_spawn)
        self.create_service(Trigger, "~/reset", self._on_reset)

        self.create_timer(1.0 / max(float(p["physics_rate_hz"]), 1.0), self._physics_tick)
        for rate, cb in ((p["joint_state_rate_hz"], self._joint_tick),
                         (p["pose_rate_hz"], self._pose_tick)):  # fmt: skip
            if float(rate) > 0:
                self.create_timer(1.0 / float(rate), cb)
        if float(p["status_period_s"]) > 0:
            self.create_timer(float(p["status_period_s"]), self._status)
        self._started = (time.perf_counter(), self.sim.time)
        self.frames = 0
        self.render_s = 0.0
        self._publish_extrinsic()
        self._render_thread = threading.Thread(target=self._render_loop, name="render",
                                               daemon=True)  # fmt: skip
        self._render_thread.start()

    # ------------------------------------------------------------------ time
    def _anchor(self) -> None:
        """Tie simulated time to wall time now (after start, spawn, reset, or a stall)."""
        self._wall0, self._sim0 = time.perf_counter(), self.sim.time

    def on_activate(self, state):
        self._anchor()  # the clock resumes where it stopped, without a catch-up burst
        return super().on_activate(state)

    def _physics_tick(self) -> None:
        if not self.active:  # the simulated world stands still while inactive
            return
        sim, factor = self.sim, float(self.p["realtime_factor"])
        now = time.perf_counter()
        if factor > 0:
            n = int((self._sim0 + (now - self._wall0) * factor - sim.time) / sim.dt)
            cap = int(math.ceil(0.25 * factor / sim.dt))  # at most 0.25 s of wall time behind
            if n > cap:  # stalled (a render, a spawn, a loaded CPU): drop the backlog
                n = cap
                self._wall0 = now - (sim.time + n * sim.dt - self._sim0) / factor
        else:  # as fast as possible: ~80% of the tick period
            budget = 0.8 / max(float(self.p["physics_rate_hz"]), 1.0)
            while time.perf_counter() - now < budget:
                with self._world_lock:
                    self._step(20)
            return
        with self._world_lock:
            self._step(n)

    def _step(self, n: int) -> None:
        """``n`` physics steps, moving ramped servo targets (per actuator) as they go."""
        sim = self.sim
        for k in range(max(0, n)):
            if not self._ramps:
                sim.step(n - k)
                return
            for ramp in list(self._ramps):
                sim.data.ctrl[ramp.idx] = ramp.at(sim.time)
                if sim.time - ramp.t0 >= ramp.times[-1]:
                    self._ramps.remove(ramp)
            sim.step(1)

    def _status(self) -> None:
        wall = time.perf_counter() - self._started[0]
        ms = 1e3 * self.render_s / max(self.frames, 1)
        self.get_logger().info(f"sim time {self.sim.time:.1f} s (since the last spawn/reset), "
                               f"up {wall:.0f} s, {self.frames} frames, {ms:.0f} ms per render")

    # ------------------------------------------------------------------ publishing
    def _header(self, frame: str, stamp=None) -> Header:
        return Header(frame_id=frame, stamp=stamp or self.get_clock().now().to_msg())

    def _render_loop(self) -> None:
        rate = float(self.p["camera_rate_hz"])
        period = 1.0 / rate if rate > 0 else None
        if period is None:
            self.first_frame.set()
        due = time.monotonic()
        try:
            while True:
                wait = None if period is None else max(0.0, due - time.monotonic())
                try:
                    job = self._jobs.get(timeout=wait)
                except queue.Empty:
                    job = None
                if job is not None:
                    fn, box, done = job
                    if fn is None:
                        break
                    try:
                        with self._world_lock:
                            box.append((True, fn()))
                    except BaseException as exc:  # noqa: BLE001 - re-raised by the caller
                        box.append((False, exc))
                    done.set()
                    continue
                if self._camera_tick():
                    self.first_frame.set()
                due += period
                if due < time.monotonic():  # late (a slow render, a loaded CPU): no burst
                    due = time.monotonic()
        except Exception as exc:  # noqa: BLE001 - reported; the node then exits with 1
            if self.stopping or not self.context.ok():
                return  # Ctrl-C / SIGTERM mid-frame: the context went down under the publish
            self.render_error = exc
            self.get_logger().error(f"render thread failed: {type(exc).__name__}: {exc}")
            self.first_frame.set()
        finally:
            self.sim.close()

    def _in_render_thread(self, fn, timeout: float = 300.0):
        """Run ``fn()`` in the render thread between two frames; its result or exception."""
        if not self._render_thread.is_alive():
            raise RuntimeError("the render thread is not running")
        box: list = []
        done = threading.Event()
        self._jobs.put((fn, box, done))
        deadline = time.monotonic() + timeout
        while not done.wait(0.5):
            if not self._render_thread.is_alive():
                raise RuntimeError("the render thread stopped")
            if time.monotonic() > deadline:
                raise TimeoutError(f"the render thread did not run the job in {timeout:.0f} s")
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def stop_render_thread(self, timeout: float = 5.0) -> None:
        self.stopping = True
        self._jobs.put((None, None, None))
        self._render_thread.join(timeout=timeout)

    def _camera_tick(self) -> bool:
        """Render and publish one RGB-D frame (False: inactive, nothing published)."""
        if not self.active:
            return False
        t = time.perf_counter()
        hdr = self._header(self.camera_frame)
        with self._world_lock:
            rgb, depth = self.sim.render_rgbd()
        info = self.sim.camera_info()
        self.render_s += time.perf_counter() - t
        msg = CameraInfo(header=hdr, width=int(info["width"]), height=int(info["height"]),
                         distortion_model="plumb_bob")  # fmt: skip
        fx, fy, cx, cy = info["fx"], info["fy"], info["cx"], info["cy"]
        msg.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        msg.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        msg.d = [0.0] * 5
        self.pub_rgb.publish(image_msg(rgb, "rgb8", hdr))
        self.pub_depth.publish(image_msg(depth.astype(np.float32), "32FC1", hdr))
        self.pub_info.publish(msg)
        self.frames += 1
        return True

    def _joint_tick(self) -> None:
        if not self.active:
            return
        js = self.sim.joint_state()
        msg = JointState(header=self._header(self.base_frame),
                         name=self.controllers.to_rig(js["names"]))
        msg.position = array.array("d", np.asarray(js["positions"], dtype=float).tobytes())
        msg.velocity = array.array("d", np.asarray(js["velocities"], dtype=float).tobytes())
        self.pub_joints.publish(msg)

    def _pose_tick(self) -> None:
        if not self.active or self.sim.scene.object_qpos is None:
            return
        pos, quat = self.sim.object_pose()
        msg = PoseStamped(header=self._header(self.base_frame))
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = (float(v) for v in pos)
        o = msg.pose.orientation
        o.x, o.y, o.z, o.w = _quat_xyzw(quat)
        self.pub_pose.publish(msg)

    def _publish_extrinsic(self) -> None:
        T = self.sim.camera_extrinsic()
        msg = TransformStamped(header=self._header(self.base_frame))
        msg.child_frame_id = self.camera_frame
        tr = msg.transform.translation
        tr.x, tr.y, tr.z = (float(v) for v in T[:3, 3])
        r = msg.transform.rotation
        r.x, r.y, r.z, r.w = _quat_xyzw(_rot_to_quat_wxyz(T[:3, :3]))
        self.pub_extr.publish(msg)

    # ------------------------------------------------------------------ commands
    def _index_joints(self) -> None:
        sc = self.sim.scene
        self._joint_index: dict[str, tuple[str, str, int]] = {}
        for side in SIDES:
            for i, n in enumerate(sc.arm_joint_names[side]):
                self._joint_index[n] = ("arm", side, i)
            for i, n in enumerate(sc.hand_joint_names[side]):
                self._joint_index[n] = ("hand", side, i)

    def _on_command(self, msg: JointTrajectory, ctrl: Controller) -> None:
        log = self.get_logger()
        if not self.active:
            log.warning(f"command rejected: {self.inactive_reason()}")
            return
        if not msg.points:
            log.warning("command rejected: the trajectory has no points")
            return
        # like a ros2_control trajectory controller: only the joints it drives, its names
        unknown = [n for n in msg.joint_names if n not in ctrl.rig_joints]
        names = self.controllers.to_model(msg.joint_names)
        times, rows = [], []
        why = (f"unknown joints {[clip(n) for n in unknown[:4]]} for controller {ctrl.name}"
               if unknown else "no joints" if not names else "")  # fmt: skip
        for k, point in enumerate(msg.points):
            if why:
                break
            q = np.asarray(point.positions, dtype=float)
            t = point.time_from_start.sec + point.time_from_start.nanosec * 1e-9
            if len(q) != len(names):
                why = f"point {k}: {len(names)} names but {len(q)} positions"
            elif not np.isfinite(q).all():
                why = f"point {k}: NaN or inf positions"
            elif not (math.isfinite(t) and t >= 0) or (times and t <= times[-1]):
                why = f"point {k}: time_from_start {t:g} s does not increase from the last"
            times.append(t)
            rows.append(q)
        if why:
            log.warning(f"command rejected: {why}")
            return
        ctrl = self.sim.data.ctrl
        start = ctrl.copy()
        targets = [self._clipped(names, q) for q in rows]  # (idx, values) per point
        ctrl[:] = start  # the other joints keep their targets (and their ramps)
        idx = targets[0][0]
        for ramp in self._ramps:  # the commanded joints leave whatever ramp they were on
            ramp.drop(idx)
        self._ramps = [r for r in self._ramps if len(r.idx)]
        if self.p["interpolate_commands"] and times[-1] > 0:
            knots = [0.0] + times if times[0] > 0 else times
            pos = [start[idx]] + [v for _, v in targets] if times[0] > 0 else [
                v for _, v in targets]
            self._ramps.append(Ramp(idx, self.sim.time, np.asarray(knots), np.stack(pos)))
        else:
            ctrl[idx] = targets[-1][1]

    def _clipped(self, names: list[str], q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actuator indices in ascending order, their targets clipped to the joint limits) of
        one trajectory point; leaves ``ctrl`` changed (the caller restores it)."""
        sc, ctrl = self.sim.scene, self.sim.data.ctrl
        targets: dict[tuple[str, str], np.ndarray] = {}
        commanded = set()
        for n, v in zip(names, q, strict=True):
            kind, side, i = self._joint_index[n]
            idx = (sc.arm_ctrl if kind == "arm" else sc.hand_ctrl)[side]
            if (kind, side) not in targets:
                targets[(kind, side)] = ctrl[idx].copy()
            targets[(kind, side)][i] = v
            commanded.add(int(idx[i]))
        for (kind, side), vec in targets.items():  # the library clips to the limits
            (self.sim.set_arm_targets if kind == "arm" else self.sim.set_hand_targets)(side, vec)
        idx = np.array(sorted(commanded))
        return idx, ctrl[idx].copy()

    def _clear_ramps(self) -> None:
        self._ramps: list[Ramp] = []

    # ------------------------------------------------------------------ services
    def _pose_request(self, asset, pose) -> tuple | None:
        p, o = pose.position, pose.orientation
        pos = np.array([p.x, p.y, p.z], dtype=float)
        quat = np.array([o.w, o.x, o.y, o.z], dtype=float)
        if not (np.isfinite(pos).all() and np.isfinite(quat).all()):
            raise ValueError("pose holds NaN or inf")
        if asset is None:
            return None
        if not pos.any():
            return None  # the library default: resting at the table centre
        layout = self.sim.scene.layout
        lo, hi = np.asarray(layout.workspace_lo), np.asarray(layout.workspace_hi)
        if p.z == 0.0:  # resting on the table: only x, y count
            lo, hi, pos_checked = lo[:2], hi[:2], pos[:2]
        else:
            pos_checked = pos
        if not ((pos_checked >= lo) & (pos_checked <= hi)).all():
            raise ValueError(f"pose position {np.array2string(pos, precision=3)} m is outside "
                             f"the workspace box {lo.tolist()} .. {hi.tolist()} m")
        norm = float(np.linalg.norm(quat))
        if norm < 1e-9:
            raise ValueError("pose orientation is a zero quaternion")
        quat /= norm
        if p.z == 0.0:  # resting on the table at (x, y), turned by the quaternion's yaw
            w, x, y, z = quat
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            return resting_pose(asset, (float(pos[0]), float(pos[1])), yaw,
                                layout=self.sim.scene.layout)  # fmt: skip
        return pos, quat

    def _spawn_source(self, oid: str) -> str:
        """What ``load_object`` may open for request id ``oid``: the library id itself, or a
        mesh path resolved inside one of ``mesh_dirs``; ValueError otherwise. Nothing here
        touches the filesystem before the id is known to be a library id or a path under an
        allowed directory."""
        limit = int(self.p["max_object_id_chars"])
        if len(oid) > limit:
            raise ValueError(f"object_id is {len(oid)} characters long (at most {limit})")
        if any(ord(c) < 32 or ord(c) == 127 for c in oid):
            raise ValueError("object_id holds control characters")
        if oid in _library_ids():
            return oid
        if not oid.lower().endswith(MESH_SUFFIXES):
            raise UnknownObjectError(f"unknown object id (not a library id such as 'pot/003', "
                                     f"nor a mesh file: {', '.join(MESH_SUFFIXES)})")
        dirs = [d for d in str(self.p["mesh_dirs"]).split(os.pathsep) if d.strip()]
        if not dirs:
            raise ValueError("mesh files are not served: the sim node's mesh_dirs parameter is "
                             "empty (library ids only)")  # fmt: skip
        lexical = os.path.abspath(oid)  # no filesystem access yet
        for d in dirs:
            root = os.path.abspath(d)
            if os.path.commonpath([root, lexical]) == root:
                real, real_root = os.path.realpath(lexical), os.path.realpath(root)
                if os.path.commonpath([real_root, real]) == real_root:  # no symlink way out
                    return real
        raise ValueError(f"mesh path outside the allowed mesh_dirs ({len(dirs)} configured)")

    def _on_spawn(self, req, resp):
        if not self.active:
            resp.success, resp.reason = False, self.inactive_reason()
            return resp
        oid = req.object_id.strip()
        shown = quote(oid)
        t0 = time.perf_counter()
        try:
            extent = float(req.extent) or self.extent
            asset = load_object(self._spawn_source(oid), extent) if oid else None
            pose = self._pose_request(asset, req.pose)
            self._in_render_thread(lambda: self.sim.spawn(asset, pose))
        except (UnknownObjectError, ObjectError, ValueError, KeyError, OSError) as exc:
            resp.success, resp.reason = False, f"cannot spawn {shown}: {clip(exc, 300)}"
            self.get_logger().warning(resp.reason)
            return resp
        except Exception as exc:  # noqa: BLE001 - the node must survive any bad request
            resp.success = False
            resp.reason = f"cannot spawn {shown}: {type(exc).__name__}: {clip(exc, 300)}"
            self.get_logger().error(resp.reason)
            return resp
        self._index_joints()
        self._clear_ramps()
        self._anchor()
        self._publish_extrinsic()
        where = "" if asset is None else " at " + np.array2string(
            self.sim.object_pose()[0], precision=3)
        resp.success = True
        resp.reason = (f"spawned {clip(oid) or 'an empty table'}{where} in "
                       f"{time.perf_counter() - t0:.2f} s")  # fmt: skip
        self.get_logger().info(resp.reason)
        return resp

    def _on_reset(self, req, resp):
        if not self.active:
            resp.success, resp.message = False, self.inactive_reason()
            return resp
        try:
            self._in_render_thread(self.sim.reset)
        except Exception as exc:  # noqa: BLE001 - answer, do not take the simulation down
            resp.success, resp.message = False, f"reset failed: {type(exc).__name__}: {exc}"
            self.get_logger().error(resp.message)
            return resp
        self._clear_ramps()
        self._anchor()
        resp.success, resp.message = True, "reset: arms home, hands open, object at its pose"
        return resp


def main(argv: list[str] | None = None) -> int:
    faulthandler.enable()  # a crash in C code prints every thread's stack (ros_node docstring)
    loopback_only()
    rclpy.init(args=sys.argv if argv is None else argv)
    node = None
    try:
        try:
            node = SimNode()
        except (ValueError, KeyError, ObjectError, ParameterException) as exc:
            # a bad parameter (an unknown object_id, a value of the wrong type): the reason
            # and exit status 2, like every other node (bidex_common.ros_node.spin_node)
            print(f"sim: cannot start: {exc}", file=sys.stderr, flush=True)
            return EXIT_BAD_PARAMETERS
        start_managed(node, "")  # configure and activate (autostart); ready after a frame
        deadline = time.monotonic() + 300.0  # the renderer is up and the first frame is out
        while not node.first_frame.wait(0.5) and rclpy.ok() and time.monotonic() < deadline:
            pass
        if node.first_frame.is_set() and node.render_error is None:
            print(READY_LINE, flush=True)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while rclpy.ok() and node.render_error is None:
            executor.spin_once(timeout_sec=0.5)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:
        if not ended_by_shutdown("sim", exc):
            raise
    finally:
        if node is not None:
            node.stop_render_thread()  # a frame in progress finishes; the renderer closes
            node.destroy_node()
        rclpy.try_shutdown()
    return 1 if node is not None and node.render_error is not None else 0


if __name__ == "__main__":
    exit_process(main())
