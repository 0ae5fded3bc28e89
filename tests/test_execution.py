"""Grasp execution (bidex_arm_ik.execution) on the in-process robot world, real MuJoCo physics.

Cases with known answers: a two-palm clamp of a box that must lift it; the same clamp 3 cm off
the faces (hands open, far) that must fail at the lift with a reason; and a grasp synthesized
by ``bidex datagen`` on box/000 (tests/data/box000_grasp.json) that the validator accepts and
the arms execute with the box lying on its side.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from grasp_fixtures import fixture_grasp, placed_pose

from bidex_arm_ik import execution
from bidex_arm_ik.execution import (
    PHASES,
    ExecutionConfig,
    ExecutionPlan,
    Phase,
    PlanError,
    Waypoint,
    build_plan,
    execute_on_sim,
    flexion_direction,
    palm_poses_of,
    transform_grasp,
)
from bidex_arm_ik.reachability import ReachabilityChecker
from bidex_common.arm import ARM_HOME_Q, DEFAULT_LAYOUT, SIDES
from bidex_common.grasp import BimanualGrasp
from bidex_sim_bridge.fixtures import box_asset, palm_half_thickness
from bidex_sim_bridge.robot_sim import RobotSim
from bidex_sim_bridge.validator import squeeze_direction, validate_grasps

CLAMP_BOX = (0.16, 0.22, 0.20)  # wide in y: the two wrists stay > 2 cm apart
# Palm frames (fingers +z, palm normal -y) with the fingers pointing away from the robot (+x)
# and the thumbs up: the right palm on the box's -y face, the left one on its +y face.
R_RIGHT = np.column_stack([[0, 0, 1.0], [0, -1.0, 0], [1.0, 0, 0]])
R_LEFT = np.column_stack([[0, 0, -1.0], [0, 1.0, 0], [1.0, 0, 0]])


@pytest.fixture(scope="module")
def checker():
    return ReachabilityChecker()


@pytest.fixture(scope="module")
def clamp_sim():
    sim = RobotSim(box_asset(CLAMP_BOX, mass=0.3), seed=0)
    yield sim
    sim.close()


def clamp_grasp(sim: RobotSim, depth: float) -> BimanualGrasp:
    """Both palms ``depth`` into the box's +-y faces (negative: that far off them), high on
    the faces so the thumbs overhang the top edge; fingers open (zero joints)."""
    pos = sim.object_pose()[0]
    h = palm_half_thickness()
    z = pos[2] + CLAMP_BOX[2] / 2 - 0.02
    x = pos[0] - 0.045
    wrist = [[x, pos[1] - CLAMP_BOX[1] / 2 - h + depth, z],
             [x, pos[1] + CLAMP_BOX[1] / 2 + h - depth, z]]  # fmt: skip
    return BimanualGrasp(np.array([wrist]), np.stack([R_RIGHT, R_LEFT])[None],
                         np.zeros((1, 2, 22)), frame="base")  # fmt: skip


def solutions(checker: ReachabilityChecker, grasp: BimanualGrasp, index: int = 0) -> dict:
    palms = palm_poses_of(grasp, index)
    r = checker.check_bimanual(palms["right"], palms["left"])
    assert r.reachable, r.reason
    return r.q


def test_squeeze_direction_is_the_validators():
    for side in SIDES:
        np.testing.assert_array_equal(flexion_direction(side), squeeze_direction(side))


def test_plan_phases_targets_and_a_straight_vertical_lift(clamp_sim, checker):
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.003)
    shape = {s: _limits(s)[0] + 0.4 * (_limits(s)[1] - _limits(s)[0]) for s in SIDES}
    g.joints[0] = np.stack([shape[s] for s in SIDES])  # a non-trivial hand shape
    cfg = ExecutionConfig()
    q = solutions(checker, g)
    plan = build_plan(g, q, cfg)
    assert [p.name for p in plan.phases] == list(PHASES)
    assert plan.notes == []  # via point and Cartesian transfer both solved
    pre = plan.phase("pre-grasp")
    for side in SIDES:
        np.testing.assert_allclose(pre.waypoints[-1].arms[side], q[side]["pregrasp"])
        np.testing.assert_allclose(plan.phase("approach").waypoints[0].arms[side],
                                   q[side]["grasp"])  # fmt: skip
        d = flexion_direction(side)
        closed = plan.phase("close").waypoints[0].hands[side]
        np.testing.assert_allclose(closed, np.clip(shape[side] + cfg.squeeze_rad * d,
                                                   *_limits(side)))  # fmt: skip
        opened = pre.waypoints[0].hands[side]
        np.testing.assert_allclose(opened, np.clip(shape[side] - cfg.open_rad * d,
                                                   *_limits(side)))  # fmt: skip
        assert (d != 0).sum() >= 15 and (closed - opened)[d != 0].any()
    assert math.isclose(pre.duration_s, cfg.pregrasp_s)
    assert math.isclose(plan.phase("lift").duration_s, cfg.lift_s)
    assert len(plan.phase("lift").waypoints) == cfg.lift_waypoints
    # every lift waypoint keeps the palm orientation and raises the squeezed palm (pressed
    # palm_squeeze_m along its normal, -y of the palm) by equal steps
    assert cfg.palm_squeeze_m > 0
    ik = checker.ik
    for side in SIDES:
        squeezed = plan.palm_poses[side][:3, 3] - cfg.palm_squeeze_m * plan.palm_poses[side][:3, 1]
        for k, wp in enumerate(plan.phase("lift").waypoints, start=1):
            pos, rot = ik.fk(wp.arms[side])
            T = checker.base[side] @ _h(pos, rot) @ checker.mount[side]
            np.testing.assert_allclose(T[:3, :3], plan.palm_poses[side][:3, :3], atol=2e-3)
            np.testing.assert_allclose(T[:2, 3], squeezed[:2], atol=2e-3)
            assert abs(T[2, 3] - squeezed[2] - cfg.lift_height_m * k / cfg.lift_waypoints) < 2e-3
    json.dumps(plan.to_dict())  # plain data


def _limits(side):
    from bidex_common.hand import finger_joint_limits

    lim = finger_joint_limits(side)
    return lim[:, 0], lim[:, 1]


def _h(pos, rot):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, pos
    return T


def test_bad_plans_fail_with_a_reason(clamp_sim, checker):
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.003)
    q = solutions(checker, g)
    obj = BimanualGrasp(g.wrist_pos, g.wrist_rot, g.joints, frame="object")
    with pytest.raises(PlanError, match="base frame"):
        build_plan(obj, q)
    with pytest.raises(PlanError, match="lack phase 'lift'"):
        build_plan(g, {s: {"pregrasp": q[s]["pregrasp"], "grasp": q[s]["grasp"]} for s in SIDES})
    bad = {s: dict(v) for s, v in q.items()}
    bad["left"]["grasp"] = np.full(6, np.nan)
    with pytest.raises(PlanError, match="left arm grasp solution must be 6 finite"):
        build_plan(g, bad)
    with pytest.raises(PlanError, match="out of range"):
        build_plan(g, q, index=3)
    nan = BimanualGrasp(g.wrist_pos.copy(), g.wrist_rot, g.joints, frame="base")
    nan.wrist_pos[0, 1, 0] = np.nan
    with pytest.raises(PlanError, match="wrist_pos is not finite"):
        build_plan(nan, q)
    with pytest.raises(ValueError, match="success_lift_m"):
        ExecutionConfig(success_lift_m=0.2)


def _other_wrist_branch(checker: ReachabilityChecker, q: np.ndarray) -> np.ndarray:
    """Joints with the same flange pose as ``q`` in the other wrist branch (4 and 6 turned by
    about pi, 5 negated; the shoulder and elbow follow), found by IK seeded there."""
    q = np.asarray(q, dtype=float)
    seed = q.copy()
    seed[3] += math.pi
    seed[4] = -seed[4]
    seed[5] += math.pi if seed[5] < 0 else -math.pi
    pos, rot = checker.ik.fk(q)
    r = checker.ik.solve(pos, rot, seed, max_restarts=0)
    assert r.success and float(np.abs(r.q - q).max()) > 2.0, r
    return r.q


def test_a_start_in_another_wrist_branch_is_met_there_or_refused(clamp_sim, checker,
                                                                  monkeypatch):  # fmt: skip
    # an arm starting in the other wrist branch than the grasp's solutions: before the check,
    # the plan's first step was a ~pi joint swing in 0.1 s (in the graph it threw bucket/000).
    # Now the solutions are solved again in the start's branch, or the grasp is refused.
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.003)
    q = solutions(checker, g)
    home = np.asarray(ARM_HOME_Q, dtype=float)
    start = {"right": _other_wrist_branch(checker, home), "left": home}
    plan = build_plan(g, q, start_q=start)
    assert any("solved again in the start" in n for n in plan.notes), plan.notes
    first = plan.phases[0].waypoints[0].arms
    for s in SIDES:
        assert float(np.abs(first[s] - start[s]).max()) <= ExecutionConfig().max_step_jump_rad

    def no_solution(*args, **kw):
        raise PlanError("no IK solution there")

    monkeypatch.setattr(execution, "_in_branch_of", no_solution)
    with pytest.raises(PlanError, match="right arm: the transfer line .* another IK branch"):
        build_plan(g, q, start_q=start)
    build_plan(g, q, start_q={s: home for s in SIDES})  # the home branch plans as before


def test_joint_space_moves_are_split_and_paced(clamp_sim, checker):
    # without the Cartesian transfer, the move to the via point from the other wrist branch is
    # one joint-space swing: it comes in steps the clearance checks see, none too fast
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.003)
    q = solutions(checker, g)
    cfg = ExecutionConfig(cartesian_transfer=False)
    start = {"right": _other_wrist_branch(checker, np.asarray(ARM_HOME_Q, dtype=float)),
             "left": np.asarray(ARM_HOME_Q, dtype=float)}
    plan = build_plan(g, q, cfg, start_q=start)
    assert any("joint-space steps" in n for n in plan.notes), plan.notes
    prev = dict(start)
    for phase in plan.phases:
        for wp in phase.waypoints:
            if not wp.arms:
                continue
            jump = max(float(np.abs(np.asarray(wp.arms[s]) - prev[s]).max()) for s in SIDES)
            assert jump <= cfg.max_step_jump_rad + 1e-9, (phase.name, jump)
            assert jump / wp.duration_s <= cfg.max_joint_speed_rad_s + 1e-6, (phase.name, wp)
            prev = {**prev, **wp.arms}


def test_palm_clamp_lifts_the_box_and_holds_it(clamp_sim, checker):
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.003)
    seen: list[tuple[str, float]] = []
    plan, res = execute_on_sim(clamp_sim, g, solutions(checker, g),
                               on_progress=lambda p, f: seen.append((p, f)))  # fmt: skip
    print("\nclamp:", json.dumps(res.to_dict()["phases"], default=str))
    assert res.success, res.reason
    assert res.reason == "" and res.failed_phase is None
    assert res.lift_height_m >= 0.10
    assert abs(res.lift_height_m - 0.15) < 0.03  # it went up with the hands
    assert res.hold_slip_m is not None and res.hold_slip_m < 0.01
    assert [p.phase for p in res.phases] == list(PHASES)
    assert all(p.sim_s > 0 for p in res.phases)
    assert abs(res.phases[-1].sim_s - 2.0) < 0.01  # the hold is 2 s of simulated time
    assert {p for p, _ in seen} == set(PHASES) and seen[-1] == ("hold", 1.0)
    assert clamp_sim.warnings() == {}


def test_hands_off_the_object_fail_at_the_lift_with_a_reason(clamp_sim, checker):
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, -0.03)  # open hands 3 cm off both faces
    _, res = execute_on_sim(clamp_sim, g, solutions(checker, g))
    assert not res.success
    assert res.failed_phase == "lift"
    assert res.reason.startswith("lift: the object did not rise"), res.reason
    assert "not held" in res.reason
    assert res.lift_height_m < 0.01
    assert [p.phase for p in res.phases] == ["pre-grasp", "approach", "close", "lift"]


def test_hands_inside_the_box_push_it_and_fail_before_closing(clamp_sim, checker):
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.0)
    g.wrist_pos[0, :, 1] += 0.08  # both palms 8 cm toward +y: the right one inside the box
    _, res = execute_on_sim(clamp_sim, g, solutions(checker, g))
    assert not res.success
    assert res.failed_phase in ("pre-grasp", "approach"), res.reason
    assert "object moved" in res.reason or "short of its target" in res.reason, res.reason


def test_a_synthesized_validated_grasp_lifts_box000(checker):
    from bidex_common.objects import load_object

    g, placement = fixture_grasp()
    asset = load_object(g.object_id)
    v = validate_grasps(asset, g)
    assert v.success[0], v.reason  # the validator's verdict on the floating hands
    T, quat = placed_pose(asset, placement)
    gb = transform_grasp(g, T)
    np.testing.assert_allclose(gb.wrist_pos[0, 0], T[:3, :3] @ g.wrist_pos[0, 0] + T[:3, 3])
    with RobotSim(asset, object_pose=(T[:3, 3], quat), seed=0) as sim:
        plan, res = execute_on_sim(sim, gb, solutions(checker, gb))
        print("\nsynthesized:", json.dumps(res.to_dict(), default=str))
        assert res.success, res.reason
        assert res.lift_height_m >= 0.10
        assert res.hold_slip_m < 0.01
        # the fingers, not only the palms, touch the box at the end of the hold
        m, d, obj = sim.model, sim.data, sim.scene.object_body
        touching = set()
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            if obj in (b1, b2):
                touching.add(m.body(b2 if b1 == obj else b1).name)
        assert any("distal" in b or "middle" in b for b in touching), touching
        assert "world" not in touching  # off the table


def clamp_plan(clamp_sim, checker):
    """The clamp grasp on the reset sim, its arm solutions and its plan."""
    clamp_sim.reset()
    g = clamp_grasp(clamp_sim, 0.003)
    q = solutions(checker, g)
    return g, q, build_plan(g, q)


def test_transform_grasp_rejects_base_frame_input():
    g, _ = fixture_grasp()
    gb = transform_grasp(g, np.eye(4))
    with pytest.raises(PlanError, match="object-frame"):
        transform_grasp(gb, np.eye(4))
    with pytest.raises(PlanError, match="4x4"):
        transform_grasp(g, np.eye(3))


def test_arm_object_clearance_finds_a_link_through_the_points(clamp_sim, checker):
    from bidex_arm_ik.execution import arm_object_clearance, select_executable

    g, q, plan = clamp_plan(clamp_sim, checker)
    box = np.asarray(clamp_sim.asset.points) + clamp_sim.object_pose()[0]
    clear, where = arm_object_clearance(plan, box)
    assert clear > 0.0, where  # the clamp's arms stay off the box (the palms touch it)
    # a point on the right forearm's axis at the approach pose: the check must see it
    p0, p1 = checker.capsules("right", q["right"]["grasp"])
    k = list(checker.geometry["right"].names).index("forearm")
    inside = np.vstack([box, 0.5 * (p0[k] + p1[k])])
    clear2, where2 = arm_object_clearance(plan, inside)
    assert clear2 < -0.03 and where2.startswith("right forearm at approach"), (clear2, where2)
    # selection skips the grasp whose arm passes through the points and takes the next one
    two = BimanualGrasp.concatenate([g, g])
    k, chosen, why = select_executable(two, [q, q], inside)
    assert k is None and len(why) == 2 and "into the object" in why[0], why
    k, chosen, why = select_executable(two, [q, q], box)
    assert k == 0 and chosen is not None and why == []
    # a deadline between grasps ends the search there and says how far it got
    asked = []
    k, chosen, why = select_executable(two, [q, q], inside,
                                       should_stop=lambda: asked.append(1) or len(asked) > 1)
    assert k is None and chosen is None and len(asked) == 2, (k, asked)
    assert "into the object" in why[0] and why[-1] == "stopped after 1 of 2 grasps", why
    with pytest.raises(PlanError, match="2 grasps but 1 arm solutions"):
        select_executable(two, [q], box)
    with pytest.raises(PlanError, match="non-empty, finite"):
        arm_object_clearance(plan, np.full((3, 3), np.nan))


def test_hand_hand_clearance_flags_hands_in_one_place(clamp_sim, checker):
    from bidex_arm_ik.execution import ExecutionPlan, Phase, Waypoint, hand_hand_clearance

    g, q, plan = clamp_plan(clamp_sim, checker)
    apart, _ = hand_hand_clearance(plan)
    assert apart > 0.05  # the clamp's pre-grasp hands are ~30 cm apart
    # the left palm where the right one is: overlap
    T = checker.flange_target("left", plan.palm_poses["right"])
    r = checker.ik.solve(T[:3, 3], T[:3, :3], q["left"]["pregrasp"])
    assert r.success, r
    clash = ExecutionPlan([Phase("pre-grasp", [Waypoint(1.0, arms={
        "right": q["right"]["grasp"], "left": r.q})])], plan.palm_poses, 0.15, 2.0)
    d, where = hand_hand_clearance(clash)
    assert d < -0.05 and where == "pre-grasp 1/1", (d, where)


# ------------------------------------------------------------------ bounded goals, cancel


class _ClockRobot:
    """A :class:`bidex_arm_ik.execution.Robot` that only counts time: nothing moves (no
    physics); ``wait`` adds to a virtual clock, each call logged."""

    def __init__(self) -> None:
        self.t = 0.0
        self.waits: list[float] = []

    def move(self, arms, hands, duration_s, settle_s):
        self.t += duration_s

    def wait(self, seconds):
        self.waits.append(seconds)
        self.t += seconds

    def object_position(self, fresh=False):
        return np.zeros(3)

    def palm_positions(self):
        return {s: np.zeros(3) for s in SIDES}

    def arm_q(self, side):
        return np.zeros(6)


def _hold_only_plan(hold_s: float):
    from bidex_arm_ik.execution import ExecutionPlan, Phase, Waypoint

    return ExecutionPlan([Phase("hold", [Waypoint(hold_s)])], {}, 0.15, hold_s)


def test_a_long_hold_is_short_waits_and_a_cancel_lands_within_one():
    """The hold is a loop of waits of at most wait_step_s, asking should_stop between them:
    an hour-long hold cancelled after 0.35 s of it ends there (one wait of an hour before)."""
    from bidex_arm_ik.execution import run_plan

    robot = _ClockRobot()
    res = run_plan(robot, _hold_only_plan(3600.0), ExecutionConfig(),
                   should_stop=lambda: robot.t >= 0.35, wait_step_s=0.1)  # fmt: skip
    assert not res.success and res.reason == "hold: cancelled", res.reason
    assert max(robot.waits) <= 0.1 + 1e-12
    assert robot.t < 0.35 + 0.1 + 1e-9


class _HeldUpRobot(_ClockRobot):
    """Arms that stop ``short`` rad before every target (a hand held up by the object)."""

    def __init__(self, short: float) -> None:
        super().__init__()
        self.short, self.q = short, {s: np.zeros(6) for s in SIDES}

    def move(self, arms, hands, duration_s, settle_s):
        super().move(arms, hands, duration_s, settle_s)
        for s, q in (arms or {}).items():
            self.q[s] = np.asarray(q, dtype=float) - self.short

    def arm_q(self, side):
        return self.q[side]


@pytest.mark.parametrize("limit, failed", [(0.08, "approach"), (None, "lift")])
def test_an_arm_held_up_at_the_approach_may_stop_short_of_it(limit, failed):
    """0.15 rad short of the grasp: within max_approach_error_rad (default 0.2) the fingers
    close and the run goes on (here to the lift, where nothing rises); with 0.08 (the other
    phases' limit) the arm is blocked."""
    from bidex_arm_ik.execution import run_plan

    q = {s: np.full(6, 0.5) for s in SIDES}
    plan = ExecutionPlan([Phase("approach", [Waypoint(1.0, arms=q)]),
                          Phase("close", [Waypoint(1.0, hands={s: np.zeros(22) for s in SIDES})]),
                          Phase("lift", [Waypoint(1.0, arms=q)])], {}, 0.15, 0.0)  # fmt: skip
    cfg = ExecutionConfig() if limit is None else ExecutionConfig(max_approach_error_rad=limit)
    res = run_plan(_HeldUpRobot(0.15), plan, cfg)
    assert not res.success and res.failed_phase == failed, res.reason
    if failed == "approach":
        assert "stopped 0.15 rad short" in res.reason


def test_a_finished_hold_waits_its_whole_duration_in_steps():
    from bidex_arm_ik.execution import run_plan

    robot = _ClockRobot()
    run_plan(robot, _hold_only_plan(0.45), ExecutionConfig(), wait_step_s=0.1)
    assert robot.waits == pytest.approx([0.1, 0.1, 0.1, 0.1, 0.05])


@pytest.mark.parametrize("field, value, words", [
    ("hold_s", 1e9, ("hold_s", "out of range")),
    ("hold_s", math.inf, ("hold_s", "finite")),
    ("hold_s", math.nan, ("hold_s", "finite")),
    ("hold_s", -1.0, ("hold_s", "out of range")),
    ("lift_height_m", 5.0, ("lift_height_m", "out of range")),
    ("lift_height_m", -math.inf, ("lift_height_m", "finite")),
])  # fmt: skip
def test_goal_overrides_out_of_bounds_are_refused_naming_the_field(field, value, words):
    from bidex_arm_ik.execution import config_for_goal

    kwargs = {"lift_height_m": 0.0, "hold_s": 0.0, field: value}
    with pytest.raises(PlanError) as err:
        config_for_goal(ExecutionConfig(), **kwargs)
    for w in words:
        assert w in str(err.value), str(err.value)


def test_goal_overrides_in_bounds_replace_the_defaults():
    from bidex_arm_ik.execution import config_for_goal

    base = ExecutionConfig()
    assert config_for_goal(base, 0.0, 0.0) == base
    cfg = config_for_goal(base, 0.05, 4.0)
    assert (cfg.lift_height_m, cfg.success_lift_m, cfg.hold_s) == (0.05, 0.05, 4.0)


def test_finger_table_clearance_follows_the_hands_to_the_grasp(clamp_sim, checker):
    from bidex_arm_ik.execution import ExecutionConfig, finger_table_clearance, select_executable

    g, q, plan = clamp_plan(clamp_sim, checker)
    clear, where = finger_table_clearance(plan)
    # the clamp holds the box's sides above the table: its fingers stay off the table top
    assert 0.0 < clear < 0.5, (clear, where)
    assert where.split(" hand at ")[1].split(" ")[0] in ("pre-grasp", "approach"), where
    # the lowest point of either hand is what is measured: a table raised to it is touched
    raised = finger_table_clearance(plan, replace(DEFAULT_LAYOUT,
                                                  table_top_z=clear + 0.01))[0]  # fmt: skip
    assert raised == pytest.approx(-0.01, abs=1e-6)
    box = np.asarray(clamp_sim.asset.points) + clamp_sim.object_pose()[0]
    strict = ExecutionConfig(finger_table_margin_m=clear + 0.01)
    # the only grasp would drag a finger: it is still taken, with the reason said
    k, chosen, why = select_executable(g, [q], box, strict)
    assert k == 0 and chosen is not None and "would touch the table" in why[0], why
    # of two such grasps the one whose fingers stay higher is taken
    low = BimanualGrasp(g.wrist_pos - [0, 0, 0.02], g.wrist_rot, g.joints, g.first_hand,
                        g.frame, g.object_id)  # fmt: skip
    q_low = solutions(checker, low)
    k, _, why = select_executable(BimanualGrasp.concatenate([low, g]), [q_low, q], box, strict)
    assert k == 1 and len(why) == 2, (k, why)


def test_hand_object_clearance_sees_a_finger_through_the_object(clamp_sim, checker):
    from bidex_arm_ik.execution import _hand_probes, hand_object_clearance

    g, q, plan = clamp_plan(clamp_sim, checker)
    box = np.asarray(clamp_sim.asset.points) + clamp_sim.object_pose()[0]
    normals = np.asarray(clamp_sim.asset.normals)
    clear, where = hand_object_clearance(plan, box, normals)
    # on the way to the pre-grasp the open clamp hands stay off the box
    assert clear > 0.0 and where.split(" hand at ")[1].startswith("pre-grasp"), (clear, where)
    # a surface patch across the right hand's deepest probe at the pre-grasp: inside it
    labels, probes, radii = _hand_probes(plan, DEFAULT_LAYOUT, ("pre-grasp",))
    probe = probes["right"][-1, 0]
    steps = (-0.01, 0.0, 0.01)
    patch = probe + np.array([[dx, dy, 0.005] for dx in steps for dy in steps])
    blocked, where2 = hand_object_clearance(plan, np.vstack([box, patch]),
                                            np.vstack([normals, np.tile([0, 0, 1.0], (9, 1))]))
    assert blocked < -radii["right"][0] + 1e-6 and where2.startswith("right hand at pre-grasp")
    with pytest.raises(PlanError, match="matching, finite"):
        hand_object_clearance(plan, box, normals[:-1])
