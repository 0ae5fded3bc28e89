"""Pinocchio inverse kinematics of one arm (the MJCF of :mod:`bidex_common.arm`).

Damped least squares on the SE(3) log error of the flange frame (Pinocchio's ``log6`` and
``Jlog6`` with the local frame Jacobian), a clamped step, clipping to the joint limits, and
seeded random restarts. Poses are *flange* poses in the *arm base* frame (DH frame 0); use
:func:`palm_to_flange` and :func:`base_to_arm` to get there from a palm pose in the robot
base frame. Library code: no ROS.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from bidex_common.arm import (
    DEFAULT_LAYOUT,
    FLANGE_BODY,
    UR5E_DH,
    DualArmLayout,
    arm_mjcf,
)

# An upper bound on the distance from the shoulder-lift axis point (0, 0, d1) to the wrist
# point (DH frame 5, the flange moved -d6 along its z): |a2| + |a3| + d4 + d5.
_REACH_BOUND = abs(UR5E_DH[1].a) + abs(UR5E_DH[2].a) + UR5E_DH[3].d + UR5E_DH[4].d
_SHOULDER = np.array([0.0, 0.0, UR5E_DH[0].d])
_D6 = UR5E_DH[5].d


@dataclass(frozen=True)
class IKConfig:
    """Solver settings. Tolerances decide ``success``; the solver stops once it is 10x tighter."""

    pos_tol: float = 1e-3  # m
    rot_tol: float = math.radians(1.0)  # rad
    max_iters: int = 30  # per attempt
    max_restarts: int = 20  # random restarts after the first attempt
    damping: float = 1e-6  # Levenberg-Marquardt damping, added to 1e-3 * |error|^2
    max_step: float = 0.6  # rad, the largest joint step norm of one iteration
    seed: int = 0  # restarts are drawn from a fixed, seeded table: solves are reproducible


@dataclass
class IKResult:
    """Joint solution and how well it meets the target (errors of the returned ``q``)."""

    q: np.ndarray
    success: bool
    pos_err_m: float
    rot_err_rad: float
    iterations: int
    restarts: int
    message: str = field(default="")


@functools.lru_cache(maxsize=4)
def pinocchio_arm_model(prefix: str = "") -> pin.Model:
    """Pinocchio model of one arm, parsed from :func:`arm_mjcf` (the text MuJoCo compiles)."""
    fd, path = tempfile.mkstemp(suffix=".xml", prefix="bidex_arm_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(arm_mjcf(prefix))
        return pin.buildModelFromMJCF(path)
    finally:
        os.unlink(path)


def _rot_angle(rot: np.ndarray) -> float:
    return float(math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(rot) - 1.0)))))


class ArmIK:
    """IK of one arm; one instance is not thread-safe (it owns a ``pin.Data``)."""

    def __init__(self, config: IKConfig = IKConfig(), prefix: str = "") -> None:
        self.config = config
        self.model = pinocchio_arm_model(prefix)
        self.data = self.model.createData()
        self.frame_id = self.model.getFrameId(f"{prefix}{FLANGE_BODY}")
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        rng = np.random.default_rng(config.seed)
        # Restart seeds: uniform in the limits, but at most +-pi (wider ranges add no pose).
        lo, hi = np.maximum(self.lower, -math.pi), np.minimum(self.upper, math.pi)
        self._restarts = rng.uniform(lo, hi, size=(max(config.max_restarts, 1) + 1, 6))
        self._eye6 = np.eye(6)

    # ---------------------------------------------------------------------------------------
    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flange (pos (3,), rot (3, 3)) in the arm base frame."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        M = pin.updateFramePlacement(self.model, self.data, self.frame_id)
        return M.translation.copy(), M.rotation.copy()

    def frame_placements(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """4x4 pose of every body frame (names as in the MJCF) in the arm base frame."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        out = {}
        for i, frame in enumerate(self.model.frames):
            if frame.type == pin.FrameType.BODY:
                out[frame.name] = self.data.oMf[i].homogeneous.copy()
        return out

    def in_reach(self, target_pos: np.ndarray, target_rot: np.ndarray) -> bool:
        """Cheap necessary condition: the wrist point lies within the arm's reach sphere."""
        wrist = np.asarray(target_pos) - _D6 * np.asarray(target_rot)[:, 2]
        return float(np.linalg.norm(wrist - _SHOULDER)) <= _REACH_BOUND

    # ---------------------------------------------------------------------------------------
    def _attempt(self, q: np.ndarray, target: pin.SE3, iters: int) -> tuple[np.ndarray, int]:
        cfg = self.config
        model, data, fid = self.model, self.data, self.frame_id
        stop_pos, stop_rot = 0.1 * cfg.pos_tol, 0.1 * cfg.rot_tol
        tpos = target.translation
        for it in range(iters):
            pin.forwardKinematics(model, data, q)
            M = pin.updateFramePlacement(model, data, fid)
            dM = M.actInv(target)
            err = pin.log6(dM).vector
            if (
                np.linalg.norm(M.translation - tpos) < stop_pos
                and np.linalg.norm(err[3:]) < stop_rot
            ):
                return q, it
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
            J = pin.Jlog6(dM.inverse()) @ J  # as in the Pinocchio IK example
            lam = cfg.damping + 1e-3 * float(err @ err)
            dq = J.T @ np.linalg.solve(J @ J.T + lam * self._eye6, err)
            n = np.linalg.norm(dq)
            if n > cfg.max_step:
                dq *= cfg.max_step / n
            q = np.clip(q + dq, self.lower, self.upper)
            if n < 1e-9:
                break  # stuck (singular or at a limit): let the caller restart
        return q, iters

    def _errors(self, q: np.ndarray, target: pin.SE3) -> tuple[float, float]:
        pin.forwardKinematics(self.model, self.data, q)
        M = pin.updateFramePlacement(self.model, self.data, self.frame_id)
        pos_err = float(np.linalg.norm(M.translation - target.translation))
        return pos_err, _rot_angle(M.rotation.T @ target.rotation)

    def solve(
        self,
        target_pos: np.ndarray,
        target_rot: np.ndarray,
        q_init: np.ndarray | None = None,
        *,
        max_restarts: int | None = None,
    ) -> IKResult:
        """Joint angles putting the flange at (``target_pos``, ``target_rot``), arm base frame.

        Starts from ``q_init`` (default: the first seeded restart), then restarts from seeded
        random configurations until the tolerances are met. Returns the best solution found
        (lowest position + rotation error) with its errors; ``success`` says whether it meets
        the tolerances. Targets outside the reach sphere get one attempt and no restarts.
        """
        cfg = self.config
        target = pin.SE3(np.asarray(target_rot, dtype=float), np.asarray(target_pos, dtype=float))
        restarts = cfg.max_restarts if max_restarts is None else max_restarts
        reachable = self.in_reach(target.translation, target.rotation)
        if not reachable:
            restarts = 0
        q0 = self._restarts[0] if q_init is None else np.asarray(q_init, dtype=float)
        q0 = np.clip(q0, self.lower, self.upper)
        best: tuple[float, np.ndarray, float, float] | None = None
        total_iters = 0
        for r in range(restarts + 1):
            start = q0 if r == 0 else self._restarts[r % len(self._restarts)]
            q, iters = self._attempt(start.copy(), target, cfg.max_iters)
            total_iters += iters
            pos_err, rot_err = self._errors(q, target)
            score = pos_err + 0.1 * rot_err  # 1 mm ~ 0.57 deg
            if best is None or score < best[0]:
                best = (score, q, pos_err, rot_err)
            if pos_err < cfg.pos_tol and rot_err < cfg.rot_tol:
                return IKResult(q, True, pos_err, rot_err, total_iters, r)
        assert best is not None
        _, q, pos_err, rot_err = best
        msg = "beyond the arm's reach" if not reachable else "no solution within tolerance"
        return IKResult(q, False, pos_err, rot_err, total_iters, restarts, msg)

    def solve_batch(
        self,
        targets_pos: np.ndarray,
        targets_rot: np.ndarray,
        q_init: np.ndarray | None = None,
    ) -> list[IKResult]:
        """Solve B targets ([B, 3], [B, 3, 3]); ``q_init`` is None, one (6,) seed or [B, 6]."""
        targets_pos = np.asarray(targets_pos, dtype=float).reshape(-1, 3)
        targets_rot = np.asarray(targets_rot, dtype=float).reshape(-1, 3, 3)
        if q_init is not None:
            q_init = np.broadcast_to(np.asarray(q_init, dtype=float), (len(targets_pos), 6))
        return [
            self.solve(p, R, None if q_init is None else q_init[i])
            for i, (p, R) in enumerate(zip(targets_pos, targets_rot, strict=True))
        ]


# ---------------------------------------------------------------------------------------------
# Frame helpers (4x4 arithmetic on plain numpy)


def homogeneous(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(pos (3,), rot (3, 3)) -> 4x4."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(rot, dtype=float)
    T[:3, 3] = np.asarray(pos, dtype=float)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def palm_to_flange(
    palm_pos: np.ndarray, palm_rot: np.ndarray, side: str, layout: DualArmLayout = DEFAULT_LAYOUT
) -> tuple[np.ndarray, np.ndarray]:
    """Flange pose that puts the palm of ``side`` at (``palm_pos``, ``palm_rot``), same frame."""
    T = homogeneous(palm_pos, palm_rot) @ invert_transform(layout.hand_mount_transform(side))
    return T[:3, 3].copy(), T[:3, :3].copy()


def flange_to_palm(
    flange_pos: np.ndarray, flange_rot: np.ndarray, side: str,
    layout: DualArmLayout = DEFAULT_LAYOUT,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Palm pose of ``side`` given its flange pose (inverse of :func:`palm_to_flange`)."""
    T = homogeneous(flange_pos, flange_rot) @ layout.hand_mount_transform(side)
    return T[:3, 3].copy(), T[:3, :3].copy()


def base_to_arm(
    pos: np.ndarray, rot: np.ndarray, side: str, layout: DualArmLayout = DEFAULT_LAYOUT
) -> tuple[np.ndarray, np.ndarray]:
    """A pose in the robot base frame -> the same pose in the arm base frame of ``side``."""
    T = invert_transform(layout.base_transform(side)) @ homogeneous(pos, rot)
    return T[:3, 3].copy(), T[:3, :3].copy()


def arm_to_base(
    pos: np.ndarray, rot: np.ndarray, side: str, layout: DualArmLayout = DEFAULT_LAYOUT
) -> tuple[np.ndarray, np.ndarray]:
    """A pose in the arm base frame of ``side`` -> the robot base frame."""
    T = layout.base_transform(side) @ homogeneous(pos, rot)
    return T[:3, 3].copy(), T[:3, :3].copy()
