"""The arm MJCF (UR5e DH kinematics): MuJoCo, Pinocchio and the DH table agree; the layout."""

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from bidex_common.arm import (
    ARM_HOME_Q,
    DEFAULT_LAYOUT,
    FLANGE_BODY,
    LINK_BODIES,
    SIDES,
    UR5E_DH,
    arm_capsules,
    arm_joint_limits,
    arm_joint_names,
    arm_mjcf,
    arm_model,
    arm_spec,
    dh_forward_kinematics,
    hand_mount,
    pose_to_matrix,
)


def _random_q(rng, n):
    lim = arm_joint_limits()
    return rng.uniform(lim[:, 0], lim[:, 1], size=(n, 6))


def _pin_model(tmp_path, prefix=""):
    path = tmp_path / "arm.xml"
    path.write_text(arm_mjcf(prefix))
    return pin.buildModelFromMJCF(str(path))


def _mj_flange(m, d, q, prefix=""):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    b = m.body(f"{prefix}{FLANGE_BODY}").id
    return d.xpos[b].copy(), d.xmat[b].reshape(3, 3).copy()


def test_compiles_with_six_hinges_and_limits():
    m = arm_model()
    assert m.njnt == 6 and m.nu == 6 and m.nq == 6
    assert all(m.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(6))
    assert arm_joint_names() == tuple(m.joint(i).name for i in range(6))
    assert len(set(arm_joint_names())) == 6
    lim = arm_joint_limits()
    expect = np.array([2 * math.pi] * 2 + [math.pi] + [2 * math.pi] * 3)
    np.testing.assert_allclose(lim[:, 1], expect)
    np.testing.assert_allclose(lim[:, 0], -expect)
    names = [m.body(i).name for i in range(1, m.nbody)]
    assert names == list(LINK_BODIES)
    assert m.body_parentid[m.body("base").id] == 0  # the single root body under the world
    assert 18.0 < m.body_subtreemass[0] < 24.0  # about a UR5e (~20 kg)
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert isinstance(arm_spec(), mujoco.MjSpec)


def test_steps_with_random_controls_without_warnings():
    m = arm_model()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    lim = m.actuator_ctrlrange
    for k in range(1500):
        if k % 100 == 0:
            d.ctrl[:] = rng.uniform(lim[:, 0], lim[:, 1])
        mujoco.mj_step(m, d)
    assert all(d.warning[i].number == 0 for i in range(len(d.warning)))
    assert np.all(np.isfinite(d.qpos))


def test_position_servos_track_a_target():
    m = arm_model()
    d = mujoco.MjData(m)
    target = np.array(ARM_HOME_Q)
    d.ctrl[:] = target
    for _ in range(1500):  # 3 s
        mujoco.mj_step(m, d)
    assert np.abs(d.qpos - target).max() < 1e-3


def test_pinocchio_reads_the_same_mjcf_and_fk_matches_mujoco(tmp_path):
    pm = _pin_model(tmp_path)
    assert pm.nq == 6
    assert [pm.names[i] for i in range(1, pm.njoints)] == list(arm_joint_names())
    np.testing.assert_allclose(pm.lowerPositionLimit, arm_joint_limits()[:, 0])
    pd = pm.createData()
    fid = pm.getFrameId(FLANGE_BODY)
    m = arm_model()
    d = mujoco.MjData(m)
    for q in _random_q(np.random.default_rng(1), 20):
        pin.framesForwardKinematics(pm, pd, q)
        pos, rot = _mj_flange(m, d, q)
        np.testing.assert_allclose(pd.oMf[fid].translation, pos, atol=1e-9)
        np.testing.assert_allclose(pd.oMf[fid].rotation, rot, atol=1e-9)
    # same dynamics description: masses and armature come from the same file
    assert math.isclose(sum(pm.inertias[i].mass for i in range(pm.njoints)),
                        m.body_subtreemass[0], rel_tol=1e-9)  # fmt: skip
    np.testing.assert_allclose(pm.armature, m.dof_armature)


def test_mjcf_encodes_the_dh_table():
    # Independent standard-DH chain from the constants (Rz(q) Tz(d) Tx(a) Rx(alpha)).
    T0 = dh_forward_kinematics(np.zeros(6))
    a2, a3 = UR5E_DH[1].a, UR5E_DH[2].a
    d1, d4, d5, d6 = UR5E_DH[0].d, UR5E_DH[3].d, UR5E_DH[4].d, UR5E_DH[5].d
    np.testing.assert_allclose(T0[:3, 3], [a2 + a3, -(d4 + d6), d1 - d5], atol=1e-12)
    m = arm_model()
    d = mujoco.MjData(m)
    pos, rot = _mj_flange(m, d, np.zeros(6))
    np.testing.assert_allclose(pos, T0[:3, 3], atol=1e-9)
    np.testing.assert_allclose(rot, T0[:3, :3], atol=1e-9)
    for q in _random_q(np.random.default_rng(2), 10):
        T = dh_forward_kinematics(q)
        pos, rot = _mj_flange(m, d, q)
        np.testing.assert_allclose(pos, T[:3, 3], atol=1e-9)
        np.testing.assert_allclose(rot, T[:3, :3], atol=1e-9)


def test_prefix_and_capsules():
    m = mujoco.MjModel.from_xml_string(arm_mjcf("right_"))
    assert all(m.joint(i).name.startswith("right_") for i in range(m.njnt))
    assert arm_joint_names("right_")[0] == "right_" + arm_joint_names()[0]
    caps = arm_capsules()
    bodies = {c.body for c in caps}
    assert set(LINK_BODIES[:-1]) <= bodies  # every link but the flange has a proxy
    assert all(c.radius > 0.01 for c in caps)


def test_dual_arm_scene_from_the_layout_compiles_and_faces_the_table():
    spec = mujoco.MjSpec()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    for side in SIDES:
        pos, quat = DEFAULT_LAYOUT.base_pose(side)
        frame = spec.worldbody.add_frame(pos=list(pos), quat=list(quat))
        frame.attach_body(arm_spec().body("base"), f"{side}_", "")
    m = spec.compile()
    d = mujoco.MjData(m)
    assert m.nu == 12
    d.qpos[:] = np.tile(ARM_HOME_Q, 2)
    d.ctrl[:] = d.qpos
    for _ in range(200):
        mujoco.mj_step(m, d)
    assert all(d.warning[i].number == 0 for i in range(len(d.warning)))
    for side in SIDES:
        b = m.body(f"{side}_{FLANGE_BODY}").id
        base = DEFAULT_LAYOUT.base_pose(side)[0]
        ahead = d.xpos[b] - base
        assert 0.3 < ahead[0] < 0.6 and 0.2 < d.xpos[b][2] < 0.4  # in front, above the table
        z = d.xmat[b].reshape(3, 3)[:, 2]
        assert z[0] > 0.99  # the home pose points the hand forward (+x)
        assert d.xmat[b].reshape(3, 3)[2, 1] > 0.99  # palm normal (-y) down
    center, half = DEFAULT_LAYOUT.table_box()
    assert math.isclose(center[2] + half[2], DEFAULT_LAYOUT.table_top_z)
    assert center[0] - half[0] > 0.1  # the table starts in front of the bases


@pytest.mark.parametrize("side", SIDES)
def test_hand_mount_continues_the_flange_z(side):
    pos, quat = hand_mount(side)
    T = pose_to_matrix(pos, quat)
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-12)  # fingers along flange z
    np.testing.assert_allclose(T[:3, 1], [0, 1, 0], atol=1e-12)  # palm normal = flange -y
    assert pos[2] == pytest.approx(DEFAULT_LAYOUT.mount_offset) and pos[2] > 0
    with pytest.raises(ValueError):
        hand_mount("middle")
