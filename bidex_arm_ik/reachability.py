"""Bimanual reachability: can both arms take their hands through pre-grasp -> grasp -> lift?

For a candidate bimanual grasp, given as the two palm poses in the robot ``base`` frame, the
checker builds three palm poses per arm:

* **pre-grasp**: the grasp pose moved ``pregrasp_offset`` along +y of the palm frame. The palm
  normal of the ShadowHand is the palm frame's -y axis, so this backs the hand away from the
  object along its approach direction;
* **grasp**: the candidate itself;
* **lift**: the grasp pose moved ``lift_height`` along the base +z axis.

It then checks, in order, and stops at the first failure with a ``reason``:

1. the flange and palm stay inside the layout's workspace box (UR-style safety planes);
2. IK of each arm for each phase (pre-grasp seeded from ``q_init``/home, grasp from the
   pre-grasp solution, lift from the grasp solution, so the sequence is continuous), and no
   joint jumps by more than ``max_joint_jump`` between consecutive phases;
3. collisions at each phase and at ``interp_steps`` joint-space interpolations between
   phases (the arms move synchronously along straight joint-space lines):

   * *arm-arm*: every collision capsule of one arm (read from the arm MJCF) and a capsule
     bounding each palm collision box (read from the hand MJCF) against those of the other
     arm, hand-vs-hand excluded (the grasp optimizer owns hand-hand penetration); the surface
     distance must be >= ``arm_arm_margin``;
   * *arm-table*: every arm capsule against the table box (signed distance of points sampled
     along the capsule axis, minus the radius; >= ``table_margin``), and every corner of the
     palm boxes >= ``hand_table_margin`` from the table (fingers are not checked).

Capsule poses come from Pinocchio's frame placements of the same arm model the IK uses.
Library code: no ROS.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np
import pinocchio as pin

from bidex_arm_ik.ik import ArmIK, IKConfig, IKResult, homogeneous, invert_transform
from bidex_common.arm import (
    ARM_HOME_Q,
    DEFAULT_LAYOUT,
    FLANGE_BODY,
    SIDES,
    DualArmLayout,
    arm_capsules,
)

PHASES: tuple[str, str, str] = ("pregrasp", "grasp", "lift")
_PHASE_LABEL = {"pregrasp": "pre-grasp", "grasp": "grasp", "lift": "lift"}
_TABLE_SAMPLES = 9  # points along each capsule axis for the capsule-table distance


@dataclass(frozen=True)
class ReachabilityConfig:
    """Phase offsets, IK tolerances and collision margins of the reachability filter."""

    pregrasp_offset: float = 0.10  # m along +y of the palm frame (away from the object)
    lift_height: float = 0.15  # m along the base +z axis
    pos_tol: float = 1e-3  # m
    rot_tol: float = math.radians(1.0)  # rad
    max_restarts: int = 20
    seed: int = 0
    max_joint_jump: float = math.pi / 2  # rad, largest joint change between phases
    arm_arm_margin: float = 0.02  # m, clearance between the two arms (and hand vs other arm)
    table_margin: float = 0.01  # m, clearance of the arm links above/around the table
    hand_table_margin: float = 0.0  # m, palm box corners vs the table
    interp_steps: int = 3  # joint-space samples checked strictly between consecutive phases


@dataclass
class BimanualReachability:
    """Outcome of :meth:`ReachabilityChecker.check_bimanual` (all poses in the base frame)."""

    reachable: bool
    reason: str
    q: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # side -> phase -> (6,)
    pos_err_m: dict[str, dict[str, float]] = field(default_factory=dict)
    rot_err_rad: dict[str, dict[str, float]] = field(default_factory=dict)
    palm_poses: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # 4x4
    arm_arm_clearance_m: float | None = None  # smallest over the checked configurations
    table_clearance_m: float | None = None
    time_s: float = 0.0

    def to_dict(self) -> dict:
        """JSON-friendly copy (lists instead of arrays)."""

        def nested(d):
            return {s: {p: np.asarray(v).tolist() for p, v in ph.items()} for s, ph in d.items()}

        return {
            "reachable": self.reachable,
            "reason": self.reason,
            "q": nested(self.q),
            "pos_err_m": {s: dict(v) for s, v in self.pos_err_m.items()},
            "rot_err_rad": {s: dict(v) for s, v in self.rot_err_rad.items()},
            "palm_poses": nested(self.palm_poses),
            "arm_arm_clearance_m": self.arm_arm_clearance_m,
            "table_clearance_m": self.table_clearance_m,
            "time_s": self.time_s,
        }


def pose_matrix(pose) -> np.ndarray:
    """A 4x4 matrix, a (pos, rot (3, 3)) pair or a (pos, quat (w, x, y, z)) pair -> 4x4."""
    if isinstance(pose, np.ndarray) and pose.shape == (4, 4):
        return pose.astype(float)
    pos, rot = pose
    rot = np.asarray(rot, dtype=float)
    if rot.shape == (4,):
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, rot / np.linalg.norm(rot))
        rot = mat.reshape(3, 3)
    return homogeneous(np.asarray(pos, dtype=float), rot)


# ---------------------------------------------------------------------------------------------
# Geometry


def segment_distances(p0, p1, q0, q1) -> np.ndarray:
    """Distances between segments p0-p1 [..., N, 3] and q0-q1 [..., M, 3], all pairs.

    Returns [..., N, M]. Closed form of Ericson, *Real-Time Collision Detection*, 5.1.9,
    vectorised (leading dimensions broadcast)."""
    p0, p1, q0, q1 = (np.asarray(x, dtype=float) for x in (p0, p1, q0, q1))
    d1 = (p1 - p0)[..., :, None, :]
    d2 = (q1 - q0)[..., None, :, :]
    r = p0[..., :, None, :] - q0[..., None, :, :]
    a = np.maximum((d1 * d1).sum(-1), 1e-12)
    e = np.maximum((d2 * d2).sum(-1), 1e-12)
    b = (d1 * d2).sum(-1)
    c = (d1 * r).sum(-1)
    f = (d2 * r).sum(-1)
    denom = a * e - b * b
    s = np.where(denom > 1e-12, np.clip((b * f - c * e) / np.maximum(denom, 1e-12), 0, 1), 0.0)
    t = (b * s + f) / e
    s = np.where(t < 0, np.clip(-c / a, 0, 1), np.where(t > 1, np.clip((b - c) / a, 0, 1), s))
    t = np.clip(t, 0, 1)
    diff = r + d1 * s[..., None] - d2 * t[..., None]
    return np.linalg.norm(diff, axis=-1)


def box_signed_distance(points, center, half) -> np.ndarray:
    """Signed distance of points [..., 3] to an axis-aligned box (negative inside)."""
    q = np.abs(np.asarray(points) - center) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


@functools.lru_cache(maxsize=2)
def palm_collision_boxes(side: str) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
    """The palm body's collision boxes of ``side``: (pos, rot (3, 3), half-size) in the palm."""
    from bidex_common.hand import ROOT_BODY, hand_model

    m = hand_model(side)
    palm = m.body(ROOT_BODY).id
    out = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] != palm or m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue
        if int(m.geom_type[g]) != int(mujoco.mjtGeom.mjGEOM_BOX):
            continue
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.geom_quat[g])
        out.append((m.geom_pos[g].copy(), rot.reshape(3, 3), m.geom_size[g].copy()))
    return tuple(out)


@dataclass(frozen=True)
class _ArmGeometry:
    """Capsules of one arm and hand, each attached to a Pinocchio frame, in local coordinates."""

    names: tuple[str, ...]
    frame_ids: np.ndarray  # [N]
    p0: np.ndarray  # [N, 3] in the frame
    p1: np.ndarray
    radius: np.ndarray  # [N]
    is_hand: np.ndarray  # [N] bool
    palm_corners: np.ndarray  # [K, 3] in the flange frame


def _arm_geometry(model: pin.Model, side: str, layout: DualArmLayout) -> _ArmGeometry:
    names, fids, p0s, p1s, radii, hand = [], [], [], [], [], []
    for cap in arm_capsules():
        names.append(cap.body if cap.geom.endswith("_link") else cap.geom)
        fids.append(model.getFrameId(cap.body))
        p0s.append(cap.p0)
        p1s.append(cap.p1)
        radii.append(cap.radius)
        hand.append(False)
    mount = layout.hand_mount_transform(side)
    corners = []
    for k, (pos, rot, half) in enumerate(palm_collision_boxes(side)):
        axis = int(np.argmax(half))
        others = [i for i in range(3) if i != axis]
        seg = rot[:, axis] * half[axis]
        names.append(f"hand{'' if k == 0 else k}")
        fids.append(model.getFrameId(FLANGE_BODY))
        p0s.append(mount[:3, :3] @ (pos - seg) + mount[:3, 3])
        p1s.append(mount[:3, :3] @ (pos + seg) + mount[:3, 3])
        radii.append(float(np.hypot(half[others[0]], half[others[1]])))
        hand.append(True)
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        local = pos + (signs * half) @ rot.T
        corners.append(local @ mount[:3, :3].T + mount[:3, 3])
    return _ArmGeometry(
        tuple(names), np.array(fids), np.array(p0s), np.array(p1s), np.array(radii),
        np.array(hand), np.concatenate(corners) if corners else np.zeros((0, 3)),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------


class ReachabilityChecker:
    """The IK reachability filter of both arms (one Pinocchio model, shared by the two arms)."""

    def __init__(
        self, config: ReachabilityConfig = ReachabilityConfig(),
        layout: DualArmLayout = DEFAULT_LAYOUT,
    ) -> None:  # fmt: skip
        self.config = config
        self.layout = layout
        self.ik = ArmIK(
            IKConfig(
                pos_tol=config.pos_tol, rot_tol=config.rot_tol,
                max_restarts=config.max_restarts, seed=config.seed,
            )
        )  # fmt: skip
        self.base = {s: layout.base_transform(s) for s in SIDES}
        self.base_inv = {s: invert_transform(self.base[s]) for s in SIDES}
        self.mount = {s: layout.hand_mount_transform(s) for s in SIDES}
        self.mount_inv = {s: invert_transform(self.mount[s]) for s in SIDES}
        self.geometry = {s: _arm_geometry(self.ik.model, s, layout) for s in SIDES}
        self.table = layout.table_box()
        self.home = np.asarray(ARM_HOME_Q, dtype=float)

    # --- poses ------------------------------------------------------------------------------
    def phase_palm_poses(self, palm_pose) -> dict[str, np.ndarray]:
        """Pre-grasp, grasp and lift palm poses (4x4, base frame) of one grasp palm pose."""
        T = pose_matrix(palm_pose)
        pre = T.copy()
        pre[:3, 3] += self.config.pregrasp_offset * T[:3, 1]
        lift = T.copy()
        lift[2, 3] += self.config.lift_height
        return {"pregrasp": pre, "grasp": T, "lift": lift}

    def flange_target(self, side: str, palm: np.ndarray) -> np.ndarray:
        """Flange pose in the arm base frame (4x4) for a palm pose in the base frame."""
        return self.base_inv[side] @ palm @ self.mount_inv[side]

    # --- geometry ---------------------------------------------------------------------------
    def _placements(self, side: str, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Capsule frames (rot [K, N, 3, 3], trans [K, N, 3]) in the base frame for qs [K, 6]."""
        geo = self.geometry[side]
        model, data = self.ik.model, self.ik.data
        fids = [int(f) for f in geo.frame_ids]
        rot = np.empty((len(qs), len(fids), 3, 3))
        trans = np.empty((len(qs), len(fids), 3))
        for k, q in enumerate(qs):
            pin.framesForwardKinematics(model, data, q)
            for i, fid in enumerate(fids):
                M = data.oMf[fid]
                rot[k, i], trans[k, i] = M.rotation, M.translation
        B = self.base[side]
        return np.einsum("ij,knjl->knil", B[:3, :3], rot), trans @ B[:3, :3].T + B[:3, 3]

    def capsules(self, side: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Capsule end points ([N, 3], [N, 3]) of arm + palm of ``side`` at ``q``, base frame."""
        rot, trans = self._placements(side, np.asarray(q, dtype=float)[None])
        geo = self.geometry[side]
        return (np.einsum("nij,nj->ni", rot[0], geo.p0) + trans[0],
                np.einsum("nij,nj->ni", rot[0], geo.p1) + trans[0])  # fmt: skip

    def clearances_batch(self, q_right: np.ndarray, q_left: np.ndarray) -> dict[str, np.ndarray]:
        """Clearances of K configurations of both arms (q_* [K, 6]), base frame, metres.

        ``arm_arm`` [K, N, M]: surface distances between right and left capsules (hand vs hand
        set to inf); ``arm_table`` {side: [K, N]}: capsule-table surface distances (inf for the
        hand capsules); ``hand_table`` {side: [K]}: smallest palm box corner distance."""
        center, half = self.table
        ts = np.linspace(0.0, 1.0, _TABLE_SAMPLES)[None, None, :, None]
        ends, arm_table, hand_table = {}, {}, {}
        for side, qs in (("right", q_right), ("left", q_left)):
            geo = self.geometry[side]
            rot, trans = self._placements(side, np.asarray(qs, dtype=float).reshape(-1, 6))
            p0 = np.einsum("knij,nj->kni", rot, geo.p0) + trans
            p1 = np.einsum("knij,nj->kni", rot, geo.p1) + trans
            ends[side] = (p0, p1)
            pts = p0[:, :, None, :] + ts * (p1 - p0)[:, :, None, :]
            d = box_signed_distance(pts, center, half).min(axis=-1) - geo.radius
            arm_table[side] = np.where(geo.is_hand, np.inf, d)
            if len(geo.palm_corners):
                f = int(np.flatnonzero(geo.is_hand)[0])  # the hand capsules ride on the flange
                corners = np.einsum("kij,cj->kci", rot[:, f], geo.palm_corners) + trans[:, f, None]
                hand_table[side] = box_signed_distance(corners, center, half).min(axis=-1)
            else:
                hand_table[side] = np.full(len(p0), np.inf)
        gr, gl = self.geometry["right"], self.geometry["left"]
        dist = segment_distances(*ends["right"], *ends["left"])
        dist -= gr.radius[:, None] + gl.radius[None, :]
        dist[:, gr.is_hand[:, None] & gl.is_hand[None, :]] = np.inf
        return {"arm_arm": dist, "arm_table": arm_table, "hand_table": hand_table}

    def clearances(self, q_right: np.ndarray, q_left: np.ndarray) -> dict:
        """Clearances at one configuration of both arms: the worst pair/part and distances.

        ``arm_arm`` (m) and ``arm_arm_pair``; ``table_distance`` (m), ``table_part`` and
        ``table_slack`` (distance minus its margin; negative means too close)."""
        return self._worst(self.clearances_batch(q_right[None], q_left[None]), 0)

    def _worst(self, c: dict, k: int) -> dict:
        cfg = self.config
        gr, gl = self.geometry["right"], self.geometry["left"]
        i, j = np.unravel_index(int(np.argmin(c["arm_arm"][k])), c["arm_arm"][k].shape)
        out = {"arm_arm": float(c["arm_arm"][k, i, j]),
               "arm_arm_pair": f"right {gr.names[i]} vs left {gl.names[j]}",
               "table_slack": math.inf, "table_part": "", "table_distance": math.inf}  # fmt: skip
        for side in SIDES:
            d = c["arm_table"][side][k]
            n = int(np.argmin(d))
            cands = [(float(d[n]), cfg.table_margin, f"{side} {self.geometry[side].names[n]}"),
                     (float(c["hand_table"][side][k]), cfg.hand_table_margin, f"{side} hand")]
            for dist, margin, part in cands:
                if dist - margin < out["table_slack"]:
                    out.update(table_slack=dist - margin, table_part=part, table_distance=dist)
        return out

    # --- the filter -------------------------------------------------------------------------
    def _workspace_reason(self, side: str, poses: dict[str, np.ndarray]) -> str:
        """Why one arm's phase poses leave the workspace box, or "" when they do not."""
        lo, hi = np.asarray(self.layout.workspace_lo), np.asarray(self.layout.workspace_hi)
        for phase in PHASES:
            palm = poses[phase]
            flange = palm @ self.mount_inv[side]
            for what, p in (("palm", palm[:3, 3]), ("flange", flange[:3, 3])):
                bad = np.flatnonzero((p < lo) | (p > hi))
                if len(bad):
                    k = int(bad[0])
                    lim, rel = (lo[k], "<") if p[k] < lo[k] else (hi[k], ">")
                    return (f"{side} arm: {_PHASE_LABEL[phase]} pose outside the workspace "
                            f"({what} {'xyz'[k]} = {p[k]:.2f} m {rel} {lim:.2f} m)")
        return ""

    def _ik_reason(self, side: str, poses: dict[str, np.ndarray], q_init,
                   res: BimanualReachability) -> str:  # fmt: skip
        """IK of one arm's three phases in order, each seeded from the previous (the first
        from ``q_init`` or home), with the joint-jump check; solutions and errors go into
        ``res``. The failure reason, or "" when every phase is solved."""
        q_prev = self.home if q_init is None else np.asarray(q_init, dtype=float)
        res.q[side], res.pos_err_m[side], res.rot_err_rad[side] = {}, {}, {}
        for phase in PHASES:
            T = self.flange_target(side, poses[phase])
            r: IKResult = self.ik.solve(T[:3, 3], T[:3, :3], q_prev)
            res.q[side][phase] = r.q
            res.pos_err_m[side][phase] = r.pos_err_m
            res.rot_err_rad[side][phase] = r.rot_err_rad
            if not r.success:
                note = f"; {r.message}" if r.message else ""
                return (f"{side} arm: {_PHASE_LABEL[phase]} pose unreachable (pos err "
                        f"{r.pos_err_m:.3f} m, rot err {math.degrees(r.rot_err_rad):.1f} deg"
                        f"{note})")  # fmt: skip
            if phase != "pregrasp":
                jump = float(np.abs(r.q - q_prev).max())
                if jump > self.config.max_joint_jump:
                    return (f"{side} arm: {_PHASE_LABEL[phase]} needs a joint jump of "
                            f"{jump:.2f} rad from the previous phase (IK branch change)")
            q_prev = r.q
        return ""

    def _phase_path(self, q: dict[str, np.ndarray]) -> tuple[list[str], np.ndarray]:
        """The configurations of one arm checked for collisions: each phase and
        ``interp_steps`` joint-space points between consecutive ones; (labels, qs [K, 6])."""
        steps = np.linspace(0.0, 1.0, self.config.interp_steps + 2)
        labels, qs = [], []
        for k, phase in enumerate(PHASES):
            nxt = PHASES[k + 1] if k + 1 < len(PHASES) else None
            for s in steps[:-1] if nxt else steps[:1]:
                labels.append(_PHASE_LABEL[phase] if s == 0 else (
                    f"{_PHASE_LABEL[phase]} -> {_PHASE_LABEL[nxt]} ({s:.0%})"))  # fmt: skip
                qs.append(q[phase] if s == 0 else (1 - s) * q[phase] + s * q[nxt])
        return labels, np.array(qs)

    def check_arm(self, side: str, palm_pose, q_init: np.ndarray | None = None
                  ) -> BimanualReachability:  # fmt: skip
        """The single-arm part of :meth:`check_bimanual` for one palm pose of ``side``
        (base frame): workspace, IK of the three phases, joint jumps, and this arm's and
        hand's clearance from the table along its path; the other arm is not checked. The
        reachability field (:mod:`bidex_arm_ik.reach_field`) learns this verdict."""
        t0 = time.perf_counter()
        res = BimanualReachability(reachable=False, reason="")
        poses = self.phase_palm_poses(palm_pose)
        res.palm_poses = {side: poses}
        reason = (self._workspace_reason(side, poses)
                  or self._ik_reason(side, poses, q_init, res))  # fmt: skip
        if not reason:
            labels, qs = self._phase_path(res.q[side])
            c = self.clearances_batch(qs, qs)  # only this side's entries are read
            arm, hand = c["arm_table"][side], c["hand_table"][side]
            res.table_clearance_m = float(min(arm.min(), hand.min()))
            names = self.geometry[side].names
            for k, where in enumerate(labels):
                n = int(np.argmin(arm[k]))
                for dist, margin, part in ((float(arm[k, n]), self.config.table_margin,
                                            names[n]),
                                           (float(hand[k]), self.config.hand_table_margin,
                                            "hand")):  # fmt: skip
                    if dist < margin and not reason:
                        reason = (f"{side} {part} hits the table at {where} (clearance "
                                  f"{dist:.3f} m < {margin:.3f} m)")
                if reason:
                    break
        res.reason, res.reachable = reason, not reason
        res.time_s = time.perf_counter() - t0
        return res

    def check_bimanual(
        self, right_palm_pose, left_palm_pose, q_init: dict[str, np.ndarray] | None = None
    ) -> BimanualReachability:
        """Check one bimanual grasp (palm poses in the base frame); see the module docstring."""
        t0 = time.perf_counter()
        cfg = self.config
        res = BimanualReachability(reachable=False, reason="")
        poses = {"right": self.phase_palm_poses(right_palm_pose),
                 "left": self.phase_palm_poses(left_palm_pose)}  # fmt: skip
        res.palm_poses = poses

        def done(reason: str) -> BimanualReachability:
            res.reason = reason
            res.reachable = not reason
            res.time_s = time.perf_counter() - t0
            return res

        for side in SIDES:
            reason = self._workspace_reason(side, poses[side])
            if reason:
                return done(reason)
        for side in SIDES:
            reason = self._ik_reason(side, poses[side], None if q_init is None
                                     else q_init[side], res)  # fmt: skip
            if reason:
                return done(reason)

        labels, q_right = self._phase_path(res.q["right"])
        _, q_left = self._phase_path(res.q["left"])
        c = self.clearances_batch(q_right, q_left)
        aa = c["arm_arm"].min(axis=(1, 2))
        table = np.min([np.min(c["arm_table"][s], axis=1) for s in SIDES]
                       + [c["hand_table"][s] for s in SIDES], axis=0)  # fmt: skip
        res.arm_arm_clearance_m, res.table_clearance_m = float(aa.min()), float(table.min())
        for k, where in enumerate(labels):
            w = self._worst(c, k)
            if w["arm_arm"] < cfg.arm_arm_margin:
                return done(
                    f"arms collide at {where} ({w['arm_arm_pair']}, clearance "
                    f"{w['arm_arm']:.3f} m < {cfg.arm_arm_margin:.3f} m)"
                )
            if w["table_slack"] < 0.0:
                margin = w["table_distance"] - w["table_slack"]
                return done(
                    f"{w['table_part']} hits the table at {where} (clearance "
                    f"{w['table_distance']:.3f} m < {margin:.3f} m)"
                )
        return done("")


# ---------------------------------------------------------------------------------------------
# Flattened arm joint solutions (FilterReachable.arm_joint_solutions)

#: arm joints per solution (UR5e, ``bidex_common.arm.arm_joint_names()`` order)
ARM_DOF = 6
#: values per reachable grasp in the flattened layout: 2 arms x 3 phases x 6 joints
SOLUTION_SIZE = len(SIDES) * len(PHASES) * ARM_DOF


def flatten_solutions(solutions) -> np.ndarray:
    """Arm joint solutions of G reachable grasps -> one flat float64 array (G * 36,).

    ``solutions``: per grasp a ``BimanualReachability`` (its ``q``) or a ``{side: {phase:
    (6,)}}`` dict. Order, outermost first: grasp (as given), arm side in ``SIDES`` (right,
    left), phase in ``PHASES`` (pregrasp, grasp, lift), joint in ``arm_joint_names()`` order
    (shoulder_pan ... wrist_3). So value ``((g * 2 + s) * 3 + p) * 6 + j`` is joint j of arm s
    in phase p of grasp g. :func:`unflatten_solutions` is the inverse."""
    out = np.empty((len(solutions), len(SIDES), len(PHASES), ARM_DOF))
    for g, sol in enumerate(solutions):
        q = sol.q if isinstance(sol, BimanualReachability) else sol
        for s, side in enumerate(SIDES):
            for p, phase in enumerate(PHASES):
                try:
                    v = np.asarray(q[side][phase], dtype=float).reshape(-1)
                except KeyError as exc:
                    raise ValueError(f"solution {g} has no {side} {phase} joints") from exc
                if v.shape != (ARM_DOF,):
                    raise ValueError(f"solution {g}: {side} {phase} has {v.size} joints, "
                                     f"expected {ARM_DOF}")  # fmt: skip
                out[g, s, p] = v
    return out.reshape(-1)


def unflatten_solutions(flat) -> list[dict[str, dict[str, np.ndarray]]]:
    """Inverse of :func:`flatten_solutions`: per grasp ``{side: {phase: q (6,)}}``."""
    a = np.asarray(flat, dtype=float).reshape(-1)
    if a.size % SOLUTION_SIZE:
        raise ValueError(f"{a.size} values is not a whole number of {SOLUTION_SIZE}-value "
                         "solutions (2 arms x 3 phases x 6 joints)")  # fmt: skip
    a = a.reshape(-1, len(SIDES), len(PHASES), ARM_DOF)
    return [{side: {phase: a[g, s, p].copy() for p, phase in enumerate(PHASES)}
             for s, side in enumerate(SIDES)} for g in range(len(a))]  # fmt: skip


@functools.lru_cache(maxsize=1)
def _default_checker() -> ReachabilityChecker:
    return ReachabilityChecker()


def check_bimanual(
    right_palm_pose,
    left_palm_pose,
    q_init: dict[str, np.ndarray] | None = None,
    checker: ReachabilityChecker | None = None,
) -> BimanualReachability:
    """Check one bimanual grasp with ``checker`` (default: a cached default-config checker)."""
    return (checker or _default_checker()).check_bimanual(right_palm_pose, left_palm_pose, q_init)


def pairs_reachable(pos: np.ndarray, rot: np.ndarray,
                    checker: ReachabilityChecker | None = None) -> np.ndarray:  # fmt: skip
    """The exact filter's verdict on M hand pairs (pos [M, 2, 3], rot [M, 2, 3, 3], base frame,
    hand order right, left) -> bool [M]. IK is per pose (Pinocchio), so this loops; callers
    check only the pairs a cheaper test (the reachability field) leaves in."""
    checker = checker or _default_checker()
    pos, rot = np.asarray(pos, dtype=float), np.asarray(rot, dtype=float)
    out = np.zeros(len(pos), dtype=bool)
    for i in range(len(pos)):
        right, left = homogeneous(pos[i, 0], rot[i, 0]), homogeneous(pos[i, 1], rot[i, 1])
        out[i] = checker.check_bimanual(right, left).reachable
    return out
