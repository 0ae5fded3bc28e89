"""The robot's joints as controllers see them: joint groups and a rig's controller topics.

The executor commands all 56 joints of the two arms and hands. In the sim one
``trajectory_msgs/JointTrajectory`` topic takes them all; a ros2_control rig usually runs
one ``joint_trajectory_controller`` per arm and per hand, each on its own topic and with its
own joint names. A controllers file says how: per controller its topic, which of the model's
joints it drives (a group name or a list of names) and, optionally, the names the rig gives
them. The executor splits each trajectory by controller and renames on the way out; it reads
``/joint_states`` in either naming. The sim subscribes to the same topics, so a graph run
with a rig's controllers file is tested end to end in simulation.

```yaml
controllers:
  right_arm_controller:
    topic: right_arm_controller/joint_trajectory
    joints: right_arm              # right_arm, left_arm, right_hand, left_hand, or a list
    rig_joints: [shoulder_pan_joint_r, ...]   # optional: the rig's names, same order
```

Without a file there is one controller, ``arm_hand/command``, with every joint under its
model name. Joint names come from the MJCF (:func:`bidex_common.arm.arm_joint_names`,
:func:`bidex_common.hand.finger_joint_names`); nothing here types them.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from bidex_common.arm import ARM_PREFIX, SIDES, arm_joint_names
from bidex_common.hand import HAND_PREFIX, finger_joint_names
from bidex_common.names import ARM_HAND_COMMAND
from bidex_common.text import clip


class ControllerConfigError(ValueError):
    """A controllers file that cannot drive the robot (says which entry and why)."""


@lru_cache(maxsize=1)
def joint_groups() -> dict[str, tuple[str, ...]]:
    """The model's joint names per group: ``right_arm``, ``left_arm`` (6 each, base to wrist)
    and ``right_hand``, ``left_hand`` (22 each, ShadowHand order), as the sim's
    ``/joint_states`` names them (the robot model's prefixes + the MJCF names)."""
    groups: dict[str, tuple[str, ...]] = {}
    for side in SIDES:
        groups[f"{side}_arm"] = tuple(f"{ARM_PREFIX[side]}{n}" for n in arm_joint_names())
    for side in SIDES:
        groups[f"{side}_hand"] = tuple(f"{HAND_PREFIX[side]}{n}" for n in finger_joint_names(side))
    return groups


def arm_joints(side: str) -> tuple[str, ...]:
    return joint_groups()[f"{side}_arm"]


def hand_joints(side: str) -> tuple[str, ...]:
    return joint_groups()[f"{side}_hand"]


def all_joints() -> tuple[str, ...]:
    return tuple(n for names in joint_groups().values() for n in names)


@dataclass(frozen=True)
class Controller:
    """One trajectory controller: its topic (relative, so a namespace applies), the model's
    joints it drives and the names it calls them (the same unless the rig renames)."""

    name: str
    topic: str
    joints: tuple[str, ...]
    rig_joints: tuple[str, ...]


@dataclass(frozen=True)
class ControllerMap:
    """The controllers that together drive every joint once."""

    controllers: tuple[Controller, ...]

    def __post_init__(self) -> None:
        self._check()

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(c.topic for c in self.controllers)

    @property
    def renames(self) -> bool:
        return any(c.joints != c.rig_joints for c in self.controllers)

    def to_rig(self, names: Iterable[str]) -> list[str]:
        """Model joint names -> the rig's (names it does not know pass unchanged)."""
        table = _rig_names(self)
        return [table.get(n, n) for n in names]

    def to_model(self, names: Iterable[str]) -> list[str]:
        """The rig's joint names -> the model's (names it does not know pass unchanged)."""
        table = _model_names(self)
        return [table.get(n, n) for n in names]

    def split(self, names: Sequence[str]) -> list[tuple[Controller, list[int]]]:
        """Which positions of a command over model joint ``names`` go to which controller:
        ``(controller, indices into names)`` for every controller that gets any, in the
        controller's own joint order."""
        where = {n: i for i, n in enumerate(names)}
        unknown = [n for n in names if n not in _rig_names(self)]
        if unknown:
            raise ControllerConfigError(f"no controller drives {[clip(n) for n in unknown[:4]]}")
        out = []
        for c in self.controllers:
            idx = [where[n] for n in c.joints if n in where]
            if idx:
                out.append((c, idx))
        return out

    def _check(self) -> None:
        if not self.controllers:
            raise ControllerConfigError("no controllers")
        known = set(all_joints())
        seen: dict[str, str] = {}
        rig_seen: dict[str, str] = {}
        topics: dict[str, str] = {}
        for c in self.controllers:
            if not c.topic:
                raise ControllerConfigError(f"controller {c.name!r}: no topic")
            if c.topic in topics:
                raise ControllerConfigError(
                    f"controllers {topics[c.topic]!r} and {c.name!r} share topic {c.topic!r}")
            topics[c.topic] = c.name
            if not c.joints:
                raise ControllerConfigError(f"controller {c.name!r}: no joints")
            if len(c.rig_joints) != len(c.joints):
                raise ControllerConfigError(
                    f"controller {c.name!r}: {len(c.joints)} joints but "
                    f"{len(c.rig_joints)} rig_joints")
            for n, r in zip(c.joints, c.rig_joints, strict=True):
                if n not in known:
                    raise ControllerConfigError(
                        f"controller {c.name!r}: {clip(n)!r} is not a joint of the model "
                        "(groups: " + ", ".join(joint_groups()) + ")")
                if n in seen:
                    raise ControllerConfigError(
                        f"joint {n!r} is in controllers {seen[n]!r} and {c.name!r}")
                seen[n] = c.name
                if r in rig_seen:
                    raise ControllerConfigError(
                        f"rig joint name {clip(r)!r} is used twice ({rig_seen[r]!r}, {c.name!r})")
                rig_seen[r] = c.name
        missing = [n for n in all_joints() if n not in seen]
        if missing:
            raise ControllerConfigError(
                f"{len(missing)} joints have no controller (first: {missing[:3]}); the "
                "executor commands every arm and hand joint")


@lru_cache(maxsize=16)
def _rig_names(cmap: ControllerMap) -> dict[str, str]:
    return {n: r for c in cmap.controllers for n, r in zip(c.joints, c.rig_joints, strict=True)}


@lru_cache(maxsize=16)
def _model_names(cmap: ControllerMap) -> dict[str, str]:
    return {r: n for n, r in _rig_names(cmap).items()}


def default_controllers() -> ControllerMap:
    """The sim's single controller: every joint on ``arm_hand/command``, model names."""
    names = all_joints()
    return ControllerMap((Controller("arm_hand", ARM_HAND_COMMAND, names, names),))


def controllers_from_dict(spec: dict) -> ControllerMap:
    """A :class:`ControllerMap` from a controllers file's parsed content."""
    if not isinstance(spec, dict) or not isinstance(spec.get("controllers"), dict):
        raise ControllerConfigError("expected a mapping 'controllers: {name: {topic, joints}}'")
    groups = joint_groups()
    out = []
    for name, entry in spec["controllers"].items():
        if not isinstance(entry, dict):
            raise ControllerConfigError(f"controller {name!r}: expected topic and joints")
        unknown_keys = set(entry) - {"topic", "joints", "rig_joints"}
        if unknown_keys:
            raise ControllerConfigError(
                f"controller {name!r}: unknown keys {sorted(unknown_keys)}")
        joints = entry.get("joints")
        if isinstance(joints, str):
            if joints not in groups:
                raise ControllerConfigError(
                    f"controller {name!r}: unknown joint group {clip(joints)!r} "
                    "(groups: " + ", ".join(groups) + ")")
            joints = groups[joints]
        if not isinstance(joints, list | tuple) or not all(isinstance(j, str) for j in joints):
            raise ControllerConfigError(
                f"controller {name!r}: joints must be a group name or a list of joint names")
        rig = entry.get("rig_joints", joints)
        if not isinstance(rig, list | tuple) or not all(isinstance(j, str) for j in rig):
            raise ControllerConfigError(f"controller {name!r}: rig_joints must be a list")
        topic = entry.get("topic")
        if not isinstance(topic, str):
            raise ControllerConfigError(f"controller {name!r}: topic must be a string")
        out.append(Controller(str(name), topic, tuple(joints), tuple(rig)))
    return ControllerMap(tuple(out))


def load_controllers(path: str | Path | None) -> ControllerMap:
    """The controllers of a YAML file, or :func:`default_controllers` for ``""``/``None``."""
    if not path:
        return default_controllers()
    import yaml

    p = Path(path)
    try:
        spec = yaml.safe_load(p.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ControllerConfigError(f"controllers file {clip(str(p))}: {exc}") from None
    try:
        return controllers_from_dict(spec)
    except ControllerConfigError as exc:
        raise ControllerConfigError(f"controllers file {clip(str(p))}: {exc}") from None
