"""ShadowHand descriptions: the single source of truth for both hands.

The right hand is the OpenAI ShadowHand MJCF shipped in the ``gymnasium-robotics`` wheel
(``envs/assets/hand/robot.xml``, MIT licence). We keep its palm subtree -- 22 finger joints,
capsule/box collision geoms and STL visual meshes -- and drop the forearm and the two wrist
joints: the palm becomes a free 6-DoF root whose pose *is* the wrist pose of a grasp.

The left hand is the exact mirror image across the palm's x = 0 plane (the lateral axis:
first finger at +x, little finger at -x, palm facing -y, fingers along +z). Mirroring with
M = diag(-1, 1, 1) maps

* positions  p -> M p,
* rotations  R -> M R M   (quaternion (w, x, y, z) -> (w, x, -y, -z)),
* hinge axes a -> -M a    (an axis is a pseudo-vector: M R(a, t) M = R(-M a, t)),
* meshes     scale (sx, sy, sz) -> (-sx, sy, sz).

Because axes flip with the frames, a left hand at joint vector q is the mirror image of the
right hand at the same q, and both hands share the same joint limits. (A public bimanual
implementation negated the left THJ0 limit instead, which made half the thumb range
unreachable; here nothing is negated by hand, the test suite checks the mirror property.)

Every other model -- torch kinematics, MuJoCo scenes, Pinocchio -- is built from the MJCF
string this module produces; joint names are read from the compiled model, never retyped.
"""

from __future__ import annotations

import functools
import importlib.util
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

SIDES: tuple[str, str] = ("right", "left")
#: prefix of each hand's joint, body and actuator names in the robot model: ``rh_FFJ3``
HAND_PREFIX: dict[str, str] = {"right": "rh_", "left": "lh_"}
MIRROR = np.diag([-1.0, 1.0, 1.0])
ROOT_BODY = "palm"
N_FINGER_JOINTS = 22

_SRC_PREFIX = "robot0:"


@dataclass(frozen=True)
class HandActuation:
    """Position servos on every finger joint (no coupling tendons, as DexGraspNet's validator).

    The OpenAI model couples J1/J0 of the four fingers through tendons and has 20 actuators;
    synthesis treats all 22 joints as free, so validation must drive all 22 too.
    """

    kp: float = 6.0  # N m / rad
    force_limit: float = 2.0  # N m, about a strong human finger joint
    damping: float = 0.1  # N m s / rad
    armature: float = 0.001  # kg m^2


def _asset_dir() -> Path:
    # Locate the wheel's files without importing it (its import prints a deprecation banner).
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError(
            "gymnasium-robotics is needed for the ShadowHand MJCF: pip install gymnasium-robotics"
        )
    return Path(next(iter(spec.submodule_search_locations))) / "envs" / "assets"


def _quat_from_attrib(el: ET.Element) -> np.ndarray | None:
    """Orientation of an MJCF element as a unit quaternion (w, x, y, z); angles in radians."""
    if "quat" in el.attrib:
        q = np.array([float(v) for v in el.attrib["quat"].split()])
        return q / np.linalg.norm(q)
    if "euler" in el.attrib:
        q = np.zeros(4)
        mujoco.mju_euler2Quat(q, np.array([float(v) for v in el.attrib["euler"].split()]), "xyz")
        return q
    if "axisangle" in el.attrib:
        ax, ay, az, ang = (float(v) for v in el.attrib["axisangle"].split())
        q = np.zeros(4)
        mujoco.mju_axisAngle2Quat(q, np.array([ax, ay, az]), ang)
        return q
    return None


def _fmt(values: np.ndarray) -> str:
    return " ".join(f"{v:.10g}" for v in np.asarray(values, dtype=float).ravel())


def _strip(name: str) -> str:
    return name[len(_SRC_PREFIX) :] if name.startswith(_SRC_PREFIX) else name


class _Converter:
    """Rewrites the OpenAI palm subtree into a clean, optionally mirrored, hand body tree."""

    def __init__(self, mirror: bool, act: HandActuation) -> None:
        self.mirror = mirror
        self.act = act
        self.joints: list[tuple[str, str]] = []  # (name, range)
        self.meshes: set[str] = set()

    def pos(self, el: ET.Element, key: str = "pos") -> str | None:
        if key not in el.attrib:
            return None
        p = np.array([float(v) for v in el.attrib[key].split()])
        return _fmt(MIRROR @ p if self.mirror else p)

    def quat(self, el: ET.Element) -> str | None:
        q = _quat_from_attrib(el)
        if q is None:
            return None
        if self.mirror:
            q = q * np.array([1.0, 1.0, -1.0, -1.0])
        return _fmt(q)

    def body(self, src: ET.Element, is_root: bool = False) -> ET.Element:
        out = ET.Element("body", name=_strip(src.attrib["name"]))
        if not is_root:
            for key, val in (("pos", self.pos(src)), ("quat", self.quat(src))):
                if val is not None:
                    out.set(key, val)
        for child in src:
            tag = child.tag
            if tag == "inertial":
                inert = ET.SubElement(out, "inertial", mass=child.attrib["mass"])
                inert.set("pos", self.pos(child) or "0 0 0")
                q = self.quat(child)
                if q is not None:
                    inert.set("quat", q)
                inert.set("diaginertia", child.attrib["diaginertia"])
            elif tag == "joint":
                if is_root:
                    continue  # WRJ0: the palm becomes the free root, wrist joints are dropped
                axis = np.array([float(v) for v in child.attrib["axis"].split()])
                if self.mirror:
                    axis = -(MIRROR @ axis)
                name = _strip(child.attrib["name"])
                ET.SubElement(
                    out,
                    "joint",
                    name=name,
                    type="hinge",
                    axis=_fmt(axis),
                    range=child.attrib["range"],
                    pos=self.pos(child) or "0 0 0",
                    damping=f"{self.act.damping}",
                    armature=f"{self.act.armature}",
                    limited="true",
                )
                self.joints.append((name, child.attrib["range"]))
            elif tag == "geom":
                self.geom(child, out)
            elif tag == "site":
                name = child.attrib.get("name", "")
                if name.startswith(_SRC_PREFIX + "S_"):
                    site = ET.SubElement(out, "site", name=_strip(name), group="3", size="0.004")
                    site.set("pos", self.pos(child) or "0 0 0")
            elif tag == "body":
                out.append(self.body(child))
        return out

    def geom(self, src: ET.Element, parent: ET.Element) -> None:
        name = _strip(src.attrib.get("name", ""))
        cls = src.attrib.get("class", "")
        out = ET.SubElement(parent, "geom", name=name)
        for key, val in (("pos", self.pos(src)), ("quat", self.quat(src))):
            if val is not None:
                out.set(key, val)
        if cls.endswith("D_Vizual") or src.attrib.get("type") == "mesh" or name.startswith("V_"):
            # Visual only: never collides, never adds mass.
            if "mesh" in src.attrib:
                mesh = _strip(src.attrib["mesh"])
                self.meshes.add(mesh)
                out.set("type", "mesh")
                out.set("mesh", mesh)
            else:
                out.set("type", src.attrib.get("type", "box"))
                out.set("size", src.attrib["size"])
            out.set("class", "visual")
        else:
            out.set("type", src.attrib["type"])
            out.set("size", src.attrib["size"])
            out.set("class", "collision")
            if "condim" in src.attrib:
                out.set("condim", src.attrib["condim"])


@functools.lru_cache(maxsize=4)
def hand_mjcf(side: str, actuation: HandActuation = HandActuation()) -> str:
    """MJCF text of one ShadowHand (``side`` in {"right", "left"}) with a free-standing palm.

    The palm body is a direct child of the world with no joint; scenes attach it to a mocap
    body, a free joint or an arm flange. Collision geoms use default class ``collision``
    (scenes choose contype/conaffinity), visual meshes class ``visual``.
    """
    if side not in SIDES:
        raise ValueError(f"hand side must be one of {SIDES}, got {side!r}")
    mirror = side == "left"
    assets = _asset_dir()
    robot = ET.parse(assets / "hand" / "robot.xml").getroot()
    palm = next(b for b in robot.iter("body") if b.attrib.get("name") == _SRC_PREFIX + ROOT_BODY)
    conv = _Converter(mirror, actuation)
    palm_body = conv.body(palm, is_root=True)

    shared_asset = ET.parse(assets / "hand" / "shared_asset.xml").getroot()
    root = ET.Element("mujoco", model=f"shadowhand_{side}")
    ET.SubElement(
        root, "compiler", angle="radian", meshdir=str(assets / "stls" / "hand"), autolimits="true"
    )
    default = ET.SubElement(root, "default")
    col = ET.SubElement(default, "default", attrib={"class": "collision"})
    ET.SubElement(
        col, "geom", group="3", rgba="0.45 0.55 0.7 1", friction="1 0.005 0.0001", condim="3"
    )
    vis = ET.SubElement(default, "default", attrib={"class": "visual"})
    ET.SubElement(
        vis, "geom", group="1", contype="0", conaffinity="0", mass="0", rgba="0.9 0.9 0.92 1"
    )
    asset = ET.SubElement(root, "asset")
    for mesh in shared_asset.iter("mesh"):
        name = _strip(mesh.attrib["name"])
        if name not in conv.meshes:
            continue
        scale = np.array([float(v) for v in mesh.attrib.get("scale", "1 1 1").split()])
        if mirror:
            scale = scale * np.array([-1.0, 1.0, 1.0])
        ET.SubElement(asset, "mesh", name=name, file=mesh.attrib["file"], scale=_fmt(scale))
    world = ET.SubElement(root, "worldbody")
    world.append(palm_body)
    actuator = ET.SubElement(root, "actuator")
    for name, rng in conv.joints:
        ET.SubElement(
            actuator,
            "position",
            name=name,
            joint=name,
            kp=f"{actuation.kp}",
            ctrlrange=rng,
            forcerange=f"{-actuation.force_limit} {actuation.force_limit}",
        )
    return ET.tostring(root, encoding="unicode")


def hand_spec(side: str, actuation: HandActuation = HandActuation()) -> mujoco.MjSpec:
    """A fresh, editable MjSpec of one hand (see :func:`hand_mjcf`)."""
    return mujoco.MjSpec.from_string(hand_mjcf(side, actuation))


@functools.lru_cache(maxsize=4)
def hand_model(side: str) -> mujoco.MjModel:
    """Compiled single-hand model (palm fixed at the world origin); cached, treat as read-only."""
    return hand_spec(side).compile()


def finger_joint_names(side: str = "right") -> tuple[str, ...]:
    """The 22 finger joint names in ShadowHand order, read from the compiled model."""
    m = hand_model(side)
    return tuple(m.joint(i).name for i in range(m.njnt))


def finger_joint_limits(side: str = "right") -> np.ndarray:
    """(22, 2) lower/upper limits in radians, read from the compiled model."""
    return hand_model(side).jnt_range.copy()


#: Finger groups of a hand's bodies: collisions are checked between groups, not inside one
#: finger (whose neighbouring links overlap at their joints by construction).
FINGER_GROUPS: tuple[str, ...] = ("palm", "ff", "mf", "rf", "lf", "th")


def finger_group(body_name: str) -> str:
    """The finger group of a hand body (``ffproximal`` -> ``ff``, ``palm`` -> ``palm``)."""
    head = body_name[:2]
    return head if head in FINGER_GROUPS else "palm"


def _collision_geoms(m: mujoco.MjModel) -> list[int]:
    return [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]


@functools.lru_cache(maxsize=2)
def rest_overlaps(side: str = "right") -> tuple[tuple[str, str, float], ...]:
    """Pairs of bodies of different finger groups whose collision geoms overlap with every
    joint at zero (the model's rest pose): ``(body_a, body_b, depth_m)``, names sorted.

    These overlaps are how the model is built (a proximal phalanx's capsule starts inside the
    palm box, the little-finger metacarpal lies inside the palm), not a self-collision of a
    grasp; validation excludes exactly these pairs. Measured, never typed: a change of the
    hand model that adds an overlap shows up here (and in the test that lists them)."""
    m = hand_model(side)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    geoms = _collision_geoms(m)
    fromto = np.zeros(6)
    worst: dict[tuple[str, str], float] = {}
    for i, a in enumerate(geoms):
        for b in geoms[i + 1:]:
            na, nb = m.body(m.geom_bodyid[a]).name, m.body(m.geom_bodyid[b]).name
            if finger_group(na) == finger_group(nb):
                continue
            dist = mujoco.mj_geomDistance(m, d, a, b, 0.01, fromto)
            if dist < 0:
                key = tuple(sorted((na, nb)))
                worst[key] = max(worst.get(key, 0.0), -dist)  # type: ignore[index]
    return tuple((a, b, round(depth, 6)) for (a, b), depth in sorted(worst.items()))
