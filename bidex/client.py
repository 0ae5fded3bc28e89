"""A small client façade of the BiDex ROS 2 graph (in the spirit of nav2's simple commander).

>>> from bidex.client import BidexClient                  # doctest: +SKIP
>>> with BidexClient() as bx:                             # doctest: +SKIP
...     bx.wait_for_graph(timeout=60)
...     points, normals, frame = bx.get_object_cloud(timeout=30)
...     bx.spawn_object("crate/010")                      # -> ServiceResult(success, reason)

The calling process needs the ROS environment of :func:`bidex.ros_env.ros_env` (the interface
install tree on the paths, ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, the graph's
``ROS_DOMAIN_ID``); ``python -m bidex.client ...`` in such an environment is a small CLI
(``graph``, ``cloud``, ``pose``, ``rate TOPIC``, ``spawn ID [x y z]``, ``reset``,
``grasp [object=ID] [pose=X,Y,YAW] [method=M] [steps=K] [n_candidates=B] [seed=S] [execute=0|1]
[timeout=S] [wait=S] [png=PATH] [title=TEXT]``: ``wait`` first waits for the whole graph,
``png`` saves the camera frame after the answer), printing JSON.

Every call has a timeout and returns a typed result; the client spins its own executor in the
calling thread only while a call runs (no background threads), on a private rclpy context, so
it does not disturb other rclpy use in the same process. :meth:`BidexClient.request_grasp`
asks the executor's ``/bidex/grasp`` for a grasp and returns a :class:`GraspResult`;
:meth:`BidexClient.request_grasp_action` sends the same request as the
``/bidex/grasp_action`` action (feedback per step, cancel).
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.signals import SignalHandlerOptions

from bidex_common import names
from bidex_common.pointcloud import NORMALS, XYZ, PointCloudError, unpack_msg
from bidex_common.ros_node import loopback_only

#: node -> topics it publishes, with their types
PUBLISHED: dict[str, dict[str, str]] = {
    "sim": {
        "/camera/color/image_raw": "sensor_msgs/msg/Image",
        "/camera/depth/image_raw": "sensor_msgs/msg/Image",
        "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
        "/camera/extrinsic": "geometry_msgs/msg/TransformStamped",
        "/joint_states": "sensor_msgs/msg/JointState",
        "/object/pose_gt": "geometry_msgs/msg/PoseStamped",
    },
    "perception": {"/object/cloud": "sensor_msgs/msg/PointCloud2",
                   "/perception/status": "std_msgs/msg/String"},
    "affordance": {"/affordance/first_heatmap": "sensor_msgs/msg/PointCloud2",
                   "/affordance/second_heatmap": "sensor_msgs/msg/PointCloud2",
                   "/affordance/keypoints": "geometry_msgs/msg/PoseArray"},
}
#: node -> services it offers, with their types
SERVICES: dict[str, dict[str, str]] = {
    "sim": {"/sim/spawn_object": "bidex_interfaces/srv/SpawnObject",
            "/sim/reset": "std_srvs/srv/Trigger"},
    "affordance": {"/affordance/predict": "bidex_interfaces/srv/PredictAffordance"},
    "refine": {"/refine/grasps": "bidex_interfaces/srv/RefineGrasps"},
    "ik_filter": {"/ik_filter/filter": "bidex_interfaces/srv/FilterReachable"},
    "executor": {"/bidex/grasp": "bidex_interfaces/srv/GraspRequest",
                 "/executor/execute_grasp/_action/send_goal":
                     "bidex_interfaces/action/ExecuteGrasp_SendGoal",
                 "/bidex/grasp_action/_action/send_goal":
                     "bidex_interfaces/action/Grasp_SendGoal"},
}  # fmt: skip
def lifecycle_services(node: str) -> dict[str, str]:
    """The lifecycle services every graph node offers (bidex_common.ros_node.ManagedNode)."""
    return {f"/{node}/get_state": "lifecycle_msgs/srv/GetState",
            f"/{node}/change_state": "lifecycle_msgs/srv/ChangeState"}


SENSOR_TOPICS = {"/camera/color/image_raw", "/camera/depth/image_raw",
                 "/camera/color/camera_info", "/object/cloud", "/affordance/first_heatmap",
                 "/affordance/second_heatmap"}  # fmt: skip
#: how long a client waits for /bidex/grasp [s]: longer than the executor's waits together
#: (the steps' timeouts, spawn + cloud + affordance + refine + ik + plan + execute +
#: cancel_wait = 445 s, plus five service waits of 5 s and the 0.5 s settle = 470.5 s at the
#: defaults), so the executor's reason comes back rather than the client's timeout
GRASP_TIMEOUT_S = 540.0
#: the nodes of the whole grasp graph (bidex.launcher.DEFAULT_NODES)
GRAPH_NODES = ("sim", "perception", "affordance", "refine", "ik_filter", "executor")
#: phases of a grasp request, in order (GraspRequest timings; bidex_arm_ik.executor_node)
REQUEST_STEPS = ("spawn", "perception", "affordance", "refine", "ik", "plan", "pre-grasp",
                 "approach", "close", "lift", "hold", "execute", "total")
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class GraphTimeout(TimeoutError):
    """The graph (or a message) did not show up in time (the message says what is missing)."""


@dataclass(frozen=True)
class GraphInfo:
    nodes: list[str]
    topics: dict[str, list[str]]
    services: dict[str, list[str]]
    waited_s: float


@dataclass(frozen=True)
class ObjectCloud:
    """The object's cloud. Unpacks as ``points, normals, frame_id = cloud``."""

    points: np.ndarray  # (N, 3) float32
    normals: np.ndarray | None  # (N, 3) float32
    frame_id: str
    stamp_s: float  # header stamp (the RGB-D frame it came from) [s, ROS time]
    received_s: float  # ROS time when it arrived [s]
    fields: tuple[str, ...] = ()

    def __iter__(self) -> Iterator:
        return iter((self.points, self.normals, self.frame_id))

    @property
    def latency_s(self) -> float:
        """From the camera frame's stamp to arrival here."""
        return self.received_s - self.stamp_s


@dataclass(frozen=True)
class ObjectPose:
    position: np.ndarray  # (3,)
    quat_wxyz: np.ndarray  # (4,)
    frame_id: str
    stamp_s: float


@dataclass(frozen=True)
class ServiceResult:
    success: bool
    reason: str
    seconds: float = 0.0


@dataclass(frozen=True)
class RateSample:
    topic: str
    count: int
    duration_s: float
    stamps_s: list[float] = field(default_factory=list, repr=False)

    @property
    def hz(self) -> float:
        """Mean rate from the first to the last message's arrival (0 with < 2 messages)."""
        if len(self.stamps_s) < 2:
            return 0.0
        return (len(self.stamps_s) - 1) / max(self.stamps_s[-1] - self.stamps_s[0], 1e-9)


@dataclass(frozen=True)
class GraspResult:
    """The answer to :meth:`BidexClient.request_grasp` (the executor's ``/bidex/grasp``).

    ``reason`` is empty on success, else ``"<step>: why"`` (step: request, spawn, perception,
    affordance, refine, ik_filter, plan, execute) or says that the service did not answer.
    ``grasp`` is the chosen grasp (a one-grasp ``BimanualGrasp`` in the base frame) or None;
    ``timings`` maps each step that ran (see :data:`REQUEST_STEPS`) to seconds, ``seconds``
    is the call's wall time here."""

    success: bool
    reason: str
    grasp: object | None = None  # bidex_common.grasp.BimanualGrasp
    method: str = ""
    energy: float = math.nan
    score: float = math.nan
    timings: dict[str, float] = field(default_factory=dict)
    lift_height_m: float = 0.0
    seconds: float = 0.0
    cancelled: bool = False  # the action's goal ended cancelled (request_grasp_action)
    #: the action's feedback as it came: (step, detail, seconds since the goal was accepted)
    feedback: list[tuple[str, str, float]] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-friendly: the grasp as lists (wrist poses, joints, first hand), NaN -> None."""

        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else round(float(x), 6)

        g = None
        if self.grasp is not None:
            g = {"frame": self.grasp.frame, "first_hand": int(self.grasp.first_hand[0]),
                 "wrist_pos": self.grasp.wrist_pos[0].round(6).tolist(),
                 "wrist_rot": self.grasp.wrist_rot[0].round(6).tolist(),
                 "joints": self.grasp.joints[0].round(6).tolist()}  # fmt: skip
        return {"success": self.success, "reason": self.reason, "method": self.method,
                "energy": num(self.energy), "score": num(self.score),
                "timings": {k: round(v, 3) for k, v in self.timings.items()},
                "lift_height_m": round(self.lift_height_m, 4), "seconds": round(self.seconds, 2),
                "grasp": g, "cancelled": self.cancelled,
                "feedback": [[st, de, round(t, 3)] for st, de, t in self.feedback]}  # fmt: skip


def _grasp_result(resp, seconds: float) -> GraspResult:
    """A GraspRequest response (or Grasp action result) as a :class:`GraspResult`."""
    from bidex_common.ros_msgs import msg_to_grasp

    grasp = None
    if resp.grasp.first_hand.side:  # an empty message when no grasp was chosen
        try:
            grasp = msg_to_grasp(resp.grasp)
        except ValueError as exc:
            return GraspResult(False, f"the answer's grasp is malformed: {exc}", seconds=seconds)
    return GraspResult(
        bool(resp.success), str(resp.reason), grasp, str(resp.grasp.method),
        float(resp.grasp.energy), float(resp.grasp.score),
        {t.phase: float(t.seconds) for t in resp.timings}, float(resp.lift_height_m), seconds,
    )  # fmt: skip


def message_class(type_name: str):
    """``"sensor_msgs/msg/Image"`` -> the class."""
    try:
        pkg, kind, name = type_name.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError) as exc:
        raise ValueError(f"cannot import message type {type_name!r}: {exc}") from exc


def _stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class BidexClient:
    """One ROS node in the calling process; see the module docstring."""

    def __init__(self, node_name: str = "bidex_client", domain_id: int | None = None,
                 namespace: str = "") -> None:  # fmt: skip
        """``namespace``: the graph's (``bidex launch --namespace``); "" = the root."""
        self._ctx = Context()
        loopback_only()
        rclpy.init(args=[], context=self._ctx, domain_id=domain_id,
                   signal_handler_options=SignalHandlerOptions.NO)  # fmt: skip
        self.namespace = "/" + namespace.strip("/")
        self.node = Node(node_name, namespace=self.namespace, context=self._ctx)
        self._executor = SingleThreadedExecutor(context=self._ctx)
        self._executor.add_node(self.node)
        self._subs: dict[str, tuple[object, list, list]] = {}
        self._clients: dict[str, object] = {}
        self._cmd_pubs: dict = {}  # topic -> JointTrajectory publisher

    # ------------------------------------------------------------------ plumbing
    def close(self) -> None:
        if self._ctx.ok():
            self._executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
            self._ctx.try_shutdown()

    def __enter__(self) -> BidexClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def now_s(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def name(self, relative: str) -> str:
        """A graph name (:mod:`bidex_common.names`, or a documented root name such as
        ``/object/cloud``) resolved in this client's namespace."""
        return names.resolved(relative.lstrip("/"), self.namespace)

    def _spin_until(self, done: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not done():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self._executor.spin_once(timeout_sec=min(0.05, left))
        return True

    def _inbox(self, topic: str, msg_cls, qos) -> list:
        """A persistent subscription's last 20 (received_monotonic, received_ros_s, msg)."""
        if topic not in self._subs:
            inbox: list = []
            arrivals: list = []

            def cb(msg, inbox=inbox, arrivals=arrivals):
                now = time.monotonic()
                inbox.append((now, self.now_s(), msg))
                del inbox[:-20]
                arrivals.append(now)
                del arrivals[:-100000]

            sub = self.node.create_subscription(msg_cls, topic, cb, qos)
            self._subs[topic] = (sub, inbox, arrivals)
        return self._subs[topic][1]

    def wait_for_message(self, topic: str, msg_cls=None, timeout: float = 10.0, qos=None,
                         accept: Callable | None = None):  # fmt: skip
        """The next message on ``topic`` that arrives after this call started (and passes
        ``accept(msg)``): ``(received_ros_s, msg)``. Raises :class:`GraphTimeout`."""
        msg_cls = msg_cls or self._topic_class(topic)
        qos = qos or (qos_profile_sensor_data if topic in SENSOR_TOPICS else RELIABLE)
        inbox = self._inbox(topic, msg_cls, qos)
        t0 = time.monotonic()
        found: list = []

        def done() -> bool:
            for t, ros_t, msg in inbox:
                if t >= t0 and (accept is None or accept(msg)):
                    found.append((ros_t, msg))
                    return True
            return False

        if not self._spin_until(done, timeout):
            raise GraphTimeout(f"no message on {topic} within {timeout:.0f} s")
        return found[0]

    def _topic_class(self, topic: str):
        for topics in PUBLISHED.values():
            if topic in topics:
                return message_class(topics[topic])
        types = dict(self.node.get_topic_names_and_types()).get(topic)
        if not types:
            raise ValueError(f"unknown topic {topic} (not advertised)")
        return message_class(types[0])

    # ------------------------------------------------------------------ graph
    def graph(self) -> GraphInfo:
        """What the graph looks like now (nodes, topics and services with their types)."""
        nodes = sorted(n for n, _ in self.node.get_node_names_and_namespaces())
        topics = {t: list(ts) for t, ts in self.node.get_topic_names_and_types()}
        services = {s: list(ts) for s, ts in self.node.get_service_names_and_types()}
        return GraphInfo(nodes, topics, services, 0.0)

    def wait_for_graph(self, timeout: float = 60.0,
                       nodes: Iterable[str] = ("sim", "perception")) -> GraphInfo:  # fmt: skip
        """Wait until ``nodes`` are up with their topics (right types, with a publisher) and
        services; raises :class:`GraphTimeout` listing what is still missing."""
        nodes = list(nodes)
        t0 = time.monotonic()
        missing: list[str] = []
        info = self.graph()

        def ready() -> bool:
            nonlocal info, missing
            info = self.graph()
            here = set(self.node.get_node_names_and_namespaces())
            missing = [f"node {n}" for n in nodes if (n, self.namespace) not in here]
            for n in nodes:
                for topic, typ in PUBLISHED.get(n, {}).items():
                    topic = self.name(topic)
                    if typ not in info.topics.get(topic, []):
                        missing.append(f"topic {topic} [{typ}]")
                    elif self.node.count_publishers(topic) == 0:
                        missing.append(f"publisher of {topic}")
                for srv, typ in {**SERVICES.get(n, {}), **lifecycle_services(n)}.items():
                    srv = self.name(srv)
                    if typ not in info.services.get(srv, []):
                        missing.append(f"service {srv} [{typ}]")
            return not missing

        active: set[str] = set()

        def ready_and_active() -> bool:
            if not ready():
                return False
            for n in nodes:  # readiness is the lifecycle state, as any ROS tool reads it
                if n not in active:
                    state = self.lifecycle_state(n, timeout=2.0)
                    if state != "active":
                        missing.append(f"node {n} is {state or 'not answering get_state'}")
                        return False
                    active.add(n)
            return True

        deadline = time.monotonic() + timeout
        while not ready_and_active():
            if time.monotonic() >= deadline:
                raise GraphTimeout(f"graph not up after {timeout:.0f} s; missing: "
                                   + ", ".join(missing))  # fmt: skip
            self._executor.spin_once(timeout_sec=0.2)
        return GraphInfo(info.nodes, info.topics, info.services, time.monotonic() - t0)

    def lifecycle_state(self, node: str, timeout: float = 5.0) -> str:
        """The lifecycle state of graph node ``node`` ("active", "inactive", "unconfigured",
        "finalized"; "" when its ``get_state`` service does not answer)."""
        from lifecycle_msgs.srv import GetState

        resp, _ = self._call(self.name(f"{node}/get_state"), GetState, GetState.Request(),
                             timeout)  # fmt: skip
        return "" if resp is None else str(resp.current_state.label)

    def set_lifecycle(self, node: str, transition: str, timeout: float = 30.0) -> bool:
        """Ask ``node`` for a lifecycle transition ("configure", "activate", "deactivate",
        "cleanup", "shutdown"); whether it succeeded."""
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState

        ids = {"configure": Transition.TRANSITION_CONFIGURE,
               "activate": Transition.TRANSITION_ACTIVATE,
               "deactivate": Transition.TRANSITION_DEACTIVATE,
               "cleanup": Transition.TRANSITION_CLEANUP,
               "shutdown": Transition.TRANSITION_UNCONFIGURED_SHUTDOWN}  # fmt: skip
        if transition not in ids:
            raise ValueError(f"unknown transition {transition!r}; known: {', '.join(ids)}")
        req = ChangeState.Request(transition=Transition(id=ids[transition]))
        resp, _ = self._call(self.name(f"{node}/change_state"), ChangeState, req, timeout)
        return bool(resp is not None and resp.success)

    def topic_rate(self, topic: str, duration: float = 3.0, msg_cls=None) -> RateSample:
        """Count the messages on ``topic`` arriving over ``duration`` seconds."""
        msg_cls = msg_cls or self._topic_class(topic)
        qos = qos_profile_sensor_data if topic in SENSOR_TOPICS else RELIABLE
        self._inbox(topic, msg_cls, qos)
        arrivals = self._subs[topic][2]
        t0 = time.monotonic()
        self._spin_until(lambda: False, duration)
        stamps = [t for t in arrivals if t >= t0]
        return RateSample(topic, len(stamps), duration, stamps)

    # ------------------------------------------------------------------ perception
    def get_object_cloud(self, timeout: float = 30.0, newer_than: float | None = None,
                         require_normals: bool = True) -> ObjectCloud:  # fmt: skip
        """The next ``/object/cloud`` (arriving after the call; with ``newer_than`` [s, ROS
        time] also stamped after it), decoded and checked (x y z [+ normals], finite)."""
        from sensor_msgs.msg import PointCloud2

        def fresh(msg) -> bool:
            return newer_than is None or _stamp_s(msg.header.stamp) > newer_than

        received, msg = self.wait_for_message(self.name(names.OBJECT_CLOUD), PointCloud2, timeout,
                                              qos_profile_sensor_data, accept=fresh)  # fmt: skip
        require = XYZ + (NORMALS if require_normals else ())
        try:
            cloud = unpack_msg(msg, require=require)
        except PointCloudError as exc:
            raise PointCloudError(f"/object/cloud: {exc}") from exc
        return ObjectCloud(cloud.points, cloud.normals, msg.header.frame_id,
                           _stamp_s(msg.header.stamp), received,
                           tuple(f.name for f in msg.fields))  # fmt: skip

    def get_object_pose(self, timeout: float = 10.0) -> ObjectPose:
        """The next ground-truth object pose from the sim (``/object/pose_gt``)."""
        from geometry_msgs.msg import PoseStamped

        _, msg = self.wait_for_message(self.name(names.OBJECT_POSE_GT), PoseStamped, timeout,
                                       RELIABLE)  # fmt: skip
        p, o = msg.pose.position, msg.pose.orientation
        return ObjectPose(np.array([p.x, p.y, p.z]), np.array([o.w, o.x, o.y, o.z]),
                          msg.header.frame_id, _stamp_s(msg.header.stamp))  # fmt: skip

    # ------------------------------------------------------------------ sim
    def _call(self, name: str, srv_cls, request, timeout: float) -> tuple[object | None, str]:
        if name not in self._clients:
            self._clients[name] = self.node.create_client(srv_cls, name)
        cli = self._clients[name]
        t0 = time.monotonic()
        if not self._spin_until(cli.service_is_ready, timeout):
            return None, f"service {name} not available within {timeout:.0f} s"
        fut = cli.call_async(request)
        left = max(0.1, timeout - (time.monotonic() - t0))
        if not self._spin_until(fut.done, left):
            cli.remove_pending_request(fut)
            return None, f"no answer from {name} within {timeout:.0f} s"
        if fut.exception() is not None:
            return None, f"{name} failed: {fut.exception()}"
        return fut.result(), ""

    def spawn_object(self, object_id: str, pose=None, timeout: float = 60.0,
                     extent: float = 0.0) -> ServiceResult:  # fmt: skip
        """Rebuild the sim's world with ``object_id`` (library id, or a mesh file under the
        sim's ``mesh_dirs`` scaled to ``extent`` metres; "" = empty table). ``pose``: None
        (resting at the table centre), ``(x, y)`` (resting there), ``(x, y, yaw)``, or
        ``(position (3,), quat_wxyz (4,))`` (that exact pose, inside the workspace)."""
        try:
            from bidex_interfaces.srv import SpawnObject
        except ImportError as exc:
            raise ImportError(
                "bidex_interfaces is not importable: run this process in the ROS environment "
                "(`eval \"$(python -m bidex.ros_env)\"`, see bidex/ros_env.py)") from exc

        req = SpawnObject.Request(object_id=str(object_id), extent=float(extent))
        if pose is not None:
            pos, quat = _pose_args(pose)
            req.pose.position.x, req.pose.position.y, req.pose.position.z = pos
            o = req.pose.orientation
            o.w, o.x, o.y, o.z = quat
        t0 = time.monotonic()
        resp, why = self._call(self.name(names.SPAWN_OBJECT), SpawnObject, req, timeout)
        dt = time.monotonic() - t0
        if resp is None:
            return ServiceResult(False, why, dt)
        return ServiceResult(bool(resp.success), str(resp.reason), dt)

    def reset(self, timeout: float = 30.0) -> ServiceResult:
        """Arms home, hands open, the object back at its spawn pose."""
        from std_srvs.srv import Trigger

        t0 = time.monotonic()
        resp, why = self._call(self.name(names.RESET), Trigger, Trigger.Request(), timeout)
        dt = time.monotonic() - t0
        if resp is None:
            return ServiceResult(False, why, dt)
        return ServiceResult(bool(resp.success), str(resp.message), dt)

    # ------------------------------------------------------------------ grasping
    def request_grasp(self, object_id: str = "", method: str = "", steps: int = 0,
                      n_candidates: int = 0, seed: int = 0, execute: bool = True,
                      timeout: float = GRASP_TIMEOUT_S,
                      object_extent: float = 0.0) -> GraspResult:  # fmt: skip
        """Ask the graph for a grasp (``/bidex/grasp``): spawn ``object_id`` ("" = whatever
        is on the table), perceive, predict (keypoint methods), refine, filter by IK and, with
        ``execute``, run pre-grasp -> approach -> close -> lift -> hold. ``method`` "" and
        ``steps``/``n_candidates`` 0 take the nodes' defaults; ``object_extent`` [m] scales a
        mesh file (0 = the sim's ``object_extent``). Never raises for a failed
        grasp or an absent or silent service: ``success`` False and the ``reason``."""
        for name, v in (("steps", steps), ("n_candidates", n_candidates)):
            if int(v) < 0:
                raise ValueError(f"{name} must be >= 0 (0 = the node's default), got {v}")
        from bidex_interfaces.srv import GraspRequest


        req = GraspRequest.Request(object_id=str(object_id), object_extent=float(object_extent),
                                   method=str(method),
                                   steps=int(steps), n_candidates=int(n_candidates),
                                   seed=int(seed), execute=bool(execute))  # fmt: skip
        t0 = time.monotonic()
        resp, why = self._call(self.name(names.GRASP), GraspRequest, req, timeout)
        dt = time.monotonic() - t0
        if resp is None:
            return GraspResult(False, why, seconds=dt)
        return _grasp_result(resp, dt)

    def request_grasp_action(self, object_id: str = "", method: str = "", steps: int = 0,
                             n_candidates: int = 0, seed: int = 0, execute: bool = True,
                             timeout: float = GRASP_TIMEOUT_S, object_extent: float = 0.0,
                             on_feedback: Callable[[str, str, float], None] | None = None,
                             cancel_when: Callable[[str, str], bool] | None = None,
                             ) -> GraspResult:  # fmt: skip
        """The same request as :meth:`request_grasp` through the ``/bidex/grasp_action``
        action (bidex_interfaces/Grasp): ``on_feedback(step, detail, elapsed_s)`` as each step
        (and execution phase) starts; the goal is cancelled once ``cancel_when(step, detail)``
        says so, or when ``timeout`` passes. The result's ``cancelled`` says whether it ended
        cancelled, ``feedback`` holds what came."""
        for name, v in (("steps", steps), ("n_candidates", n_candidates)):
            if int(v) < 0:
                raise ValueError(f"{name} must be >= 0 (0 = the node's default), got {v}")
        from action_msgs.msg import GoalStatus
        from bidex_interfaces.action import Grasp
        from rclpy.action import ActionClient

        name = self.name(names.GRASP_ACTION)
        if name not in self._clients:
            self._clients[name] = ActionClient(self.node, Grasp, name)
        cli = self._clients[name]
        t0 = time.monotonic()
        seen: list[tuple[str, str, float]] = []

        def feedback(msg) -> None:
            f = msg.feedback
            seen.append((str(f.step), str(f.detail), float(f.elapsed_s)))
            if on_feedback is not None:
                on_feedback(*seen[-1])

        def left() -> float:
            return max(0.1, timeout - (time.monotonic() - t0))

        if not self._spin_until(cli.server_is_ready, timeout):
            return GraspResult(False, f"action {name} not available within {timeout:.0f} s",
                               seconds=time.monotonic() - t0)  # fmt: skip
        goal = Grasp.Goal(object_id=str(object_id), object_extent=float(object_extent),
                          method=str(method), steps=int(steps), n_candidates=int(n_candidates),
                          seed=int(seed), execute=bool(execute))  # fmt: skip
        sent = cli.send_goal_async(goal, feedback_callback=feedback)
        if not self._spin_until(sent.done, left()):
            return GraspResult(False, f"no answer from {name} within {timeout:.0f} s",
                               seconds=time.monotonic() - t0, feedback=seen)  # fmt: skip
        handle = sent.result()
        if not handle.accepted:
            return GraspResult(False, f"{name} rejected the goal",
                               seconds=time.monotonic() - t0)  # fmt: skip
        result = handle.get_result_async()
        asked = False

        def finished_or_cancel() -> bool:
            nonlocal asked
            if result.done():
                return True
            if not asked and cancel_when is not None and seen and cancel_when(*seen[-1][:2]):
                handle.cancel_goal_async()
                asked = True
            return False

        if not self._spin_until(finished_or_cancel, left()):
            handle.cancel_goal_async()
            self._spin_until(result.done, 5.0)
            return GraspResult(False, f"no result from {name} within {timeout:.0f} s "
                               "(the goal was cancelled)", seconds=time.monotonic() - t0,
                               feedback=seen)  # fmt: skip
        out = _grasp_result(result.result().result, time.monotonic() - t0)
        return dataclasses.replace(
            out, cancelled=result.result().status == GoalStatus.STATUS_CANCELED, feedback=seen)

    def get_camera_image(self, timeout: float = 10.0) -> np.ndarray:
        """The next colour image (``/camera/color/image_raw``, rgb8) as (H, W, 3) uint8."""
        from sensor_msgs.msg import Image

        _, msg = self.wait_for_message(self.name(names.COLOR_IMAGE), Image, timeout,
                                       qos_profile_sensor_data)  # fmt: skip
        if msg.encoding != "rgb8":
            raise ValueError(f"camera image encoding {msg.encoding!r}, expected rgb8")
        data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
        rows = data.reshape(msg.height, msg.step)[:, : msg.width * 3]
        return rows.reshape(msg.height, msg.width, 3).copy()

    def save_camera_png(self, path, title: str = "", timeout: float = 10.0):
        """Write the next camera frame to ``path`` (PNG), ``title`` printed on it."""
        from pathlib import Path

        from PIL import Image, ImageDraw

        img = Image.fromarray(self.get_camera_image(timeout))
        if title:
            draw = ImageDraw.Draw(img)
            draw.rectangle([0, 0, img.width, 22], fill=(255, 255, 255))
            draw.text((6, 5), title, fill=(0, 0, 0))
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        img.save(out)
        return out

    def send_joint_command(self, joint_names: Sequence[str], positions: Sequence[float],
                           duration_s: float = 0.0) -> None:  # fmt: skip
        """Publish servo targets on ``/arm_hand/command`` (ramped over ``duration_s``)."""
        self.send_joint_trajectory(joint_names, [positions], [duration_s])

    def send_joint_trajectory(self, joint_names: Sequence[str],
                              points: Sequence[Sequence[float]],
                              times_s: Sequence[float],
                              topic: str = names.ARM_HAND_COMMAND) -> None:  # fmt: skip
        """Publish a timed trajectory on ``topic`` (``/arm_hand/command``, or a controller's
        of a controllers file): ``points[k]`` (one position per joint name) reached
        ``times_s[k]`` seconds after it arrives (increasing), as a ros2_control joint
        trajectory controller takes it."""
        from builtin_interfaces.msg import Duration
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        if len(points) != len(times_s):
            raise ValueError(f"{len(points)} points but {len(times_s)} times")
        if topic not in self._cmd_pubs:
            self._cmd_pubs[topic] = self.node.create_publisher(JointTrajectory, self.name(topic),
                                                               RELIABLE)  # fmt: skip
        msg = JointTrajectory(joint_names=list(joint_names))
        for q, t in zip(points, times_s, strict=True):
            sec = int(math.floor(t))
            msg.points.append(JointTrajectoryPoint(
                positions=[float(v) for v in q],
                time_from_start=Duration(sec=sec, nanosec=int((t - sec) * 1e9) % 1_000_000_000)))
        self._cmd_pubs[topic].publish(msg)


def _pose_args(pose) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    if len(pose) == 2 and np.ndim(pose[0]) == 1:
        pos = np.asarray(pose[0], dtype=float)
        quat = np.asarray(pose[1], dtype=float)
        if pos.shape != (3,) or quat.shape != (4,):
            raise ValueError("pose must be (position (3,), quat_wxyz (4,))")
        return tuple(pos), tuple(quat)
    vals = [float(v) for v in pose]
    if len(vals) == 2:
        vals.append(0.0)
    if len(vals) != 3:
        raise ValueError("pose must be (x, y), (x, y, yaw) or (position, quat_wxyz)")
    x, y, yaw = vals
    return (x, y, 0.0), (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if not args:
        print(__doc__)
        return 2
    cmd, rest = args[0], args[1:]
    with BidexClient("bidex_client_cli") as bx:
        if cmd == "graph":
            info = bx.wait_for_graph(timeout=float(rest[0]) if rest else 60.0)
            out = {"nodes": info.nodes, "waited_s": round(info.waited_s, 2),
                   "topics": info.topics, "services": info.services}  # fmt: skip
        elif cmd == "cloud":
            c = bx.get_object_cloud()
            out = {"n_points": len(c.points), "frame_id": c.frame_id, "fields": c.fields,
                   "centroid": c.points.mean(0).round(4).tolist(),
                   "latency_s": round(c.latency_s, 3)}  # fmt: skip
        elif cmd == "pose":
            p = bx.get_object_pose()
            out = {"position": p.position.tolist(), "quat_wxyz": p.quat_wxyz.tolist(),
                   "frame_id": p.frame_id}  # fmt: skip
        elif cmd == "rate" and rest:
            r = bx.topic_rate(rest[0], float(rest[1]) if len(rest) > 1 else 3.0)
            out = {"topic": r.topic, "count": r.count, "hz": round(r.hz, 2)}
        elif cmd == "spawn" and rest:
            kw = dict(a.split("=", 1) for a in rest[1:] if "=" in a)
            pose = [float(v) for v in rest[1:] if "=" not in v] or None
            r = bx.spawn_object(rest[0], pose, extent=float(kw.get("extent", 0.0)))
            out = {"success": r.success, "reason": r.reason}
        elif cmd == "reset":
            r = bx.reset()
            out = {"success": r.success, "reason": r.reason}
        elif cmd == "grasp":
            kw = dict(a.split("=", 1) for a in rest if "=" in a)
            if "wait" in kw:  # the whole grasp graph up first
                bx.wait_for_graph(timeout=float(kw["wait"]), nodes=GRAPH_NODES)
            object_id = kw.get("object", "")
            if kw.get("pose"):  # spawn there first (x,y,yaw: resting), then grasp what is on
                # the table, once the clouds of the old world are older than the executor's
                # cloud_max_age_s
                pose = [float(v) for v in kw["pose"].split(",")]
                spawned = bx.spawn_object(object_id, pose, extent=float(kw.get("extent", 0.0)))
                if not spawned.success:
                    print(json.dumps({"success": False, "reason": f"spawn: {spawned.reason}",
                                      "timings": {}}, indent=2))  # fmt: skip
                    return 0
                time.sleep(float(kw.get("settle", 2.5)))
                object_id = ""
            r = bx.request_grasp(
                object_id=object_id, method=kw.get("method", ""),
                object_extent=float(kw.get("extent", 0.0)),
                steps=int(kw.get("steps", 0)), n_candidates=int(kw.get("n_candidates", 0)),
                seed=int(kw.get("seed", 0)), execute=kw.get("execute", "1") not in ("0", "false"),
                timeout=float(kw.get("timeout", GRASP_TIMEOUT_S)))  # fmt: skip
            out = r.to_dict()
            if kw.get("png"):
                verdict = (f"SUCCESS: lifted {100 * r.lift_height_m:.1f} cm and held"
                           if r.success else f"FAILURE: {r.reason[:90]}")  # fmt: skip
                title = " | ".join(t for t in (kw.get("title", ""), verdict) if t)
                try:
                    out["png"] = str(bx.save_camera_png(kw["png"], title=title))
                except (GraphTimeout, OSError, ValueError) as exc:
                    out["png_error"] = str(exc)
        else:
            print(__doc__)
            return 2
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(_main())
