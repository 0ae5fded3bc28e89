"""MuJoCo scene building (model construction only; simulation lives elsewhere).

Collision filtering by bit masks: the object collides with both hands, the hands collide
with each other, and the finger groups of one hand (palm, ff, mf, rf, lf, th) collide with
each other, so that fingers cannot pass through each other or the palm while holding. Links
of one finger do not collide (neighbouring links overlap at their joints by construction),
and the body pairs that overlap at the model's rest pose (:func:`bidex_common.hand.
rest_overlaps`) are excluded explicitly.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from bidex_common.hand import (
    FINGER_GROUPS,
    HAND_PREFIX,
    SIDES,
    HandActuation,
    finger_group,
    hand_spec,
    rest_overlaps,
)

OBJECT_BITS = 1
HAND_BITS = {"right": 2, "left": 4}  # every geom of that hand carries its hand's bit
# One bit per finger group and hand, above the bits other scenes use (table 8, arms 16).
_GROUP_BIT0 = 32
FINGER_BITS = {
    side: {g: _GROUP_BIT0 << (len(FINGER_GROUPS) * h + k) for k, g in enumerate(FINGER_GROUPS)}
    for h, side in enumerate(SIDES)
}


@dataclass(frozen=True)
class ContactParams:
    """Hardened contacts (cf. MuJoCo Menagerie's ShadowHand notes) so grasps do not slip
    through soft-constraint creep, without making them sticky: plain Coulomb friction."""

    friction: float = 1.0
    solref: tuple[float, float] = (0.008, 1.0)
    solimp: tuple[float, float, float, float, float] = (0.95, 0.99, 0.001, 0.5, 2.0)
    impratio: float = 10.0
    # Compliance of the wrist weld: the palms are free bodies pulled to their mocap targets.
    # Rigid (mocap) palms let MuJoCo's solver invent squeeze forces between opposing contacts
    # (internal forces cost almost nothing there), which "holds" a 3 kg box between two palms
    # that merely touch it. A compliant wrist makes squeeze come from real penetration.
    # Stiff enough to carry a 3 kg object like a robot arm would (~1e4 N/m; 0.02 let the
    # object's weight drag the hand 1.7 cm, failing the 2 cm test regardless of the grasp);
    # 0.008 s is MuJoCo's stability floor (2 x timestep).
    wrist_solref: tuple[float, float] = (0.008, 1.0)
    timestep: float = 0.004  # implicitfast is stable here; 2.5x cheaper than 0.002 (bench)


def add_object(spec: mujoco.MjSpec, asset, contact: ContactParams, free: bool = True,
               name: str = "object", pos=(0.0, 0.0, 0.0)) -> mujoco.MjsBody:  # fmt: skip
    """Add an ObjectAsset as a body with its convex parts as mesh geoms and its real mass."""
    body = spec.worldbody.add_body(name=name, pos=list(pos))
    if free:
        body.add_freejoint(name=f"{name}_free")
    body.explicitinertial = True
    body.mass = float(asset.mass)
    body.ipos = np.asarray(asset.com, dtype=float)
    inertia = np.asarray(asset.inertia, dtype=float)
    body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2],
                        inertia[0, 1], inertia[0, 2], inertia[1, 2]]  # fmt: skip
    for k, part in enumerate(asset.convex_parts):
        mesh_name = f"{name}_part{k}"
        spec.add_mesh(
            name=mesh_name,
            uservert=np.asarray(part.vertices, dtype=np.float32).ravel().tolist(),
            userface=np.asarray(part.faces, dtype=np.int32).ravel().tolist(),
        )
        body.add_geom(
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=mesh_name,
            contype=OBJECT_BITS,
            conaffinity=HAND_BITS["right"] | HAND_BITS["left"],
            friction=[contact.friction, 0.005, 0.0001],
            solref=list(contact.solref),
            solimp=list(contact.solimp),
            density=0.0,
            rgba=[0.85, 0.55, 0.3, 1.0],
        )
    return body


def attach_hand(spec: mujoco.MjSpec, side: str, parent, contact: ContactParams,
                actuation: HandActuation = HandActuation(), floating: bool = False,
                pos=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0)) -> mujoco.MjsBody:  # fmt: skip
    """Attach one ShadowHand under ``parent`` (world or an arm flange) with prefixed names.

    ``floating``: the palm gets a free joint and gravity compensation (validation scenes
    weld it to a mocap target); otherwise it is rigidly fixed to ``parent``."""
    hspec = hand_spec(side, actuation)
    other = HAND_BITS["left" if side == "right" else "right"]
    groups = FINGER_BITS[side]
    all_groups = sum(groups.values())
    for body in hspec.bodies:
        own = groups[finger_group(body.name)]
        for geom in body.geoms:
            if geom.contype == 0 and geom.conaffinity == 0:
                continue  # visual
            geom.contype = HAND_BITS[side] | own
            # the object, the other hand, and this hand's other finger groups
            geom.conaffinity = OBJECT_BITS | other | (all_groups & ~own)
            geom.friction = [contact.friction, 0.005, 0.0001]
            geom.solref = list(contact.solref)
            geom.solimp = list(contact.solimp)
    prefix = HAND_PREFIX[side]
    for body_a, body_b, _ in rest_overlaps(side):
        spec.add_exclude(bodyname1=prefix + body_a, bodyname2=prefix + body_b)
    palm = hspec.body("palm")
    if floating:
        palm.add_freejoint(name="wrist_free")
        for body in hspec.bodies:
            body.gravcomp = 1.0  # a floating hand is carried by its (absent) arm
    frame = parent.add_frame(pos=list(pos), quat=list(quat))
    return frame.attach_body(palm, HAND_PREFIX[side], "")


@dataclass
class ValidationScene:
    """Two floating hands welded to mocap targets and one free object (model indices)."""

    model: mujoco.MjModel
    object_body: int
    object_qpos: slice  # 7 entries of the object's free joint
    hand_qpos: dict[str, np.ndarray]  # 22 qpos indices per side, ShadowHand order
    wrist_qpos: dict[str, slice]  # 7 entries of each palm's free joint
    hand_ctrl: dict[str, np.ndarray]  # 22 actuator indices per side
    mocap_id: dict[str, int]
    hand_bodies: dict[str, np.ndarray]  # body ids per side
    object_geoms: np.ndarray


def build_validation_scene(
    asset, contact: ContactParams = ContactParams(), actuation: HandActuation = HandActuation()
) -> ValidationScene:
    """Validation world: no floor, hands float on mocap bodies, gravity set per rollout."""
    spec = mujoco.MjSpec()
    spec.modelname = f"validate_{asset.id}".replace("/", "_")
    spec.option.timestep = contact.timestep
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = contact.impratio
    spec.option.gravity = [0.0, 0.0, -9.81]
    add_object(spec, asset, contact)
    for side in SIDES:
        prefix = HAND_PREFIX[side]
        spec.worldbody.add_body(name=f"{prefix}target", mocap=True)
        attach_hand(spec, side, spec.worldbody, contact, actuation, floating=True)
        spec.add_equality(
            type=mujoco.mjtEq.mjEQ_WELD, objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1=f"{prefix}target", name2=f"{prefix}palm", solref=list(contact.wrist_solref),
            data=[0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0],  # anchor, relpose = identity, torque 1
        )  # fmt: skip
    model = spec.compile()
    obj = model.body("object").id
    jnt = model.joint("object_free")
    hand_qpos, hand_ctrl, hand_bodies, mocap, wrist_qpos = {}, {}, {}, {}, {}
    for side in SIDES:
        prefix = HAND_PREFIX[side]
        free = model.joint(f"{prefix}wrist_free")
        wrist_qpos[side] = slice(int(free.qposadr[0]), int(free.qposadr[0]) + 7)
        joints = [j for j in range(model.njnt) if model.joint(j).name.startswith(prefix)
                  and model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]  # fmt: skip
        hand_qpos[side] = np.array([model.jnt_qposadr[j] for j in joints])
        hand_ctrl[side] = np.array(
            [model.actuator(f"{prefix}{model.joint(j).name[len(prefix):]}").id for j in joints]
        )
        hand_bodies[side] = np.array(
            [b for b in range(model.nbody) if model.body(b).name.startswith(prefix)]
        )
        mocap[side] = int(model.body_mocapid[model.body(f"{prefix}target").id])
    object_geoms = np.flatnonzero(model.geom_bodyid == obj)
    adr = int(model.jnt_qposadr[jnt.id])
    return ValidationScene(model, obj, slice(adr, adr + 7), hand_qpos, wrist_qpos, hand_ctrl,
                           mocap, hand_bodies, object_geoms)  # fmt: skip
