"""MuJoCo validation protocol: physics verdicts that must be able to fail."""

import numpy as np
import pytest

from bidex_common.grasp import BimanualGrasp, GraspError
from bidex_common.hand import finger_joint_names
from bidex_sim_bridge.fixtures import box_asset, palm_clamp
from bidex_sim_bridge.validator import DIRECTIONS, GraspValidator, ValidationConfig


def clamp(depth: float = 0.0005, gap: float = 0.0, n: int = 1) -> BimanualGrasp:
    return palm_clamp(depth=depth, gap=gap, n=n)


@pytest.fixture(scope="module")
def validator():
    return GraspValidator(box_asset())


def test_two_palm_clamp_holds_in_all_six_directions(validator):
    res = validator.validate(clamp())
    assert res.reason == [""], res.rows()
    assert res.success.all() and res.direction_ok.all()
    assert np.nanmax(res.translation_m) < 0.005
    assert 0.3 < res.max_penetration_mm[0] < 1.0


def test_hands_far_from_the_object_fail_all_directions():
    far = clamp(gap=0.3)
    # run every direction (no early exit) by validating each gravity direction alone
    v = GraspValidator(box_asset())
    res = v.validate(far)
    assert res.reason == ["slip:+x"] and not res.success.any()
    for k in range(6):
        t, _, fail = v._hold(*_initial_for(v, far), k)
        assert fail.all() and t[0] >= 0.02, DIRECTIONS[k]


def _initial_for(v, grasps):
    states, controls, *_ = v._initial(grasps)
    return states, controls


def test_five_millimetres_deep_fails_on_penetration(validator):
    res = validator.validate(clamp(depth=0.005))
    assert res.reason == ["penetration"]
    assert res.max_penetration_mm[0] == pytest.approx(5.0, abs=0.2)


def test_hands_in_each_other_fail_as_hand_collision():
    g = clamp(gap=0.3)
    g.wrist_pos[0, 1] = g.wrist_pos[0, 0] + [0.0, 0.0, 0.03]  # left palm inside the right
    g.wrist_rot[0, 1] = g.wrist_rot[0, 0]
    res = GraspValidator(box_asset()).validate(g)
    assert res.reason == ["hand_collision"]


def test_wrists_carry_a_heavy_object_without_sagging():
    """A clamp that holds 3 kg must not let the object's weight drag the hands along."""
    res = GraspValidator(box_asset(mass=3.0)).validate(clamp(depth=0.0005))
    assert res.reason == [""] and np.nanmax(res.translation_m) < 0.002


def test_heavy_object_slips_out_of_a_light_clamp():
    """Touching palms without squeeze cannot carry 3 kg: friction needs normal force."""
    res = GraspValidator(box_asset(mass=3.0)).validate(clamp(depth=0.0))
    assert res.reason[0].startswith("slip:")


def test_verdicts_do_not_depend_on_batch_size_or_threads():
    asset = box_asset()
    mixed = BimanualGrasp.concatenate([clamp(), clamp(gap=0.3), clamp(depth=0.005),
                                       clamp(depth=0.0002), clamp(gap=0.002)])  # fmt: skip
    one = GraspValidator(asset, ValidationConfig(threads=1))
    two = GraspValidator(asset, ValidationConfig(threads=2))
    batch = two.validate(mixed)
    singles = [one.validate(mixed[i]) for i in range(len(mixed))]
    assert batch.reason == [s.reason[0] for s in singles]
    per_grasp = np.concatenate([s.translation_m for s in singles])
    np.testing.assert_allclose(batch.translation_m, per_grasp, equal_nan=True, atol=1e-9)


def test_one_bad_grasp_never_takes_down_a_batch(validator):
    g = BimanualGrasp.concatenate([clamp(), clamp(), clamp()])
    g.wrist_pos[1, 0, 0] = np.nan
    g.joints[2, 1, finger_joint_names().index("THJ0")] = 0.5  # THJ0 range is [-1.571, 0]
    res = validator.validate(g)
    assert res.reason[0] == ""
    assert res.reason[1].startswith("invalid:wrist_pos")
    assert res.reason[2].startswith("invalid:joints[left]") and "0.5000" in res.reason[2]
    with pytest.raises(GraspError, match="wrist_pos"):
        validator.validate(g, on_invalid="raise")


def test_wrong_shapes_raise_naming_the_field():
    with pytest.raises(GraspError, match="joints"):
        BimanualGrasp(np.zeros((2, 2, 3)), np.tile(np.eye(3), (2, 2, 1, 1)), np.zeros((2, 2, 21)))
    with pytest.raises(GraspError, match="wrist_rot"):
        BimanualGrasp(np.zeros((2, 2, 3)), np.zeros((2, 2, 3)), np.zeros((2, 2, 22)))
    bad_rot = clamp()
    bad_rot.wrist_rot[0, 0] *= 2.0
    assert "rotation" in bad_rot.problems()[0]


def test_grasp_file_round_trip(tmp_path):
    g = clamp(n=3)
    g.first_hand[:] = [0, 1, 0]
    g.save(tmp_path / "g.npz", extra={"energy": np.arange(3.0)}, meta={"method": "test"})
    back, extra, header = BimanualGrasp.load(tmp_path / "g.npz")
    np.testing.assert_array_equal(back.wrist_pos, g.wrist_pos)
    np.testing.assert_array_equal(back.first_hand, [0, 1, 0])
    assert header["method"] == "test" and list(extra["energy"]) == [0, 1, 2]
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(GraspError, match="bad.npz"):
        BimanualGrasp.load(tmp_path / "bad.npz")


# --- within-hand collisions (protocol version 2) -------------------------------------------


def test_rest_overlaps_of_the_hand_model_are_exactly_these():
    """The only within-hand overlaps the validator forgives; a new one must fail this test."""
    from bidex_common.hand import rest_overlaps

    for side in ("right", "left"):
        pairs = {(a, b): depth for a, b, depth in rest_overlaps(side)}
        assert set(pairs) == {("ffproximal", "palm"), ("lfmetacarpal", "palm"),
                              ("palm", "rfproximal"), ("palm", "thproximal")}, side
        assert pairs[("palm", "thproximal")] == pytest.approx(0.0151, abs=1e-4)


def test_fingers_through_each_other_fail_as_self_collision(validator):
    """Index and middle finger abducted into each other: the palms still hold the box (so a
    validator blind to within-hand overlap accepts it), but the fingers overlap by ~16 mm."""
    g = clamp()
    g.joints[0, :, 0] = 0.349  # FFJ3 toward the middle finger
    g.joints[0, :, 4] = -0.349  # MFJ3 toward the index finger
    res = validator.validate(g)
    assert res.reason == ["self_collision"]
    assert res.self_penetration_mm[0] > 10.0
    forgiving = GraspValidator(box_asset(), ValidationConfig(max_self_penetration_m=1.0))
    assert forgiving.validate(g).reason == [""]  # the hold itself is fine


def test_rest_pose_has_no_self_penetration(validator):
    res = validator.validate(clamp())
    assert res.self_penetration_mm[0] == 0.0
    assert res.rows()[0]["self_penetration_mm"] == 0.0


def test_finger_groups_collide_during_the_hold():
    """Two fingers of one hand are separate collision groups in the scene; links of one
    finger and the rest overlaps are not."""
    import mujoco

    v = GraspValidator(box_asset())
    m = v.model

    def geom(name):
        return m.geom(name).id

    def collide(a, b):
        ga, gb = geom(a), geom(b)
        bits = (m.geom_contype[ga] & m.geom_conaffinity[gb]) or (
            m.geom_contype[gb] & m.geom_conaffinity[ga])
        ba, bb = m.geom_bodyid[ga], m.geom_bodyid[gb]
        excluded = any({m.body(int(m.exclude_signature[k] >> 16)).id,
                        m.body(int(m.exclude_signature[k] & 0xFFFF)).id} == {ba, bb}
                       for k in range(m.nexclude))
        return bool(bits) and not excluded

    assert mujoco.mjtGeom(m.geom_type[geom("rh_C_ffdistal")]) == mujoco.mjtGeom.mjGEOM_CAPSULE
    assert collide("rh_C_ffdistal", "rh_C_mfdistal")
    assert collide("rh_C_thdistal", "rh_C_ffmiddle")
    assert collide("rh_C_thdistal", "rh_C_palm0")
    assert not collide("rh_C_ffproximal", "rh_C_ffmiddle")  # one finger
    assert not collide("rh_C_ffproximal", "rh_C_palm0")  # a rest overlap
    assert collide("rh_C_ffdistal", "lh_C_ffdistal")  # hand-hand


def test_sensitivity_shows_a_clamp_that_needs_a_stiff_wrist_at_low_friction():
    """A two-palm clamp of a 1 kg box holds with the protocol's weld at friction 0.6 and 1.0,
    but a 1e3 N/m wrist lets it sag out at friction 0.6."""
    from bidex_sim_bridge.validator import sensitivity, wrist_solref

    rows = sensitivity(box_asset(mass=1.0), palm_clamp(depth=0.0008))
    got = {(r["friction"], r["wrist_n_per_m"]): r["n_success"] for r in rows}
    assert got == {(0.6, 1000.0): 0, (0.6, "weld"): 1, (1.0, 1000.0): 1, (1.0, "weld"): 1}
    k, b = wrist_solref(1e3)
    assert k == pytest.approx(-1e3 / 0.611) and b < 0
