"""The 6-DoF arm (UR5e kinematics) and the dual-arm cell layout: the single source of truth.

The arm MJCF is generated from Universal Robots' published standard Denavit-Hartenberg table
(:data:`UR5E_DH`, the only place a link length is written). MuJoCo simulates the MJCF text
returned by :func:`arm_mjcf`, Pinocchio loads the very same text (its worldbody holds one root
body, ``base``, at the origin, which is what ``pin.buildModelFromMJCF`` reads), and the
collision proxies used by the IK reachability filter are read back from the compiled model.

Frames. Standard DH: joint i turns about z_{i-1} and
``T_{i-1,i}(q_i) = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``. Body ``k`` of the MJCF (``shoulder``
.. ``wrist_3``) is DH frame k-1 turned by q_k about its z axis (its hinge axis is the body's
local z); the fixed ``flange`` body is DH frame 6 (UR's ``tool0``). The arm base frame is DH
frame 0: z up, and at q = 0 the arm lies stretched along its -x axis (a2, a3 < 0).

Dynamics are rough (UR5e link masses, ~20 kg in all, inertias from the capsules), with joint
armature for the gearboxes, position servos (kp 2000 N m/rad with velocity gain kv), UR5e
torque limits, and gravity compensation on every arm body (as a UR controller compensates
gravity; MuJoCo ``gravcomp``, which Pinocchio ignores -- it only needs the kinematics). Use the
``implicitfast`` integrator: the MJCF sets it, and a scene that attaches the arm must set it on
its own spec too (MuJoCo keeps the parent's options and warns about the conflict).
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from bidex_common.hand import SIDES

#: prefix of each arm's joint, body and actuator names in the robot model (so in the sim's
#: /joint_states): ``right_shoulder_pan_joint``
ARM_PREFIX: dict[str, str] = {"right": "right_", "left": "left_"}


@dataclass(frozen=True)
class DHRow:
    """One standard DH row: link length a [m], offset d [m], twist alpha [rad]."""

    a: float
    d: float
    alpha: float


#: UR5e standard DH parameters as published by Universal Robots (joints 1..6).
UR5E_DH: tuple[DHRow, ...] = (
    DHRow(a=0.0, d=0.1625, alpha=math.pi / 2),
    DHRow(a=-0.425, d=0.0, alpha=0.0),
    DHRow(a=-0.3922, d=0.0, alpha=0.0),
    DHRow(a=0.0, d=0.1333, alpha=math.pi / 2),
    DHRow(a=0.0, d=0.0997, alpha=-math.pi / 2),
    DHRow(a=0.0, d=0.0996, alpha=0.0),
)

#: Bodies of one arm, root first; bodies 1..6 carry the joints, ``flange`` is fixed.
LINK_BODIES: tuple[str, ...] = (
    "base", "shoulder", "upper_arm", "forearm", "wrist_1", "wrist_2", "wrist_3", "flange",
)  # fmt: skip
FLANGE_BODY = "flange"
_JOINTS = (
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
    "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
)  # fmt: skip
_TWO_PI = 2.0 * math.pi
_RANGES = ((-_TWO_PI, _TWO_PI),) * 2 + ((-math.pi, math.pi),) + ((-_TWO_PI, _TWO_PI),) * 3
_MASS = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)  # UR5e link masses [kg]; base 4.0 below
_BASE_MASS = 4.0
_ARMATURE = (0.3, 0.3, 0.15, 0.05, 0.05, 0.05)  # reflected gearbox inertia [kg m^2], rough
_KP = 2000.0  # N m / rad
_KV = (250.0, 250.0, 120.0, 30.0, 30.0, 30.0)  # N m s / rad, about critical with the armature
_TORQUE = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)  # UR5e joint torque limits [N m]
_JOINT_DAMPING = 1.0  # N m s / rad, viscous friction

# Collision/visual capsules per moving body, in that body's frame: (from, to, radius) [m].
# Lateral offsets (along the hinge axes) follow the real UR5e: the upper arm runs ~0.135 m
# out along the shoulder-lift axis, the forearm comes back, and the wrist_1 housing spans d4.
_A2, _A3 = UR5E_DH[1].a, UR5E_DH[2].a
_D1, _D4, _D5, _D6 = UR5E_DH[0].d, UR5E_DH[3].d, UR5E_DH[4].d, UR5E_DH[5].d
_UPPER_OFFSET = 0.135
_CAPSULES: dict[str, tuple[tuple[tuple[float, ...], tuple[float, ...], float], ...]] = {
    "shoulder": (((0.0, 0.0, 0.10), (0.0, 0.0, _D1), 0.06),),
    "upper_arm": (((0.0, 0.0, _UPPER_OFFSET), (_A2, 0.0, _UPPER_OFFSET), 0.058),),
    "forearm": (
        ((0.0, 0.0, 0.0), (0.0, 0.0, _UPPER_OFFSET - 0.03), 0.05),
        ((0.0, 0.0, 0.0), (_A3, 0.0, 0.0), 0.042),
    ),
    "wrist_1": (((0.0, 0.0, 0.0), (0.0, 0.0, _D4), 0.045),),
    "wrist_2": (((0.0, 0.0, 0.0), (0.0, 0.0, _D5), 0.045),),
    "wrist_3": (((0.0, 0.0, 0.0), (0.0, 0.0, _D6 - 0.04), 0.04),),
}
_BASE_RADIUS, _BASE_HEIGHT = 0.075, 0.09
# Pairs inside one arm whose geoms touch by construction and that MuJoCo's parent/child filter
# misses (the jointless base is welded to the world, so base-shoulder is not filtered).
_EXCLUDES = (("base", "shoulder"),)


def _fmt(values) -> str:
    return " ".join(f"{v:.12g}" for v in np.asarray(values, dtype=float).ravel())


def _rx_quat(alpha: float) -> np.ndarray:
    return np.array([math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0])


def _capsule_pose(p0, p1) -> tuple[np.ndarray, np.ndarray, float]:
    """Center, quaternion (local z along p0->p1) and half-length of a capsule segment."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = p1 - p0
    half = 0.5 * float(np.linalg.norm(axis))
    quat = np.zeros(4)
    mujoco.mju_quatZ2Vec(quat, axis / max(2 * half, 1e-12))
    return 0.5 * (p0 + p1), quat, half


def _build_tree(prefix: str, inertials: dict[str, tuple] | None) -> ET.Element:
    root = ET.Element("mujoco", model=f"{prefix}ur5e_dh")
    ET.SubElement(root, "compiler", angle="radian", autolimits="true")
    ET.SubElement(root, "option", integrator="implicitfast")
    default = ET.SubElement(root, "default")
    cls = ET.SubElement(default, "default", attrib={"class": f"{prefix}arm"})
    ET.SubElement(cls, "geom", group="2", rgba="0.62 0.66 0.72 1", friction="0.8 0.005 0.0001")
    world = ET.SubElement(root, "worldbody")

    def add_inertial(body: ET.Element, name: str) -> None:
        if inertials is None:
            return
        mass, ipos, iquat, diag = inertials[name]
        ET.SubElement(body, "inertial", mass=f"{mass:.12g}", pos=_fmt(ipos), quat=_fmt(iquat),
                      diaginertia=_fmt(diag))  # fmt: skip

    base = ET.SubElement(world, "body", name=f"{prefix}base", pos="0 0 0", gravcomp="1")
    add_inertial(base, "base")
    ET.SubElement(base, "geom", name=f"{prefix}base_link", type="cylinder",
                  size=_fmt([_BASE_RADIUS, _BASE_HEIGHT / 2]), pos=_fmt([0, 0, _BASE_HEIGHT / 2]),
                  mass=f"{_BASE_MASS}", attrib={"class": f"{prefix}arm"})  # fmt: skip
    parent = base
    pos, quat = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    for k, (jname, rng) in enumerate(zip(_JOINTS, _RANGES, strict=True)):
        bname = LINK_BODIES[k + 1]
        body = ET.SubElement(parent, "body", name=f"{prefix}{bname}", pos=_fmt(pos),
                             quat=_fmt(quat), gravcomp="1")  # fmt: skip
        add_inertial(body, bname)
        ET.SubElement(body, "joint", name=f"{prefix}{jname}", type="hinge", axis="0 0 1",
                      range=_fmt(rng), armature=f"{_ARMATURE[k]}",
                      damping=f"{_JOINT_DAMPING}")  # fmt: skip
        caps = _CAPSULES[bname]
        for c, (p0, p1, radius) in enumerate(caps):
            center, cquat, half = _capsule_pose(p0, p1)
            ET.SubElement(body, "geom", name=f"{prefix}{bname}_link{c if c else ''}",
                          type="capsule", size=_fmt([radius, half]), pos=_fmt(center),
                          quat=_fmt(cquat), mass=f"{_MASS[k] / len(caps):.12g}",
                          attrib={"class": f"{prefix}arm"})  # fmt: skip
        row = UR5E_DH[k]
        pos, quat = np.array([row.a, 0.0, row.d]), _rx_quat(row.alpha)
        parent = body
    flange = ET.SubElement(parent, "body", name=f"{prefix}{FLANGE_BODY}", pos=_fmt(pos),
                           quat=_fmt(quat))  # fmt: skip
    ET.SubElement(flange, "site", name=f"{prefix}flange_site", size="0.01", group="3")
    contact = ET.SubElement(root, "contact")
    for b1, b2 in _EXCLUDES:
        ET.SubElement(contact, "exclude", body1=f"{prefix}{b1}", body2=f"{prefix}{b2}")
    actuator = ET.SubElement(root, "actuator")
    for k, (jname, rng) in enumerate(zip(_JOINTS, _RANGES, strict=True)):
        ET.SubElement(actuator, "position", name=f"{prefix}{jname}", joint=f"{prefix}{jname}",
                      kp=f"{_KP}", kv=f"{_KV[k]}", ctrlrange=_fmt(rng),
                      forcerange=_fmt([-_TORQUE[k], _TORQUE[k]]))  # fmt: skip
    return root


@functools.lru_cache(maxsize=8)
def arm_mjcf(prefix: str = "") -> str:
    """Standalone MJCF of one arm; every name carries ``prefix``.

    The worldbody holds a single root body, ``{prefix}base``, at the origin (so Pinocchio reads
    the file directly). Inertias are written explicitly (computed by MuJoCo from the capsules
    and the UR5e link masses in a first pass) so MuJoCo and Pinocchio share the same dynamics.
    """
    first = mujoco.MjModel.from_xml_string(ET.tostring(_build_tree(prefix, None), "unicode"))
    inertials = {}
    for name in LINK_BODIES[:-1]:
        b = first.body(f"{prefix}{name}")
        inertials[name] = (float(b.mass[0]), b.ipos.copy(), b.iquat.copy(), b.inertia.copy())
    return ET.tostring(_build_tree(prefix, inertials), encoding="unicode")


def arm_spec(prefix: str = "") -> mujoco.MjSpec:
    """A fresh, editable MjSpec of one arm (see :func:`arm_mjcf`)."""
    return mujoco.MjSpec.from_string(arm_mjcf(prefix))


@functools.lru_cache(maxsize=8)
def arm_model(prefix: str = "") -> mujoco.MjModel:
    """Compiled single-arm model (base at the world origin); cached, treat as read-only."""
    return mujoco.MjModel.from_xml_string(arm_mjcf(prefix))


def arm_joint_names(prefix: str = "") -> tuple[str, ...]:
    """The 6 arm joint names, base to wrist, read from the compiled model."""
    m = arm_model(prefix)
    return tuple(m.joint(i).name for i in range(m.njnt))


def arm_joint_limits(prefix: str = "") -> np.ndarray:
    """(6, 2) lower/upper joint limits [rad], read from the compiled model."""
    return arm_model(prefix).jnt_range.copy()


@dataclass(frozen=True)
class Capsule:
    """A collision proxy: segment ``p0``-``p1`` [m] in the frame of ``body``, and a radius."""

    body: str
    geom: str
    p0: np.ndarray
    p1: np.ndarray
    radius: float


def arm_capsules(prefix: str = "") -> tuple[Capsule, ...]:
    """The arm's collision geoms as capsules in their body frames, read from the compiled model.

    The base cylinder is returned as the capsule with the same axis and radius (conservative).
    Body and geom names are returned without ``prefix``.
    """
    m = arm_model(prefix)
    out = []
    for g in range(m.ngeom):
        if int(m.geom_type[g]) not in (int(mujoco.mjtGeom.mjGEOM_CAPSULE),
                                       int(mujoco.mjtGeom.mjGEOM_CYLINDER)):  # fmt: skip
            continue
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.geom_quat[g])
        axis = rot.reshape(3, 3)[:, 2] * m.geom_size[g][1]
        pos = m.geom_pos[g]
        body = m.body(m.geom_bodyid[g]).name[len(prefix) :]
        out.append(Capsule(body, m.geom(g).name[len(prefix) :], pos - axis, pos + axis,
                           float(m.geom_size[g][0])))  # fmt: skip
    return tuple(out)


def dh_forward_kinematics(q: np.ndarray, dh: tuple[DHRow, ...] = UR5E_DH) -> np.ndarray:
    """4x4 pose of DH frame 6 (the flange) in DH frame 0 (the arm base), straight from the table."""
    T = np.eye(4)
    for qi, row in zip(np.asarray(q, dtype=float), dh, strict=True):
        ct, st, ca, sa = math.cos(qi), math.sin(qi), math.cos(row.alpha), math.sin(row.alpha)
        T = T @ np.array([
            [ct, -st * ca, st * sa, row.a * ct],
            [st, ct * ca, -ct * sa, row.a * st],
            [0.0, sa, ca, row.d],
            [0.0, 0.0, 0.0, 1.0],
        ])  # fmt: skip
    return T


# ---------------------------------------------------------------------------------------------
# Dual-arm layout


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _quat_to_rot(quat) -> np.ndarray:
    rot = np.zeros(9)
    mujoco.mju_quat2Mat(rot, np.asarray(quat, dtype=float))
    return rot.reshape(3, 3)


def pose_to_matrix(pos, quat) -> np.ndarray:
    """(pos (3,), quat (w, x, y, z)) -> 4x4 homogeneous transform."""
    T = np.eye(4)
    T[:3, :3] = _quat_to_rot(quat)
    T[:3, 3] = pos
    return T


#: A ready configuration: elbow up, the flange ~0.45 m in front of the arm base at 0.3 m height,
#: its z axis pointing forward (+x of the robot base with the default ``base_yaw``) and its
#: -y axis (the palm normal with the default mount) pointing down. IK seeds start here.
ARM_HOME_Q: tuple[float, ...] = (-0.39, -1.62, 2.12, -0.5, 1.18, 0.0)


@dataclass(frozen=True)
class DualArmLayout:
    """Where the two arms, the hands and the table sit, in the robot ``base`` frame (z up, x ahead).

    * Arm bases at ``right_base_pos`` / ``left_base_pos``, each turned by ``base_yaw`` about z.
      With ``base_yaw = pi`` the DH base frame's -x (the direction the arm stretches at q = 0)
      points along +x: both arms face the table in front.
    * Hand mount (flange -> palm), the same for both sides: the palm frame is the flange frame
      turned by ``mount_yaw`` about the flange z and moved ``mount_offset`` along it. So the
      fingers (+z of the ShadowHand palm frame) continue the flange's z axis and, with
      ``mount_yaw = 0``, the palm normal (-y of the palm) is the flange's -y. The default
      offset, 0.05 m, is a 0.016 m adapter plate plus the ShadowHand wrist-to-palm distance
      (0.034 m in the OpenAI model): the flange stands where the hand's wrist was.
    * Table: a box whose top is at ``table_top_z``, centred at ``table_center_xy`` with
      half-extents ``table_half_xy`` in x/y, reaching ``table_height`` down to the floor.
    * ``workspace_lo/hi``: UR-style safety planes, a box the flange and palm must stay inside
      (the hands work in front of the robot, never behind the arm bases).
    """

    right_base_pos: tuple[float, float, float] = (0.0, -0.35, 0.0)
    left_base_pos: tuple[float, float, float] = (0.0, 0.35, 0.0)
    base_yaw: float = math.pi
    mount_offset: float = 0.05
    mount_yaw: float = 0.0
    table_center_xy: tuple[float, float] = (0.55, 0.0)
    table_half_xy: tuple[float, float] = (0.30, 0.60)
    table_top_z: float = 0.0
    table_height: float = 0.75
    workspace_lo: tuple[float, float, float] = (0.10, -0.90, -0.05)
    workspace_hi: tuple[float, float, float] = (1.20, 0.90, 1.20)

    def base_pose(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Arm base (DH frame 0) in the robot base frame: (pos (3,), quat (w, x, y, z))."""
        _check_side(side)
        pos = self.right_base_pos if side == "right" else self.left_base_pos
        return np.array(pos, dtype=float), _yaw_quat(self.base_yaw)

    def base_transform(self, side: str) -> np.ndarray:
        """4x4 robot base <- arm base."""
        return pose_to_matrix(*self.base_pose(side))

    def hand_mount(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Palm frame in the flange frame: (pos (3,), quat (w, x, y, z))."""
        _check_side(side)
        return np.array([0.0, 0.0, self.mount_offset]), _yaw_quat(self.mount_yaw)

    def hand_mount_transform(self, side: str) -> np.ndarray:
        """4x4 flange <- palm."""
        return pose_to_matrix(*self.hand_mount(side))

    def table_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Table as an axis-aligned box in the robot base frame: (center (3,), half-sizes (3,))."""
        half = np.array([*self.table_half_xy, self.table_height / 2])
        center = np.array([*self.table_center_xy, self.table_top_z - self.table_height / 2])
        return center, half


DEFAULT_LAYOUT = DualArmLayout()


def _check_side(side: str) -> None:
    if side not in SIDES:
        raise ValueError(f"arm side must be one of {SIDES}, got {side!r}")


def hand_mount(side: str, layout: DualArmLayout = DEFAULT_LAYOUT) -> tuple[np.ndarray, np.ndarray]:
    """Flange -> palm mount of ``side`` in ``layout``: (pos, quat (w, x, y, z))."""
    return layout.hand_mount(side)


def base_pose(side: str, layout: DualArmLayout = DEFAULT_LAYOUT) -> tuple[np.ndarray, np.ndarray]:
    """Arm base pose of ``side`` in the robot base frame: (pos, quat (w, x, y, z))."""
    return layout.base_pose(side)
