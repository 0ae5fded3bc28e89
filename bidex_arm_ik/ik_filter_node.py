"""The ``ik_filter`` node: ranked grasp candidates -> the ones both arms can execute.

Run: ``python -m bidex_arm_ik.ik_filter_node [--ros-args --params-file config/graph.yaml]``.

A thin adapter over :class:`bidex_arm_ik.reachability.ReachabilityChecker` (Pinocchio IK of
both UR5e arms for the pre-grasp, grasp and lift palm poses, joint-jump, workspace, arm-arm and
arm-table checks, each failure with a reason) and :mod:`bidex_common.ros_msgs`.

Service ``/ik_filter/filter`` (bidex_interfaces/FilterReachable, reliable): ``grasps`` (wrist =
palm poses in ``base_frame``). Response:

- ``reachable``: the reachable grasps, unchanged and in request order (so a ranked request
  stays ranked), at most ``max_reachable`` of them (0 = all);
- ``arm_joint_solutions``: flattened, 36 values per reachable grasp in the same order:
  grasp, then arm side (right, left), then phase (pregrasp, grasp, lift), then the 6 joints in
  ``bidex_common.arm.arm_joint_names()`` order; index ``((g * 2 + s) * 3 + p) * 6 + j``.
  :func:`bidex_arm_ik.reachability.unflatten_solutions` turns it back into
  ``[{side: {phase: q (6,)}}]`` (and :func:`~bidex_arm_ik.reachability.flatten_solutions`
  makes it);
- ``rejection_reasons``: one per rejected grasp, in request order, each starting
  ``"grasp <index in the request>: "`` (e.g. ``"grasp 3: left arm: lift pose unreachable
  (pos err 0.081 m, ...)"``); malformed grasps (another frame, bad quaternions, wrong joint
  names, joints outside their limits) are rejected the same way;
- ``success``: true when at least one grasp is reachable; else false with a ``reason``
  (no grasps, more than ``max_grasps``, or none reachable: the first rejection quoted).

Prints ``BIDEX_READY ik_filter`` once set up and warmed up (the launcher waits for it).
"""

from __future__ import annotations

import array
import dataclasses
import threading
import time

import numpy as np
from bidex_interfaces.srv import FilterReachable
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

from bidex_arm_ik.ik import homogeneous
from bidex_arm_ik.reachability import ReachabilityChecker, ReachabilityConfig, flatten_solutions
from bidex_common import names
from bidex_common.ros_msgs import GraspError, msg_to_grasp
from bidex_common.ros_node import ManagedNode, declare_parameters, exit_process, spin_node
from bidex_common.text import quote

NODE_NAME = "ik_filter"
READY_LINE = f"BIDEX_READY {NODE_NAME}"

_REACH_TEXT = {
    "pregrasp_offset": "pre-grasp: the palm backed off this far along its +y (away from the "
                       "object) [m]",
    "lift_height": "lift: the grasp pose raised this far along the base +z [m]",
    "pos_tol": "IK position tolerance [m]",
    "rot_tol": "IK orientation tolerance [rad]",
    "max_restarts": "IK random restarts per pose",
    "seed": "IK restart seed",
    "max_joint_jump": "largest joint change between consecutive phases [rad]",
    "arm_arm_margin": "clearance between the two arms (and a hand vs the other arm) [m]",
    "table_margin": "clearance of the arm links from the table [m]",
    "hand_table_margin": "clearance of the palm box corners from the table [m]",
    "interp_steps": "joint-space samples collision-checked between consecutive phases",
}  # fmt: skip
_REACH_DEFAULTS = ReachabilityConfig()
# The reachability parameters take their defaults from ReachabilityConfig (one source of truth).
PARAMETERS: dict[str, tuple[object, str]] = {
    **{f.name: (getattr(_REACH_DEFAULTS, f.name), _REACH_TEXT[f.name])
       for f in dataclasses.fields(ReachabilityConfig)},
    "base_frame": ("base", "frame the grasps' wrist poses must be in"),
    "max_grasps": (256, "requests with more grasps are rejected"),
    "max_reachable": (0, "stop after this many reachable grasps (0 = check all)"),
    "status_period_s": (60.0, "log requests served and their cost this often (0 = off)"),
}  # fmt: skip


class IKFilterNode(ManagedNode):
    def __init__(self) -> None:
        super().__init__(NODE_NAME)
        self.p = p = declare_parameters(self, PARAMETERS)
        config = ReachabilityConfig(**{
            f.name: type(getattr(_REACH_DEFAULTS, f.name))(p[f.name])
            for f in dataclasses.fields(ReachabilityConfig)})  # fmt: skip
        self.checker = ReachabilityChecker(config)
        self.busy = threading.Lock()  # held while a request is served (clean shutdown)
        self.served = 0
        self.checked = 0
        self.check_s = 0.0

        work = MutuallyExclusiveCallbackGroup()  # one request at a time: one Pinocchio data
        io = MutuallyExclusiveCallbackGroup()
        self.create_service(FilterReachable, names.FILTER_REACHABLE, self._on_filter,
                            callback_group=work)  # fmt: skip
        if float(p["status_period_s"]) > 0:
            self.create_timer(float(p["status_period_s"]), self._status, callback_group=io)

    def warm_up(self) -> None:
        """One check of palms facing each other over the table centre (IK, collision code)."""
        poses = []
        for y_sign in (-1.0, 1.0):  # right hand at -y, left at +y, palm normals inward
            y = np.array([0.0, y_sign, 0.0])
            z = np.array([1.0, 0.0, 0.0])
            rot = np.stack([np.cross(y, z), y, z], axis=1)
            poses.append(homogeneous(np.array([0.49, 0.0, 0.15]) + 0.165 * y, rot))
        self.checker.check_bimanual(*poses)

    def _status(self) -> None:
        ms = 1e3 * self.check_s / max(self.checked, 1)
        self.get_logger().info(f"{self.served} requests served, {self.checked} grasps checked, "
                               f"{ms:.0f} ms per grasp")  # fmt: skip

    def _on_filter(self, req, resp):
        if not self.active:
            resp.success, resp.reason = False, self.inactive_reason()
            return resp
        with self.busy:
            try:
                return self._filter(req, resp)
            except Exception as exc:  # noqa: BLE001 - the node must survive any bad request
                resp.success = False
                resp.reason = f"{type(exc).__name__}: {exc}"
                self.get_logger().error(f"filter failed: {resp.reason}")
                return resp

    def _filter(self, req, resp):
        t0 = time.perf_counter()
        n, base = len(req.grasps), str(self.p["base_frame"])
        if n == 0:
            resp.success, resp.reason = False, "no grasps to filter"
            return resp
        if n > int(self.p["max_grasps"]):
            resp.success = False
            resp.reason = f"{n} grasps > max_grasps {self.p['max_grasps']}"
            return resp
        limit = int(self.p["max_reachable"])
        reachable, solutions, reasons = [], [], []
        for i, msg in enumerate(req.grasps):
            if limit and len(reachable) >= limit:
                break
            try:
                g = msg_to_grasp(msg)
            except GraspError as exc:
                reasons.append(f"grasp {i}: {exc}")
                continue
            if g.frame != base:
                reasons.append(f"grasp {i}: wrist poses in frame {quote(g.frame)}, not the base "
                               f"frame {base!r}")  # fmt: skip
                continue
            problem = g.problems()[0]
            if problem is not None:
                reasons.append(f"grasp {i}: {problem}")
                continue
            r = self.checker.check_bimanual((g.wrist_pos[0, 0], g.wrist_rot[0, 0]),
                                            (g.wrist_pos[0, 1], g.wrist_rot[0, 1]))
            self.checked += 1
            self.check_s += r.time_s
            if r.reachable:
                reachable.append(msg)
                solutions.append(r)
            else:
                reasons.append(f"grasp {i}: {r.reason}")
        resp.reachable = reachable
        resp.arm_joint_solutions = array.array("d", flatten_solutions(solutions).tobytes())
        resp.rejection_reasons = reasons
        dt = time.perf_counter() - t0
        checked = len(reachable) + len(reasons)
        resp.success = bool(reachable)
        if reachable:
            resp.reason = f"{len(reachable)} of {checked} grasps reachable ({dt:.2f} s)"
            self.get_logger().info(resp.reason)
        else:
            resp.reason = f"none of {n} grasps is reachable; first rejection: {reasons[0]}"
            self.get_logger().warning(resp.reason)
        self.served += 1
        return resp


def main(argv: list[str] | None = None) -> int:
    return spin_node(IKFilterNode, NODE_NAME, READY_LINE,
                     start_errors=(TypeError, ValueError),
                     argv=argv)


if __name__ == "__main__":
    exit_process(main())
