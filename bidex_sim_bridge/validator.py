"""The MuJoCo grasp validation protocol (README, "How the pieces are built").

Per grasp: both palms float, welded (compliantly) to mocap targets at the wrist poses; the
44 finger joints start at the grasp joints and are servoed to them plus a small pre-squeeze
in the flexion direction; the object (real hollow-object mass) is free. From that same
start the world's gravity points along +x, -x, +y, -y, +z, -z in turn, each held for
``hold_s``. A grasp succeeds iff in every direction the object never moves more than 2 cm
nor turns more than 15 degrees during the hold, and at the start the hand-object, hand-hand
and within-hand (finger-finger, finger-palm) penetrations are each below 1 mm. Within a hand
the overlaps that the model has at rest (:func:`bidex_common.hand.rest_overlaps`) are
excluded; every other pair of finger groups collides during the hold too (see ``scene.py``),
so fingers cannot slide through each other while holding.

``PROTOCOL_VERSION`` names this protocol; every results file records it. Version 1 did not
check or simulate within-hand collisions.

Taking the maximum displacement over the hold (not only the end value) is stricter than
"at the end" and is what lets us stop a rollout early. Directions run stage by stage over
the whole batch; a grasp that fails one direction is not simulated in the remaining ones
(their entries are NaN). Rollouts run in C++ threads (``mujoco.rollout``); each grasp's
trajectory is independent of batch size and thread count.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np
from mujoco import rollout

from bidex_common.grasp import BimanualGrasp, GraspError
from bidex_common.hand import SIDES, HandActuation, finger_joint_limits
from bidex_common.rotations import matrix_to_quat_np
from bidex_sim_bridge.scene import ContactParams, ValidationScene, build_validation_scene

PROTOCOL_VERSION = "2"
DIRECTIONS: tuple[str, ...] = ("+x", "-x", "+y", "-y", "+z", "-z")
_DIR_VECTORS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_CONTROL_SPEC = (
    mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS
    | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)  # fmt: skip


@dataclass(frozen=True)
class ValidationConfig:
    hold_s: float = 1.7  # >= 1.67 s: the paper's 100 Isaac steps at 1/60 s
    max_translation_m: float = 0.02
    max_rotation_deg: float = 15.0
    max_penetration_m: float = 0.001
    max_hand_hand_penetration_m: float = 0.001
    max_self_penetration_m: float = 0.001  # within one hand, rest overlaps excluded
    # Pre-squeeze added to every flexion joint target: with kp = 6 N m/rad that is 0.3 N m
    # per joint, ~12 N at a fingertip (a firm human pinch), on top of the grasp pose.
    squeeze_rad: float = 0.05
    gravity: float = 9.81
    check_every_s: float = 0.2  # early-exit granularity
    threads: int = 2
    contact: ContactParams = field(default_factory=ContactParams)
    actuation: HandActuation = field(default_factory=HandActuation)


@dataclass
class ValidationResult:
    """Per-grasp verdicts; direction columns follow ``DIRECTIONS``."""

    success: np.ndarray  # (B,) bool
    translation_m: np.ndarray  # (B, 6) max displacement during each hold; NaN = not run
    rotation_deg: np.ndarray  # (B, 6)
    direction_ok: np.ndarray  # (B, 6) bool (False where not run)
    max_penetration_mm: np.ndarray  # (B,) hand-object, at the start
    hand_hand_penetration_mm: np.ndarray  # (B,)
    self_penetration_mm: np.ndarray  # (B,) deepest within-hand overlap of either hand
    # "" on success, else penetration | hand_collision | self_collision | slip:<dir> | invalid:..
    reason: list[str]
    wall_s: float = 0.0

    def __len__(self) -> int:
        return len(self.reason)

    @property
    def n_success(self) -> int:
        return int(self.success.sum())

    def summary(self) -> dict:
        reasons: dict[str, int] = {}
        for r in self.reason:
            key = r.split(":")[0] if r.startswith("invalid") else r
            if key:
                reasons[key] = reasons.get(key, 0) + 1
        n = len(self)
        return {
            "n_candidates": n,
            "n_success": self.n_success,
            "success_rate": self.n_success / n if n else 0.0,
            "failure_reasons": dict(sorted(reasons.items())),
            "wall_s": round(self.wall_s, 3),
            "grasps_per_s": round(n / self.wall_s, 2) if self.wall_s > 0 else None,
        }

    def rows(self) -> list[dict]:
        out = []
        for b in range(len(self)):
            out.append({
                "success": bool(self.success[b]),
                "reason": self.reason[b],
                "max_penetration_mm": _num(self.max_penetration_mm[b]),
                "hand_hand_penetration_mm": _num(self.hand_hand_penetration_mm[b]),
                "self_penetration_mm": _num(self.self_penetration_mm[b]),
                "directions": {
                    d: {"translation_m": _num(self.translation_m[b, k]),
                        "rotation_deg": _num(self.rotation_deg[b, k])}
                    for k, d in enumerate(DIRECTIONS)
                },
            })  # fmt: skip
        return out


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)


def squeeze_direction(side: str) -> np.ndarray:
    """+1/-1 on flexion joints (toward the larger-magnitude limit), 0 on symmetric ones."""
    lim = finger_joint_limits(side)
    mag_hi, mag_lo = np.abs(lim[:, 1]), np.abs(lim[:, 0])
    return np.where(np.isclose(mag_hi, mag_lo), 0.0, np.where(mag_hi > mag_lo, 1.0, -1.0))


class GraspValidator:
    """Validates batches of grasps on one object; reuse it across batches of that object."""

    def __init__(self, asset, config: ValidationConfig = ValidationConfig()) -> None:
        self.asset = asset
        self.config = config
        self.scene: ValidationScene = build_validation_scene(
            asset, config.contact, config.actuation
        )
        self.model = self.scene.model
        self._datas = [mujoco.MjData(self.model) for _ in range(max(1, config.threads))]
        self._squeeze = {s: squeeze_direction(s) for s in SIDES}
        self._limits = {s: finger_joint_limits(s) for s in SIDES}
        self._nstate = mujoco.mj_stateSize(self.model, _STATE_SPEC)
        self._hand_of_geom = np.full(self.model.ngeom, -1)
        for h, side in enumerate(SIDES):
            self._hand_of_geom[np.isin(self.model.geom_bodyid, self.scene.hand_bodies[side])] = h
        self._is_object_geom = np.zeros(self.model.ngeom, dtype=bool)
        self._is_object_geom[self.scene.object_geoms] = True

    # --- set-up ----------------------------------------------------------------------------
    def _initial(self, grasps: BimanualGrasp) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                        np.ndarray, np.ndarray]:  # fmt: skip
        """Initial states, control vectors and start penetrations (hand-object, hand-hand,
        within-hand) for valid grasps."""
        m, d, sc = self.model, self._datas[0], self.scene
        b = len(grasps)
        quats = matrix_to_quat_np(grasps.wrist_rot)  # (B, 2, 4)
        states = np.empty((b, self._nstate))
        controls = np.empty((b, m.nu + 7 * m.nmocap))
        pen = np.zeros(b)
        hand_pen = np.zeros(b)
        self_pen = np.zeros(b)
        for i in range(b):  # MuJoCo set-up per grasp: a C call each, no simulation
            mujoco.mj_resetData(m, d)
            d.qpos[sc.object_qpos] = [0, 0, 0, 1, 0, 0, 0]
            for h, side in enumerate(SIDES):
                q = grasps.joints[i, h]
                d.qpos[sc.hand_qpos[side]] = q
                target = np.clip(q + self.config.squeeze_rad * self._squeeze[side],
                                 self._limits[side][:, 0], self._limits[side][:, 1])  # fmt: skip
                d.ctrl[sc.hand_ctrl[side]] = target
                d.mocap_pos[sc.mocap_id[side]] = grasps.wrist_pos[i, h]
                d.mocap_quat[sc.mocap_id[side]] = quats[i, h]
                d.qpos[sc.wrist_qpos[side]] = np.concatenate([grasps.wrist_pos[i, h], quats[i, h]])
            mujoco.mj_forward(m, d)
            for c in d.contact[: d.ncon]:
                depth = -float(c.dist)
                h1, h2 = self._hand_of_geom[c.geom1], self._hand_of_geom[c.geom2]
                if self._is_object_geom[c.geom1] or self._is_object_geom[c.geom2]:
                    pen[i] = max(pen[i], depth)
                elif h1 >= 0 and h2 >= 0 and h1 != h2:
                    hand_pen[i] = max(hand_pen[i], depth)
                elif h1 >= 0 and h1 == h2:  # rest overlaps are excluded in the scene
                    self_pen[i] = max(self_pen[i], depth)
            mujoco.mj_getState(m, d, states[i], _STATE_SPEC)
            controls[i, : m.nu] = d.ctrl
            controls[i, m.nu : m.nu + 3 * m.nmocap] = d.mocap_pos.ravel()
            controls[i, m.nu + 3 * m.nmocap :] = d.mocap_quat.ravel()
        return states, controls, pen, hand_pen, self_pen

    def start_overlaps(self, grasps: BimanualGrasp) -> dict[str, np.ndarray]:
        """The protocol's first, static test without simulating: per grasp the deepest
        hand-object, hand-hand and within-hand overlap [m] at the grasp pose, and whether all
        three are under the protocol's limits (``ok``)."""
        if grasps.frame != "object":
            raise GraspError("the validator needs grasps in the object frame")
        _, _, pen, hand_pen, self_pen = self._initial(grasps)
        c = self.config
        ok = ((pen < c.max_penetration_m) & (hand_pen < c.max_hand_hand_penetration_m)
              & (self_pen < c.max_self_penetration_m))  # fmt: skip
        return {"penetration": pen, "hand_hand": hand_pen, "self": self_pen, "ok": ok}

    # --- protocol --------------------------------------------------------------------------
    def validate(self, grasps: BimanualGrasp, on_invalid: str = "mark",
                 skip: list[str | None] | None = None) -> ValidationResult:  # fmt: skip
        """Run the protocol. ``on_invalid="mark"`` fails bad grasps with ``invalid:<field>``
        and validates the rest; ``"raise"`` raises GraspError naming the field instead.
        ``skip[i]``, when not None, fails grasp i with that reason without simulating it
        (e.g. candidates an energy filter already rejected)."""
        import time

        t0 = time.perf_counter()
        if grasps.frame != "object":
            raise GraspError("the validator needs grasps in the object frame")
        b = len(grasps)
        problems = grasps.problems()
        if on_invalid == "raise":
            grasps.check()
        reason = [f"invalid:{p}" if p else "" for p in problems]
        if skip is not None:
            if len(skip) != b:
                raise ValueError(f"skip has {len(skip)} entries for {b} grasps")
            reason = [r or (s or "") for r, s in zip(reason, skip, strict=True)]
        trans = np.full((b, 6), np.nan)
        rot = np.full((b, 6), np.nan)
        ok_dir = np.zeros((b, 6), dtype=bool)
        pen_mm = np.full(b, np.nan)
        hand_mm = np.full(b, np.nan)
        self_mm = np.full(b, np.nan)
        valid = np.array([r == "" for r in reason], dtype=bool)
        idx = np.flatnonzero(valid)
        if idx.size:
            states, controls, pen, hand_pen, self_pen = self._initial(grasps[idx])
            pen_mm[idx], hand_mm[idx], self_mm[idx] = pen * 1e3, hand_pen * 1e3, self_pen * 1e3
            alive = np.ones(idx.size, dtype=bool)
            for k, i in enumerate(idx):
                if pen[k] >= self.config.max_penetration_m:
                    reason[i], alive[k] = "penetration", False
                elif hand_pen[k] >= self.config.max_hand_hand_penetration_m:
                    reason[i], alive[k] = "hand_collision", False
                elif self_pen[k] >= self.config.max_self_penetration_m:
                    reason[i], alive[k] = "self_collision", False
            for dk, dname in enumerate(DIRECTIONS):
                run = np.flatnonzero(alive)
                if run.size == 0:
                    break
                t_max, r_max, fail = self._hold(states[run], controls[run], dk)
                trans[idx[run], dk], rot[idx[run], dk] = t_max, r_max
                ok_dir[idx[run], dk] = ~fail
                for k in run[fail]:
                    reason[idx[k]] = f"slip:{dname}"
                alive[run[fail]] = False
        success = np.array([r == "" for r in reason], dtype=bool)
        return ValidationResult(success, trans, rot, ok_dir, pen_mm, hand_mm, self_mm, reason,
                                time.perf_counter() - t0)  # fmt: skip

    def _hold(self, states: np.ndarray, controls: np.ndarray, direction: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
        """Simulate one gravity direction for the given start states, with early exit."""
        cfg, m = self.config, self.model
        m.opt.gravity[:] = cfg.gravity * _DIR_VECTORS[direction]
        n = states.shape[0]
        q0 = self.scene.object_qpos.start + 1  # +1: the state vector starts with time
        start_pos = states[:, q0 : q0 + 3].copy()
        start_quat = states[:, q0 + 3 : q0 + 7].copy()
        t_max, r_max = np.zeros(n), np.zeros(n)
        fail = np.zeros(n, dtype=bool)
        cur = states.copy()
        total = int(math.ceil(cfg.hold_s / m.opt.timestep))
        chunk = max(1, int(round(cfg.check_every_s / m.opt.timestep)))
        done = 0
        with rollout.Rollout(nthread=len(self._datas)) as pool:
            while done < total:
                active = np.flatnonzero(~fail)
                if active.size == 0:
                    break
                steps = min(chunk, total - done)
                traj, _ = pool.rollout(
                    m, self._datas, cur[active], controls[active][:, None, :],
                    control_spec=_CONTROL_SPEC, nstep=steps,
                )  # fmt: skip
                pos = traj[:, :, q0 : q0 + 3]
                quat = traj[:, :, q0 + 3 : q0 + 7]
                disp = np.linalg.norm(pos - start_pos[active, None], axis=-1).max(axis=1)
                dots = np.abs((quat * start_quat[active, None]).sum(-1)).clip(0, 1)
                ang = np.degrees(2 * np.arccos(dots)).max(axis=1)
                bad = ~np.isfinite(traj[:, -1]).all(axis=1)  # diverged: counts as a slip
                disp[bad], ang[bad] = np.inf, np.inf
                t_max[active] = np.maximum(t_max[active], disp)
                r_max[active] = np.maximum(r_max[active], ang)
                fail[active] = (t_max[active] >= cfg.max_translation_m) | (
                    r_max[active] >= cfg.max_rotation_deg
                )
                cur[active] = traj[:, -1]
                done += steps
        return t_max, r_max, fail


def validate_grasps(asset, grasps: BimanualGrasp, config: ValidationConfig = ValidationConfig(),
                    on_invalid: str = "mark") -> ValidationResult:  # fmt: skip
    """One-shot helper: build the scene for ``asset`` and validate ``grasps``."""
    return GraspValidator(asset, config).validate(grasps, on_invalid=on_invalid)


def config_dict(config: ValidationConfig) -> dict:
    return asdict(config)


#: The settings ``sensitivity`` varies: Coulomb friction and the wrist's stiffness. ``None``
#: is the protocol's weld (solref 0.008 s, about 9.5e3 N/m for a 0.61 kg hand).
SENSITIVITY_FRICTION: tuple[float, ...] = (0.6, 1.0)
SENSITIVITY_WRIST_N_PER_M: tuple[float | None, ...] = (1e3, None)
HAND_MASS_KG = 0.611  # one ShadowHand's subtree mass in this model (critical wrist damping)


def wrist_solref(stiffness_n_per_m: float | None) -> tuple[float, float]:
    """The weld's solref for a wrist of the given stiffness, critically damped, or the
    protocol's default for None. MuJoCo's direct solref (-k, -b) is a reference
    *acceleration* per metre, so a force stiffness is divided by the hand's mass (the
    default's time constant 0.008 s is 1 / 0.008^2 = 15625 s^-2, about 9.5e3 N/m)."""
    if stiffness_n_per_m is None:
        return ContactParams().wrist_solref
    k = float(stiffness_n_per_m) / HAND_MASS_KG
    return (-k, -2.0 * math.sqrt(k))


def sensitivity(asset, grasps: BimanualGrasp, config: ValidationConfig = ValidationConfig(),
                friction: tuple[float, ...] = SENSITIVITY_FRICTION,
                wrist: tuple[float | None, ...] = SENSITIVITY_WRIST_N_PER_M) -> list[dict]:
    """Validate the same grasps under every (friction, wrist stiffness) pair: how much the
    verdicts depend on the two settings a real rig differs in most. One row per pair."""
    from dataclasses import replace

    rows = []
    for mu in friction:
        for k in wrist:
            contact = replace(config.contact, friction=mu, wrist_solref=wrist_solref(k))
            res = GraspValidator(asset, replace(config, contact=contact)).validate(grasps)
            rows.append({"friction": mu, "wrist_n_per_m": k if k is not None else "weld",
                         "n": len(res), "n_success": res.n_success,
                         "success_rate": round(res.n_success / len(res), 4) if len(res) else None})
    return rows
