"""bidex placements: every validated grasp x resting face x yaw x position is judged once."""

import numpy as np
import pytest

from bidex.paths import repo_path
from bidex.placements import RESTING_FACES, load_valid_grasps, run_placements

SHARD = repo_path("data/affordance/shards/box_000.npz")


def test_every_placement_gets_exactly_one_outcome(tmp_path):
    with np.load(SHARD) as d:
        six = {k: d[k][:6] for k in ("grasp_wrist_pos", "grasp_wrist_rot", "grasp_joints",
                                     "grasp_first_hand")}  # fmt: skip
    path = tmp_path / "six.npz"
    np.savez(path, **six)
    assert len(load_valid_grasps(path, "box/000")) == 6
    r = run_placements("box/000", str(path), yaws=2, positions=((0.55, 0.0),), log=None)
    assert r["n_grasps"] == 6 and r["n_grasp_placements"] == 6 * 2 * len(RESTING_FACES)
    assert sum(r["outcomes"].values()) == r["n_grasp_placements"]
    assert r["n_reachable"] == r["n_grasp_placements"] - r["outcomes"].get(
        "ik filter: unreachable", 0)
    assert r["n_success"] == len(r["successes"]) <= r["n_reachable"]
    # these six grasps of box/000 include placements the arms reach and execute in MuJoCo
    assert any(k.startswith("executed: ") for k in r["outcomes"]), r["outcomes"]
    executed = sum(v for k, v in r["outcomes"].items() if k.startswith("executed: "))
    assert len(r["executed"]) == executed
    for e in r["executed"]:
        assert e["outcome"] in r["outcomes"]
        # the planner's check includes the arm links' own clearance, and more
        assert e["arm_object_clearance_m"] <= e["arm_links_clearance_m"] + 1e-4
        assert -0.2 < e["hand_object_clearance_m"] < 1.0
    half = run_placements("box/000", str(path), yaws=1, positions=((0.55, 0.0),), log=None,
                          stride=2)  # fmt: skip
    assert half["n_grasps"] == 3 and half["stride"] == 2
    for s in r["successes"]:
        assert s["face"] in RESTING_FACES and 0 <= s["grasp"] < 6 and s["lift_height_m"] > 0


def test_a_missing_grasp_file_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        load_valid_grasps(tmp_path / "none.npz", "box/000")
