"""Arm IK (Pinocchio) and the bimanual pre-grasp/grasp/lift reachability filter."""

import math
import time

import mujoco
import numpy as np
import pytest

from bidex_arm_ik.ik import (
    ArmIK,
    arm_to_base,
    base_to_arm,
    flange_to_palm,
    homogeneous,
    palm_to_flange,
)
from bidex_arm_ik.reachability import (
    PHASES,
    ReachabilityChecker,
    check_bimanual,
    segment_distances,
)
from bidex_common.arm import DEFAULT_LAYOUT, FLANGE_BODY, SIDES, arm_spec


@pytest.fixture(scope="module")
def ik():
    return ArmIK()


@pytest.fixture(scope="module")
def checker():
    return ReachabilityChecker()


def _rot_err(a, b):
    return math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(a.T @ b) - 1.0))))


def _bimanual_grasp(cx=0.55, cz=0.15, radius=0.15, fingers=(1.0, 0.0, 0.0)):
    """Palms facing each other across an object of ``radius`` centred at (cx, 0, cz)."""
    z = np.asarray(fingers, dtype=float)
    poses = []
    for side, y_sign in (("right", -1.0), ("left", 1.0)):
        y = np.array([0.0, y_sign, 0.0])  # palm normal (-y of the palm) points at the object
        rot = np.stack([np.cross(y, z), y, z], axis=1)
        pos = np.array([cx, 0.0, cz]) - 0.06 * z + y * (radius + 0.015)
        poses.append(homogeneous(pos, rot))
        assert side in SIDES
    return poses


def test_fk_poses_are_solved_within_tolerance_and_limits(ik):
    rng = np.random.default_rng(0)
    qs = rng.uniform(ik.lower, ik.upper, size=(50, 6))
    times, solved = [], 0
    for q in qs:
        pos, rot = ik.fk(q)
        t = time.perf_counter()
        r = ik.solve(pos, rot)
        times.append(time.perf_counter() - t)
        assert np.all(r.q >= ik.lower - 1e-12) and np.all(r.q <= ik.upper + 1e-12)
        if r.success:
            solved += 1
            p2, R2 = ik.fk(r.q)
            assert np.linalg.norm(p2 - pos) < 1e-3 and r.pos_err_m < 1e-3
            assert _rot_err(R2, rot) < math.radians(1.0)
    print(f"\nIK: {solved}/50 solved, median {1e3 * np.median(times):.2f} ms, "
          f"mean {1e3 * np.mean(times):.2f} ms")  # fmt: skip
    assert solved >= 45


def test_seeded_solve_stays_near_the_seed(ik):
    q = np.array([0.3, -1.4, 1.6, -0.8, 1.2, 0.4])
    pos, rot = ik.fk(q)
    r = ik.solve(pos + [0.01, 0.0, 0.0], rot, q_init=q)
    assert r.success and r.restarts == 0 and np.abs(r.q - q).max() < 0.2


def test_out_of_reach_target_fails_with_a_reason(ik):
    pos, rot = ik.fk(np.zeros(6))
    far = pos / np.linalg.norm(pos) * 2.0
    t = time.perf_counter()
    r = ik.solve(far, rot)
    assert time.perf_counter() - t < 0.5
    assert not r.success and r.pos_err_m > 0.5 and r.message
    assert np.all(r.q >= ik.lower) and np.all(r.q <= ik.upper)


def test_solve_batch(ik):
    rng = np.random.default_rng(3)
    qs = rng.uniform(-math.pi, math.pi, size=(8, 6))
    poses = [ik.fk(q) for q in qs]
    out = ik.solve_batch(np.array([p for p, _ in poses]), np.array([R for _, R in poses]))
    assert len(out) == 8 and sum(r.success for r in out) >= 7


def test_frame_helpers_round_trip():
    rng = np.random.default_rng(4)
    pos = rng.normal(size=3)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rot *= np.linalg.det(rot)
    for side in SIDES:
        fp, fr = palm_to_flange(pos, rot, side)
        pp, pr = flange_to_palm(fp, fr, side)
        np.testing.assert_allclose(pp, pos, atol=1e-12)
        np.testing.assert_allclose(pr, rot, atol=1e-12)
        # the palm sits mount_offset beyond the flange along the flange z
        np.testing.assert_allclose(pos - fp, DEFAULT_LAYOUT.mount_offset * fr[:, 2], atol=1e-12)
        ap, ar = base_to_arm(pos, rot, side)
        bp, br = arm_to_base(ap, ar, side)
        np.testing.assert_allclose(bp, pos, atol=1e-12)
        np.testing.assert_allclose(br, rot, atol=1e-12)


def test_front_bimanual_grasp_is_reachable(checker, ik):
    right, left = _bimanual_grasp()
    t = time.perf_counter()
    res = check_bimanual(right, left, checker=checker)
    print(f"\nreachability check: {1e3 * (time.perf_counter() - t):.1f} ms, "
          f"arm-arm clearance {res.arm_arm_clearance_m:.3f} m, "
          f"table clearance {res.table_clearance_m:.3f} m")  # fmt: skip
    assert res.reachable, res.reason
    assert res.reason == ""
    for side, grasp in (("right", right), ("left", left)):
        assert set(res.q[side]) == set(PHASES)
        P = res.palm_poses[side]
        np.testing.assert_allclose(P["grasp"], grasp)
        np.testing.assert_allclose(P["pregrasp"][:3, 3] - grasp[:3, 3], 0.10 * grasp[:3, 1])
        np.testing.assert_allclose(P["lift"][:3, 3] - grasp[:3, 3], [0.0, 0.0, 0.15])
        for phase in PHASES:
            q = res.q[side][phase]
            assert np.all(q >= ik.lower) and np.all(q <= ik.upper)
            fp, fr = ik.fk(q)
            pp, pr = flange_to_palm(*arm_to_base(fp, fr, side), side)
            assert np.linalg.norm(pp - P[phase][:3, 3]) < 1e-3
            assert _rot_err(pr, P[phase][:3, :3]) < math.radians(1.0)
        # continuity: consecutive phases are close in joint space
        assert np.abs(res.q[side]["grasp"] - res.q[side]["pregrasp"]).max() < 1.0
        assert np.abs(res.q[side]["lift"] - res.q[side]["grasp"]).max() < 1.0
    d = res.to_dict()
    assert d["reachable"] and len(d["q"]["left"]["lift"]) == 6


def test_grasp_behind_the_robot_is_rejected(checker):
    right, left = _bimanual_grasp(cx=-0.6)
    res = checker.check_bimanual(right, left)
    assert not res.reachable
    assert "workspace" in res.reason and res.reason.startswith("right arm")


def test_grasp_beyond_reach_is_rejected_by_ik(checker):
    right, left = _bimanual_grasp(cx=1.1, cz=0.4)
    res = checker.check_bimanual(right, left)
    assert not res.reachable and "unreachable" in res.reason and "pos err" in res.reason


def test_arms_that_cross_are_rejected(checker):
    right, _ = _bimanual_grasp()
    left = right.copy()
    left[1, 3] += 0.05  # the left hand right next to the right one, same orientation
    res = checker.check_bimanual(right, left)
    assert not res.reachable and "arms collide" in res.reason


def test_segment_distances():
    p0, p1 = np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]])
    q0 = np.array([[0.5, 1, -1], [2.0, 0, 0], [0.2, 0.3, 0]])
    q1 = np.array([[0.5, 1, 1], [3.0, 0, 0], [0.8, 0.3, 0]])
    np.testing.assert_allclose(segment_distances(p0, p1, q0, q1)[0], [1.0, 1.0, 0.3])


def test_capsules_follow_the_mujoco_geoms(checker):
    """Pinocchio-placed collision proxies sit on MuJoCo's geoms in a two-arm layout scene."""
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST  # as the arm MJCF's
    for side in SIDES:
        pos, quat = DEFAULT_LAYOUT.base_pose(side)
        frame = spec.worldbody.add_frame(pos=list(pos), quat=list(quat))
        frame.attach_body(arm_spec().body("base"), f"{side}_", "")
    m = spec.compile()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    q = {s: rng.uniform(-math.pi, math.pi, 6) for s in SIDES}
    d.qpos[:] = np.concatenate([q["right"], q["left"]])
    mujoco.mj_kinematics(m, d)
    for side in SIDES:
        p0, p1 = checker.capsules(side, q[side])
        geo = checker.geometry[side]
        for i, name in enumerate(geo.names):
            if geo.is_hand[i]:
                continue
            gname = name if name.endswith("_link1") else f"{name}_link"
            g = m.geom(f"{side}_{gname}").id
            half = m.geom_size[g][1]
            axis = d.geom_xmat[g].reshape(3, 3)[:, 2] * half
            np.testing.assert_allclose(p0[i], d.geom_xpos[g] - axis, atol=1e-9)
            np.testing.assert_allclose(p1[i], d.geom_xpos[g] + axis, atol=1e-9)
        b = m.body(f"{side}_{FLANGE_BODY}").id
        fp, fr = arm_to_base(*checker.ik.fk(q[side]), side)
        np.testing.assert_allclose(fp, d.xpos[b], atol=1e-9)


def test_hand_into_the_table_is_rejected(checker):
    # fingers down, the palm box reaches ~3 cm below the table top at z = 0
    right, left = _bimanual_grasp(cz=0.0, fingers=(0.0, 0.0, -1.0))
    res = checker.check_bimanual(right, left)
    assert not res.reachable and "hits the table" in res.reason, res.reason
