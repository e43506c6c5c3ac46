"""The scene rebuilt from an env config reproduces the simulator's poses frame by frame (no rerun involved)."""

import mujoco
import numpy as np
import pytest

from armdata.config import EnvConfig, task_config
from armdata.envs import make_env
from armdata.rollout import run_expert_episode
from armdata.viz.scene import ArmScene


def _quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    m = np.zeros(9)
    mujoco.mju_quat2Mat(m, np.array([q[3], q[0], q[1], q[2]]))
    return m.reshape(3, 3)


@pytest.fixture(scope="module")
def grasp_episode():
    cfg = EnvConfig(task=task_config("grasp", max_seconds=3.0))  # clean sensors: tcp_pos is exact
    return cfg, run_expert_episode(cfg, seed=3)


def test_replayed_tcp_matches_the_recorded_tcp_sensor(grasp_episode):
    cfg, ep = grasp_episode
    poses = ArmScene(cfg).poses(ep.qpos, None)
    tcp_cols = [ep.sensor_names.index(f"tcp_pos.{a}") for a in "xyz"]
    # MuJoCo evaluates sensors before the last physics substep of a control step integrates: 2 ms of motion
    np.testing.assert_allclose(poses.tcp, ep.sensors[:, tcp_cols], atol=2e-3)
    assert np.abs(poses.tcp - ep.sensors[:, tcp_cols]).max() < 2e-3 and np.ptp(poses.tcp, axis=0).max() > 0.05
    opening = ep.sensors[:, ep.sensor_names.index("gripper.opening")]
    np.testing.assert_allclose(poses.gripper_opening, opening, atol=1e-6)


def test_body_pose_times_geom_offset_is_mujocos_geom_pose(grasp_episode):
    cfg, ep = grasp_episode
    scene = ArmScene(cfg)
    t = ep.length // 2
    poses = scene.poses(ep.qpos, None)
    d = mujoco.MjData(scene.model)
    d.qpos[:] = ep.qpos[t]
    mujoco.mj_kinematics(scene.model, d)
    np.testing.assert_allclose(poses.tcp[t], d.site_xpos[scene.physics.tcp], atol=1e-12)
    checked = 0
    for j, body in enumerate(scene.moving_bodies):
        R = _quat_xyzw_to_mat(poses.body_quat_xyzw[t, j])
        for g in body.geoms:
            gid = scene.model.geom(g.name).id
            np.testing.assert_allclose(poses.body_pos[t, j] + R @ np.array(g.pos), d.geom_xpos[gid], atol=1e-9)
            np.testing.assert_allclose(R @ _quat_xyzw_to_mat(np.array(g.quat_xyzw)), d.geom_xmat[gid].reshape(3, 3),
                                       atol=1e-9)
            checked += 1
    assert checked >= 15  # every arm link, the gripper, both pads and the cube
    assert {b.group for b in scene.bodies} == {"scene", "arm", "objects"}


def test_path_planning_obstacle_radii_come_from_the_episode_channels():
    cfg = EnvConfig(task=task_config("path_planning"))
    env = make_env(cfg)
    obs, _ = env.reset(seed=1)
    scene = ArmScene(cfg)
    radii = scene.obstacle_radii(env.sensor_names, obs[None])
    n_active = int(np.sum(env.physics.data.mocap_pos[env.physics.obstacle_mocap, 2] > -1))
    np.testing.assert_allclose(radii[:n_active], env.physics.model.geom_size[env.physics.obstacle_geoms[:n_active], 0],
                               atol=1e-6)
    qpos, mocap = env.physics.data.qpos[None].copy(), env.physics.data.mocap_pos.reshape(1, -1).copy()
    poses = scene.poses(qpos, mocap, env.sensor_names, obs[None])
    visible = np.isfinite(poses.obstacles[0, :, 0])
    assert visible.sum() == n_active and visible[:n_active].all()  # parked ones hidden, and always the last ones
    assert np.isfinite(poses.targets[0]).all()  # the goal marker


def test_wrong_qpos_width_is_refused_naming_the_shapes(grasp_episode):
    cfg, ep = grasp_episode
    with pytest.raises(ValueError, match=r"qpos must have shape \(T, 15\)"):
        ArmScene(cfg).poses(ep.qpos[:, :8], None)
