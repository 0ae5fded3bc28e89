"""The ``executor`` node: a grasp request through the whole graph, and the execution action.

Run: ``python -m bidex_arm_ik.executor_node [--ros-args --params-file config/graph.yaml]``.

An adapter: the grasp request is :func:`bidex.pipeline.run_pipeline` (ROS-free, the pipeline
``bidex trials`` runs in-process too), whose stages this file implements over the other nodes
(``RosScene``, ``RosAffordance``, ``RosRefiner``, ``RosReachability``, ``RosExecution``);
planning and the phase checks are :mod:`bidex_arm_ik.execution`, message conversions
:mod:`bidex_common.ros_msgs`.

Service ``/bidex/grasp`` (bidex_interfaces/GraspRequest, reliable) -- the graph's top-level
request. First the whole request is checked (:func:`bidex.pipeline.check_request`: object_id
a library id or a mesh file name of at most ``max_object_id_chars``, object_extent, a served
method, 0 <= steps <= ``max_steps``, 0 <= n_candidates <= ``max_candidates``, seed >= 0), in
well under a second and before any work, the reason naming the field ("request: ..."). Then,
in order, each step with its own timeout parameter:

1. ``object_id`` not empty: ``/sim/spawn_object`` (the object resting at the table centre; an
   unknown id fails here with the sim's reason); empty: "whatever is on the table";
2. the object cloud: the latest ``/object/cloud`` (sensor-data QoS) -- after a spawn the first
   one rendered at least ``settle_after_spawn_s`` after it, else one no older than
   ``cloud_max_age_s``; checked (x y z finite, ``min_points``);
3. methods that start from keypoints (``ours``, ``ours-uni``, ``ours-joint``):
   ``/affordance/predict``; random-start baselines (``bimangrasp``, ``uni2bim``) skip it;
4. ``/refine/grasps`` (the cloud, the keypoints, method, steps, n_candidates, seed; 0 = the
   refine node's defaults) -> ranked base-frame grasps;
5. ``/ik_filter/filter`` -> the reachable ones with their arm solutions; then ``plan``: the
   best-ranked reachable grasp whose execution plan keeps the arm links off the object's cloud
   (:func:`bidex_arm_ik.execution.select_executable`; the IK filter checks arm-arm and
   arm-table clearance only) is the answer's ``grasp``;
6. ``execute``: the ``/executor/execute_grasp`` action (below) on that grasp.

The response carries ``success``, ``reason`` (empty on success; else ``"<step>: why"``, the
steps named request, spawn, perception, affordance, refine, ik, plan, execute; quoted input at
most 80 characters, the whole reason at most ``MAX_REASON_CHARS``), the
chosen grasp, ``timings`` (seconds per step: spawn, perception, affordance, refine, ik, plan,
then the execution phases pre-grasp, approach, close, lift, hold timed from the action's
feedback, and total) and ``lift_height_m``. A service that is not advertised within
``service_wait_s`` fails the request at once ("refine service /refine/grasps not
available"); one that does not answer within its timeout fails it then ("refine did not answer
within 90 s"); one whose server disappears while the request waits (the node died) fails it
as soon as discovery notices, or as soon as the node's new process shows up (a respawn: a new
``/rosout`` publisher of that node name), whichever comes first. One grasp request at a time:
a second one meanwhile is answered "busy", and so is one while the execution action runs (a
goal sent to it directly); a goal sent directly while a grasp request runs is rejected. The
plan step stops after ``plan_timeout_s``. An execution that outlasts ``execute_timeout_s`` is
cancelled, and the request waits up to ``cancel_wait_s`` for the arms to stop before it
answers; the reason says whether they did.

Action ``/bidex/grasp_action`` (bidex_interfaces/Grasp): the same request and answer as an
action. Feedback as each step starts (``step``; ``detail``: the execution phase; seconds since
the goal came; the steps finished so far). A cancel lands inside every step: the call in
flight is abandoned (a refine job is told to stop on ``/refine/cancel`` with this node's name
and the job's id), an execution is cancelled and the arms stopped; the goal ends cancelled,
the reason ``"<step>: cancelled ..."``. It shares the one-request-at-a-time rule with the
service: a goal meanwhile ends aborted with "busy".

Action ``/executor/execute_grasp`` (bidex_interfaces/ExecuteGrasp): goal = a base-frame
``grasp``, its 36 ``arm_joint_solutions`` (ik_filter's flattened layout), ``lift_height_m`` and
``hold_s`` (0: the parameters; each must be finite and within [0, ``max_lift_height_m``] /
[0, ``max_hold_s``], and the plan must fit in ``execute_timeout_s``, or the goal is aborted at
once with a reason naming the field). ``execute_timeout_s`` bounds every goal, also one sent
straight to the action; a cancel or the timeout is seen within 0.1 s in every phase (each
ramp and the hold are loops of short waits; a stopped ramp is held where the arms are). Builds
the plan from the arms' current joint states
(:func:`bidex_arm_ik.execution.build_plan`), publishes each waypoint as a
``/arm_hand/command`` JointTrajectory (the sim ramps it over ``time_from_start``; with
``controllers_file``, one per arm and hand controller of a rig, under its joint names), waits for
the arms to arrive (``/joint_states``), and judges every phase from where the object is, with
the palms from the arms' forward kinematics. Where the object is comes from ``/object/pose_gt``
(the sim's ground truth) or, without it (a real rig; ``object_tracking``), from
``/object/cloud``: each cloud registered to the first one after the goal
(:class:`bidex_perception.tracking.CloudTracker`), the checks that decide the run (start, end
of lift, hold) on a cloud sensed after them. Feedback:
``phase`` and ``progress`` (0..1 within it) per waypoint. Result: success (object lifted
>= ``success_lift_m`` and still held after the hold), reason, lift height. Durations are wall
seconds: the sim node runs in real time (it falls behind, never ahead, on a loaded machine).

After every grasp request ``/bidex/markers`` (visualization_msgs/MarkerArray, reliable,
transient local) shows it in RViz (:func:`bidex_common.ros_msgs.grasp_markers`: the chosen
grasp's palms, the keypoints, the refined candidates), in ``base_frame`` ("base": the robot's
base, what a URDF would call ``base_link``; every message of the graph is in it).

Callback groups: the grasp service and every client in a Reentrant group (the request handler
is a coroutine that ``await``s its calls with timeouts: it never blocks a thread or spins),
the action server in its own MutuallyExclusive group (one execution at a time; its callback
blocks while the robot moves), the subscriptions in another; a MultiThreadedExecutor with
``executor_threads`` threads serves them.

Prints ``BIDEX_READY executor`` once set up (the launcher waits for it).
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
import time
from collections.abc import Callable

import numpy as np
from action_msgs.msg import GoalStatus
from bidex_interfaces.action import ExecuteGrasp
from bidex_interfaces.action import Grasp as GraspAction
from bidex_interfaces.msg import PhaseTiming
from bidex_interfaces.srv import (
    FilterReachable,
    GraspRequest,
    PredictAffordance,
    RefineGrasps,
    SpawnObject,
)
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PoseStamped
from rclpy.action import ActionClient, ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from rclpy.task import Future
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import String
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from visualization_msgs.msg import MarkerArray

from bidex.paths import repo_path
from bidex.pipeline import (
    Executed,
    GraspRequestSpec,
    Perceived,
    PipelineConfig,
    Ranked,
    Reachable,
    RequestError,
    RequestLimits,
    StageFailure,
    Stages,
    check_request,
    plan_executable,
    run_pipeline,
)
from bidex.pipeline import served_methods as _served_methods
from bidex_affordance.defaults import DEFAULT_SELECTION, DEFAULT_TEMPERATURE
from bidex_arm_ik.execution import (
    PHASES,
    WAIT_STEP_S,
    ExecutionConfig,
    GoalLimits,
    PlanError,
    build_plan,
    config_for_goal,
    run_plan,
)
from bidex_arm_ik.ik import homogeneous
from bidex_arm_ik.reachability import (
    SOLUTION_SIZE,
    ReachabilityChecker,
    flatten_solutions,
    unflatten_solutions,
)
from bidex_common import names
from bidex_common.arm import SIDES
from bidex_common.controllers import arm_joints, hand_joints, load_controllers
from bidex_common.ros_msgs import (
    GraspError,
    PointCloudError,
    cloud_to_numpy,
    grasp_markers,
    keypoints_to_points,
    msg_to_grasp,
    msgs_to_grasps,
    points_to_keypoints,
    stamp_to_s,
)
from bidex_common.ros_node import ManagedNode, declare_parameters, exit_process, spin_node
from bidex_common.text import clip
from bidex_perception.tracking import CloudTracker, TrackingError

NODE_NAME = "executor"
READY_LINE = f"BIDEX_READY {NODE_NAME}"
#: the model's joint names (the sim's /joint_states; a rig's are mapped by controllers_file)
ARM_JOINTS = {s: arm_joints(s) for s in SIDES}
HAND_JOINTS = {s: hand_joints(s) for s in SIDES}
#: methods the graph serves, and which of them start from affordance keypoints
SERVED_METHODS = _served_methods()

_EXEC_DEFAULTS = ExecutionConfig()
_EXEC_TEXT = {
    "pregrasp_s": "pre-grasp phase duration [s]",
    "approach_s": "approach phase duration [s]",
    "close_s": "finger closing duration [s]",
    "lift_s": "lift duration [s]",
    "hold_s": "hold duration [s] (a goal's hold_s > 0 overrides it)",
    "settle_s": "extra wait for the servos after each waypoint [s]",
    "lift_height_m": "lift height [m] (a goal's lift_height_m > 0 overrides it)",
    "lift_waypoints": "IK waypoints of the lift",
    "via_height_m": "via point above the pre-grasp poses [m] (0 = none)",
    "cartesian_transfer": "reach the via point on straight Cartesian palm lines",
    "line_step_m": "Cartesian line step [m]",
    "line_step_rad": "Cartesian line rotation step [rad]",
    "max_step_jump_rad": "largest joint change between line waypoints [rad]",
    "max_joint_speed_rad_s": "no arm joint commanded faster than this [rad/s]",
    "open_rad": "pre-shape: flexion joints opened this much from the grasp [rad]",
    "squeeze_rad": "close: flexion joints this much past the grasp [rad]",
    "palm_squeeze_m": "close: palms pressed this much further along their normals [m]",
    "success_lift_m": "success: the object at least this high above its start [m]",
    "max_slip_m": "success: object motion relative to the palms during the hold below [m]",
    "max_push_m": "failure: the object moved more than this before the fingers closed [m]",
    "max_arm_error_rad": "failure: an arm this far from its target after a phase [rad]",
    "max_approach_error_rad": "failure: an arm this far from its grasp target after the "
                              "approach (held up by the object, which did not move) [rad]",
    "arm_object_margin_m": "planning: arm links at least this far from the object cloud [m]",
    "finger_table_margin_m": "planning: prefer grasps whose fingers stay this far above the "
                             "table on the way to the grasp [m]",
}  # fmt: skip
PARAMETERS: dict[str, tuple[object, str]] = {
    "default_method": ("ours", "method when a request names none"),
    "spawn_timeout_s": (60.0, "/sim/spawn_object must answer within this [s]"),
    "settle_after_spawn_s": (0.5, "after a spawn, use clouds rendered this much later [s]"),
    "cloud_timeout_s": (30.0, "wait this long for a fresh /object/cloud [s]"),
    "cloud_max_age_s": (2.0, "without a spawn, the latest cloud may be this old [s]"),
    "min_points": (128, "clouds with fewer points fail the request"),
    "affordance_timeout_s": (30.0, "/affordance/predict must answer within this [s]"),
    "affordance_selection": (DEFAULT_SELECTION, "keypoint selection: argmax or sample"),
    "affordance_temperature": (DEFAULT_TEMPERATURE, "softmax temperature of 'sample'"),
    "affordance_pairs": (16, "keypoint pairs asked of the affordance node when the request's "
                         "n_candidates is <= 0 (else one pair per candidate); refine cycles "
                         "them over its candidates"),
    "affordance_max_pairs": (64, "never ask for more pairs than this (the affordance node's "
                             "max_pairs): refine cycles them over more candidates"),
    "refine_timeout_s": (130.0, "/refine/grasps must answer within this [s]; longer than the "
                         "refine node's own request_timeout_s (120), so its reason comes back"),
    "ik_timeout_s": (30.0, "/ik_filter/filter must answer within this [s]"),
    "plan_timeout_s": (30.0, "the plan step stops looking for an executable grasp after this "
                       "[s]"),
    "execute_timeout_s": (120.0, "the execution action must finish within this [s], whether "
                          "its goal came from a grasp request or straight to the action"),
    "max_hold_s": (30.0, "an execution goal's hold_s may be at most this [s]"),
    "max_lift_height_m": (0.4, "an execution goal's lift_height_m may be at most this [m]"),
    "max_steps": (20000, "grasp requests with more optimiser steps are refused at once (the "
                  "refine node's max_steps)"),
    "max_candidates": (256, "grasp requests with more candidates are refused at once (the "
                       "refine node's max_candidates)"),
    "max_object_id_chars": (256, "grasp requests with a longer object_id are refused"),
    "cancel_wait_s": (15.0, "after an execute timeout, wait this long for the cancelled "
                      "execution to stop the arms [s]"),
    "service_wait_s": (5.0, "a service not advertised within this is 'not available' [s]"),
    "server_gone_s": (3.0, "a server unseen this long during a call has died [s]"),
    "joint_state_timeout_s": (5.0, "execution needs /joint_states and /object/pose_gt this "
                              "fresh [s]"),
    "arrive_tol_rad": (0.02, "an arm has arrived when within this of its target [rad]"),
    "arrive_slack_s": (3.0, "extra wall time to arrive when the sim runs behind [s]"),
    "arrive_stall_s": (0.5, "an arm within max_arm_error_rad of its target that has not "
                       "closed in for this long has arrived as far as it goes [s]"),
    "executor_threads": (3, "MultiThreadedExecutor threads (one blocks while the robot "
                         "moves; more cost CPU while idle)"),
    "base_frame": ("base", "frame of clouds, grasps and poses"),
    "controllers_file": ("", "YAML of the rig's trajectory controllers (topic, joints and the "
                             "rig's joint names per arm/hand controller; see "
                             "bidex_common/controllers.py); '' = every joint on "
                             "arm_hand/command under the model's names"),
    "object_tracking": ("auto", "how the execution checks see the object: 'pose_gt' (the "
                        "sim's /object/pose_gt), 'cloud' (/object/cloud registered to the "
                        "first one: a rig without ground truth), 'auto' (pose_gt while it is "
                        "published, else cloud)"),
    "cloud_track_wait_s": (3.0, "object_tracking cloud: a check waits this long for a cloud "
                           "sensed after it [s]"),
    **{f.name: (getattr(_EXEC_DEFAULTS, f.name), _EXEC_TEXT[f.name])
       for f in dataclasses.fields(ExecutionConfig)},
}  # fmt: skip

#: allowed ranges (in the parameters' descriptors; a value outside fails the start)
RANGES: dict[str, tuple[float, float]] = {
    **{name: (0.1, 3600.0) for name in (
        "spawn_timeout_s", "cloud_timeout_s", "affordance_timeout_s", "refine_timeout_s",
        "ik_timeout_s", "plan_timeout_s", "execute_timeout_s", "cancel_wait_s",
        "service_wait_s", "server_gone_s", "joint_state_timeout_s")},
    "settle_after_spawn_s": (0.0, 60.0),
    "cloud_max_age_s": (0.0, 60.0),
    "cloud_track_wait_s": (0.1, 60.0),
    "max_hold_s": (0.1, 600.0),
    "max_lift_height_m": (0.01, 2.0),
    "max_steps": (1, 1_000_000),
    "max_candidates": (1, 4096),
    "max_object_id_chars": (1, 4096),
    "executor_threads": (2, 64),
    "affordance_pairs": (1, 4096),
    "affordance_max_pairs": (1, 4096),
    "min_points": (1, 10_000_000),
}
RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)  # fmt: skip
#: how often a waiting request looks at its futures [s]: timeouts are seconds, and every
#: wake-up of rclpy's Python executor costs CPU the refine node needs (a 50 ms poll made this
#: node burn ~16 CPU-s during one 50 s request on 2 cores)
POLL_S = 0.2
#: the refine job is told to stop this much before the executor stops waiting for it [s]
REFINE_MARGIN_S = 5.0
#: the execution action stops a goal this long after execute_timeout_s [s]
ACTION_GRACE_S = 1.0
#: a response's reason, whatever it quotes, is at most this long
MAX_REASON_CHARS = 1000


class StepFailure(StageFailure):
    """A grasp request step that failed (the message is the response's reason)."""


class Cancelled(StepFailure):
    """The requester cancelled the grasp request (an action goal's cancel)."""


def _duration(seconds: float) -> Duration:
    sec = int(math.floor(seconds))
    return Duration(sec=sec, nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


class RosRobot:
    """:class:`bidex_arm_ik.execution.Robot` over the sim node's topics."""

    def __init__(self, node: ExecutorNode, should_stop=None,
                 tracker: CloudTracker | None = None) -> None:  # fmt: skip
        """``tracker``: see the object in the cloud (None: ``/object/pose_gt``)."""
        self.node = node
        self.should_stop = should_stop or (lambda: False)
        self.tracker = tracker
        self._tracked: tuple[float, np.ndarray] | None = None  # (cloud received at, position)

    def _sleep(self, seconds: float) -> bool:
        """Sleep ``seconds`` in short steps; False (at once) when asked to stop."""
        end = time.monotonic() + seconds
        while True:
            if self.should_stop():
                return False
            left = end - time.monotonic()
            if left <= 0:
                return True
            time.sleep(min(WAIT_STEP_S, left))

    def move(self, arms, hands, duration_s: float, settle_s: float) -> None:
        node = self.node
        names: list[str] = []
        values: list[float] = []
        for side, q in (arms or {}).items():
            names += ARM_JOINTS[side]
            values += [float(v) for v in q]
        for side, q in (hands or {}).items():
            names += HAND_JOINTS[side]
            values += [float(v) for v in q]
        node.command(names, values, duration_s)
        if not self._sleep(duration_s):
            self.hold_still()
            return
        if not arms:
            self._sleep(settle_s)
            return
        deadline = time.monotonic() + settle_s + float(node.p["arrive_slack_s"]) + duration_s
        tol = float(node.p["arrive_tol_rad"])
        # An arm pressing the object on purpose (the palms' squeeze, and the lift on that line)
        # or held up by it at the end of the approach stops short of its target and stays
        # there: near it and no longer closing in, it is as far as it goes. Farther off it may
        # still be running behind, and waits.
        near = max(float(node.p["max_arm_error_rad"]), float(node.p["max_approach_error_rad"]))
        stall_s, stall_rad = float(node.p["arrive_stall_s"]), 0.1 * tol
        mark = None
        while time.monotonic() < deadline and not self.should_stop():
            err = max(float(np.abs(self.arm_q(s) - np.asarray(q)).max()) for s, q in arms.items())
            if err < tol:
                break
            now = time.monotonic()
            if mark is None or err < mark[1] - stall_rad:
                mark = (now, err)
            elif err < near and now - mark[0] >= stall_s:
                break
            time.sleep(0.02)

    def hold_still(self) -> None:
        """Stop a ramp in progress: command the arms where they are now (a cancel must not
        leave them running on to the old target)."""
        try:
            here = {s: self.arm_q(s) for s in SIDES}
        except StepFailure:
            return
        names: list[str] = []
        values: list[float] = []
        for side, q in here.items():
            names += ARM_JOINTS[side]
            values += [float(v) for v in q]
        self.node.command(names, values, 0.0)

    def wait(self, seconds: float) -> None:
        self._sleep(seconds)

    def object_position(self, fresh: bool = False) -> np.ndarray:
        if self.tracker is None:
            return self.node.latest_pose()
        cloud, at = self.node.cloud_after(self.node.now_s() if fresh else -math.inf,
                                          self.should_stop)  # fmt: skip
        if self._tracked is not None and self._tracked[0] == at:
            return self._tracked[1].copy()
        try:
            points, _ = cloud_to_numpy(cloud, min_points=10)
            pos = self.tracker.position(points)
        except (PointCloudError, TrackingError) as exc:
            raise StepFailure(f"cannot follow the object in /object/cloud: {exc}") from exc
        self._tracked = (at, pos)
        return pos.copy()

    def arm_q(self, side: str) -> np.ndarray:
        return self.node.latest_joints(ARM_JOINTS[side])

    def palm_positions(self) -> dict[str, np.ndarray]:
        c = self.node.checker
        out = {}
        for side in SIDES:
            pos, rot = c.ik.fk(self.arm_q(side))
            out[side] = (c.base[side] @ homogeneous(pos, rot) @ c.mount[side])[:3, 3]
        return out


class RosScene:
    """:class:`bidex.pipeline.Scene` over ``/sim/spawn_object`` and ``/object/cloud``."""

    def __init__(self, node: ExecutorNode) -> None:
        self.node = node
        # without a spawn, the latest cloud may be cloud_max_age_s old
        self.newer_than = node.now_s() - float(node.p["cloud_max_age_s"])

    async def spawn(self, object_id: str, extent: float) -> None:
        n = self.node
        r = await n._call(n.cli_spawn, SpawnObject.Request(object_id=object_id, extent=extent),
                          float(n.p["spawn_timeout_s"]), "spawn")  # fmt: skip
        if not r.success:
            raise StepFailure(clip(r.reason, 400))
        self.newer_than = n.now_s() + float(n.p["settle_after_spawn_s"])

    async def perceive(self, spawned: bool) -> Perceived:
        n, p = self.node, self.node.p
        deadline = time.monotonic() + float(p["cloud_timeout_s"])
        while True:
            with n._state_lock:
                cloud, stamp = n._cloud, n._cloud_stamp
            if cloud is not None and stamp > self.newer_than:
                break
            if n.request_cancelled():
                raise Cancelled("cancelled while waiting for a cloud")
            if time.monotonic() >= deadline:
                what = "after the spawn" if spawned else f"of the last {p['cloud_max_age_s']} s"
                said = n._perception_status
                why = (f"the perception node says: {clip(said, 300)}" if said
                       else "no word from the perception node: is it up?")  # fmt: skip
                raise StepFailure(f"no /object/cloud {what} within {p['cloud_timeout_s']} s "
                                  f"({why})")  # fmt: skip
            await n._sleep(POLL_S)
        if cloud.header.frame_id != n.base_frame:
            raise StepFailure(f"cloud in frame {clip(cloud.header.frame_id)!r}, not "
                              f"{n.base_frame!r}")  # fmt: skip
        try:
            points, normals = cloud_to_numpy(cloud, min_points=int(p["min_points"]))
        except PointCloudError as exc:
            raise StepFailure(f"bad object cloud: {exc}") from exc
        return Perceived(points, normals, source=cloud)


class RosAffordance:
    """:class:`bidex.pipeline.Affordance` over ``/affordance/predict``."""

    def __init__(self, node: ExecutorNode) -> None:
        self.node = node

    async def keypoints(self, cloud: Perceived, n_pairs: int, seed: int):
        n, p = self.node, self.node.p
        a = await n._call(
            n.cli_affordance,
            PredictAffordance.Request(cloud=cloud.source, selection=str(p["affordance_selection"]),
                                      temperature=float(p["affordance_temperature"]), seed=seed,
                                      num_pairs=n_pairs),
            float(p["affordance_timeout_s"]), "affordance")  # fmt: skip
        if not a.success:
            raise StepFailure(clip(a.reason, 400))
        first = list(a.result.first_keypoints) or [a.result.first_keypoint]
        second = list(a.result.second_keypoints) or [a.result.second_keypoint]
        return points_to_keypoints(first), points_to_keypoints(second)


class RosRefiner:
    """:class:`bidex.pipeline.Refiner` over ``/refine/grasps``; the job stops when this
    request stops waiting for it (``timeout_s``, a little less than ours, so that its reason
    comes back) or when this node goes away (``requester``)."""

    def __init__(self, node: ExecutorNode) -> None:
        self.node = node

    async def refine(self, cloud: Perceived, first, second, spec) -> Ranked:
        n = self.node
        wait = float(n.p["refine_timeout_s"])
        rq = RefineGrasps.Request(cloud=cloud.source, first_keypoints=keypoints_to_points(first),
                                  second_keypoints=keypoints_to_points(second),
                                  method=spec.method, steps=spec.steps,
                                  n_candidates=spec.n_candidates, seed=spec.seed,
                                  timeout_s=max(1.0, wait - REFINE_MARGIN_S),
                                  requester=n.get_fully_qualified_name(),
                                  job_id=n.next_job_id())  # fmt: skip
        r = await n._call(n.cli_refine, rq, wait, "refine", cancel_key=f"{rq.requester} "
                          f"{rq.job_id}")  # fmt: skip
        if not r.success:
            raise StepFailure(clip(r.reason, 400))
        if not r.grasps:
            raise StepFailure("answered success with no grasps")
        try:
            grasps = msgs_to_grasps(list(r.grasps))
        except (GraspError, ValueError) as exc:
            raise StepFailure(f"malformed answer: {exc}") from exc
        return Ranked(grasps, np.array([g.energy for g in r.grasps], dtype=float),
                      source=list(r.grasps))  # fmt: skip


class RosReachability:
    """:class:`bidex.pipeline.ReachabilityFilter` over ``/ik_filter/filter``."""

    def __init__(self, node: ExecutorNode) -> None:
        self.node = node

    async def filter(self, ranked: Ranked) -> Reachable:
        n = self.node
        f = await n._call(n.cli_ik, FilterReachable.Request(grasps=ranked.source),
                          float(n.p["ik_timeout_s"]), "ik_filter")  # fmt: skip
        if not f.success or not f.reachable:
            raise StepFailure(clip(f.reason, 400) or "no reachable grasp")
        try:
            grasps = msgs_to_grasps(list(f.reachable))
            sols = unflatten_solutions(list(f.arm_joint_solutions))
        except (GraspError, ValueError) as exc:
            raise StepFailure(f"malformed ik_filter answer: {exc}") from exc
        if len(sols) != len(grasps):
            raise StepFailure(f"ik_filter answered {len(grasps)} reachable grasps but "
                              f"{len(sols)} arm solutions")  # fmt: skip
        return Reachable(grasps, sols, None, source=list(f.reachable))


class RosExecution:
    """:class:`bidex.pipeline.Execution`: plans from the arms' joint states, runs the
    execution action."""

    def __init__(self, node: ExecutorNode) -> None:
        self.node = node

    def plan(self, reachable: Reachable, points: np.ndarray, config: PipelineConfig):
        n = self.node
        try:
            start = {s: n.latest_joints(ARM_JOINTS[s]) for s in SIDES}
        except StepFailure:
            start = None  # no joint states (yet): plan from home
        with n._ik_lock:  # the plans' IK (one Pinocchio data) in two threads
            return plan_executable(reachable, points, config, start)

    async def execute(self, reachable: Reachable, k: int, plan) -> Executed:
        flat = flatten_solutions([reachable.solutions[k]]).tolist()
        result, phase_s = await self.node.execute_goal(reachable.source[k], flat)
        return Executed(bool(result.success), str(result.reason),
                        float(result.lift_height_m), phase_s)  # fmt: skip


class ExecutorNode(ManagedNode):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.p = p = declare_parameters(self, PARAMETERS, RANGES)
        self.exec_config = ExecutionConfig(**{
            f.name: type(getattr(_EXEC_DEFAULTS, f.name))(p[f.name])
            for f in dataclasses.fields(ExecutionConfig)})  # fmt: skip
        if str(p["default_method"]) not in SERVED_METHODS:
            raise ValueError(f"default_method {p['default_method']!r} is not served; "
                             f"choose one of {', '.join(SERVED_METHODS)}")  # fmt: skip
        if int(p["executor_threads"]) < 2:  # the blocking action callback needs a second one
            raise ValueError(f"executor_threads must be >= 2, got {p['executor_threads']}: "
                             "with one, the thread a moving robot blocks is the only one, and "
                             "no timeout could fire")  # fmt: skip
        self.base_frame = str(p["base_frame"])
        path = str(p["controllers_file"])
        self.controllers = load_controllers(repo_path(path) if path else None)
        if str(p["object_tracking"]) not in ("auto", "pose_gt", "cloud"):
            raise ValueError(f"object_tracking must be auto, pose_gt or cloud, got "
                             f"{p['object_tracking']!r}")  # fmt: skip
        self.goal_limits = GoalLimits(max_hold_s=float(p["max_hold_s"]),
                                      max_lift_height_m=float(p["max_lift_height_m"]))
        self.request_limits = RequestLimits(max_steps=int(p["max_steps"]),
                                            max_candidates=int(p["max_candidates"]),
                                            max_object_id_chars=int(p["max_object_id_chars"]))
        if not 0 < float(p["execute_timeout_s"]) < math.inf:
            raise ValueError(f"execute_timeout_s must be finite and > 0, got "
                             f"{p['execute_timeout_s']}")  # fmt: skip
        self.checker = ReachabilityChecker()  # IK for the plan's waypoints and palm FK
        self.pipeline_config = PipelineConfig(
            affordance_pairs=int(p["affordance_pairs"]),
            affordance_max_pairs=int(p["affordance_max_pairs"]),
            plan_timeout_s=float(p["plan_timeout_s"]), execution=self.exec_config)
        self._state_lock = threading.Lock()
        self._joints: dict[str, float] = {}
        self._joints_at = 0.0
        self._pose: np.ndarray | None = None
        self._pose_at = 0.0
        self._cloud: PointCloud2 | None = None
        self._cloud_stamp = -math.inf
        self._cloud_at = -math.inf
        self._busy = threading.Lock()  # one grasp request at a time
        self._ik_lock = threading.Lock()  # the plans' IK (one Pinocchio data) in two threads
        # the execution action: one goal at a time, and none beside a grasp request's other
        # steps (a spawn or a cloud while the arms move); _goal_active is set when a goal is
        # accepted and cleared before its result goes out
        self._goal_lock = threading.Lock()
        self._goal_active = False
        self._own_goal = False  # the running grasp request is sending its own goal
        self.served = 0
        self._jobs_sent = 0
        # the running grasp request's hooks (one request at a time): whether its requester
        # has cancelled it, and who hears of each execution phase as it starts
        self.request_cancelled: Callable[[], bool] = _never
        self._on_execution_phase: Callable[[str], None] = _ignore

        calls = ReentrantCallbackGroup()
        io = MutuallyExclusiveCallbackGroup()
        motion = MutuallyExclusiveCallbackGroup()
        self.calls = calls
        self.create_subscription(JointState, names.JOINT_STATES, self._on_joints, RELIABLE,
                                 callback_group=io)  # fmt: skip
        self.create_subscription(PoseStamped, names.OBJECT_POSE_GT, self._on_pose, RELIABLE,
                                 callback_group=io)  # fmt: skip
        self.create_subscription(PointCloud2, names.OBJECT_CLOUD, self._on_cloud,
                                 qos_profile_sensor_data, callback_group=io)  # fmt: skip
        self._perception_status = ""  # the perception node's last word (/perception/status)
        self.create_subscription(String, names.PERCEPTION_STATUS, self._on_perception_status,
                                 LATCHED, callback_group=io)  # fmt: skip
        # one JointTrajectory publisher per controller of the rig (the sim: one for all)
        self.pub_cmd = {c.topic: self.create_publisher(JointTrajectory, c.topic, RELIABLE)
                        for c in self.controllers.controllers}  # fmt: skip
        # RViz: the last request's chosen grasp, keypoints and candidates (latched)
        self.pub_markers = self.create_publisher(MarkerArray, names.MARKERS, LATCHED)
        self.cli_spawn = self.create_client(SpawnObject, names.SPAWN_OBJECT, callback_group=calls)
        self.cli_affordance = self.create_client(PredictAffordance, names.PREDICT_AFFORDANCE,
                                                 callback_group=calls)  # fmt: skip
        self.cli_refine = self.create_client(RefineGrasps, names.REFINE_GRASPS,
                                             callback_group=calls)  # fmt: skip
        # a cancelled request's refine job stops at once instead of at its timeout
        self.pub_refine_cancel = self.create_publisher(String, names.REFINE_CANCEL, RELIABLE)
        self.cli_ik = self.create_client(FilterReachable, names.FILTER_REACHABLE,
                                         callback_group=calls)  # fmt: skip
        self.action_server = ActionServer(
            self, ExecuteGrasp, names.EXECUTE_GRASP, self._execute,
            goal_callback=self._on_goal, cancel_callback=lambda _: CancelResponse.ACCEPT,
            callback_group=motion,
        )  # fmt: skip
        self.action_client = ActionClient(self, ExecuteGrasp, names.EXECUTE_GRASP,
                                          callback_group=calls)  # fmt: skip
        self._sleep_lock = threading.Lock()
        self._sleepers: list[tuple[float, Future]] = []
        # the awaiting coroutines' clock: steady, so no ROS time source (use_sim_time without
        # a /clock publisher, a clock jump) can freeze or cut short a request's waits
        self.create_timer(POLL_S / 2, self._tick, callback_group=MutuallyExclusiveCallbackGroup(),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))  # fmt: skip
        self.create_service(GraspRequest, names.GRASP, self._on_grasp, callback_group=calls)
        self.grasp_action = ActionServer(
            self, GraspAction, names.GRASP_ACTION, self._on_grasp_goal,
            cancel_callback=lambda _: CancelResponse.ACCEPT, callback_group=calls,
        )  # fmt: skip

    # ------------------------------------------------------------------ state
    def _on_perception_status(self, msg: String) -> None:
        self._perception_status = msg.data

    def command(self, joint_names: list[str], positions: list[float], duration_s: float) -> None:
        """Send one timed trajectory point for model joints ``joint_names``: split by
        controller, in each controller's joint order and under the rig's joint names."""
        stamp = self.get_clock().now().to_msg()
        for ctrl, idx in self.controllers.split(joint_names):
            point = JointTrajectoryPoint(positions=[positions[i] for i in idx],
                                         time_from_start=_duration(duration_s))
            msg = JointTrajectory(joint_names=self.controllers.to_rig(joint_names[i] for i in idx),
                                  points=[point])  # fmt: skip
            msg.header.frame_id = self.base_frame
            msg.header.stamp = stamp
            self.pub_cmd[ctrl.topic].publish(msg)

    def _on_joints(self, msg: JointState) -> None:
        names = self.controllers.to_model(msg.name)
        with self._state_lock:
            self._joints.update(zip(names, msg.position, strict=False))
            self._joints_at = time.monotonic()

    def _on_pose(self, msg: PoseStamped) -> None:
        p = msg.pose.position
        with self._state_lock:
            self._pose = np.array([p.x, p.y, p.z])
            self._pose_at = time.monotonic()

    def _on_cloud(self, msg: PointCloud2) -> None:
        with self._state_lock:
            self._cloud, self._cloud_stamp = msg, stamp_to_s(msg.header.stamp)
            self._cloud_at = time.monotonic()

    def cloud_after(self, since: float, should_stop=None) -> tuple[PointCloud2, float]:
        """The last /object/cloud sensed after ``since`` (its stamp, ROS time: the camera
        frame's capture, not the cloud's arrival, which comes a processing time later) and
        when it came (time.monotonic), waiting ``cloud_track_wait_s`` for one."""
        wait = float(self.p["cloud_track_wait_s"])
        t0 = time.monotonic()
        while True:
            with self._state_lock:
                cloud, stamp, at = self._cloud, self._cloud_stamp, self._cloud_at
            if cloud is not None and stamp > since:
                return cloud, at
            if time.monotonic() - t0 > wait or (should_stop is not None and should_stop()):
                raise StepFailure(f"no fresh /object/cloud within {wait:g} s to see the object "
                                  "(object_tracking: cloud)")  # fmt: skip
            time.sleep(0.02)

    def _fresh(self, at: float, what: str) -> None:
        age = time.monotonic() - at
        if age > float(self.p["joint_state_timeout_s"]):
            raise StepFailure(f"no {what} for {age:.1f} s (is the sim node running?)")

    def latest_joints(self, names) -> np.ndarray:
        with self._state_lock:
            self._fresh(self._joints_at, "/joint_states")
            try:
                return np.array([self._joints[n] for n in names])
            except KeyError as exc:
                raise StepFailure(f"/joint_states lacks joint {exc}") from None

    def wait_fresh_state(self, since: float, need_pose: bool = True) -> None:
        """Wait (at most ``joint_state_timeout_s``) for a ``/joint_states`` and (``need_pose``)
        an ``/object/pose_gt`` message received after ``since`` (time.monotonic)."""
        limit = float(self.p["joint_state_timeout_s"])
        while True:
            with self._state_lock:
                joints, pose = self._joints_at, self._pose_at if self._pose is not None else 0.0
            if joints > since and (pose > since or not need_pose):
                return
            if time.monotonic() - since > limit:
                what = "/object/pose_gt" if joints > since else "/joint_states"
                raise StepFailure(f"no {what} within {limit:g} s of the goal (is the sim node "
                                  "running, with an object?)")  # fmt: skip
            time.sleep(0.02)

    def latest_pose(self) -> np.ndarray:
        with self._state_lock:
            if self._pose is None:
                raise StepFailure("no /object/pose_gt received (is there an object?)")
            self._fresh(self._pose_at, "/object/pose_gt")
            return self._pose.copy()

    def now_s(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def object_tracking(self) -> str:
        """How this execution sees the object: "pose_gt" or "cloud" (``object_tracking``;
        "auto": pose_gt while it is being published)."""
        mode = str(self.p["object_tracking"])
        if mode != "auto":
            return mode
        with self._state_lock:
            live = self._pose is not None and \
                time.monotonic() - self._pose_at <= float(self.p["joint_state_timeout_s"])
        return "pose_gt" if live else "cloud"

    def next_job_id(self) -> str:
        """An id for a refine job, unique across this node's processes."""
        self._jobs_sent += 1
        return f"{os.getpid()}-{self._jobs_sent}"

    # ------------------------------------------------------------------ awaiting
    def _sleep(self, seconds: float) -> Future:
        """A future done after about ``seconds`` (``await node._sleep(0.1)``), completed by
        one shared tick timer at 2 / ``POLL_S`` (timers created and destroyed per sleep race
        with the executor's wait set)."""
        fut = Future()
        with self._sleep_lock:
            self._sleepers.append((time.monotonic() + seconds, fut))
        return fut

    def _tick(self) -> None:
        now = time.monotonic()
        with self._sleep_lock:
            due = [f for t, f in self._sleepers if t <= now]
            self._sleepers = [(t, f) for t, f in self._sleepers if t > now]
        for f in due:
            if not f.done():
                f.set_result(None)

    async def _wait_service(self, client, label: str) -> None:
        deadline = time.monotonic() + float(self.p["service_wait_s"])
        while not client.service_is_ready():
            if time.monotonic() >= deadline:
                raise StepFailure(f"service {client.service_name} not available "
                                  f"(not advertised within {self.p['service_wait_s']} s)")
            await self._sleep(0.1)

    async def _call(self, client, request, timeout: float, label: str, cancel_key: str = ""):
        """``client``'s response to ``request``, awaited with a timeout; StepFailure when the
        service is not there, does not answer in time, or its server disappears meanwhile."""
        await self._wait_service(client, label)
        self.get_logger().info(f"grasp request: calling {label} ({client.service_name}, timeout "
                               f"{timeout:.0f} s)")  # fmt: skip
        server = self._server_node(client.service_name)
        known = self._rosout_gids(server)
        fut = client.call_async(request)
        t0 = time.monotonic()
        deadline = t0 + timeout
        gone_since = None
        next_check = t0 + 0.5
        while not fut.done():
            now = time.monotonic()
            if self.request_cancelled():
                client.remove_pending_request(fut)
                if cancel_key:  # the job would run on to its timeout
                    self.pub_refine_cancel.publish(String(data=cancel_key))
                    raise Cancelled(f"cancelled after {now - t0:.1f} s (the job was told to "
                                    "stop)")  # fmt: skip
                raise Cancelled(f"cancelled after {now - t0:.1f} s")
            if now >= deadline:
                client.remove_pending_request(fut)
                raise StepFailure(f"{label} did not answer within {timeout:.0f} s (the job "
                                  "was told to stop)")
            if server and now >= next_check:
                next_check = now + 0.5
                if self._rosout_gids(server) - known:
                    client.remove_pending_request(fut)
                    who = f"{server[1].rstrip('/')}/{server[0]}"
                    raise StepFailure(f"{label} restarted during the request (node {who!r} "
                                      f"came back as a new process: the old one died) after "
                                      f"{now - t0:.0f} s")  # fmt: skip
            if client.service_is_ready():
                gone_since = None
            elif gone_since is None:
                gone_since = now
            elif now - gone_since > float(self.p["server_gone_s"]):
                client.remove_pending_request(fut)
                raise StepFailure(f"{label} service {client.service_name} went away during the "
                                  f"request (the node died?) after {now - deadline + timeout:.0f}"
                                  " s")  # fmt: skip
            await self._sleep(POLL_S)
        if fut.exception() is not None:
            raise StepFailure(f"{label} call failed: {fut.exception()}")
        return fut.result()

    def _server_node(self, srv_name: str) -> tuple[str, str] | None:
        """(name, namespace) of the node that offers ``srv_name`` (a resolved name) now (None
        when none or several)."""
        found = []
        for name, ns in self.get_node_names_and_namespaces():
            if (name, ns) == (self.get_name(), self.get_namespace()):
                continue
            try:
                services = self.get_service_names_and_types_by_node(name, ns)
            except Exception:  # noqa: BLE001 - a node that left meanwhile
                continue
            if any(s == srv_name for s, _ in services):
                found.append((name, ns))
        return found[0] if len(set(found)) == 1 else None

    def _rosout_gids(self, node: tuple[str, str] | None) -> set[tuple[int, ...]]:
        """Endpoint ids of the /rosout publishers of ``node`` (name, namespace): a new one
        means a new process of that node (a respawn), long before discovery drops the dead
        one's endpoints."""
        if not node:
            return set()
        return {tuple(i.endpoint_gid) for i in self.get_publishers_info_by_topic("/rosout")
                if (i.node_name, i.node_namespace) == node}  # fmt: skip

    async def _await_future(self, fut: Future, deadline: float, what: str,
                            cancellable: bool = False):  # fmt: skip
        while not fut.done():
            if cancellable and self.request_cancelled():
                raise Cancelled("cancelled")
            if time.monotonic() >= deadline:
                raise StepFailure(f"{what} within {self.p['execute_timeout_s']} s")
            await self._sleep(POLL_S)
        if fut.exception() is not None:
            raise StepFailure(f"{what}: {fut.exception()}")
        return fut.result()

    # ------------------------------------------------------------------ the grasp request
    async def _on_grasp(self, req, resp):
        await self._serve(req, resp)
        return resp

    async def _on_grasp_goal(self, goal_handle):
        """The grasp action: the service's request, with feedback as each step (and each
        execution phase) starts, and cancel inside every step."""
        result = GraspAction.Result()
        t0 = time.monotonic()
        fb = GraspAction.Feedback()
        finished: list[tuple[str, float]] = []

        def send(step: str, detail: str = "") -> None:
            fb.step, fb.detail, fb.elapsed_s = step, detail, time.monotonic() - t0
            fb.finished = [PhaseTiming(phase=n, seconds=float(v)) for n, v in finished]
            goal_handle.publish_feedback(fb)

        def on_stage(step: str, done: list[tuple[str, float]]) -> None:
            finished[:] = done
            send(step)

        cancelled = await self._serve(goal_handle.request, result, on_stage,
                                      lambda: goal_handle.is_cancel_requested,
                                      lambda phase: send("execute", phase))  # fmt: skip
        if cancelled and goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif result.success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return result

    async def _serve(self, req, resp, on_stage=None, cancelled=None,
                     on_execution_phase=None) -> bool:  # fmt: skip
        """Answer one grasp request (the service's or the action's ``req``) into ``resp``;
        True when it ended because ``cancelled()`` turned true."""
        t_all = time.perf_counter()
        timings: list[tuple[str, float]] = []
        if not self.active:
            resp.success, resp.reason = False, self.inactive_reason()
            return False
        if not self._busy.acquire(blocking=False):
            resp.success, resp.reason = False, "busy: another grasp request is running"
            return False
        was_cancelled = False
        self.request_cancelled = cancelled or _never
        self._on_execution_phase = on_execution_phase or _ignore
        try:
            await self._grasp(req, resp, timings, on_stage)
            resp.success, resp.reason = True, ""
        except StepFailure as exc:
            resp.success, resp.reason = False, str(exc)
            was_cancelled = self.request_cancelled()
        except Exception as exc:  # noqa: BLE001 - the node must survive any bad request
            resp.success, resp.reason = False, f"internal error: {type(exc).__name__}: {exc}"
            self.get_logger().error(resp.reason)
        finally:
            self.request_cancelled, self._on_execution_phase = _never, _ignore
            self._busy.release()
        timings.append(("total", time.perf_counter() - t_all))
        resp.timings = [PhaseTiming(phase=n, seconds=float(s)) for n, s in timings]
        self.served += 1
        summary = ", ".join(f"{n} {s:.1f} s" for n, s in timings)
        resp.reason = clip(resp.reason, MAX_REASON_CHARS)  # each echo is bounded; so is all
        text = (f"grasp request {clip(req.object_id) or '(table)'} / "
                f"{clip(req.method) or 'default'}: "
                f"{'success' if resp.success else 'failure: ' + resp.reason} ({summary})")
        # (rclpy forbids one call site logging at two severities)
        if resp.success:
            self.get_logger().info(text)
        else:
            self.get_logger().warning(text)
        return was_cancelled

    async def _grasp(self, req, resp, timings: list, on_stage=None) -> None:
        p = self.p
        try:  # the whole request, before any work (and before "busy": a bad request is bad)
            spec = check_request(
                GraspRequestSpec(object_id=req.object_id, object_extent=req.object_extent,
                                 method=req.method, steps=req.steps,
                                 n_candidates=req.n_candidates, seed=req.seed,
                                 execute=req.execute),
                self.request_limits, str(p["default_method"]), SERVED_METHODS)  # fmt: skip
        except RequestError as exc:
            raise StepFailure(f"request: {exc}") from None
        if self._goal_active:  # an action goal moves the arms (sent directly, or one that
            # outlived its request's cancel): a spawn or a cloud now would meet moving arms
            raise StepFailure("busy: the arms are executing a grasp (the execution action)")
        stages = Stages(RosScene(self), RosAffordance(self), RosRefiner(self),
                        RosReachability(self), RosExecution(self))
        res = await run_pipeline(spec, stages, self.pipeline_config,
                                 log=lambda m: self.get_logger().info(f"grasp request: {m}"),
                                 on_stage=on_stage, cancelled=self.request_cancelled)
        timings.extend(res.timings)
        self.pub_markers.publish(grasp_markers(
            res.grasp, res.candidates, res.first_keypoints, res.second_keypoints,
            self.base_frame, self.get_clock().now().to_msg()))  # fmt: skip
        if res.source is not None:  # the grasp that is reported is the grasp that is executed
            resp.grasp = res.source
        resp.lift_height_m = float(res.lift_height_m)
        if not res.success:
            raise StepFailure(res.reason)

    async def execute_goal(self, grasp_msg, solutions: list[float]):
        """Send the execution action's goal for ``grasp_msg`` and await its result, timed
        out after ``execute_timeout_s`` (then cancelled, waiting ``cancel_wait_s`` for the arms
        to stop): (result, {phase: seconds} from the feedback)."""
        p = self.p
        goal = ExecuteGrasp.Goal(grasp=grasp_msg, arm_joint_solutions=solutions,
                                 lift_height_m=0.0, hold_s=0.0)  # fmt: skip
        starts: dict[str, float] = {}

        def feedback(fb) -> None:
            if fb.feedback.phase not in starts:
                starts[fb.feedback.phase] = time.perf_counter()
                self._on_execution_phase(fb.feedback.phase)

        wait_until = time.monotonic() + float(p["service_wait_s"])
        while not self.action_client.server_is_ready():
            if time.monotonic() >= wait_until:
                raise StepFailure("action /executor/execute_grasp not available")
            await self._sleep(0.1)
        deadline = time.monotonic() + float(p["execute_timeout_s"])
        self._own_goal = True
        sent = self.action_client.send_goal_async(goal, feedback_callback=feedback)
        try:
            handle = await self._await_future(
                sent, deadline, "the action server did not accept the goal")
        except StepFailure:
            # accepted later, it would move the arms after this request has answered
            sent.add_done_callback(_cancel_if_accepted)
            raise
        finally:
            self._own_goal = False
        if not handle.accepted:
            raise StepFailure("goal rejected (another execution is running)")
        result_future = handle.get_result_async()
        try:
            result = await self._await_future(result_future, deadline,
                                              "the execution did not finish", cancellable=True)
        except StepFailure as exc:
            result, how = await self._cancel(handle, result_future)
            if isinstance(exc, Cancelled):
                raise Cancelled(how) from exc
            if result is None or result.status != GoalStatus.STATUS_SUCCEEDED:
                raise StepFailure(f"{exc}; {how}") from exc
            # it finished between the deadline and the cancel: an ordinary result
        end = time.perf_counter()
        seen = [ph for ph in PHASES if ph in starts]
        phase_s = {}
        for k, ph in enumerate(seen):
            phase_s[ph] = (starts[seen[k + 1]] if k + 1 < len(seen) else end) - starts[ph]
        return result.result, phase_s

    async def _cancel(self, handle, result_future: Future):
        """Cancel a running execution and wait (``cancel_wait_s``) until it has stopped, so the
        request is not answered while the arms still move: (its result, or None if it did not
        stop in time; how it ended)."""
        handle.cancel_goal_async()
        wait = float(self.p["cancel_wait_s"])
        stop_by = time.monotonic() + wait
        while not result_future.done() and time.monotonic() < stop_by:
            await self._sleep(POLL_S)
        if not result_future.done() or result_future.exception() is not None:
            return None, (f"cancelled, but it had not stopped {wait:.0f} s later: the arms may "
                          "still be moving (requests are refused until it ends)")
        result = result_future.result()
        reason = result.result.reason
        return result, (f"cancelled; it stopped ({reason})" if reason
                        else "cancelled; it stopped")  # fmt: skip

    # ------------------------------------------------------------------ the action
    def _on_goal(self, goal) -> GoalResponse:
        if not self.active:
            return GoalResponse.REJECT
        with self._goal_lock:
            if self._goal_active:  # one execution at a time
                return GoalResponse.REJECT
            if self._busy.locked() and not self._own_goal:  # a grasp request is spawning,
                return GoalResponse.REJECT  # perceiving or refining: not under moving arms
            self._goal_active = True
            return GoalResponse.ACCEPT

    def _execute(self, goal_handle):
        result = ExecuteGrasp.Result()
        try:
            res = self._run(goal_handle)
            result.success, result.reason = res.success, res.reason
            result.lift_height_m = float(res.lift_height_m)
        except (StepFailure, PlanError, GraspError, ValueError) as exc:
            result.success, result.reason = False, str(exc)
        except Exception as exc:  # noqa: BLE001 - the node must survive any bad goal
            result.success, result.reason = False, f"internal error: {type(exc).__name__}: {exc}"
            self.get_logger().error(result.reason)
        finally:
            with self._goal_lock:  # before the result goes out: a next request is welcome
                self._goal_active = False
        if goal_handle.is_cancel_requested:
            goal_handle.canceled()
        elif result.success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        lift_cm = round(100 * result.lift_height_m, 1) + 0.0  # no "-0.0"
        self.get_logger().info(f"execution: {'success' if result.success else result.reason} "
                               f"(lift {lift_cm:.1f} cm)")  # fmt: skip
        return result

    def _run(self, goal_handle):
        goal = goal_handle.request
        grasp = msg_to_grasp(goal.grasp)
        if grasp.frame != self.base_frame:
            raise PlanError(f"the grasp is in frame {grasp.frame!r}, not {self.base_frame!r}")
        values = np.asarray(goal.arm_joint_solutions, dtype=float)
        if len(values) != SOLUTION_SIZE or not np.isfinite(values).all():
            raise PlanError(f"goal field arm_joint_solutions must be {SOLUTION_SIZE} finite joint "
                            f"values (one grasp), got {len(values)}"
                            + ("" if np.isfinite(values).all() else " with NaN or inf"))
        sols = unflatten_solutions(list(goal.arm_joint_solutions))
        if len(sols) != 1:
            raise PlanError(f"expected the 36 arm joint values of one grasp, got {len(sols)} "
                            "solutions")  # fmt: skip
        cfg = config_for_goal(self.exec_config, goal.lift_height_m, goal.hold_s,
                              self.goal_limits)  # fmt: skip
        timeout = float(self.p["execute_timeout_s"])
        # whoever sent the goal; a grasp request cancels its own goal at execute_timeout_s and
        # waits for it to stop, so the action's own limit comes a little later
        deadline = time.monotonic() + timeout + ACTION_GRACE_S
        timed_out = threading.Event()

        def should_stop() -> bool:
            if goal_handle.is_cancel_requested:
                return True
            if time.monotonic() >= deadline:
                timed_out.set()
                return True
            return False

        tracking = self.object_tracking()
        tracker = None
        t_goal = time.monotonic()
        if tracking == "cloud":  # the first cloud after the goal came is the reference
            self.get_logger().info("execution: following the object in /object/cloud")
            cloud, _ = self.cloud_after(self.now_s(), should_stop)
            try:
                tracker = CloudTracker(cloud_to_numpy(cloud, min_points=10)[0])
            except (PointCloudError, TrackingError) as exc:
                raise StepFailure(f"cannot follow the object in /object/cloud: {exc}") from exc
        robot = RosRobot(self, should_stop, tracker)
        # the checks measure from the object's pose at the start: one received after the goal
        # came, not one of a world that a spawn just replaced (seen on a loaded machine: a
        # pose 15 cm up in the old world's hands read as the start, the run then failed with
        # "the object moved 15 cm")
        self.wait_fresh_state(t_goal, need_pose=tracker is None)
        start = {s: robot.arm_q(s) for s in SIDES}
        with self._ik_lock:
            plan = build_plan(grasp, sols[0], cfg, start_q=start)
        if plan.duration_s > timeout:
            raise PlanError(f"the plan takes {plan.duration_s:.1f} s, longer than "
                            f"execute_timeout_s ({timeout:g} s)")  # fmt: skip
        fb = ExecuteGrasp.Feedback()

        def progress(phase: str, fraction: float) -> None:
            fb.phase, fb.progress = phase, float(fraction)
            goal_handle.publish_feedback(fb)

        res = run_plan(robot, plan, cfg, on_progress=progress, should_stop=should_stop)
        if timed_out.is_set() and not res.success:
            res.reason = (f"{res.failed_phase or 'execution'}: stopped, execute_timeout_s "
                          f"({timeout:g} s) passed")  # fmt: skip
        return res


def _never() -> bool:
    return False


def _ignore(_phase: str) -> None:
    return None


def _cancel_if_accepted(sent: Future) -> None:
    """Done-callback of a goal whose acceptance came too late for its request: cancel it."""
    handle = sent.result() if sent.exception() is None else None
    if handle is not None and handle.accepted:
        handle.cancel_goal_async()


def main(argv: list[str] | None = None) -> int:
    return spin_node(ExecutorNode, NODE_NAME, READY_LINE,
                     start_errors=(TypeError, ValueError),
                     threads=lambda node: int(node.p["executor_threads"]),
                     before_stop=None,
                     argv=argv)


if __name__ == "__main__":
    exit_process(main())
