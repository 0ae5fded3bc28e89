"""Grasp execution: pre-grasp -> approach -> close -> lift -> hold, as data and as a runner.

Library code (no ROS, no simulator import). :func:`build_plan` turns one bimanual grasp in the
robot ``base`` frame and its reachability solutions (:mod:`bidex_arm_ik.reachability`: arm
joints per side for ``pregrasp``, ``grasp``, ``lift``) into an :class:`ExecutionPlan`: per phase
a list of waypoints, each with arm and/or hand joint targets and a duration.

============  ================================================================================
phase         what moves
============  ================================================================================
pre-grasp     both arms from where they are to the pre-grasp solution (the palm backed off
              along its normal); the hands pre-shape: grasp joints opened by ``open_rad`` on
              every flexion joint
approach      arms to the grasp solution (the palm moves in along its normal), hands still
              pre-shaped
close         fingers to the grasp joints plus ``squeeze_rad`` on every flexion joint (in the
              direction of the validator's pre-squeeze, :mod:`bidex_sim_bridge.validator`,
              three times as far); optionally both palms pressed ``palm_squeeze_m`` further
              along their normals (arm IK)
lift          ``lift_waypoints`` arm IK solutions with both palms raised by equal steps up to
              ``lift_height_m`` (a straight vertical line in Cartesian space, not a joint-space
              chord), each seeded from the previous one
hold          nothing moves for ``hold_s``
============  ================================================================================

:func:`run_plan` executes a plan on a :class:`Robot` -- :class:`SimRobot` wraps an in-process
:class:`bidex_sim_bridge.robot_sim.RobotSim` (duck-typed: this package does not import the
simulator); the ``executor`` node implements the same protocol over ROS topics. It watches the
ground-truth object position and the palm positions and stops at the first failed check, with a
reason naming the phase:

- pre-grasp / approach (after every waypoint, so a blocked arm stops the run at once): an arm
  that stops short of its target (blocked), or an object moved more than ``max_push_m`` before
  the fingers close (a hand or arm ran into it);
- lift: the object must rise at least ``success_lift_m`` (default 10 cm) above where it stood
  when execution started;
- hold: at the end of the hold the object must still be ``success_lift_m`` up and must not have
  slid more than ``max_slip_m`` relative to the two palms during the hold.

Success = every check passed (object lifted >= 10 cm and still held at the end of the hold).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Protocol

import numpy as np

from bidex_arm_ik.ik import homogeneous
from bidex_common.arm import ARM_HOME_Q, DEFAULT_LAYOUT, SIDES, DualArmLayout
from bidex_common.grasp import BimanualGrasp
from bidex_common.hand import finger_joint_limits

PHASES: tuple[str, ...] = ("pre-grasp", "approach", "close", "lift", "hold")
SOLUTION_PHASES: tuple[str, ...] = ("pregrasp", "grasp", "lift")


class PlanError(ValueError):
    """The grasp or its arm solutions cannot be turned into an execution plan (says why)."""


@dataclass(frozen=True)
class ExecutionConfig:
    """Durations [s], offsets [m, rad] and the success thresholds of grasp execution."""

    pregrasp_s: float = 2.5
    approach_s: float = 1.5
    close_s: float = 1.0
    lift_s: float = 2.0
    hold_s: float = 2.0
    settle_s: float = 0.3  # extra time after each waypoint for the servos to arrive
    lift_height_m: float = 0.15
    lift_waypoints: int = 6
    # pre-grasp goes through a via point this far above the pre-grasp palm poses (0 = straight
    # there in joint space, which can sweep a hand through the object)
    via_height_m: float = 0.12
    # ... reached from the start pose on straight Cartesian lines of the palms (rotation
    # slerped; False = one joint-space move to the via point)
    cartesian_transfer: bool = True
    line_step_m: float = 0.04  # Cartesian lines: at most this far per IK waypoint ...
    line_step_rad: float = 0.25  # ... and this much palm rotation
    max_step_jump_rad: float = 0.6  # a larger joint change between waypoints = IK branch change
    # no arm joint commanded faster than this: a waypoint that needs more gets more time (a
    # 3 rad wrist flip in a 0.12 s transfer step swept a hand through the object)
    max_joint_speed_rad_s: float = 2.5
    open_rad: float = 0.3  # pre-shape: every flexion joint this much more open than the grasp
    # close: flexion joints this much past the grasp. More than the validator's 0.05 rad: the
    # arms lift the object's weight through the fingers alone (of 24 ours trials that dropped
    # the object at 0.05 rad, 11 lifted and held it at 0.15 rad; 1 of 24 on a rerun at 0.05).
    squeeze_rad: float = 0.15
    # close: palms this much further along their normals, so that the two hands press the
    # object between them. Without it fingertip grasps slid off during the lift (the commonest
    # failed trial); on the seen trial objects (scripts/tune_execution.py, 20 trials each,
    # results/tune_execution.json) 0 / 0.01 / 0.015 / 0.02 m lifted 11 / 14 / 16 / 16.
    palm_squeeze_m: float = 0.015
    success_lift_m: float = 0.10
    max_slip_m: float = 0.03  # object motion relative to the palms during the hold
    max_push_m: float = 0.03  # object motion before the fingers close
    max_arm_error_rad: float = 0.08  # an arm further than this from its target is blocked
    # ... except at the end of the approach, where the hand meets the object: an arm held up
    # there by the object (which has not moved more than max_push_m) may stop this far short
    # and the fingers still close. On the seen trial objects (results/tune_approach.json, 20
    # trials each) 0.08 / 0.2 / 0.3 rad lifted 14 / 16 / 16.
    max_approach_error_rad: float = 0.2
    # planning check: the arm links (not the hands) stay this far from the object's points on
    # the way to the grasp (the IK filter checks arm-arm and arm-table only)
    arm_object_margin_m: float = 0.0
    # the fingers' clearance from the table top on the way to the grasp (pre-grasp and
    # approach waypoints, at their hand targets); the IK filter checks only the palm boxes
    finger_table_margin_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("pregrasp_s", "approach_s", "close_s", "lift_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExecutionConfig.{name} must be > 0, got {getattr(self, name)}")
        for name in ("hold_s", "settle_s", "open_rad", "squeeze_rad", "palm_squeeze_m",
                     "via_height_m", "max_approach_error_rad"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"ExecutionConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("line_step_m", "line_step_rad", "max_step_jump_rad",
                     "max_joint_speed_rad_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExecutionConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.lift_waypoints < 1:
            raise ValueError(f"ExecutionConfig.lift_waypoints must be >= 1, got "
                             f"{self.lift_waypoints}")  # fmt: skip
        if not 0 < self.success_lift_m <= self.lift_height_m:
            raise ValueError(
                f"ExecutionConfig: need 0 < success_lift_m ({self.success_lift_m}) <= "
                f"lift_height_m ({self.lift_height_m})"
            )


@dataclass(frozen=True)
class GoalLimits:
    """Bounds of the per-goal overrides an execution request may carry (everything else comes
    from :class:`ExecutionConfig`): a goal outside them is refused before anything moves."""

    max_hold_s: float = 30.0
    max_lift_height_m: float = 0.4

    def __post_init__(self) -> None:
        for name in ("max_hold_s", "max_lift_height_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"GoalLimits.{name} must be finite and > 0, got {value}")


def _bounded(name: str, value: float, upper: float, unit: str) -> float:
    """``value`` as a float if finite and in [0, upper] (0 = "the configured default"), else
    PlanError naming the field."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise PlanError(f"goal field {name} must be a number, got {type(value).__name__}") from None
    if not math.isfinite(v):
        raise PlanError(f"goal field {name} must be finite, got {v}")
    if not 0.0 <= v <= upper:
        raise PlanError(f"goal field {name} = {v:g} {unit} is out of range [0, {upper:g}] {unit} "
                        "(0 = the executor's default)")  # fmt: skip
    return v


def config_for_goal(config: ExecutionConfig, lift_height_m: float, hold_s: float,
                    limits: GoalLimits = GoalLimits()) -> ExecutionConfig:  # fmt: skip
    """``config`` with a goal's ``lift_height_m`` / ``hold_s`` overrides (0 = keep), each
    checked finite and within ``limits`` first (PlanError naming the field)."""
    lift = _bounded("lift_height_m", lift_height_m, limits.max_lift_height_m, "m")
    hold = _bounded("hold_s", hold_s, limits.max_hold_s, "s")
    over: dict[str, float] = {}
    if lift > 0:
        over["lift_height_m"] = lift
        over["success_lift_m"] = min(config.success_lift_m, lift)
    if hold > 0:
        over["hold_s"] = hold
    return replace(config, **over) if over else config


@dataclass
class Waypoint:
    """Servo targets reached linearly in joint space over ``duration_s`` (None: unchanged)."""

    duration_s: float
    arms: dict[str, np.ndarray] | None = None  # side -> (6,)
    hands: dict[str, np.ndarray] | None = None  # side -> (22,) ShadowHand order

    def to_dict(self) -> dict:
        def lists(d):
            return None if d is None else {s: np.asarray(v).round(6).tolist() for s, v in d.items()}

        return {"duration_s": self.duration_s, "arms": lists(self.arms),
                "hands": lists(self.hands)}  # fmt: skip


@dataclass
class Phase:
    name: str
    waypoints: list[Waypoint]

    @property
    def duration_s(self) -> float:
        return float(sum(w.duration_s for w in self.waypoints))


@dataclass
class ExecutionPlan:
    """Phases in order; palm poses (4x4, base frame) of the grasp for reference."""

    phases: list[Phase]
    palm_poses: dict[str, np.ndarray]
    lift_height_m: float
    hold_s: float
    notes: list[str] = field(default_factory=list)

    def phase(self, name: str) -> Phase:
        for p in self.phases:
            if p.name == name:
                return p
        raise KeyError(f"no phase {name!r} in the plan (phases: {[p.name for p in self.phases]})")

    @property
    def duration_s(self) -> float:
        return float(sum(p.duration_s for p in self.phases))

    def to_dict(self) -> dict:
        return {
            "phases": [{"name": p.name, "duration_s": p.duration_s,
                        "waypoints": [w.to_dict() for w in p.waypoints]} for p in self.phases],
            "palm_poses": {s: np.asarray(T).round(6).tolist() for s, T in self.palm_poses.items()},
            "lift_height_m": self.lift_height_m,
            "hold_s": self.hold_s,
            "notes": list(self.notes),
        }  # fmt: skip


# ------------------------------------------------------------------------------- helpers


def flexion_direction(side: str) -> np.ndarray:
    """+1/-1 per finger joint toward its larger-magnitude limit (flexion), 0 on symmetric
    (abduction) joints: the same rule as the validator's pre-squeeze direction."""
    lim = finger_joint_limits(side)
    hi, lo = np.abs(lim[:, 1]), np.abs(lim[:, 0])
    return np.where(np.isclose(hi, lo), 0.0, np.where(hi > lo, 1.0, -1.0))


def _clip_hand(side: str, q: np.ndarray) -> np.ndarray:
    lim = finger_joint_limits(side)
    return np.clip(q, lim[:, 0], lim[:, 1])


def hand_targets(side: str, grasp_q: np.ndarray, config: ExecutionConfig
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(pre-shape, closed) finger targets of one hand for grasp joints ``grasp_q`` (22,)."""
    d = flexion_direction(side)
    q = np.asarray(grasp_q, dtype=float)
    return (_clip_hand(side, q - config.open_rad * d),
            _clip_hand(side, q + config.squeeze_rad * d))  # fmt: skip


def transform_grasp(grasp: BimanualGrasp, T_base_object: np.ndarray) -> BimanualGrasp:
    """An object-frame grasp batch in the base frame, given the 4x4 base <- object pose."""
    if grasp.frame != "object":
        raise PlanError(f"transform_grasp needs object-frame grasps, got frame {grasp.frame!r}")
    T = np.asarray(T_base_object, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise PlanError(f"T_base_object must be a finite 4x4 matrix, got shape {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    return BimanualGrasp(grasp.wrist_pos @ R.T + t, np.einsum("ij,bhjk->bhik", R, grasp.wrist_rot),
                         grasp.joints.copy(), grasp.first_hand.copy(), "base",
                         grasp.object_id)  # fmt: skip


def palm_poses_of(grasp: BimanualGrasp, index: int = 0) -> dict[str, np.ndarray]:
    """4x4 palm poses per side of grasp ``index`` (base frame)."""
    out = {}
    for h, side in enumerate(SIDES):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = grasp.wrist_rot[index, h], grasp.wrist_pos[index, h]
        out[side] = T
    return out


def _cached_checker(layout: DualArmLayout, _cache: dict = {}):  # noqa: B006 - a module cache
    if layout not in _cache:
        from bidex_arm_ik.reachability import ReachabilityChecker

        _cache[layout] = ReachabilityChecker(layout=layout)
    return _cache[layout]


def _check_solutions(solutions: Mapping) -> dict[str, dict[str, np.ndarray]]:
    out: dict[str, dict[str, np.ndarray]] = {}
    for side in SIDES:
        if side not in solutions:
            raise PlanError(f"arm solutions lack the {side} arm (need {SIDES})")
        out[side] = {}
        for phase in SOLUTION_PHASES:
            if phase not in solutions[side]:
                raise PlanError(f"{side} arm solutions lack phase {phase!r} "
                                f"(need {SOLUTION_PHASES})")  # fmt: skip
            q = np.asarray(solutions[side][phase], dtype=float).ravel()
            if q.shape != (6,) or not np.isfinite(q).all():
                raise PlanError(f"{side} arm {phase} solution must be 6 finite joint angles, "
                                f"got {q.shape} {q.tolist()[:6]}")  # fmt: skip
            out[side][phase] = q
    return out


def _slerp_poses(T0: np.ndarray, T1: np.ndarray, fractions: np.ndarray) -> list[np.ndarray]:
    """Poses on the straight line T0 -> T1 (positions lerped, rotations slerped)."""
    from scipy.spatial.transform import Rotation, Slerp

    slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
    rots = slerp(np.asarray(fractions, dtype=float)).as_matrix()
    return [homogeneous((1 - f) * T0[:3, 3] + f * T1[:3, 3], R)
            for f, R in zip(fractions, rots, strict=True)]  # fmt: skip


def _rotation_angle(R: np.ndarray) -> float:
    return float(math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(R) - 1.0)))))


class _Planner:
    """IK along Cartesian palm lines for both arms (one shared Pinocchio model)."""

    def __init__(self, layout: DualArmLayout, config: ExecutionConfig) -> None:
        self.checker = _cached_checker(layout)
        self.config = config

    def palm(self, side: str, q: np.ndarray) -> np.ndarray:
        """4x4 palm pose (base frame) of ``side``'s arm at joints ``q``."""
        c = self.checker
        pos, rot = c.ik.fk(q)
        return c.base[side] @ homogeneous(pos, rot) @ c.mount[side]

    def solve(self, side: str, palm: np.ndarray, seed: np.ndarray, what: str,
              max_jump: float = math.pi / 2, local: bool = False) -> np.ndarray:  # fmt: skip
        """IK of one palm pose seeded from ``seed``; ``local``: no random restarts (stay in the
        seed's branch or fail)."""
        c = self.checker
        T = c.flange_target(side, palm)
        r = c.ik.solve(T[:3, 3], T[:3, :3], seed, max_restarts=0 if local else None)
        if not r.success:
            raise PlanError(f"{side} arm: no IK solution for {what} (pos err {r.pos_err_m:.3f} m, "
                            f"rot err {math.degrees(r.rot_err_rad):.1f} deg)")  # fmt: skip
        jump = float(np.abs(r.q - seed).max())
        if jump > max_jump:
            raise PlanError(f"{side} arm: {what} needs a joint jump of {jump:.2f} rad")
        return r.q

    def steps(self, pairs: list[tuple[np.ndarray, np.ndarray]]) -> int:
        """Waypoints needed so that no palm moves more than the configured step."""
        cfg, n = self.config, 1
        for T0, T1 in pairs:
            dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
            ang = _rotation_angle(T0[:3, :3].T @ T1[:3, :3])
            n = max(n, math.ceil(dist / cfg.line_step_m), math.ceil(ang / cfg.line_step_rad))
        return n

    def line(self, start_q: dict[str, np.ndarray], goal: dict[str, np.ndarray], what: str,
             n: int | None = None) -> list[dict[str, np.ndarray]]:  # fmt: skip
        """Arm waypoints (both sides, ``n`` of them, the last at ``goal``) moving each palm on a
        straight line from its pose at ``start_q`` to the palm pose ``goal[side]``, each IK
        seeded from the previous waypoint (small steps keep one IK branch)."""
        starts = {s: self.palm(s, start_q[s]) for s in SIDES}
        n = n or self.steps([(starts[s], goal[s]) for s in SIDES])
        out: list[dict[str, np.ndarray]] = [{} for _ in range(n)]
        for side in SIDES:
            for k, q in enumerate(self.side_line(side, start_q[side], goal[side], what, n)):
                out[k][side] = q
        return out

    def side_line(self, side: str, start_q: np.ndarray, goal: np.ndarray, what: str,
                  n: int | None = None) -> list[np.ndarray]:  # fmt: skip
        """:meth:`line` for one arm: its ``n`` waypoints (default: by the configured steps)."""
        start = self.palm(side, start_q)
        n = n or self.steps([(start, goal)])
        prev, out = np.asarray(start_q, dtype=float), []
        for k, T in enumerate(_slerp_poses(start, goal, np.arange(1, n + 1) / n)):
            prev = self.solve(side, T, prev, f"{what} ({k + 1}/{n})",
                              self.config.max_step_jump_rad, local=True)  # fmt: skip
            out.append(prev)
        return out


def build_plan(grasp: BimanualGrasp, solutions: Mapping,
               config: ExecutionConfig = ExecutionConfig(), index: int = 0,
               layout: DualArmLayout = DEFAULT_LAYOUT,
               start_q: Mapping[str, np.ndarray] | None = None) -> ExecutionPlan:  # fmt: skip
    """The execution plan of grasp ``index`` of ``grasp`` (base frame).

    ``solutions``: side -> {"pregrasp", "grasp", "lift"} -> 6 arm joints, e.g.
    ``BimanualReachability.q``. ``start_q``: where the arms start (default: home).

    Pre-grasp: the palms rise ``via_height_m`` above their pre-grasp poses (the via point) and
    get there on straight Cartesian lines from the start pose (IK solved backwards from the via
    point, so the motion ends in the pre-grasp's IK branch), then descend. Lift: straight up in
    ``lift_waypoints`` steps. The squeezed palm poses (``palm_squeeze_m`` > 0) are solved too.
    When the transfer line reaches the start pose in another IK branch than the arm starts in,
    the arm's solutions are solved again from the start (noted), else PlanError. Every arm move
    comes in steps of at most ``max_step_jump_rad`` at ``max_joint_speed_rad_s`` at most.
    Raises :class:`PlanError` when a lift or squeeze waypoint has no solution; a via point or
    transfer line without one falls back to a joint-space move (noted in ``plan.notes``)."""
    if not isinstance(grasp, BimanualGrasp):
        raise PlanError(f"expected a BimanualGrasp, got {type(grasp).__name__}")
    if grasp.frame != "base":
        raise PlanError(f"execution needs a grasp in the base frame, got frame {grasp.frame!r} "
                        "(transform_grasp moves an object-frame grasp there)")  # fmt: skip
    if not 0 <= index < len(grasp):
        raise PlanError(f"grasp index {index} out of range for {len(grasp)} grasp(s)")
    problem = grasp.problems()[index]
    if problem:
        raise PlanError(f"bad grasp: {problem}")
    q = _check_solutions(solutions)
    planner = _Planner(layout, config)
    if start_q is None:
        start = {s: np.asarray(ARM_HOME_Q, dtype=float) for s in SIDES}
    else:
        start = _check_start(start_q)
    try:
        return _plan(grasp, index, q, start, planner, config)
    except _BranchChange as exc:
        first, sides = str(exc), exc.sides
    try:  # the same palm poses reached in the start's wrist branch, if it has them
        q = {**q, **{s: _in_branch_of(planner, s, q[s], start[s]) for s in sides}}
        plan = _plan(grasp, index, q, start, planner, config)
    except PlanError:
        raise PlanError(first) from None
    plan.notes.append(f"the {' and '.join(sides)} arm's solutions solved again in the start's "
                      f"IK branch ({first})")  # fmt: skip
    return plan


class _BranchChange(PlanError):
    """The arms' solutions lie in another IK branch than their start (``sides``)."""

    def __init__(self, message: str, sides: list[str]) -> None:
        super().__init__(message)
        self.sides = sides


def _in_branch_of(planner: _Planner, side: str, solutions: dict[str, np.ndarray],
                  start: np.ndarray) -> dict[str, np.ndarray]:  # fmt: skip
    """``side``'s pre-grasp, grasp and lift solutions solved again for the same palm poses in
    the branch of ``start``: along the plan's own lines from the start (to the via point, down
    to the pre-grasp), then the grasp and the lift each seeded from the one before, no
    restarts (PlanError if a pose has no solution on the way)."""
    config = planner.config
    pre = planner.palm(side, solutions["pregrasp"])
    via = pre.copy()
    via[2, 3] += config.via_height_m
    q = planner.side_line(side, start, via, "the transfer line from the start")[-1]
    out = {"pregrasp": planner.side_line(side, q, pre, "the way down from the via point")[-1]}
    seed = out["pregrasp"]
    for phase in SOLUTION_PHASES[1:]:
        seed = planner.solve(side, planner.palm(side, solutions[phase]), seed,
                             f"the {phase} pose in the start's IK branch", math.inf,
                             local=True)  # fmt: skip
        out[phase] = seed
    return out


def _plan(grasp: BimanualGrasp, index: int, q: dict[str, dict[str, np.ndarray]],
          start: dict[str, np.ndarray], planner: _Planner, config: ExecutionConfig
          ) -> ExecutionPlan:  # fmt: skip
    palms = palm_poses_of(grasp, index)
    notes: list[str] = []
    pre_hand, closed_hand = {}, {}
    for h, side in enumerate(SIDES):
        pre_hand[side], closed_hand[side] = hand_targets(side, grasp.joints[index, h], config)

    # pre-grasp: start -> via (straight lines) -> down to the pre-grasp solution
    pre_q = {s: q[s]["pregrasp"] for s in SIDES}
    moves = [pre_q]
    descend = 0
    branch_change = None
    if config.via_height_m > 0:
        try:
            via_pose = {}
            for s in SIDES:
                via_pose[s] = planner.palm(s, pre_q[s])
                via_pose[s][2, 3] += config.via_height_m
            up = planner.line(pre_q, via_pose, "the via point above the pre-grasp")
            moves = up[::-1][1:] + [pre_q]  # via, ..., just above the pre-grasp, pre-grasp
            descend = len(moves)
            via_q = up[-1]
            transfer = [via_q]
            if config.cartesian_transfer:
                try:
                    home_pose = {s: planner.palm(s, start[s]) for s in SIDES}
                    back = planner.line(via_q, home_pose, "the transfer line")
                    transfer = back[::-1][1:] + [via_q]  # from next to the start to the via
                except PlanError as exc:
                    notes.append(f"no Cartesian transfer ({exc}): joint-space move to the via "
                                 "point")  # fmt: skip
                else:
                    branch_change = _branch_change(start, back[-1], config)
            moves = transfer + moves[1:]
        except PlanError as exc:
            notes.append(f"no via point ({exc}): straight to the pre-grasp in joint space")
    if branch_change:
        raise _BranchChange(*branch_change)
    n_transfer = len(moves) - descend
    pre_wps = []
    for k, arms in enumerate(moves):
        share = 0.6 / max(n_transfer, 1) if k < n_transfer else 0.4 / max(descend, 1)
        if not descend:
            share = 1.0 / len(moves)
        pre_wps.append(Waypoint(share * config.pregrasp_s, arms=arms,
                                hands=pre_hand if k == 0 else None))  # fmt: skip

    grasp_q = {s: q[s]["grasp"] for s in SIDES}
    squeeze_q = dict(grasp_q)
    if config.palm_squeeze_m > 0:
        for s in SIDES:
            T = palms[s].copy()
            T[:3, 3] -= config.palm_squeeze_m * T[:3, 1]  # the palm normal is -y
            squeeze_q[s] = planner.solve(s, T, grasp_q[s], "the palm squeeze")

    lift_goal = {}
    for s in SIDES:
        lift_goal[s] = planner.palm(s, squeeze_q[s])
        lift_goal[s][2, 3] += config.lift_height_m
    lift = planner.line(squeeze_q, lift_goal, "the lift", n=config.lift_waypoints)

    phases = [
        Phase("pre-grasp", pre_wps),
        Phase("approach", [Waypoint(config.approach_s, arms=grasp_q)]),
        Phase("close", [Waypoint(config.close_s, arms=squeeze_q if config.palm_squeeze_m > 0
                                 else None, hands=closed_hand)]),
        Phase("lift", [Waypoint(config.lift_s / len(lift), arms=a) for a in lift]),
        Phase("hold", [Waypoint(config.hold_s)] if config.hold_s > 0 else []),
    ]  # fmt: skip
    phases, paced = _paced(start, phases, config)
    if paced:
        notes.append(paced)
    return ExecutionPlan(phases, palms, config.lift_height_m, config.hold_s, notes)


def _branch_change(start: Mapping[str, np.ndarray], end: Mapping[str, np.ndarray],
                   config: ExecutionConfig) -> tuple[str, list[str]] | None:
    """Why the plan is refused, and the arms concerned (None if it is not), when the transfer
    line, solved backwards from the via point, reaches the start pose in another IK branch
    than the arm is in: the same palm pose, but (typically) the wrist flipped, joints 4-6
    turned by about pi. Getting there is a joint-space swing of the whole hand next to the
    object, which the clearance checks' capsules do not judge safely (one pushed bucket/000
    36 cm)."""
    why, sides = [], []
    for s in SIDES:
        jump = np.abs(np.asarray(end[s], dtype=float) - np.asarray(start[s], dtype=float))
        if float(jump.max()) > config.max_step_jump_rad:
            sides.append(s)
            why.append(f"{s} arm: the transfer line reaches the start pose in another IK "
                       f"branch (joint {int(jump.argmax()) + 1} differs by "
                       f"{float(jump.max()):.2f} rad): the arm would swing its wrist around "
                       "next to the object")  # fmt: skip
    return ("; ".join(why), sides) if sides else None


def _paced(start: Mapping[str, np.ndarray], phases: list[Phase], config: ExecutionConfig
           ) -> tuple[list[Phase], str]:  # fmt: skip
    """``phases`` with every arm move of more than ``max_step_jump_rad`` split into equal
    joint-space steps, and every step given at least the time ``max_joint_speed_rad_s``
    allows; and a note of what changed ("" if nothing).

    The moves in joint space (a fallback without the via point or the Cartesian transfer, the
    approach) can be long: split into steps, the arm-object clearance check sees each of them,
    and a rig's trajectory controller gets no step faster than its arms may go."""
    prev = {s: np.asarray(q, dtype=float) for s, q in start.items()}
    out: list[Phase] = []
    split, slowed = [], 0
    for phase in phases:
        wps: list[Waypoint] = []
        for k, wp in enumerate(phase.waypoints):
            if not wp.arms:
                wps.append(wp)
                continue
            goal = {s: np.asarray(q, dtype=float) for s, q in wp.arms.items()}
            jump = max(float(np.abs(goal[s] - prev[s]).max()) for s in goal)
            n = max(1, math.ceil(jump / config.max_step_jump_rad - 1e-9))
            if n > 1:
                split.append(f"{phase.name} {k + 1}/{len(phase.waypoints)} ({jump:.2f} rad)")
            least = jump / n / config.max_joint_speed_rad_s
            duration = wp.duration_s / n
            if duration < least:
                duration, slowed = least, slowed + 1
            for i in range(1, n + 1):
                arms = {s: prev[s] + (i / n) * (goal[s] - prev[s]) for s in goal}
                wps.append(Waypoint(duration, arms=arms, hands=wp.hands if i == 1 else None))
            prev.update(goal)
        out.append(Phase(phase.name, wps))
    notes = []
    if split:
        notes.append("joint-space steps for the arm moves of " + ", ".join(split))
    if slowed:
        notes.append(f"{slowed} waypoint(s) slowed to {config.max_joint_speed_rad_s:g} rad/s")
    return out, "; ".join(notes)


def _check_start(start_q: Mapping) -> dict[str, np.ndarray]:
    out = {}
    for s in SIDES:
        if s not in start_q:
            raise PlanError(f"start_q lacks the {s} arm")
        v = np.asarray(start_q[s], dtype=float).ravel()
        if v.shape != (6,) or not np.isfinite(v).all():
            raise PlanError(f"start_q[{s!r}] must be 6 finite joint angles, got {v.shape}")
        out[s] = v
    return out


# ------------------------------------------------------------------------------- object clearance


def _point_segment_distances(points: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Distances [N, C] from points [N, 3] to segments p0-p1 [C, 3]."""
    d = p1 - p0
    L2 = np.maximum((d * d).sum(-1), 1e-12)
    t = np.clip(((points[:, None, :] - p0[None]) * d[None]).sum(-1) / L2, 0.0, 1.0)
    closest = p0[None] + t[..., None] * d[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1)


#: a whole hand (palm + straight fingers) as one capsule in the palm frame: from 2 cm to 16 cm
#: along the fingers (+z), radius 3 cm (the palm is 6.4 cm wide, the fingers reach 17 cm)
HAND_CAPSULE = ((0.0, 0.0, 0.02), (0.0, 0.0, 0.16), 0.03)


def arm_object_clearance(plan: ExecutionPlan, points, layout: DualArmLayout = DEFAULT_LAYOUT,
                         phases: tuple[str, ...] = ("pre-grasp", "approach"),
                         hands_in: tuple[str, ...] = ("pre-grasp",),
                         max_points: int = 2048) -> tuple[float, str]:  # fmt: skip
    """Smallest surface distance [m] between the arm links (the arm model's capsules; in
    ``hands_in`` phases the palm capsules and the whole hand, fingers included, as
    :data:`HAND_CAPSULE` too -- not in the approach, where the hands are meant to reach the
    object) and the object's points, over every arm waypoint of ``phases`` and the midpoints
    between consecutive ones, and where it occurs. Negative: a link would pass through the
    object (e.g. a forearm leaning on it)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(pts) == 0 or not np.isfinite(pts).all():
        raise PlanError("object points must be a non-empty, finite (N, 3) array")
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    checker = _cached_checker(layout)
    best, where = math.inf, ""
    prev: dict[str, np.ndarray] | None = None
    for phase in plan.phases:
        for k, wp in enumerate(phase.waypoints):
            if not wp.arms:
                continue
            if phase.name not in phases:
                prev = {**(prev or {}), **wp.arms}
                continue
            for side, q in wp.arms.items():
                configs = [(np.asarray(q, dtype=float), f"{phase.name} {k + 1}/"
                            f"{len(phase.waypoints)}")]
                if prev is not None and side in prev:
                    configs.append((0.5 * (prev[side] + np.asarray(q)), f"{phase.name} "
                                    f"{k + 1}/{len(phase.waypoints)} (midway)"))
                geo = checker.geometry[side]
                arm = np.ones_like(geo.is_hand) if phase.name in hands_in else ~geo.is_hand
                for qq, label in configs:
                    p0, p1 = checker.capsules(side, qq)
                    p0, p1, rad = p0[arm], p1[arm], geo.radius[arm]
                    names = list(np.asarray(geo.names)[arm])
                    if phase.name in hands_in:  # the whole hand, fingers included
                        h0, h1 = _hand_segment(checker, side, qq)
                        p0, p1 = np.vstack([p0, h0]), np.vstack([p1, h1])
                        rad = np.append(rad, HAND_CAPSULE[2])
                        names.append("hand")
                    dist = _point_segment_distances(pts, p0, p1) - rad
                    i, j = np.unravel_index(int(np.argmin(dist)), dist.shape)
                    if dist[i, j] < best:
                        best, where = float(dist[i, j]), f"{side} {names[j]} at {label}"
            prev = {**(prev or {}), **wp.arms}
    return best, where


def _hand_segment(checker, side: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """End points of :data:`HAND_CAPSULE` (base frame) with ``side``'s arm at ``q``."""
    pos, rot = checker.ik.fk(q)
    T = checker.base[side] @ homogeneous(pos, rot) @ checker.mount[side]
    a, b = (np.asarray(v, dtype=float) for v in HAND_CAPSULE[:2])
    return T[:3, :3] @ a + T[:3, 3], T[:3, :3] @ b + T[:3, 3]


def hand_hand_clearance(plan: ExecutionPlan, layout: DualArmLayout = DEFAULT_LAYOUT,
                        phases: tuple[str, ...] = ("pre-grasp",)) -> tuple[float, str]:
    """Smallest distance [m] between the two hands (each :data:`HAND_CAPSULE`) over the arm
    waypoints of ``phases`` (the IK filter leaves hand-hand contact to the grasp optimiser,
    which only knows the final grasp, not the way there), and where."""
    checker = _cached_checker(layout)
    radius = float(HAND_CAPSULE[2])
    best, where = math.inf, ""
    arms: dict[str, np.ndarray] = {}
    for phase in plan.phases:
        for k, wp in enumerate(phase.waypoints):
            if wp.arms:
                arms = {**arms, **wp.arms}
            if phase.name not in phases or not wp.arms or len(arms) < 2:
                continue
            seg = {side: _hand_segment(checker, side, arms[side]) for side in SIDES}
            from bidex_arm_ik.reachability import segment_distances

            d = float(segment_distances(seg["right"][0][None], seg["right"][1][None],
                                        seg["left"][0][None], seg["left"][1][None])[0, 0])
            d -= 2 * radius
            if d < best:
                best, where = d, f"{phase.name} {k + 1}/{len(phase.waypoints)}"
    return best, where


@functools.lru_cache(maxsize=2)
def _hand_kinematics(side: str):
    from bidex_common.hand_kinematics import HandKinematics

    return HandKinematics(side)


def _hand_probes(plan: ExecutionPlan, layout: DualArmLayout, phases: tuple[str, ...]
                 ) -> tuple[list[str], dict[str, np.ndarray], dict[str, np.ndarray]]:  # fmt: skip
    """Each hand's penetration probes (base frame) at every waypoint of ``phases``, the arms and
    hands at that waypoint's targets: (labels, side -> [W, P, 3], side -> radii [P])."""
    import torch

    checker = _cached_checker(layout)
    arms: dict[str, np.ndarray] = {}
    hands: dict[str, np.ndarray] = {}
    poses: dict[str, list[np.ndarray]] = {s: [] for s in SIDES}
    joints: dict[str, list[np.ndarray]] = {s: [] for s in SIDES}
    labels: list[str] = []
    for phase in plan.phases:
        for k, wp in enumerate(phase.waypoints):
            arms = {**arms, **(wp.arms or {})}
            hands = {**hands, **(wp.hands or {})}
            if phase.name not in phases or len(arms) < 2 or len(hands) < 2:
                continue
            labels.append(f"{phase.name} {k + 1}/{len(phase.waypoints)}")
            for side in SIDES:
                pos, rot = checker.ik.fk(arms[side])
                poses[side].append(checker.base[side] @ homogeneous(pos, rot)
                                   @ checker.mount[side])  # fmt: skip
                joints[side].append(np.asarray(hands[side], dtype=float))
    probes: dict[str, np.ndarray] = {}
    radii: dict[str, np.ndarray] = {}
    if not labels:
        return labels, probes, radii
    for side in SIDES:
        hk = _hand_kinematics(side)
        T = torch.as_tensor(np.stack(poses[side]), dtype=hk.dtype)
        with torch.no_grad():
            rot, pos = hk.forward(T[:, :3, 3], T[:, :3, :3],
                                  torch.as_tensor(np.stack(joints[side]), dtype=hk.dtype))
            probes[side] = hk.transform(rot, pos, hk.probe_body, hk.probe_local).numpy()
        radii[side] = np.broadcast_to(np.asarray(hk.probe_radius, dtype=float),
                                      probes[side].shape[1:2]).copy()  # fmt: skip
    return labels, probes, radii


def finger_table_clearance(plan: ExecutionPlan, layout: DualArmLayout = DEFAULT_LAYOUT,
                           phases: tuple[str, ...] = ("pre-grasp", "approach")
                           ) -> tuple[float, str]:  # fmt: skip
    """Smallest height [m] of either hand's surface (its penetration probes, radius included)
    above the table top over the waypoints of ``phases``, each at its arm and hand targets,
    and where. A finger that drags on the table stops the arm short of its target."""
    labels, probes, radii = _hand_probes(plan, layout, phases)
    best, where = math.inf, ""
    for side in probes:
        height = (probes[side][..., 2] - radii[side]).min(-1)
        k = int(np.argmin(height))
        if height[k] - layout.table_top_z < best:
            best, where = float(height[k] - layout.table_top_z), f"{side} hand at {labels[k]}"
    return best, where


#: nearest object points whose normals vote on whether a hand probe is inside the object
SIGN_NEIGHBOURS = 8


def hand_object_clearance(plan: ExecutionPlan, points, normals,
                          layout: DualArmLayout = DEFAULT_LAYOUT,
                          phases: tuple[str, ...] = ("pre-grasp",)) -> tuple[float, str]:
    """Smallest signed distance [m] between either hand's surface (its penetration probes with
    the pre-shaped fingers, radius included) and the object's surface points with outward
    ``normals`` over the waypoints of ``phases``, and where; negative: a finger or the palm
    would pass through the object on the way. The sign is the side of the nearest points'
    normals (:data:`SIGN_NEIGHBOURS` of them, on average)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    nrm = np.asarray(normals, dtype=float).reshape(-1, 3)
    if len(pts) == 0 or len(nrm) != len(pts) or not np.isfinite(pts).all() \
            or not np.isfinite(nrm).all():  # fmt: skip
        raise PlanError("object points and normals must be matching, finite (N, 3) arrays")
    labels, probes, radii = _hand_probes(plan, layout, phases)
    tree = cKDTree(pts)
    n_vote = min(SIGN_NEIGHBOURS, len(pts))
    best, where = math.inf, ""
    for side in probes:
        q = probes[side].reshape(-1, 3)
        dist, j = tree.query(q, k=n_vote)
        dist, j = dist.reshape(len(q), n_vote), j.reshape(len(q), n_vote)
        # inside when the offsets from the nearest points lie behind their normals on average:
        # a single nearest sample near an edge can sit on the other face
        side_of = np.einsum("ikj,ikj->ik", q[:, None] - pts[j], nrm[j]).mean(1)
        inside, dist = side_of < 0, dist[:, 0]
        gap = (np.where(inside, -dist, dist).reshape(probes[side].shape[:2])
               - radii[side]).min(-1)  # fmt: skip
        k = int(np.argmin(gap))
        if gap[k] < best:
            best, where = float(gap[k]), f"{side} hand at {labels[k]}"
    return best, where


def select_executable(grasps: BimanualGrasp, solutions: list, points,
                      config: ExecutionConfig = ExecutionConfig(),
                      layout: DualArmLayout = DEFAULT_LAYOUT,
                      start_q: Mapping[str, np.ndarray] | None = None,
                      should_stop: Callable[[], bool] | None = None,
                      ) -> tuple[int | None, ExecutionPlan | None, list[str]]:  # fmt: skip
    """The first grasp (in the given order, e.g. ranked and IK-filtered) whose plan builds,
    keeps the hands off each other, the arm links ``config.arm_object_margin_m`` clear of the
    object's ``points`` and the fingers ``config.finger_table_margin_m`` above the table:
    (index, plan, one reason per grasp passed over before it); (None, None, reasons) if none.
    When every grasp that passes the other checks would drag a finger on the table, the one
    whose fingers go least deep is taken (its reason stays in ``reasons``): a light touch
    often still executes, and the table is a hard limit only for the palms (the IK filter).

    ``should_stop()`` (e.g. a deadline) is asked before each grasp: when it says stop, the
    search ends there with (None, None, reasons), the last reason saying how far it got."""
    if len(solutions) != len(grasps):
        raise PlanError(f"{len(grasps)} grasps but {len(solutions)} arm solutions")
    reasons: list[str] = []
    touching: tuple[float, int, ExecutionPlan] | None = None  # the best finger-table only fail
    for i in range(len(grasps)):
        if should_stop is not None and should_stop():
            reasons.append(f"stopped after {i} of {len(grasps)} grasps")
            if touching is not None:
                return touching[1], touching[2], reasons
            return None, None, reasons
        try:
            plan = build_plan(grasps, solutions[i], config, i, layout, start_q)
        except PlanError as exc:
            reasons.append(f"grasp {i}: {exc}")
            continue
        hands, at = hand_hand_clearance(plan, layout)
        if hands < 0.0:
            reasons.append(f"grasp {i}: the hands would run into each other at {at} "
                           f"({-100 * hands:.1f} cm overlap)")
            continue
        clearance, where = arm_object_clearance(plan, points, layout)
        if clearance < config.arm_object_margin_m:
            reasons.append(f"grasp {i}: the {where} would pass {-100 * clearance:.1f} cm into "
                           f"the object" if clearance < 0 else f"grasp {i}: the {where} "
                           f"would pass {100 * clearance:.1f} cm from the object")
            continue
        fingers, at = finger_table_clearance(plan, layout)
        if fingers < config.finger_table_margin_m:
            reasons.append(f"grasp {i}: the {at} would touch the table "
                           f"({100 * fingers:.1f} cm clearance)")  # fmt: skip
            if touching is None or fingers > touching[0]:
                touching = (fingers, i, plan)
            continue
        return i, plan, reasons
    if touching is not None:  # every clear way drags a finger: the one that drags least
        return touching[1], touching[2], reasons
    return None, None, reasons


# ------------------------------------------------------------------------------- running


class Robot(Protocol):
    """What the runner needs from a robot (in-process sim or the ROS graph)."""

    def move(self, arms: dict[str, np.ndarray] | None, hands: dict[str, np.ndarray] | None,
             duration_s: float, settle_s: float) -> None:  # fmt: skip
        """Ramp the servo targets over ``duration_s``; return once there (or ``settle_s`` later)."""

    def wait(self, seconds: float) -> None: ...

    def object_position(self, fresh: bool = False) -> np.ndarray:
        """Where the object is; ``fresh``: sensed after this call (a check that decides the
        run; a robot that senses it slower than it moves waits for that)."""

    def palm_positions(self) -> dict[str, np.ndarray]: ...

    def arm_q(self, side: str) -> np.ndarray: ...


class SimRobot:
    """:class:`Robot` over an in-process ``bidex_sim_bridge.robot_sim.RobotSim``."""

    def __init__(self, sim) -> None:
        self.sim = sim

    def move(self, arms, hands, duration_s: float, settle_s: float) -> None:
        self.sim.move(arm_targets=arms, hand_targets=hands, duration_s=duration_s,
                      settle_s=settle_s)  # fmt: skip

    def wait(self, seconds: float) -> None:
        self.sim.step(int(math.ceil(seconds / self.sim.dt)))

    def object_position(self, fresh: bool = False) -> np.ndarray:
        return self.sim.object_pose()[0]

    def palm_positions(self) -> dict[str, np.ndarray]:
        return {s: self.sim.palm_pose(s)[:3, 3].copy() for s in SIDES}

    def arm_q(self, side: str) -> np.ndarray:
        return self.sim.arm_q(side)

    def sim_time(self) -> float:
        return self.sim.time


@dataclass
class PhaseReport:
    phase: str
    wall_s: float
    sim_s: float | None  # simulated seconds (when the robot tells)
    object_displacement_m: float  # from the start of execution, at the end of the phase
    lift_m: float  # object height above its start, at the end of the phase
    arm_error_rad: float  # largest |q - target| of the arms at the end of the phase


@dataclass
class ExecutionResult:
    success: bool
    reason: str  # "" on success, else "<phase>: why"
    lift_height_m: float  # object height above its start at the end (after the hold)
    max_lift_m: float  # highest it got
    hold_slip_m: float | None  # object motion relative to the palms during the hold
    phases: list[PhaseReport] = field(default_factory=list)
    failed_phase: str | None = None
    wall_s: float = 0.0

    def timings(self) -> dict[str, float]:
        return {p.phase: p.wall_s for p in self.phases}

    def to_dict(self) -> dict:
        d = asdict(self)
        for k in ("lift_height_m", "max_lift_m", "hold_slip_m", "wall_s"):
            if d[k] is not None:
                d[k] = round(float(d[k]), 4)
        return d


def _palm_frame(palms: dict[str, np.ndarray]) -> np.ndarray:
    return 0.5 * (palms["right"] + palms["left"])


#: the longest single wait of a hold: ``should_stop`` is asked at least this often
WAIT_STEP_S = 0.1


def run_plan(robot: Robot, plan: ExecutionPlan, config: ExecutionConfig = ExecutionConfig(),
             on_progress: Callable[[str, float], None] | None = None,
             should_stop: Callable[[], bool] | None = None,
             wait_step_s: float = WAIT_STEP_S) -> ExecutionResult:  # fmt: skip
    """Execute ``plan`` on ``robot``; see the module docstring for the checks.

    ``on_progress(phase, fraction)`` is called at the start of each phase (0.0) and after each
    waypoint; ``should_stop()`` (e.g. a cancelled action goal or a deadline) is asked before and
    after every waypoint and, inside a wait (the hold), every ``wait_step_s``: the run ends
    "<phase>: cancelled" at the first yes. A robot whose ``move`` takes wall time should end
    the move early itself when asked (the executor node's does)."""
    stop = should_stop or (lambda: False)
    t_start = time.perf_counter()
    sim_time = getattr(robot, "sim_time", None)
    start = np.asarray(robot.object_position(fresh=True), dtype=float).copy()
    reports: list[PhaseReport] = []
    max_lift = 0.0
    hold_slip: float | None = None
    targets: dict[str, np.ndarray] = {}

    def state(fresh: bool = False) -> tuple[np.ndarray, float, float]:
        p = np.asarray(robot.object_position(fresh=fresh), dtype=float)
        return p, float(np.linalg.norm(p - start)), float(p[2] - start[2])

    def arm_error() -> tuple[float, str]:
        worst, who = 0.0, ""
        for side, qt in targets.items():
            e = float(np.abs(np.asarray(robot.arm_q(side)) - qt).max())
            if e > worst:
                worst, who = e, side
        return worst, who

    def report(name: str, t0: float, s0: float | None) -> PhaseReport:
        _, disp, lift = state()
        return PhaseReport(name, time.perf_counter() - t0,
                           (sim_time() - s0) if sim_time else None, disp, lift, arm_error()[0])

    def approach_failure(name: str) -> str:
        """Why the way to the grasp failed so far ("" if it did not)."""
        _, disp, _ = state()
        if disp > config.max_push_m:
            what = ("the hands or arms ran into the object" if name == "pre-grasp"
                    else "the hands pushed it before the fingers closed")  # fmt: skip
            return f"{name}: the object moved {100 * disp:.1f} cm ({what})"
        err, who = arm_error()
        limit = config.max_approach_error_rad if name == "approach" else config.max_arm_error_rad
        if err > limit:
            return (f"{name}: the {who} arm stopped {err:.2f} rad short of its target (blocked "
                    "by a collision)")
        return ""

    def finish(reason: str, phase: str | None) -> ExecutionResult:
        p, _, lift = state(fresh=True)
        return ExecutionResult(not reason, reason, lift, max(max_lift, lift), hold_slip, reports,
                               phase, time.perf_counter() - t_start)  # fmt: skip

    for phase in plan.phases:
        t0, s0 = time.perf_counter(), sim_time() if sim_time else None
        if on_progress:
            on_progress(phase.name, 0.0)
        rel0 = None
        if phase.name == "hold":
            rel0 = (np.asarray(robot.object_position(fresh=True))
                    - _palm_frame(robot.palm_positions()))  # fmt: skip
        for k, wp in enumerate(phase.waypoints):
            if stop():
                return finish(f"{phase.name}: cancelled", phase.name)
            if wp.arms:
                targets.update({s: np.asarray(v, dtype=float) for s, v in wp.arms.items()})
            if wp.arms is None and wp.hands is None:
                left = wp.duration_s  # a loop of short waits, so a cancel lands within one
                while left > 1e-9 and not stop():
                    robot.wait(min(wait_step_s, left))
                    left -= wait_step_s
            else:
                robot.move(wp.arms, wp.hands, wp.duration_s, config.settle_s)
            if stop():
                return finish(f"{phase.name}: cancelled", phase.name)
            max_lift = max(max_lift, state()[2])
            if on_progress:
                on_progress(phase.name, (k + 1) / len(phase.waypoints))
            if phase.name in ("pre-grasp", "approach"):  # stop at the first collision
                why = approach_failure(phase.name)
                if why:
                    reports.append(report(phase.name, t0, s0))
                    return finish(why, phase.name)
        reports.append(report(phase.name, t0, s0))
        _, disp, lift = state(fresh=phase.name in ("lift", "hold"))
        if phase.name == "lift" and lift < config.success_lift_m:
            rose = f"rose only {100 * lift:.1f} cm" if lift >= 0.0005 else "did not rise"
            return finish(f"lift: the object {rose} (needs {100 * config.success_lift_m:.0f} cm): "
                          f"not held, it stayed behind or slipped out of the hands",
                          phase.name)  # fmt: skip
        elif phase.name == "hold":
            rel1 = np.asarray(robot.object_position()) - _palm_frame(robot.palm_positions())
            hold_slip = float(np.linalg.norm(rel1 - rel0))
            if lift < config.success_lift_m:
                return finish(f"hold: the object dropped during the {plan.hold_s:.1f} s hold "
                              f"(now {100 * lift:.1f} cm up, at most {100 * max_lift:.1f} cm)",
                              phase.name)  # fmt: skip
            if hold_slip > config.max_slip_m:
                return finish(f"hold: the object slid {100 * hold_slip:.1f} cm in the hands "
                              f"(limit {100 * config.max_slip_m:.0f} cm)", phase.name)  # fmt: skip
    _, _, lift = state()
    if lift < config.success_lift_m:  # a plan without a lift phase
        return finish(f"the object is {100 * lift:.1f} cm up at the end, not "
                      f"{100 * config.success_lift_m:.0f} cm", None)  # fmt: skip
    return finish("", None)


def execute_on_sim(sim, grasp: BimanualGrasp, solutions: Mapping,
                   config: ExecutionConfig = ExecutionConfig(), index: int = 0,
                   on_progress: Callable[[str, float], None] | None = None
                   ) -> tuple[ExecutionPlan, ExecutionResult]:  # fmt: skip
    """Build the plan of a base-frame grasp and run it on an in-process RobotSim."""
    plan = build_plan(grasp, solutions, config, index, layout=sim.scene.layout)
    return plan, run_plan(SimRobot(sim), plan, config, on_progress)
