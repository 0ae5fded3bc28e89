"""The robot stand-in: MuJoCo simulation of :mod:`bidex_sim_bridge.robot_scene` (no ROS).

>>> sim = RobotSim("pot/003", seed=0)                    # doctest: +SKIP
>>> sim.move_arms({"right": q_right}, duration_s=2.0)    # doctest: +SKIP
>>> rgb, depth = sim.render_rgbd()                       # doctest: +SKIP

Frames and camera convention. Everything is expressed in the robot ``base`` frame, which is
the MuJoCo world frame. Images follow the OpenCV pinhole convention: pixel (u, v) = (column,
row), row 0 at the top, pixel centres at integer coordinates; the camera frame is the optical
frame, x right, y down, z forward (MuJoCo's camera frame, x right, y up, looking along -z, is
turned by pi about its x axis). :meth:`RobotSim.camera_info` gives fx = fy = (H/2)/tan(fovy/2),
cx = (W-1)/2, cy = (H-1)/2 (no distortion); :meth:`RobotSim.camera_extrinsic` gives the 4x4
``T_base_camera`` (p_base = T @ p_camera). Depth is the z coordinate in that optical frame
[m] (what an RGB-D sensor reports), 0 where nothing was hit ("no return").

Realism options: ``depth_noise_std_m`` adds Gaussian noise to each valid depth pixel;
``extrinsic_error = (rot_deg, trans_m)`` perturbs the *reported* extrinsic (never the true
camera) by a rotation of ``rot_deg`` about a random axis through the camera centre and a
translation of ``trans_m`` in a random direction, drawn once per seed, as a calibrated real
camera is off by a little. ``realtime_factor`` None runs as fast as possible; ``f`` keeps
simulated time at most ``f`` times wall time.

Rendering uses ``mujoco.Renderer`` with ``MUJOCO_GL=egl`` (set here if unset before MuJoCo is
first imported; a process that imported MuJoCo earlier without it gets an EGL context anyway,
see :func:`make_renderer`).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math  # noqa: E402
import time  # noqa: E402

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from bidex_common.arm import DEFAULT_LAYOUT, SIDES, DualArmLayout  # noqa: E402
from bidex_common.hand import HandActuation  # noqa: E402
from bidex_sim_bridge.robot_scene import (  # noqa: E402
    DEFAULT_CAMERA,
    BoardConfig,
    CameraConfig,
    RobotScene,
    build_robot_scene,
)
from bidex_sim_bridge.scene import ContactParams  # noqa: E402

#: MuJoCo camera frame (x right, y up, looking along -z) -> OpenCV optical frame.
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


def make_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A ``mujoco.Renderer``; headless EGL even when MuJoCo was imported without MUJOCO_GL.

    MuJoCo picks its GL backend when it is first imported. If that was GLFW (MUJOCO_GL unset)
    and there is no display, the renderer's context class is switched to MuJoCo's own EGL
    context, the same one ``MUJOCO_GL=egl`` selects."""
    from mujoco.rendering.classic import gl_context

    backend = os.environ.get("MUJOCO_GL", "").lower()
    cls = getattr(gl_context, "GLContext", None)
    headless = not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY")
    if cls is None or (headless and cls.__module__.startswith("mujoco.glfw")):
        if backend not in ("", "egl", "glfw"):
            raise RuntimeError(f"cannot render offscreen with MUJOCO_GL={backend!r}; use egl")
        from mujoco import egl

        gl_context.GLContext = egl.GLContext
    return mujoco.Renderer(model, height, width)


def _axis_angle_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def perturbation(rot_deg: float, trans_m: float, rng: np.random.Generator) -> np.ndarray:
    """4x4 rigid transform: rotation ``rot_deg`` about a random axis, translation ``trans_m``
    along a random direction."""
    delta = np.eye(4)
    if rot_deg:
        delta[:3, :3] = _axis_angle_matrix(rng.normal(size=3), math.radians(rot_deg))
    if trans_m:
        t = rng.normal(size=3)
        delta[:3, 3] = trans_m * t / np.linalg.norm(t)
    return delta


class RobotSim:
    """Two arms + hands, a table, one object and an RGB-D camera, stepped by MuJoCo.

    ``obj``: an ObjectAsset, a library id, a mesh path (with ``extent`` [m], see
    ``bidex_common.objects.load_object``), or None (an empty table).
    """

    def __init__(
        self,
        obj=None,
        object_pose: tuple | None = None,
        *,
        layout: DualArmLayout = DEFAULT_LAYOUT,
        camera: CameraConfig = DEFAULT_CAMERA,
        contact: ContactParams = ContactParams(),
        actuation: HandActuation = HandActuation(),
        timestep: float = 0.002,
        board: BoardConfig | None = None,
        depth_noise_std_m: float = 0.0,
        extrinsic_error: tuple[float, float] = (0.0, 0.0),
        realtime_factor: float | None = None,
        seed: int | None = None,
        extent: float | None = None,
    ) -> None:
        self._build_args = dict(layout=layout, camera=camera, contact=contact,
                                actuation=actuation, timestep=timestep, board=board)  # fmt: skip
        self.depth_noise_std_m = float(depth_noise_std_m)
        self.extrinsic_error = (float(extrinsic_error[0]), float(extrinsic_error[1]))
        self.realtime_factor = realtime_factor
        self._renderer: mujoco.Renderer | None = None
        self.asset = None
        self.scene: RobotScene
        self._build(obj, object_pose, extent)
        self.reset(seed=seed)

    # ------------------------------------------------------------------ world
    def _build(self, obj, object_pose, extent: float | None = None) -> None:
        if isinstance(obj, str | os.PathLike):
            from bidex_common.objects import load_object

            obj = load_object(str(obj), extent)
        scene = build_robot_scene(obj, object_pose, **self._build_args)  # old world kept on error
        self.close()
        self.asset, self.scene, self.model = obj, scene, scene.model
        self.data = mujoco.MjData(self.model)

    def reset(self, seed: int | None = None, object_pose: tuple | None = None) -> None:
        """Arms at home, hands open, zero velocities, the object at ``object_pose`` (default:
        the scene's initial pose). A ``seed`` (re)draws the depth noise and extrinsic error."""
        if seed is not None or not hasattr(self, "_rng"):
            self._rng = np.random.default_rng(seed)
            self._extrinsic_delta = perturbation(*self.extrinsic_error, self._rng)
        m, d, sc = self.model, self.data, self.scene
        mujoco.mj_resetData(m, d)
        d.qpos[:] = sc.home_qpos
        d.ctrl[:] = sc.home_ctrl
        if object_pose is not None:
            if sc.object_qpos is None:
                raise ValueError("no object in the scene: spawn one first")
            pos, quat = np.asarray(object_pose[0], float), np.asarray(object_pose[1], float)
            d.qpos[sc.object_qpos] = np.concatenate([pos, quat / np.linalg.norm(quat)])
        mujoco.mj_forward(m, d)
        self._z0 = float(d.qpos[sc.object_qpos][2]) if sc.object_qpos is not None else None
        self._clock = (time.perf_counter(), float(d.time))

    def spawn(self, obj, pose: tuple | None = None, extent: float | None = None) -> None:
        """Rebuild the world with a new object (asset, library id, or mesh path with its
        ``extent`` in metres; None: empty table) at ``pose`` (default: resting at the table
        centre, see :func:`~bidex_sim_bridge.robot_scene.resting_pose`) and reset."""
        self._build(obj, pose, extent)
        self.reset()

    # ------------------------------------------------------------------ stepping
    @property
    def dt(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, n: int = 1) -> None:
        for _ in range(int(n)):
            mujoco.mj_step(self.model, self.data)
        if self.realtime_factor:
            wall0, sim0 = self._clock
            ahead = (self.data.time - sim0) / self.realtime_factor - (time.perf_counter() - wall0)
            if ahead > 0:
                time.sleep(ahead)

    def set_arm_targets(self, side: str, q) -> None:
        """Position-servo targets of one arm (6, ``arm_joint_names`` order), clipped to limits."""
        idx = self.scene.arm_ctrl[_side(side)]
        self.data.ctrl[idx] = self._clip(idx, q, 6)

    def set_hand_targets(self, side: str, q) -> None:
        """Position-servo targets of one hand's 22 finger joints (ShadowHand order), clipped."""
        idx = self.scene.hand_ctrl[_side(side)]
        self.data.ctrl[idx] = self._clip(idx, q, 22)

    def _clip(self, idx: np.ndarray, q, n: int) -> np.ndarray:
        q = np.asarray(q, dtype=float).ravel()
        if q.shape != (n,) or not np.isfinite(q).all():
            raise ValueError(f"expected {n} finite joint targets, got shape {q.shape}")
        rng = self.model.actuator_ctrlrange[idx]
        return np.clip(q, rng[:, 0], rng[:, 1])

    def move(
        self, arm_targets: dict | None = None, hand_targets: dict | None = None,
        duration_s: float = 1.0, settle_s: float = 0.5, tol: float = 1e-3,
    ) -> float:  # fmt: skip
        """Interpolate servo targets linearly in joint space from the current targets to the
        given ones over ``duration_s`` while stepping, then step until every commanded joint is
        within ``tol`` [rad] of its target (and nearly still) or ``settle_s`` has passed.

        Returns the largest remaining |q - target| over the commanded joints [rad]. (Fingers
        stopped by contact do not reach their targets: that is a grasp, not an error.)"""
        sc, d = self.scene, self.data
        idx, qidx, didx, goal = [], [], [], []
        for targets, ctrl, qpos, dof, n in (
            (arm_targets, sc.arm_ctrl, sc.arm_qpos, sc.arm_dof, 6),
            (hand_targets, sc.hand_ctrl, sc.hand_qpos, sc.hand_dof, 22),
        ):
            for side, q in (targets or {}).items():
                i = ctrl[_side(side)]
                idx.append(i)
                qidx.append(qpos[side])
                didx.append(dof[side])
                goal.append(self._clip(i, q, n))
        if not idx:
            return 0.0
        idx, qidx, didx = np.concatenate(idx), np.concatenate(qidx), np.concatenate(didx)
        goal = np.concatenate(goal)
        start = d.ctrl[idx].copy()
        n = max(1, int(math.ceil(duration_s / self.dt)))
        for k in range(1, n + 1):
            d.ctrl[idx] = start + (k / n) * (goal - start)
            self.step()
        for _ in range(int(math.ceil(settle_s / self.dt))):
            if np.abs(d.qpos[qidx] - goal).max() < tol and np.abs(d.qvel[didx]).max() < 1e-2:
                break
            self.step()
        return float(np.abs(d.qpos[qidx] - goal).max())

    def move_arms(self, targets: dict, duration_s: float = 2.0, **kw) -> float:
        """:meth:`move` for arms only: ``targets`` maps side -> 6 joint angles."""
        return self.move(arm_targets=targets, duration_s=duration_s, **kw)

    def move_hands(self, targets: dict, duration_s: float = 0.5, **kw) -> float:
        """:meth:`move` for hands only: ``targets`` maps side -> 22 finger joint angles."""
        return self.move(hand_targets=targets, duration_s=duration_s, **kw)

    # ------------------------------------------------------------------ state
    def joint_state(self) -> dict:
        """``{"names", "positions", "velocities"}`` (56 each, as a JointState message): arm
        joints (right, left), then finger joints (right, left), with the scene's names."""
        sc, d = self.scene, self.data
        names = sum((sc.arm_joint_names[s] for s in SIDES), ()) + sum(
            (sc.hand_joint_names[s] for s in SIDES), ()
        )
        q = np.concatenate([sc.arm_qpos[s] for s in SIDES] + [sc.hand_qpos[s] for s in SIDES])
        v = np.concatenate([sc.arm_dof[s] for s in SIDES] + [sc.hand_dof[s] for s in SIDES])
        return {"names": list(names), "positions": d.qpos[q].copy(),
                "velocities": d.qvel[v].copy()}  # fmt: skip

    def arm_q(self, side: str) -> np.ndarray:
        return self.data.qpos[self.scene.arm_qpos[_side(side)]].copy()

    def hand_q(self, side: str) -> np.ndarray:
        return self.data.qpos[self.scene.hand_qpos[_side(side)]].copy()

    def object_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground-truth object pose in the base frame: (pos (3,), quat (w, x, y, z))."""
        if self.scene.object_qpos is None:
            raise ValueError("no object in the scene")
        q = self.data.qpos[self.scene.object_qpos]
        return q[:3].copy(), q[3:].copy()

    def object_transform(self) -> np.ndarray:
        """Ground-truth 4x4 base <- object."""
        pos, quat = self.object_pose()
        T = np.eye(4)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, quat)
        T[:3, :3], T[:3, 3] = rot.reshape(3, 3), pos
        return T

    def lift_height(self) -> float:
        """Object z now minus its z at the last reset [m]."""
        return float(self.object_pose()[0][2] - self._z0)

    def palm_pose(self, side: str) -> np.ndarray:
        """4x4 base <- palm frame of ``side`` (fingers +z, palm normal -y)."""
        b = self.scene.palm_body[_side(side)]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.data.xmat[b].reshape(3, 3), self.data.xpos[b]
        return T

    def warnings(self) -> dict[str, int]:
        """MuJoCo warning counters that are non-zero."""
        return {mujoco.mjtWarning(i).name: int(w.number)
                for i, w in enumerate(self.data.warning) if w.number}  # fmt: skip

    # ------------------------------------------------------------------ camera
    def camera_info(self) -> dict:
        """Pinhole intrinsics from the camera's fovy (square pixels, centred principal point)."""
        cam = self.scene.camera
        fy = 0.5 * cam.height / math.tan(math.radians(self.model.cam_fovy[self.scene.camera_id])
                                         / 2)  # fmt: skip
        return {"width": cam.width, "height": cam.height, "fx": fy, "fy": fy,
                "cx": (cam.width - 1) / 2.0, "cy": (cam.height - 1) / 2.0}  # fmt: skip

    def true_camera_extrinsic(self) -> np.ndarray:
        """The exact 4x4 ``T_base_camera`` (OpenCV optical frame)."""
        cid = self.scene.camera_id
        T = np.eye(4)
        T[:3, :3] = self.data.cam_xmat[cid].reshape(3, 3) @ MJ_TO_CV
        T[:3, 3] = self.data.cam_xpos[cid]
        return T

    def camera_extrinsic(self) -> np.ndarray:
        """The *reported* 4x4 ``T_base_camera``: the true one with ``extrinsic_error`` applied."""
        return self.true_camera_extrinsic() @ self._extrinsic_delta

    def render_rgbd(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 (H, W, 3), depth float32 (H, W) metres, 0 = no return), noise applied."""
        cam = self.scene.camera
        if self._renderer is None:
            self._renderer = make_renderer(self.model, cam.height, cam.width)
        r = self._renderer
        r.update_scene(self.data, camera=self.scene.camera_id)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        try:
            depth = r.render().astype(np.float32)
        finally:
            r.disable_depth_rendering()
        depth[~(depth < 0.999 * cam.zfar)] = 0.0  # background / beyond range: no return
        if self.depth_noise_std_m > 0:
            valid = depth > 0
            depth[valid] += self._rng.normal(0.0, self.depth_noise_std_m, int(valid.sum()))
        return rgb, depth

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> RobotSim:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _side(side: str) -> str:
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {side!r}")
    return side
