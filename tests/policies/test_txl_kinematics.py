"""The optional arm geometry (policy.kinematics): D-H points of the joint targets, per-obstacle link clearances."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch
from policy_helpers import REPO, TINY_TRAINING, tiny_policy_config

from armdata.errors import ConfigError
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec
from policies.txl import TXLPolicy
from policies.txl.configuration_txl import set_index_from_names
from policies.txl.encoders import SetEncoder
from policies.txl.kinematics import KIN_GOAL_SOFT, ArmCapsules, ArmKinematics

# a PathPlanning-like state: joint targets, goal, three obstacle slots (the channel names armdata's env writes)
NAMES = ([f"joint_cmd.j{k}" for k in range(1, 7)] + [f"goal_pos.{a}" for a in "xyz"]
         + [f"obstacle{k}.{a}" for k in range(3) for a in "xyzr"])
RANGE = [[-3.0, 3.0]] * 6 + [[-1.0, 1.0]] * 3 + [[-1.0, 1.0], [-1.0, 1.0], [0.0, 1.0], [0.0, 0.1]] * 3
KIN = dict(set_inputs=["obstacle"], set_dim=16, set_index=set_index_from_names(["obstacle"], NAMES),
           set_fields=["x", "y", "z", "r"], kinematics=True, kin_arm="spherical_wrist",
           kin_joint_index=list(range(6)), state_range=RANGE)
GOAL = dict(kin_goal="goal_pos", kin_goal_index=[6, 7, 8])


def _config(**kw):
    return tiny_policy_config(state_dim=len(NAMES), **{**KIN, **kw})


def _normalise(values: np.ndarray) -> torch.Tensor:
    """Metres and radians -> the [0, 1] state, through RANGE (formula 5)."""
    lo, hi = np.array(RANGE).T
    return torch.tensor((values - lo) / (hi - lo), dtype=torch.float32)


@pytest.mark.parametrize("arm", ["spherical_wrist", "paper"])
def test_arm_points_are_the_mujoco_arm_frames_and_tcp_of_the_joint_targets(arm):
    physics = ArmPhysics(arm, 0.002, SceneSpec())
    m, d = physics.model, physics.data
    kin = ArmKinematics(_config(kin_arm=arm))
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(np.maximum(physics.joint_low, -3), np.minimum(physics.joint_high, 3))
        d.qpos[physics.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        state = np.zeros(len(NAMES))
        state[:6] = q
        points = kin(_normalise(state)).double().numpy()  # (8, 3)
        np.testing.assert_allclose(points[0], 0.0)
        for i in range(1, 6):  # body link{i+1} sits at D-H frame {i}
            np.testing.assert_allclose(points[i], d.xpos[m.body(f"link{i + 1}").id], atol=1e-5)
        np.testing.assert_allclose(points[6], d.site_xpos[physics.flange], atol=1e-5)
        np.testing.assert_allclose(points[7], d.site_xpos[physics.tcp], atol=1e-5)


@pytest.mark.parametrize("arm", ["spherical_wrist", "paper"])
def test_goal_features_are_the_offset_and_the_mujoco_jacobian_transpose_step(arm):
    physics = ArmPhysics(arm, 0.002, SceneSpec())
    m, d = physics.model, physics.data
    kin = ArmKinematics(_config(kin_arm=arm, **GOAL))
    rng = np.random.default_rng(2)
    jac = np.zeros((3, m.nv))
    for k in range(20):
        q = rng.uniform(np.maximum(physics.joint_low, -3), np.minimum(physics.joint_high, 3))
        d.qpos[physics.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_jacSite(m, d, jac, None, physics.tcp)
        tcp = d.site_xpos[physics.tcp]
        goal = tcp + rng.normal(size=3) * (0.01 if k < 5 else 0.3)  # near the goal (linear) and far (saturated)
        state = np.zeros(len(NAMES))
        state[:6], state[6:9] = q, goal
        x = _normalise(state)
        feats = kin.goal_features(x, *kin.frames(x)).double().numpy()  # (10,)
        e = goal - tcp
        g = e / (np.linalg.norm(e) + KIN_GOAL_SOFT)
        np.testing.assert_allclose(feats[:3], g, atol=1e-4)
        np.testing.assert_allclose(feats[3], np.linalg.norm(e), atol=1e-5)
        np.testing.assert_allclose(feats[4:], jac[:, physics.dof_idx].T @ g, atol=1e-4)


def test_clearances_are_the_distances_from_each_link_segment_less_the_radius():
    enc = SetEncoder(_config())
    kin = ArmKinematics(_config())
    rng = np.random.default_rng(1)
    state = np.concatenate([rng.uniform(-2, 2, 6), [0.5, 0.0, 0.3],
                            [0.5, 0.1, 0.4, 0.05], [0.3, -0.4, 0.2, 0.08], [0, 0, 0, 0]])  # slot 2 is empty
    x = _normalise(state)
    points = kin(x)
    geo = enc.clearances(x, points).view(3, ArmKinematics.n_segments, 4).double().numpy()
    p = points.double().numpy()
    s = np.linspace(0, 1, 20001)[:, None]
    for k in range(2):
        centre, r = state[9 + 4 * k: 12 + 4 * k], state[12 + 4 * k]
        for j in range(ArmKinematics.n_segments):  # brute force: dense points along the segment
            dense = p[j] + s * (p[j + 1] - p[j])
            nearest = dense[np.argmin(np.linalg.norm(dense - centre, axis=1))]
            np.testing.assert_allclose(geo[k, j, :3], centre - nearest, atol=1e-4)
            np.testing.assert_allclose(geo[k, j, 3], np.linalg.norm(centre - nearest) - r, atol=1e-4)
    np.testing.assert_array_equal(geo[2, :, :3], 0.0)  # an empty slot: nothing near
    np.testing.assert_array_equal(geo[2, :, 3], 1.0)


def test_set_features_with_geometry_do_not_depend_on_the_slot_but_on_the_arm():
    torch.manual_seed(0)
    model = TXLPolicy(_config()).eval().model
    x = torch.rand(5, len(NAMES))
    swapped = x.clone()
    swapped[:, 9:13], swapped[:, 17:21] = x[:, 17:21], x[:, 9:13]  # obstacles 0 and 2 trade slots
    with torch.no_grad():
        out = model.sets(x, model.kin(x))
        torch.testing.assert_close(model.sets(swapped, model.kin(swapped)), out, rtol=0, atol=1e-6)
        assert model.inputs(x).shape == (5, len(NAMES) + 3 * ArmKinematics.n_points + 2 * 16)
        turned = x.clone()
        turned[:, 0] += 0.1  # the arm turns, the obstacles stay: their clearances change
        assert not torch.allclose(model.sets(turned, model.kin(turned)), out, atol=1e-4)


def test_arm_capsules_are_each_obstacles_clearance_to_each_arm_capsule_and_see_the_gripper_turn():
    from armdata.sim.scene import collision_capsules

    G = len(collision_capsules("spherical_wrist"))
    torch.manual_seed(0)
    model = TXLPolicy(_config()).eval().model
    capsules = ArmCapsules(model.kin, "spherical_wrist")
    rng = np.random.default_rng(4)
    state = np.concatenate([rng.uniform(-1, 1, 6), [0.5, 0.0, 0.3],
                            [0.45, 0.1, 0.35, 0.05], [0.3, -0.3, 0.25, 0.08], [0, 0, 0, 0]])  # slot 2 empty
    x = _normalise(state)
    q = model.kin.joint_angles(x)
    centres, radii = model.sets.spheres(x)
    expected = capsules.clearances(q, centres, radii)  # (3, G)
    assert expected.shape == (3, G)
    assert (expected[2] == 1.0).all()  # the empty slot: nothing near
    # the shield's check is their minimum over the obstacles that exist
    assert capsules(q, centres, radii).item() == pytest.approx(expected[:2].min().item())
    # joint 6 turns the gripper about the TCP's axis: the D-H segments do not move, the palm and pads do
    turned = state.copy()
    turned[5] += np.pi / 2
    y = _normalise(turned)
    qy = model.kin.joint_angles(y)
    torch.testing.assert_close(model.sets.clearances(y, model.kin(y))[:2], model.sets.clearances(x, model.kin(x))[:2],
                               rtol=0, atol=1e-5)
    assert (capsules.clearances(qy, *model.sets.spheres(y))[:2] - expected[:2]).abs().max() > 5e-3


@pytest.mark.parametrize("mem_len,goal", [(64, False), (0, False), (0, True)])
def test_one_step_cache_equals_the_full_forward_with_kinematics(mem_len, goal):
    torch.manual_seed(0)
    extra = GOAL if goal else {}
    p = TXLPolicy(_config(mem_len=mem_len, **extra)).eval()
    x = torch.rand(3, 30, len(NAMES))
    with torch.no_grad():
        full = p.model(x)[0] if mem_len else torch.cat([p.model(x[:, t:t + 1])[0] for t in range(30)], 1)
    p.reset()
    steps = torch.stack([p.actors[0].logits(x[:, t], None, p.config) for t in range(30)], 1)
    assert (steps - full).abs().max().item() < 1e-5


def test_kinematics_folder_round_trip(tmp_path):
    torch.manual_seed(0)
    p = TXLPolicy(_config(**GOAL)).eval()
    p.save_pretrained(tmp_path / "policy")
    loaded = TXLPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.config.state_range == RANGE and loaded.config.kin_arm == "spherical_wrist"
    assert loaded.config.kin_goal == "goal_pos" and loaded.config.kin_goal_index == [6, 7, 8]
    x = torch.rand(2, 10, len(NAMES))
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(x)[0], p.model(x)[0], rtol=0, atol=0)


def test_bad_kinematics_configs_are_named():
    with pytest.raises(ConfigError, match=r"policy.kin_arm.*spherical_wrist"):
        _config(kin_arm="ur5")
    with pytest.raises(ConfigError, match="kin_joint_index"):
        _config(kin_joint_index=[0, 1]).validate_features()
    with pytest.raises(ConfigError, match="state_range has 3 rows"):
        _config(state_range=RANGE[:3]).validate_features()
    with pytest.raises(ConfigError, match="policy.state_range"):
        _config(state_range=[[1.0, 0.0]] * len(NAMES))
    with pytest.raises(ConfigError, match=r"fields x, y, z.*\['a', 'b'\]"):
        _config(set_fields=["a", "b"]).validate_features()
    with pytest.raises(ConfigError, match=r"policy.kin_goal.*unless policy.kinematics is true"):
        _config(kinematics=False, kin_goal="goal_pos")
    with pytest.raises(ConfigError, match=r"kin_goal_index \[6\] must hold the 3 state indices of goal_pos"):
        _config(kin_goal="goal_pos", kin_goal_index=[6]).validate_features()
    with pytest.raises(ConfigError, match="given without kin_goal"):
        _config(kin_goal_index=[6, 7, 8])


def test_pretrain_fills_the_arm_from_a_path_planning_dataset(path_planning_dataset, path_planning_policy,
                                                             tmp_path, capsys):
    """End to end: a real PathPlanning build, the shipped recipe's `kinematics: true`, the folder drives the env."""
    import json

    from armdata.cli import main as armdata_main
    from policies.txl.closed_loop import evaluate_closed_loop, held_out_seeds, policy_env_config

    data, out = path_planning_dataset, path_planning_policy
    cfg = json.loads((out / "config.json").read_text())
    meta = json.loads((data / "meta" / "armdata.json").read_text())
    names = json.loads((out / "training" / "dataset_meta.json").read_text())["state_names"]
    assert cfg["kinematics"] is True
    assert cfg["kin_arm"] == meta["recipe"]["env"]["sim"]["arm"] and cfg["set_fields"] == ["x", "y", "z", "r"]
    assert [names[i] for i in cfg["kin_joint_index"]] == [f"joint_cmd.j{k}" for k in range(1, 7)]
    assert cfg["kin_goal"] == "goal_pos" and [names[i] for i in cfg["kin_goal_index"]] == [
        "goal_pos.x", "goal_pos.y", "goal_pos.z"]
    assert cfg["state_range"] == [[lo, hi] for lo, hi in zip(meta["cleaning"]["stats"]["min"],
                                                            meta["cleaning"]["stats"]["max"])]
    res = evaluate_closed_loop(out, policy_env_config(out, ["--task.max_seconds=1.0"]), held_out_seeds(1))
    assert len(res.episodes) == 1 and 1 <= res.episodes[0].steps <= 10
    capsys.readouterr()
    recipe = str(REPO / "recipes/pretrain_path_planning.yaml")
    assert armdata_main(["pretrain", recipe, f"--dataset={data}", "--epochs=1", f"--output={tmp_path / 'x'}",
                         *TINY_TRAINING, "--policy.kin_arm=paper"]) != 0
    assert "policy.kin_arm='paper' is invalid" in capsys.readouterr().err
    assert armdata_main(["pretrain", recipe, f"--dataset={data}", "--epochs=1", f"--output={tmp_path / 'y'}",
                         *TINY_TRAINING, "--policy.kin_goal=target"]) != 0
    err = capsys.readouterr().err
    assert "policy.kin_goal='target' is invalid" in err and "goal_pos" in err and not (tmp_path / "y").exists()
