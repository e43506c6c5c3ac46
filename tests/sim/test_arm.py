"""The MuJoCo arm is the D-H arm of Table 2 (or its spherical-wrist fix), and the defect is what we say it is."""

import mujoco
import numpy as np
import pytest

from armdata.sim.dh import PAPER, SPHERICAL_WRIST, TABLES, forward_kinematics
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec


@pytest.fixture(scope="module", params=["spherical_wrist", "paper"])
def physics(request):
    return ArmPhysics(request.param, 0.002, SceneSpec())


def test_flange_pose_matches_dh_forward_kinematics(physics):
    m, d = physics.model, physics.data
    rng = np.random.default_rng(0)
    pos_err, rot_err = 0.0, 0.0
    for _ in range(60):
        q = rng.uniform(physics.joint_low, physics.joint_high)
        d.qpos[physics.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        T = forward_kinematics(TABLES[physics.arm], q)[-1]
        pos_err = max(pos_err, np.abs(d.site_xpos[physics.flange] - T[:3, 3]).max())
        rot_err = max(rot_err, np.abs(d.site_xmat[physics.flange].reshape(3, 3) - T[:3, :3]).max())
    assert pos_err < 1e-6
    assert rot_err < 1e-6


def test_intermediate_frames_match_dh(physics):
    m, d = physics.model, physics.data
    q = np.array([0.3, 1.2, -0.7, 0.4, 0.9, -1.1])
    d.qpos[physics.qpos_idx] = q
    mujoco.mj_kinematics(m, d)
    frames = forward_kinematics(TABLES[physics.arm], q)
    for i in range(1, 6):  # body link{i+1} sits at D-H frame {i}
        np.testing.assert_allclose(d.xpos[m.body(f"link{i + 1}").id], frames[i - 1][:3, 3], atol=1e-9)


def _jacobian_ranks(physics, n=300):
    m, d = physics.model, physics.data
    rng = np.random.default_rng(1)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    ranks = []
    for _ in range(n):
        d.qpos[physics.qpos_idx] = rng.uniform(-np.pi, np.pi, 6)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jp, jr, physics.flange)
        J = np.vstack([jp[:, physics.dof_idx], jr[:, physics.dof_idx]])
        ranks.append(np.linalg.matrix_rank(J, tol=1e-9))
    return np.array(ranks)


def test_paper_table_has_coaxial_joints_4_and_5_rank_5_everywhere():
    ranks = _jacobian_ranks(ArmPhysics("paper", 0.002, SceneSpec()))
    assert np.all(ranks == 5)


def test_spherical_wrist_fix_has_rank_6():
    ranks = _jacobian_ranks(ArmPhysics("spherical_wrist", 0.002, SceneSpec()))
    assert np.mean(ranks == 6) > 0.99  # singular only on a measure-zero set


def test_tables_differ_only_in_alpha4():
    assert PAPER.d == SPHERICAL_WRIST.d and PAPER.a == SPHERICAL_WRIST.a
    assert [i for i in range(6) if PAPER.alpha_deg[i] != SPHERICAL_WRIST.alpha_deg[i]] == [3]


def test_home_is_collision_free_top_down_and_holds():
    p = ArmPhysics("spherical_wrist", 0.002, SceneSpec(object_size=0.04))
    p.reset_home()
    assert not p.config_collides(p.home_q, mujoco.MjData(p.model))
    np.testing.assert_allclose(p.data.site_xpos[p.tcp], [0.5, 0.0, 0.3], atol=1e-3)
    assert p.data.site_xmat[p.tcp].reshape(3, 3)[2, 2] < -0.999  # tool z points down
    mujoco.mj_step(p.model, p.data, nstep=500)
    assert np.abs(p.q - p.home_q).max() < 1e-4


def test_self_collision_is_on_and_frequent_in_random_configurations(physics):
    rng = np.random.default_rng(2)
    scratch = mujoco.MjData(physics.model)
    hits = sum(physics.config_collides(rng.uniform(physics.joint_low, physics.joint_high), scratch)
               for _ in range(400))
    assert 0.1 < hits / 400 < 0.9
