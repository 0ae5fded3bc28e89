"""The ``ik_filter`` node as a real process over real Fast DDS (loopback, its own domain),
called from a probe process: reachable grasps come back with flattened arm joint solutions
(checked here against the arm's forward kinematics, which pins the flattening order), every
rejected grasp gets one reason naming it, and bad requests fail with a reason. Also the
flatten/unflatten helpers themselves (no ROS).

Skipped (the ROS part) when ros_ws/install does not exist.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from ros_harness import answered, domain_id, needs_ros_build, running_node, running_probe

from bidex_arm_ik.reachability import (
    PHASES,
    SOLUTION_SIZE,
    BimanualReachability,
    flatten_solutions,
    unflatten_solutions,
)
from bidex_common.arm import SIDES

DOMAIN = domain_id("test_ik_filter_node")
TIMEOUT = 30.0

PROBE = """
    from bidex_interfaces.srv import FilterReachable
    from bidex_common.grasp import BimanualGrasp
    from bidex_common.hand import SIDES, finger_joint_limits
    from bidex_common.ros_msgs import grasp_to_msg

    JOINTS = np.stack([np.clip(0.0, *finger_joint_limits(s).T) for s in SIDES])

    def palms(cx=0.55, cz=0.15, radius=0.15):
        # palms facing each other across an object centred at (cx, 0, cz), fingers along +x
        z = np.array([1.0, 0.0, 0.0])
        pos, rot = [], []
        for y_sign in (-1.0, 1.0):  # right hand at -y, left at +y
            y = np.array([0.0, y_sign, 0.0])
            rot.append(np.stack([np.cross(y, z), y, z], axis=1))
            pos.append(np.array([cx, 0.0, cz]) - 0.06 * z + y * (radius + 0.015))
        return np.array(pos), np.array(rot)

    def grasp_msg(kind):
        pos, rot = palms(cx=-0.6) if kind == "behind" else palms()
        g = BimanualGrasp(pos[None], rot[None], JOINTS[None], np.array([1]),
                          "object" if kind == "object_frame" else "base")
        m = grasp_to_msg(g, 0, energy=1.0, score=0.5, method="ours")
        if kind == "two_rights":
            m.first_hand.side = m.second_hand.side  # both "right"
        if kind == "nan_joint":
            q = list(m.first_hand.joint_positions)
            q[3] = float("nan")
            m.first_hand.joint_positions = q
        if kind == "over_limit":
            q = list(m.first_hand.joint_positions)
            q[0] = 5.0
            m.first_hand.joint_positions = q
        return m, pos

    def filter_(a):
        msgs, poses = zip(*[grasp_msg(k) for k in a["kinds"]]) if a["kinds"] else ((), ())
        req = FilterReachable.Request(grasps=list(msgs))
        resp, dt = call(FilterReachable, "/ik_filter/filter", req, a["timeout"])
        if resp is None:
            return {"answered": False, "seconds": dt}
        return {"answered": True, "seconds": dt, "success": resp.success, "reason": resp.reason,
                "n_reachable": len(resp.reachable),
                "reachable_first_side": [m.first_hand.side for m in resp.reachable],
                "reachable_energy": [m.energy for m in resp.reachable],
                "solutions": list(resp.arm_joint_solutions),
                "rejections": list(resp.rejection_reasons),
                "palms": [p.tolist() for p in poses], "rot": palms()[1].tolist()}

    HANDLERS = {"filter": filter_}
"""


def test_flatten_and_unflatten_are_inverse_with_the_documented_order():
    rng = np.random.default_rng(0)
    sols = [{s: {p: rng.normal(size=6) for p in PHASES} for s in SIDES} for _ in range(3)]
    flat = flatten_solutions(sols)
    assert flat.shape == (3 * SOLUTION_SIZE,) and SOLUTION_SIZE == 36
    # value ((g * 2 + s) * 3 + p) * 6 + j is joint j of arm s in phase p of grasp g
    g, s, p, j = 2, 1, 2, 4
    assert flat[((g * 2 + s) * 3 + p) * 6 + j] == sols[g][SIDES[s]][PHASES[p]][j]
    back = unflatten_solutions(flat)
    for a, b in zip(sols, back, strict=True):
        for side in SIDES:
            for phase in PHASES:
                np.testing.assert_array_equal(a[side][phase], b[side][phase])
    r = BimanualReachability(True, "", q=sols[0])  # a reachability result flattens the same
    np.testing.assert_array_equal(flatten_solutions([r]), flat[:SOLUTION_SIZE])
    assert flatten_solutions([]).shape == (0,) and unflatten_solutions([]) == []
    with pytest.raises(ValueError, match="36-value"):
        unflatten_solutions(np.zeros(35))
    with pytest.raises(ValueError, match="no left pregrasp"):
        flatten_solutions([{"right": sols[0]["right"], "left": {"grasp": np.zeros(6)}}])


@pytest.fixture(scope="module")
def node():
    with running_node("bidex_arm_ik.ik_filter_node", "ik_filter", DOMAIN,
                      {"status_period_s": 0.0}) as n:  # fmt: skip
        yield n


@pytest.fixture(scope="module")
def probe(node):
    with running_probe(PROBE, DOMAIN) as p:
        yield p


def _answered(r: dict) -> dict:
    return answered(r, TIMEOUT)


@needs_ros_build
def test_reachable_grasp_comes_back_with_arm_solutions_that_reach_its_palms(probe):
    from bidex_arm_ik.ik import ArmIK, arm_to_base, flange_to_palm

    r = _answered(probe("filter", timeout=TIMEOUT, kinds=["good"]))
    assert r["success"] is True, r["reason"]
    assert r["n_reachable"] == 1 and r["rejections"] == []
    assert r["reachable_first_side"] == ["left"] and r["reachable_energy"] == [1.0]
    assert len(r["solutions"]) == SOLUTION_SIZE
    (sol,) = unflatten_solutions(r["solutions"])
    ik = ArmIK()
    for h, side in enumerate(SIDES):
        pos, rot = flange_to_palm(*arm_to_base(*ik.fk(sol[side]["grasp"]), side), side)
        assert np.linalg.norm(pos - np.array(r["palms"][0][h])) < 2e-3, side
        cos = 0.5 * (np.trace(np.asarray(r["rot"][h]).T @ rot) - 1.0)
        assert math.degrees(math.acos(min(1.0, cos))) < 2.0, side
        lift, _ = flange_to_palm(*arm_to_base(*ik.fk(sol[side]["lift"]), side), side)
        assert lift[2] - pos[2] == pytest.approx(0.15, abs=2e-3)  # lift = 15 cm up


@needs_ros_build
def test_each_rejected_grasp_gets_one_reason_naming_it(probe):
    kinds = ["behind", "good", "two_rights", "object_frame", "nan_joint", "over_limit"]
    r = _answered(probe("filter", timeout=TIMEOUT, kinds=kinds))
    assert r["success"] is True and r["n_reachable"] == 1, r["rejections"]
    assert len(r["solutions"]) == SOLUTION_SIZE
    rej = r["rejections"]
    assert [x.split(":")[0] for x in rej] == ["grasp 0", "grasp 2", "grasp 3", "grasp 4",
                                              "grasp 5"]  # fmt: skip
    assert "workspace" in rej[0]
    assert "both hands are 'right'" in rej[1]
    assert "'object'" in rej[2] and "base" in rej[2]
    assert "NaN or inf" in rej[3]
    assert "outside" in rej[4]


@needs_ros_build
def test_unreachable_only_request_fails_with_the_reason(probe):
    r = _answered(probe("filter", timeout=TIMEOUT, kinds=["behind"]))
    assert r["success"] is False and r["n_reachable"] == 0 and r["solutions"] == []
    assert len(r["rejections"]) == 1
    assert "none of 1 grasps is reachable" in r["reason"] and "workspace" in r["reason"]


@needs_ros_build
def test_empty_request_fails_with_a_reason(node, probe):
    r = _answered(probe("filter", timeout=TIMEOUT, kinds=[]))
    assert r["success"] is False and r["reason"] == "no grasps to filter"
    assert node.alive()
