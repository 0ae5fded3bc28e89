"""bidex_common.controllers: a rig's trajectory controllers from a file, and how a command
over the model's joints is split and renamed for them."""

from __future__ import annotations

import pytest

from bidex.paths import repo_path
from bidex_common.arm import arm_joint_names
from bidex_common.controllers import (
    ControllerConfigError,
    all_joints,
    controllers_from_dict,
    default_controllers,
    joint_groups,
    load_controllers,
)
from bidex_common.hand import finger_joint_names

SPLIT = repo_path("config/controllers_split.yaml")


def test_joint_groups_come_from_the_models():
    groups = joint_groups()
    assert list(groups) == ["right_arm", "left_arm", "right_hand", "left_hand"]
    assert [n.removeprefix("right_") for n in groups["right_arm"]] == list(arm_joint_names())
    assert [n.removeprefix("lh_") for n in groups["left_hand"]] == list(
        finger_joint_names("left"))
    assert len(all_joints()) == len(set(all_joints())) == 2 * 6 + 2 * 22


def test_the_default_is_one_topic_with_every_joint_under_its_model_name():
    cmap = default_controllers()
    assert cmap.topics == ("arm_hand/command",) and not cmap.renames
    names = list(all_joints())
    [(ctrl, idx)] = cmap.split(names)
    assert idx == list(range(len(names))) and cmap.to_rig(names) == names


def test_the_shipped_split_file_splits_a_command_per_arm_and_hand_and_renames_the_arms():
    cmap = load_controllers(SPLIT)
    assert len(cmap.controllers) == 4 and cmap.renames
    # a waypoint as the executor builds it: the right arm, then both hands
    names = list(joint_groups()["right_arm"] + joint_groups()["left_hand"]
                 + joint_groups()["right_hand"])  # fmt: skip
    parts = {c.name: idx for c, idx in cmap.split(names)}
    assert set(parts) == {"right_arm_controller", "left_hand_controller",
                          "right_hand_controller"}  # fmt: skip
    assert parts["right_arm_controller"] == list(range(6))
    assert parts["left_hand_controller"] == list(range(6, 28))
    assert sorted(i for idx in parts.values() for i in idx) == list(range(len(names)))
    rig = cmap.to_rig(names)
    assert rig[0] == "ur_r_shoulder_pan_joint" and rig[6:] == names[6:]  # hands keep theirs
    assert cmap.to_model(rig) == names
    assert cmap.to_model(["not_a_joint"]) == ["not_a_joint"]  # passes through


def test_a_command_for_a_joint_no_controller_drives_is_refused():
    with pytest.raises(ControllerConfigError, match="no controller drives"):
        load_controllers(SPLIT).split(["right_elbow_joint", "elbow_of_nobody"])


def _spec(**over):
    base = {f"{g}_ctrl": {"topic": f"{g}/joint_trajectory", "joints": g} for g in joint_groups()}
    base.update(over)
    return {"controllers": base}


@pytest.mark.parametrize(("over", "match"), [
    ({"right_arm_ctrl": {"topic": "t", "joints": "right_leg"}}, "unknown joint group"),
    ({"right_arm_ctrl": {"topic": "t", "joints": ["right_elbow_joint", "nose"]}},
     "not a joint of the model"),
    ({"right_arm_ctrl": {"topic": "left_arm/joint_trajectory", "joints": "right_arm"}},
     "share topic"),
    ({"right_arm_ctrl": {"topic": "t", "joints": "left_arm"}}, "is in controllers"),
    ({"right_arm_ctrl": {"topic": "t", "joints": "right_arm", "rig_joints": ["a", "b"]}},
     "6 joints but 2 rig_joints"),
    ({"right_arm_ctrl": {"topic": "t", "joints": "right_arm",
                         "rig_joints": ["a", "a", "b", "c", "d", "e"]}}, "used twice"),
    ({"right_arm_ctrl": {"topic": "t", "joints": ["right_elbow_joint"]}},
     "5 joints have no controller"),
    ({"right_arm_ctrl": {"topic": "t", "joints": "right_arm", "gains": 1}}, "unknown keys"),
    ({"right_arm_ctrl": {"topic": 3, "joints": "right_arm"}}, "topic must be a string"),
])  # fmt: skip
def test_a_controllers_file_that_cannot_drive_the_robot_is_refused_saying_why(over, match):
    controllers_from_dict(_spec())  # the unchanged spec is fine
    with pytest.raises(ControllerConfigError, match=match):
        controllers_from_dict(_spec(**over))


def test_a_missing_or_malformed_file_names_itself(tmp_path):
    with pytest.raises(ControllerConfigError, match="nothing.yaml"):
        load_controllers(tmp_path / "nothing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("controllers: [1, 2]\n")
    with pytest.raises(ControllerConfigError, match="bad.yaml.*expected a mapping"):
        load_controllers(bad)


def test_the_launcher_checks_the_file_before_any_node_starts(tmp_path):
    from bidex.launcher import LaunchError, launch

    bad = tmp_path / "bad.yaml"
    bad.write_text("controllers: {a: {topic: t, joints: right_arm}}\n")
    with pytest.raises(LaunchError, match="joints have no controller"):
        launch(["sim"], controllers=bad)
