"""The robot world: two UR5e-like arms with a ShadowHand on each flange, a table, one object
and an RGB-D camera (model building only; :mod:`bidex_sim_bridge.robot_sim` simulates it).

Frames. The MuJoCo world frame *is* the robot ``base`` frame of
:class:`bidex_common.arm.DualArmLayout` (z up, x ahead, the table in front). Arms stand at the
layout's base poses; each hand is welded to its flange with the layout's ``hand_mount(side)``.

Names. Arm joints, bodies and actuators carry the prefix
:data:`bidex_common.arm.ARM_PREFIX` (``right_``, ``left_``: ``right_shoulder_pan_joint``),
hands :data:`bidex_common.hand.HAND_PREFIX` (``rh_FFJ3``), the object is body ``object``
with free joint ``object_free``, the camera ``rgbd``.

Collisions (bit masks; a pair collides if either's contype meets the other's conaffinity):

============  =========  ===========================================
geoms         contype    collides with
============  =========  ===========================================
object        1          table/floor, both hands, both arms
right hand    2          object, left hand, table/floor
left hand     4          object, right hand, table/floor
table, floor  8          object, hands, arms
arms          16         object, table/floor (not each other, not the hands)
============  =========  ===========================================

The arms' gravity compensation (see :mod:`bidex_common.arm`) extends to the hands, as a UR
controller compensates its configured payload; a grasped object's weight is not compensated.
Arm-arm and arm-hand contacts are left to the IK filter's capsule checks (an arm's own links
overlap by construction at the wrist, as on the real robot's housings).

Calibration variant: ``build_robot_scene(None, board=BoardConfig())`` puts a visual-only
checkerboard flat on the table at a known pose (``RobotScene.board_pose``); the board
geometry convention is shared with :class:`bidex_perception.calibration.Checkerboard`:
``squares = (nx, ny)`` squares of side ``square_m``, board frame at the pattern centre on its
top surface, x along the ``nx`` squares, z up; square ``(a, b)`` (a along x from -x, b along y
from -y) is black iff ``a + b`` is even.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from bidex_common.arm import (
    ARM_HOME_Q,
    ARM_PREFIX,
    DEFAULT_LAYOUT,
    FLANGE_BODY,
    SIDES,
    DualArmLayout,
    arm_spec,
    pose_to_matrix,
)
from bidex_common.controllers import arm_joints, hand_joints
from bidex_common.hand import HandActuation, finger_joint_limits
from bidex_sim_bridge.scene import (
    HAND_BITS,
    HAND_PREFIX,
    OBJECT_BITS,
    ContactParams,
    add_object,
    attach_hand,
)

TABLE_BITS = 8
ARM_BITS = 16
CAMERA_NAME = "rgbd"
OBJECT_NAME = "object"


@dataclass(frozen=True)
class CameraConfig:
    """A fixed RGB-D camera aimed at ``target`` (base frame, metres).

    ``fovy_deg`` is the vertical field of view (58 deg, a RealSense D435's depth FOV), pixels
    are square, the principal point is the image centre. Depth is clipped at ``znear``/``zfar``.
    """

    pos: tuple[float, float, float] = (1.25, 0.0, 0.75)
    target: tuple[float, float, float] = (0.55, 0.0, 0.0)
    fovy_deg: float = 58.0
    width: int = 640
    height: int = 480
    znear: float = 0.05
    zfar: float = 6.0


@dataclass(frozen=True)
class BoardConfig:
    """A flat checkerboard lying on the table (calibration marker), visual only.

    ``pos`` is the (x, y) of the board frame origin (pattern centre, on the board's top
    surface, ``thickness_m`` above the table top) in the base frame; ``yaw_deg`` turns the board
    about base z. ``squares[0] + squares[1]`` must be odd for an unambiguous orientation.
    """

    squares: tuple[int, int] = (9, 6)
    square_m: float = 0.04
    pos: tuple[float, float] = (0.55, 0.0)
    yaw_deg: float = 0.0
    margin_squares: float = 1.0  # white quiet zone around the pattern
    thickness_m: float = 0.003


DEFAULT_CAMERA = CameraConfig()


@dataclass
class RobotScene:
    """The compiled robot world and its index maps (all arrays index the compiled model)."""

    model: mujoco.MjModel
    layout: DualArmLayout
    camera: CameraConfig
    arm_joint_names: dict[str, tuple[str, ...]]  # per side, ``arm_joint_names`` order
    arm_qpos: dict[str, np.ndarray]  # (6,) qpos addresses per side
    arm_dof: dict[str, np.ndarray]  # (6,) dof (qvel) addresses per side
    arm_ctrl: dict[str, np.ndarray]  # (6,) actuator ids per side
    hand_joint_names: dict[str, tuple[str, ...]]  # per side, ShadowHand finger order (22)
    hand_qpos: dict[str, np.ndarray]
    hand_dof: dict[str, np.ndarray]
    hand_ctrl: dict[str, np.ndarray]
    flange_body: dict[str, int]
    palm_body: dict[str, int]
    camera_id: int
    table_geom: int
    floor_geom: int
    home_qpos: np.ndarray  # arms at ARM_HOME_Q, hands open, object at its initial pose
    home_ctrl: np.ndarray
    object_body: int | None = None
    object_joint: int | None = None
    object_qpos: slice | None = None  # 7 entries (pos, quat w x y z) of the free joint
    object_dof: slice | None = None
    object_geoms: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    object_pose0: tuple[np.ndarray, np.ndarray] | None = None
    board: BoardConfig | None = None
    board_pose: np.ndarray | None = None  # 4x4 base <- board

    @property
    def table_top_z(self) -> float:
        return float(self.layout.table_top_z)


def open_hand_q(side: str = "right") -> np.ndarray:
    """Finger joint targets of an open hand: zero (straight fingers), clipped into the limits."""
    lim = finger_joint_limits(side)
    return np.clip(np.zeros(len(lim)), lim[:, 0], lim[:, 1])


def look_at_quat(pos, target) -> np.ndarray:
    """Quaternion (w, x, y, z) of a MuJoCo camera at ``pos`` looking at ``target``, z up.

    MuJoCo cameras look along their -z axis with +y up and +x to the right of the image."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    fwd = target - pos
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-9:
        raise ValueError("camera must not look straight up or down with this helper")
    right /= np.linalg.norm(right)
    z = -fwd
    y = np.cross(z, right)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.column_stack([right, y, z]).ravel())
    return quat


def resting_pose(
    asset, xy=(0.55, 0.0), yaw: float = 0.0, layout: DualArmLayout = DEFAULT_LAYOUT
) -> tuple[np.ndarray, np.ndarray]:
    """Object pose (pos, quat w x y z) standing upright on the table at ``xy``, turned ``yaw``
    [rad] about z: its lowest vertex touches the table top."""
    quat = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    zmin = float(np.asarray(asset.mesh.vertices)[:, 2].min())  # yaw keeps the z extent
    pos = np.array([xy[0], xy[1], layout.table_top_z - zmin])
    return pos, quat


def _add_board(spec: mujoco.MjSpec, board: BoardConfig, layout: DualArmLayout) -> np.ndarray:
    nx, ny = board.squares
    s = board.square_m
    yaw = math.radians(board.yaw_deg)
    top = layout.table_top_z + board.thickness_m
    T = pose_to_matrix([board.pos[0], board.pos[1], top],
                       [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    spec.add_material(name="board_white", rgba=[0.95, 0.95, 0.95, 1], specular=0.0,
                      shininess=0.0, reflectance=0.0)  # fmt: skip
    spec.add_material(name="board_black", rgba=[0.04, 0.04, 0.04, 1], specular=0.0,
                      shininess=0.0, reflectance=0.0)  # fmt: skip
    quat = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    body = spec.worldbody.add_body(name="calib_board", pos=list(T[:3, 3]), quat=quat)
    half = [(nx / 2 + board.margin_squares) * s, (ny / 2 + board.margin_squares) * s]
    black_h = 0.0005
    plate_h = board.thickness_m - black_h
    common = dict(contype=0, conaffinity=0, group=0, type=mujoco.mjtGeom.mjGEOM_BOX)
    body.add_geom(name="board_plate", size=[*half, plate_h / 2],
                  pos=[0, 0, -black_h - plate_h / 2], material="board_white", **common)  # fmt: skip
    for a in range(nx):
        for b in range(ny):
            if (a + b) % 2:
                continue
            cx, cy = (a + 0.5 - nx / 2) * s, (b + 0.5 - ny / 2) * s
            body.add_geom(name=f"board_sq_{a}_{b}", size=[s / 2, s / 2, black_h / 2],
                          pos=[cx, cy, -black_h / 2], material="board_black", **common)  # fmt: skip
    return T


def build_robot_scene(
    asset=None,
    object_pose: tuple | None = None,
    layout: DualArmLayout = DEFAULT_LAYOUT,
    camera: CameraConfig = DEFAULT_CAMERA,
    contact: ContactParams = ContactParams(),
    actuation: HandActuation = HandActuation(),
    timestep: float = 0.002,
    board: BoardConfig | None = None,
) -> RobotScene:
    """Compile the robot world (see the module docstring).

    ``asset``: an ObjectAsset, or None for an empty table. ``object_pose``: (pos, quat w x y z)
    in the base frame; default :func:`resting_pose` at (0.55, 0). ``board``: add a calibration
    checkerboard (visual only) lying on the table.
    """
    spec = mujoco.MjSpec()
    spec.modelname = "bidex_robot" + (f"_{asset.id}".replace("/", "_") if asset else "")
    spec.option.timestep = timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = contact.impratio
    spec.option.gravity = [0.0, 0.0, -9.81]
    # Rendering: fixed near/far planes (relative to a fixed extent), offscreen buffer = camera.
    spec.stat.extent = 2.0
    spec.visual.map.znear = camera.znear / 2.0
    spec.visual.map.zfar = camera.zfar / 2.0
    spec.visual.global_.offwidth = max(camera.width, 640)
    spec.visual.global_.offheight = max(camera.height, 480)
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.35, 0.35, 0.35]
    spec.visual.headlight.specular = [0.0, 0.0, 0.0]

    friction = [contact.friction, 0.005, 0.0001]
    world = spec.worldbody
    directional = mujoco.mjtLightType.mjLIGHT_DIRECTIONAL
    world.add_light(name="key", pos=[0.6, 0.0, 2.5], dir=[0.0, 0.0, -1.0], type=directional,
                    diffuse=[0.55] * 3, specular=[0.1] * 3, castshadow=False)  # fmt: skip
    world.add_light(name="fill", pos=[1.8, 1.0, 1.5], dir=[-1.0, -0.6, -0.8], type=directional,
                    diffuse=[0.2] * 3, specular=[0.0] * 3, castshadow=False)  # fmt: skip
    env = dict(
        contype=TABLE_BITS,
        conaffinity=OBJECT_BITS | HAND_BITS["right"] | HAND_BITS["left"] | ARM_BITS,
        friction=friction, solref=list(contact.solref), solimp=list(contact.solimp),
    )  # fmt: skip
    floor_z = layout.table_top_z - layout.table_height
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3.0, 3.0, 0.05],
                   pos=[0.0, 0.0, floor_z], rgba=[0.42, 0.44, 0.46, 1], **env)  # fmt: skip
    center, half = layout.table_box()
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half),
                   pos=list(center), rgba=[0.62, 0.5, 0.38, 1], **env)  # fmt: skip
    cam_quat = look_at_quat(camera.pos, camera.target)
    world.add_camera(name=CAMERA_NAME, pos=list(camera.pos), quat=list(cam_quat),
                     fovy=camera.fovy_deg, resolution=[camera.width, camera.height])  # fmt: skip

    for side in SIDES:
        prefix = ARM_PREFIX[side]
        pos, quat = layout.base_pose(side)
        frame = world.add_frame(pos=list(pos), quat=list(quat))
        frame.attach_body(arm_spec().body("base"), prefix, "")
        flange = spec.body(f"{prefix}{FLANGE_BODY}")
        mpos, mquat = layout.hand_mount(side)
        attach_hand(spec, side, flange, contact, actuation, floating=False,
                    pos=mpos, quat=mquat)  # fmt: skip
    for body in spec.bodies:
        # The arm controller compensates the hand's weight (a UR with its payload configured);
        # a grasped object is not compensated.
        if body.name.startswith(tuple(HAND_PREFIX.values())):
            body.gravcomp = 1.0
    for geom in spec.geoms:
        if geom.name.startswith(tuple(ARM_PREFIX.values())) and geom.contype:
            geom.contype = ARM_BITS
            geom.conaffinity = OBJECT_BITS | TABLE_BITS
            geom.friction = friction

    pose0 = None
    if asset is not None:
        pose0 = resting_pose(asset, layout=layout) if object_pose is None else object_pose
        pos0 = np.asarray(pose0[0], float)
        quat0 = np.asarray(pose0[1], float)
        quat0 = quat0 / np.linalg.norm(quat0)
        pose0 = (pos0, quat0)
        body = add_object(spec, asset, contact, free=True, name=OBJECT_NAME, pos=pos0)
        body.quat = list(quat0)
    board_T = _add_board(spec, board, layout) if board is not None else None

    model = spec.compile()
    return _index(model, layout, camera, pose0, board, board_T)


def _index(model, layout, camera, pose0, board, board_T) -> RobotScene:
    names = {s: arm_joints(s) for s in SIDES}
    hnames = {s: hand_joints(s) for s in SIDES}

    def jq(n):
        return int(model.joint(n).qposadr[0])

    def jd(n):
        return int(model.joint(n).dofadr[0])

    def act(n):
        return model.actuator(n).id

    arm_qpos = {s: np.array([jq(n) for n in names[s]]) for s in SIDES}
    arm_dof = {s: np.array([jd(n) for n in names[s]]) for s in SIDES}
    arm_ctrl = {s: np.array([act(n) for n in names[s]]) for s in SIDES}
    hand_qpos = {s: np.array([jq(n) for n in hnames[s]]) for s in SIDES}
    hand_dof = {s: np.array([jd(n) for n in hnames[s]]) for s in SIDES}
    hand_ctrl = {s: np.array([act(n) for n in hnames[s]]) for s in SIDES}
    home_qpos = model.qpos0.copy()
    home_ctrl = np.zeros(model.nu)
    for s in SIDES:
        home_qpos[arm_qpos[s]] = ARM_HOME_Q
        home_ctrl[arm_ctrl[s]] = ARM_HOME_Q
        home_qpos[hand_qpos[s]] = open_hand_q(s)
        home_ctrl[hand_ctrl[s]] = open_hand_q(s)
    scene = RobotScene(
        model=model, layout=layout, camera=camera, arm_joint_names=names, arm_qpos=arm_qpos,
        arm_dof=arm_dof, arm_ctrl=arm_ctrl, hand_joint_names=hnames, hand_qpos=hand_qpos,
        hand_dof=hand_dof, hand_ctrl=hand_ctrl,
        flange_body={s: model.body(f"{ARM_PREFIX[s]}{FLANGE_BODY}").id for s in SIDES},
        palm_body={s: model.body(f"{HAND_PREFIX[s]}palm").id for s in SIDES},
        camera_id=model.camera(CAMERA_NAME).id, table_geom=model.geom("table").id,
        floor_geom=model.geom("floor").id, home_qpos=home_qpos, home_ctrl=home_ctrl,
        board=board, board_pose=board_T,
    )  # fmt: skip
    if pose0 is not None:
        jnt = model.joint(f"{OBJECT_NAME}_free")
        qadr, dadr = int(jnt.qposadr[0]), int(jnt.dofadr[0])
        scene.object_body = model.body(OBJECT_NAME).id
        scene.object_joint = jnt.id
        scene.object_qpos = slice(qadr, qadr + 7)
        scene.object_dof = slice(dadr, dadr + 6)
        scene.object_geoms = np.flatnonzero(model.geom_bodyid == scene.object_body)
        scene.object_pose0 = pose0
        home_qpos[scene.object_qpos] = np.concatenate(pose0)
    return scene
