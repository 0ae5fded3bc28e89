"""The robot stand-in world (bidex_sim_bridge.robot_scene / robot_sim): model, physics, camera."""

import math
import time

import mujoco
import numpy as np
import pytest

from bidex_common.arm import ARM_HOME_Q, DEFAULT_LAYOUT, SIDES, arm_joint_names, pose_to_matrix
from bidex_common.hand import finger_joint_names
from bidex_sim_bridge.robot_scene import ARM_BITS, TABLE_BITS, open_hand_q, resting_pose
from bidex_sim_bridge.robot_sim import RobotSim

OBJECT_ID = "pot/003"
TABLE_TOP = DEFAULT_LAYOUT.table_top_z


@pytest.fixture(scope="module")
def sim():
    s = RobotSim(OBJECT_ID, seed=0)
    yield s
    s.close()


@pytest.fixture(scope="module")
def empty():
    s = RobotSim(None, seed=0)
    yield s
    s.close()


def _rot_deg(R: np.ndarray) -> float:
    return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def test_scene_structure_and_index_maps(sim):
    m, sc = sim.model, sim.scene
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert 0.002 <= m.opt.timestep <= 0.004
    assert m.nu == 2 * (6 + 22)
    free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    assert free == [sc.object_joint]  # hands are welded to the flanges, not floating
    for side in SIDES:
        assert [n.split("_", 1)[1] for n in sc.arm_joint_names[side]] == list(arm_joint_names())
        assert [m.joint(int(j)).name for j in m.dof_jntid[sc.arm_dof[side]]] == list(
            sc.arm_joint_names[side])
        assert [m.actuator(int(a)).name for a in sc.arm_ctrl[side]] == list(
            sc.arm_joint_names[side])
        assert [n[3:] for n in sc.hand_joint_names[side]] == list(finger_joint_names(side))
        assert [m.actuator(int(a)).name for a in sc.hand_ctrl[side]] == list(
            sc.hand_joint_names[side])
    table = sc.table_geom
    assert m.geom_contype[table] == TABLE_BITS
    assert all(m.geom_contype[g] == 1 for g in sc.object_geoms)
    arm_geoms = [g for g in range(m.ngeom) if m.geom(g).name.startswith("right_")]
    assert arm_geoms and all(m.geom_contype[g] in (0, ARM_BITS) for g in arm_geoms)


def test_hands_are_mounted_rigidly_at_the_layout_mount(sim):
    sim.reset()
    sim.move_arms({"right": np.array(ARM_HOME_Q) + 0.3, "left": np.array(ARM_HOME_Q) - 0.2},
                  duration_s=0.3)  # fmt: skip
    d = sim.data
    for side in SIDES:
        f = sim.scene.flange_body[side]
        T_flange = np.eye(4)
        T_flange[:3, :3], T_flange[:3, 3] = d.xmat[f].reshape(3, 3), d.xpos[f]
        expected = T_flange @ pose_to_matrix(*DEFAULT_LAYOUT.hand_mount(side))
        np.testing.assert_allclose(sim.palm_pose(side), expected, atol=1e-9)


def test_steps_under_random_controls_without_warnings(sim):
    sim.reset()
    m, d = sim.model, sim.data
    rng = np.random.default_rng(0)
    lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
    for t in range(600):
        if t % 25 == 0:
            d.ctrl[:] = rng.uniform(lo, hi)
        sim.step()
    assert sim.warnings() == {}
    assert np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all()


def test_home_pose_and_open_hands_after_reset(sim):
    sim.reset()
    for side in SIDES:
        np.testing.assert_allclose(sim.arm_q(side), ARM_HOME_Q)
        np.testing.assert_allclose(sim.hand_q(side), open_hand_q(side))
    js = sim.joint_state()
    assert len(js["names"]) == len(js["positions"]) == len(js["velocities"]) == 56
    assert js["names"][0] == "right_shoulder_pan_joint" and js["names"][12] == "rh_FFJ3"
    np.testing.assert_allclose(js["positions"][:6], ARM_HOME_Q)


def test_object_rests_on_the_table(sim):
    sim.reset()
    pos0, quat0 = sim.object_pose()
    zmin = float(sim.asset.mesh.vertices[:, 2].min())
    assert pos0[:2] == pytest.approx([0.55, 0.0]) and pos0[2] + zmin == pytest.approx(TABLE_TOP)
    sim.step(int(round(1.0 / sim.dt)))  # 1 s with the arms at home
    pos, quat = sim.object_pose()
    assert np.linalg.norm(pos - pos0) < 0.005
    assert pos[2] + zmin > TABLE_TOP - 0.002  # did not sink into / fall through the table
    assert abs(sim.lift_height()) < 0.005
    R0, R = pose_to_matrix(pos0, quat0)[:3, :3], pose_to_matrix(pos, quat)[:3, :3]
    assert _rot_deg(R @ R0.T) < 1.0
    assert sim.warnings() == {}


def test_move_arms_reaches_the_targets(sim):
    sim.reset()
    targets = {"right": np.array(ARM_HOME_Q) + [0.2, -0.15, 0.2, 0.1, -0.3, 0.5],
               "left": np.array(ARM_HOME_Q) + [-0.2, 0.1, -0.2, 0.3, 0.2, -0.5]}  # fmt: skip
    t0 = sim.time
    err = sim.move_arms(targets, duration_s=1.0)
    assert sim.time >= t0 + 1.0
    assert err < 0.01
    for side in SIDES:
        assert np.abs(sim.arm_q(side) - targets[side]).max() < 0.01
    # one arm moves, the other holds still; a target into the table is not reached
    sim.reset()
    start = np.array(ARM_HOME_Q)
    err = sim.move_arms({"right": start + [0.0, 0.15, 0.0, 0.0, 0.0, 0.3]}, duration_s=0.5)
    assert err < 0.01 and np.abs(sim.arm_q("left") - start).max() < 0.005
    sim.reset()
    assert sim.move_arms({"right": start + 0.4}, duration_s=0.5) > 0.1  # fingers on the table
    assert sim.warnings() == {}


def test_move_hands_and_target_validation(sim):
    sim.reset()
    q = np.zeros(22)
    q[[1, 2, 5, 6]] = 0.6  # FFJ2, FFJ1, MFJ2, MFJ1 flexed
    err = sim.move_hands({"right": q}, duration_s=0.3)
    assert err < 0.02
    assert np.abs(sim.hand_q("left") - open_hand_q("left")).max() < 0.02
    with pytest.raises(ValueError):
        sim.set_arm_targets("middle", np.zeros(6))
    with pytest.raises(ValueError):
        sim.set_hand_targets("right", np.zeros(6))
    with pytest.raises(ValueError):
        sim.set_arm_targets("left", [np.nan] * 6)


def test_camera_info_matches_fovy_and_the_extrinsic_points_at_the_target(sim):
    info = sim.camera_info()
    cam = sim.scene.camera
    assert (info["width"], info["height"]) == (cam.width, cam.height) == (640, 480)
    assert info["fy"] == pytest.approx(240 / math.tan(math.radians(cam.fovy_deg) / 2))
    assert info["fx"] == info["fy"] and (info["cx"], info["cy"]) == (319.5, 239.5)
    T = sim.camera_extrinsic()
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(T[:3, 3], cam.pos, atol=1e-9)
    p = np.linalg.inv(T) @ np.array([*cam.target, 1.0])  # target in the optical frame
    assert p[2] > 0  # in front (OpenCV: z forward)
    u, v = info["fx"] * p[0] / p[2] + info["cx"], info["fy"] * p[1] / p[2] + info["cy"]
    assert (u, v) == (pytest.approx(319.5, abs=1e-6), pytest.approx(239.5, abs=1e-6))
    assert R[:, 1] @ [0, 0, 1] < 0  # image y (down) points downwards in the world
    # the camera faces the robot (looks along -x): image right is base +y, the left arm's side
    assert R[:, 0] @ [0, 1, 0] > 0.99


def test_render_rgbd_sees_the_object_and_depth_matches_ray_casting(sim, empty):
    sim.reset()
    empty.reset()
    rgb, depth = sim.render_rgbd()
    rgb0, depth0 = empty.render_rgbd()
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    changed = np.abs(rgb.astype(int) - rgb0.astype(int)).sum(2) > 30
    assert changed.sum() > 2000  # the object is visible...
    assert changed[220:260, 300:340].mean() > 0.9  # ...at the image centre, where it stands
    # depth at the principal point (between the 4 centre pixels) vs a ray cast along the axis
    # against the object's mesh (trimesh; MuJoCo 4.0.1's mj_ray reports the far side of some
    # meshes, e.g. cylinders)
    T = sim.true_camera_extrinsic()
    To = sim.object_transform()
    origin = (T[:3, 3] - To[:3, 3]) @ To[:3, :3]
    hits, _, _ = sim.asset.mesh.ray.intersects_location([origin], [T[:3, 2] @ To[:3, :3]])
    dist = float(np.linalg.norm(hits - origin, axis=1).min())
    assert dist < 0.98  # the object stands in front of the table top
    assert depth[239:241, 319:321].mean() == pytest.approx(dist, abs=0.003)
    # empty table: the axis hits the table top at the target, ~1.026 m away
    expected = float(np.linalg.norm(np.subtract(empty.scene.camera.pos,
                                                empty.scene.camera.target)))  # fmt: skip
    assert depth0[239:241, 319:321].mean() == pytest.approx(expected, abs=0.002)
    # back-projecting a central window of the empty view lands on the table plane (z = 0)
    info = empty.camera_info()
    v, u = np.mgrid[180:300, 260:380]
    z = depth0[v, u]
    pc = np.stack([(u - info["cx"]) * z / info["fx"], (v - info["cy"]) * z / info["fy"], z], -1)
    pb = pc.reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    assert np.abs(pb[:, 2] - TABLE_TOP).max() < 0.001


def test_depth_noise_and_extrinsic_error_options():
    s = RobotSim(None, depth_noise_std_m=0.002, extrinsic_error=(0.5, 0.005), seed=3)
    try:
        _, noisy = s.render_rgbd()
        s.depth_noise_std_m = 0.0
        _, clean = s.render_rgbd()
        valid = clean > 0
        assert (noisy[~valid] == 0).all()
        assert np.std(noisy[valid] - clean[valid]) == pytest.approx(0.002, rel=0.05)
        T_true, T_rep = s.true_camera_extrinsic(), s.camera_extrinsic()
        assert _rot_deg(T_rep[:3, :3] @ T_true[:3, :3].T) == pytest.approx(0.5, abs=1e-6)
        assert np.linalg.norm(T_rep[:3, 3] - T_true[:3, 3]) == pytest.approx(0.005, abs=1e-9)
        s.reset(seed=4)  # a new seed draws a new error of the same size
        T_rep2 = s.camera_extrinsic()
        assert not np.allclose(T_rep2, T_rep)
        assert _rot_deg(T_rep2[:3, :3] @ T_true[:3, :3].T) == pytest.approx(0.5, abs=1e-6)
    finally:
        s.close()


def test_spawn_reset_and_realtime_factor(sim):
    sim.spawn("tray/000", resting_pose_for("tray/000", yaw=0.7))
    try:
        pos, quat = sim.object_pose()
        exp_pos, exp_quat = resting_pose_for("tray/000", yaw=0.7)
        np.testing.assert_allclose(pos, exp_pos, atol=1e-9)
        np.testing.assert_allclose(quat, exp_quat, atol=1e-9)
        assert sim.scene.model.body("object").mass[0] == pytest.approx(sim.asset.mass)
        sim.reset(object_pose=([0.5, 0.1, 0.2], [1, 0, 0, 0]))
        assert sim.object_pose()[0] == pytest.approx([0.5, 0.1, 0.2])
        sim.realtime_factor = 1.0
        sim.reset()
        t0 = time.perf_counter()
        sim.step(int(round(0.1 / sim.dt)))
        assert time.perf_counter() - t0 >= 0.095
    finally:
        sim.realtime_factor = None
        sim.spawn(OBJECT_ID)
    sim.spawn(None)
    try:
        with pytest.raises(ValueError, match="no object"):
            sim.object_pose()
    finally:
        sim.spawn(OBJECT_ID)


def resting_pose_for(object_id: str, yaw: float):
    from bidex_common.objects import load_object

    return resting_pose(load_object(object_id), xy=(0.5, 0.05), yaw=yaw)
