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
from policies.txl.configuration_txl import frame_channels_from_names, set_index_from_names
from policies.txl.modeling_txl import KIN_GOAL_SOFT, ArmKinematics, BaseFrame, SetEncoder

# a PathPlanning-like state: joint targets, goal, three obstacle slots (the channel names armdata's env writes)
NAMES = ([f"joint_cmd.j{k}" for k in range(1, 7)] + [f"goal_pos.{a}" for a in "xyz"]
         + [f"obstacle{k}.{a}" for k in range(3) for a in "xyzr"])
RANGE = [[-3.0, 3.0]] * 6 + [[-1.0, 1.0]] * 3 + [[-1.0, 1.0], [-1.0, 1.0], [0.0, 1.0], [0.0, 0.1]] * 3
KIN = dict(set_inputs=["obstacle"], set_dim=16, set_index=set_index_from_names(["obstacle"], NAMES),
           set_fields=["x", "y", "z", "r"], kinematics=True, kin_arm="spherical_wrist",
           kin_joint_index=list(range(6)), state_range=RANGE)
GOAL = dict(kin_goal="goal_pos", kin_goal_index=[6, 7, 8])
FRAME = dict(kin_frame="base", kin_frame_pairs=frame_channels_from_names(NAMES)[0],
             kin_frame_angles=frame_channels_from_names(NAMES)[1])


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


@pytest.mark.parametrize("arm", ["spherical_wrist", "paper"])
def test_goal_step_is_the_cartesian_experts_damped_least_squares_step(arm):
    """policy.kin_goal_step: the 6 extra goal features are armdata's resolved-rate step (IKSolver.position_step on
    joints 1-5, the Cartesian PathPlanning expert's), divided by the step, near the goal and far from it."""
    from armdata.experts.ik import IKSolver

    physics = ArmPhysics(arm, 0.002, SceneSpec())
    ik = IKSolver(physics)
    step = 0.02
    kin = ArmKinematics(_config(kin_arm=arm, kin_goal_step=step, kin_goal_damping=ik.damping, **GOAL))
    rng = np.random.default_rng(4)
    for k in range(20):
        q = rng.uniform(np.maximum(physics.joint_low, -3), np.minimum(physics.joint_high, 3))
        goal = ik.fk(q)[0] + rng.normal(size=3) * (0.005 if k < 5 else 0.3)  # within one step and far
        state = np.zeros(len(NAMES))
        state[:6], state[6:9] = q, goal
        x = _normalise(state)
        feats = kin.goal_features(x, *kin.frames(x)).double().numpy()  # (16,)
        _, dq = ik.position_step(q, goal, step)  # (6,), joint 6 = 0
        np.testing.assert_allclose(feats[10:] * step, dq, atol=2e-4)
        assert np.abs(dq).max() > 1e-3  # a real step, not two zeros agreeing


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


def test_clearance_gradient_is_the_joint_space_gradient_of_each_obstacles_nearest_clearance():
    """Against autograd through the points and clearances (float64), with obstacles at random places and one empty
    slot (gradient 0)."""
    cfg = _config(kin_clearance_gradient=True)
    kin, enc = ArmKinematics(cfg).double(), SetEncoder(cfg).double()
    lo, hi = (torch.tensor(v, dtype=torch.float64) for v in np.array(RANGE).T)
    rng = np.random.default_rng(3)
    for _ in range(10):
        state = np.zeros(len(NAMES))
        state[:6] = rng.uniform(-2, 2, 6)
        for k in range(2):
            state[9 + 4 * k:13 + 4 * k] = [*rng.uniform([-0.5, -0.5, 0.1], [0.5, 0.5, 0.7]), 0.06]
        q = torch.tensor(state[:6], requires_grad=True)
        x = torch.cat([(q - lo[:6]) / (hi[:6] - lo[:6]), ((torch.tensor(state) - lo) / (hi - lo))[6:]])
        points, axes = kin.frames(x)
        off, clear, near = enc.nearest(x, points)
        grad = enc.clearance_gradient(off, clear, near, points, axes).detach()  # (3, 6)
        for k in range(2):
            (expected,) = torch.autograd.grad(clear[k].min(), q, retain_graph=True)
            torch.testing.assert_close(grad[k], expected, rtol=0, atol=1e-9)
        assert grad[2].abs().max() == 0  # the empty slot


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


def _element_features(model, x: torch.Tensor) -> torch.Tensor:
    """What the set encoder's shared layer reads for each element: (..., N, E)."""
    seen = []
    hook = model.sets.elem.register_forward_hook(lambda mod, args, out: seen.append(args[0]))
    with torch.no_grad():
        model.inputs(x)
    hook.remove()
    return seen[0]


def test_capsule_features_are_each_obstacles_clearance_to_each_arm_capsule_and_see_the_gripper_turn():
    from armdata.sim.scene import collision_capsules

    G = len(collision_capsules("spherical_wrist"))
    torch.manual_seed(0)
    plain, caps = (TXLPolicy(_config(kin_capsules=on)).eval().model for on in (False, True))
    rng = np.random.default_rng(4)
    state = np.concatenate([rng.uniform(-1, 1, 6), [0.5, 0.0, 0.3],
                            [0.45, 0.1, 0.35, 0.05], [0.3, -0.3, 0.25, 0.08], [0, 0, 0, 0]])  # slot 2 empty
    x = _normalise(state)
    feats = _element_features(caps, x)  # (3, E + 4S + G)
    assert feats.shape[-1] == _element_features(plain, x).shape[-1] + G
    q = caps.kin.joint_angles(x)
    centres, radii = caps.sets.spheres(x)
    expected = caps.capsules.clearances(q, centres, radii)  # (3, G)
    torch.testing.assert_close(feats[:, -G:], expected, rtol=0, atol=0)
    assert (feats[2, -G:] == 1.0).all()  # the empty slot: nothing near
    # the shield's check is their minimum over the obstacles that exist
    assert caps.capsules(q, centres, radii).item() == pytest.approx(expected[:2].min().item())
    # joint 6 turns the gripper about the TCP's axis: the D-H segments do not move, the palm and pads do
    turned = state.copy()
    turned[5] += np.pi / 2
    y = _normalise(turned)
    old, new = feats, _element_features(caps, y)
    torch.testing.assert_close(new[:2, :-G], old[:2, :-G], rtol=0, atol=1e-5)
    assert (new[:2, -G:] - old[:2, -G:]).abs().max() > 5e-3


@pytest.mark.parametrize("mem_len,goal", [(64, False), (0, False), (0, True)])
def test_one_step_cache_equals_the_full_forward_with_kinematics(mem_len, goal):
    torch.manual_seed(0)
    extra = dict(**GOAL, kin_goal_step=0.02, kin_clearance_gradient=True, kin_capsules=True, **FRAME) if goal else {}
    p = TXLPolicy(_config(mem_len=mem_len, **extra)).eval()
    x = torch.rand(3, 30, len(NAMES))
    with torch.no_grad():
        full = p.model(x)[0] if mem_len else torch.cat([p.model(x[:, t:t + 1])[0] for t in range(30)], 1)
    p.reset()
    steps = torch.stack([p.step_logits(x[:, t]) for t in range(30)], 1)
    assert (steps - full).abs().max().item() < 1e-5


def test_kinematics_folder_round_trip(tmp_path):
    torch.manual_seed(0)
    p = TXLPolicy(_config(**GOAL, kin_goal_step=0.02, kin_goal_damping=0.04, kin_capsules=True, **FRAME)).eval()
    p.save_pretrained(tmp_path / "policy")
    loaded = TXLPolicy.from_pretrained(tmp_path / "policy")
    assert loaded.config.state_range == RANGE and loaded.config.kin_arm == "spherical_wrist"
    assert loaded.config.kin_goal == "goal_pos" and loaded.config.kin_goal_index == [6, 7, 8]
    assert (loaded.config.kin_goal_step, loaded.config.kin_goal_damping) == (0.02, 0.04)
    assert (loaded.config.kin_frame, loaded.config.kin_frame_pairs) == ("base", FRAME["kin_frame_pairs"])
    assert loaded.config.kin_capsules
    x = torch.rand(2, 10, len(NAMES))
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(x)[0], p.model(x)[0], rtol=0, atol=0)


def test_min_clearance_is_the_smallest_link_clearance_and_weights_only_the_near_steps():
    """`TXLPolicy.min_clearance` is the minimum of `SetEncoder.clearances`; `clearance_weight` changes the update
    only through the steps within `clearance_near` of an obstacle, and never the reported loss."""
    from policies.txl.data import Episode
    from policies.txl.train import run_epoch

    rng = np.random.default_rng(2)
    T = 24
    q = np.cumsum(rng.normal(0, 0.05, (T, 6)), 0) + rng.uniform(-1, 1, 6)
    obstacles = np.tile([0.5, 0.1, 0.4, 0.05, 0.3, -0.4, 0.2, 0.08, 0, 0, 0, 0], (T, 1))
    x = _normalise(np.concatenate([q, np.tile([0.5, 0.0, 0.3], (T, 1)), obstacles], 1))  # (T, D)
    torch.manual_seed(0)
    policy = TXLPolicy(_config(dropout=0.0))
    enc, kin = policy.model.sets, policy.model.kin
    clear = enc.clearances(x, kin(x)).view(T, 3, ArmKinematics.n_segments, 4)[..., 3]
    got = policy.min_clearance(x)  # (T,)
    torch.testing.assert_close(got, clear.flatten(1).amin(1))
    near = float(got.median())  # half the steps are "near"
    ep = [Episode(x.numpy(), rng.integers(0, 11, (T, 7)) % np.array([11] * 6 + [2]), 0, 0)]

    def one_epoch(weight, near_m, lr=1e-2):
        p = TXLPolicy(_config(dropout=0.0))
        p.load_state_dict(policy.state_dict())
        opt = torch.optim.SGD(p.parameters(), lr=lr)
        loss = run_epoch(p, ep, lanes=1, seg_len=T, optimizer=opt, clearance_weight=weight, clearance_near=near_m)
        return loss["loss"], torch.cat([v.flatten() for v in p.state_dict().values()])

    loss1, plain = one_epoch(1.0, near)
    loss5, weighted = one_epoch(5.0, near)
    _, none_near = one_epoch(5.0, float(got.min()) - 1e-3)  # no step is near: plain cross-entropy
    assert loss1 == pytest.approx(loss5, rel=1e-6)  # reported unweighted, from the same weights
    assert not torch.allclose(plain, weighted)
    manual = TXLPolicy(_config(dropout=0.0))  # the same step with the weights written out: 5 where near
    manual.load_state_dict(policy.state_dict())
    opt = torch.optim.SGD(manual.parameters(), lr=1e-2)
    w = torch.where(got < near, 5.0, 1.0)[None, :, None].expand(1, T, 7)
    states, actions = torch.from_numpy(ep[0].states)[None], torch.from_numpy(ep[0].actions)[None]
    manual.train()
    manual.forward_segment(states, actions, torch.ones(1, T, dtype=torch.bool), None, w)[0].backward()
    opt.step()
    torch.testing.assert_close(weighted, torch.cat([v.flatten() for v in manual.state_dict().values()]))
    torch.testing.assert_close(plain, none_near)
    with pytest.raises(ValueError, match="min_clearance needs policy.kinematics"):
        TXLPolicy(tiny_policy_config(state_dim=len(NAMES))).min_clearance(x)


def _rz(phi: float) -> np.ndarray:
    return np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])


def _scene(rng) -> np.ndarray:
    """A physical PathPlanning-like state (radians, metres), joint 1 within [-1, 1]; obstacle slot 2 empty."""
    return np.concatenate([rng.uniform(-1, 1, 6), [0.5, 0.1, 0.3], [0.5, 0.2, 0.4, 0.05], [0.3, -0.3, 0.2, 0.08],
                           [0, 0, 0, 0]])


def _turned(state: np.ndarray, phi: float) -> np.ndarray:
    """The same scene and arm turned by phi about the base's vertical axis."""
    out = state.copy()
    out[0] += phi
    for i in (6, 9, 13, 17):
        out[i:i + 2] = _rz(phi) @ state[i:i + 2]
    return out


def test_base_frame_turns_the_scene_with_joint_1():
    assert frame_channels_from_names(NAMES) == ([[6, 7, 1], [9, 10, 1], [13, 14, 1], [17, 18, 1]], [0])
    names = ["tcp_pos.x", "tcp_pos.y", "tcp_pos.z", "joint_pos.j1", "joint_pos.j2", "joint_cmd.j1",
             "obstacle0.x", "obstacle0.y", "obstacle0.vx", "obstacle0.vy", "object_yaw.cos4", "object_yaw.sin4"]
    assert frame_channels_from_names(names) == ([[0, 1, 1], [6, 7, 1], [8, 9, 1], [10, 11, 4]], [5, 3])
    state = _scene(np.random.default_rng(3))
    q1 = state[0]
    out = BaseFrame(_config(**FRAME))(_normalise(state)).double().numpy()
    lo, hi = np.array(RANGE).T
    phys = lo + out * (hi - lo)
    assert phys[0] == pytest.approx(0.0, abs=1e-6)  # joint 1 reads 0: the frame turns with it
    np.testing.assert_allclose(phys[1:6], state[1:6], atol=1e-6)  # joints 2-6 stay
    for i in (6, 9, 13):  # every point is seen from joint 1's heading; heights and radii stay
        np.testing.assert_allclose(phys[i:i + 2], _rz(-q1) @ state[i:i + 2], atol=1e-6)
        np.testing.assert_allclose(phys[i + 2], state[i + 2], atol=1e-6)
    np.testing.assert_allclose(phys[17:21], 0.0, atol=1e-6)  # an empty slot stays empty


@pytest.mark.parametrize("frame", ["world", "base"])
def test_base_frame_policy_is_invariant_to_turning_the_scene(frame):
    """The whole scene and the arm turned about the base's axis: the same commands in the base frame (every
    reader: the flat state, the arm points, the goal features, the set encoder with clearance gradients)."""
    torch.manual_seed(0)
    extra = FRAME if frame == "base" else {}
    p = TXLPolicy(_config(mem_len=0, **GOAL, kin_goal_step=0.02, kin_clearance_gradient=True, **extra)).eval()
    rng = np.random.default_rng(4)
    scenes = [_scene(rng) for _ in range(8)]
    x = _normalise(np.stack(scenes))[:, None]  # (8, 1, D)
    y = _normalise(np.stack([_turned(s, phi) for s, phi in zip(scenes, rng.uniform(-1, 1, 8))]))[:, None]
    with torch.no_grad():
        diff = (p.model(x)[0] - p.model(y)[0]).abs().max().item()
    assert diff < 1e-4 if frame == "base" else diff > 1e-3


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
    with pytest.raises(ConfigError, match=r"kin_clearance_gradient.*only with policy.kinematics"):
        _config(kin_clearance_gradient=True, set_inputs=[], set_index=[], set_fields=[])
    with pytest.raises(ConfigError, match=r"kin_capsules.*only with policy.kinematics"):
        _config(kin_capsules=True, kinematics=False)
    with pytest.raises(ConfigError, match=r"kin_capsules needs set elements with a radius.*\['x', 'y', 'z', 'w'\]"):
        _config(kin_capsules=True, set_fields=["x", "y", "z", "w"]).validate_features()
    with pytest.raises(ConfigError, match="given without kin_goal"):
        _config(kin_goal_index=[6, 7, 8]).validate_features()
    with pytest.raises(ConfigError, match=r"policy.kin_goal_step=0.02.*only with policy.kin_goal"):
        _config(kin_goal_step=0.02)
    with pytest.raises(ConfigError, match=r"policy.kin_goal_step=-0.1.*>= 0"):
        _config(kin_goal_step=-0.1, **GOAL)
    with pytest.raises(ConfigError, match=r"policy.kin_goal_damping=0.*> 0"):
        _config(kin_goal_damping=0, **GOAL)
    with pytest.raises(ConfigError, match=r"policy.kin_frame='arm'.*'world', 'base'"):
        _config(kin_frame="arm")
    with pytest.raises(ConfigError, match=r"policy.kin_frame.*unless policy.kinematics is true"):
        _config(kinematics=False, kin_frame="base")
    with pytest.raises(ConfigError, match=r"kin_frame_angles \[\] must hold joint 1's target channel 0"):
        _config(**{**FRAME, "kin_frame_angles": []}).validate_features()
    with pytest.raises(ConfigError, match="given with kin_frame world"):
        _config(kin_frame_pairs=FRAME["kin_frame_pairs"]).validate_features()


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
