"""policy.mirror: the scene reflected in the base's x-z plane. The simulated arm is its own mirror image under the
joint signs `mirror_signs` finds; a policy's mirrored states are what the cleaning makes of the reflected readings;
acting with the mirror view is the mean of the two views' probabilities and makes the policy act on a mirrored
scene as the mirror image of how it acts on the scene; and what cannot be mirrored is refused by name."""

from __future__ import annotations

import copy
import json

import mujoco
import numpy as np
import pytest
import torch

from armdata.constants import OBS_STATE
from armdata.errors import ConfigError
from armdata.eval import policy_env_config
from armdata.sim.dh import TABLES, mirror_signs
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec
from policies.txl.configuration_txl import mirror_signs_from_names
from policies.txl.controller import TXLController
from policies.txl.heads import head_log_probs
from policies.txl.modeling_txl import TXLPolicy
from policies.txl.processor_txl import CleanSensorsProcessorStep

REFLECT = np.array([1.0, -1.0, 1.0])


def test_the_simulated_arm_is_its_own_mirror_image():
    signs = mirror_signs(TABLES["spherical_wrist"])
    assert signs == (-1, 1, 1, -1, 1, -1)
    assert mirror_signs(TABLES["paper"]) is None  # Table 2 verbatim (coaxial joints 4 and 5) has none
    phys = ArmPhysics("spherical_wrist", 0.002, SceneSpec())
    m, d = phys.model, phys.data
    arm = np.flatnonzero(phys.is_arm_geom)
    rng = np.random.default_rng(0)

    def geoms(q):  # (n, 3) centres and (n, 3) rotated extents of the arm's geoms at joint angles q
        d.qpos[phys.qpos_idx] = q
        mujoco.mj_kinematics(m, d)
        return d.geom_xpos[arm].copy()

    for _ in range(10):
        q = rng.uniform(phys.joint_low, phys.joint_high)
        here, there = geoms(q) * REFLECT, geoms(np.asarray(signs) * q)
        # each reflected geom centre is some geom's centre in the mirrored pose (the fingers swap sides)
        gap = np.linalg.norm(here[:, None] - there[None], axis=-1).min(1)
        assert gap.max() < 1e-9
    assert np.allclose(-phys.joint_low[[0, 3, 5]], phys.joint_high[[0, 3, 5]])  # the mirrored joints' limits too


def test_mirror_signs_from_names_follow_what_each_channel_measures():
    names = ["joint_cmd.j1", "joint_cmd.j2", "joint_pos.j4", "gripper.cmd", "goal_pos.x", "goal_pos.y",
             "obstacle3.r", "obstacle3.vy", "object_yaw.cos4", "object_yaw.sin4", "cue.1", "go"]
    signs, unknown = mirror_signs_from_names(names, (-1, 1, 1, -1, 1, -1))
    assert unknown == [] and signs == [-1, 1, -1, 1, 1, -1, 1, -1, 1, -1, 1, 1]
    signs, unknown = mirror_signs_from_names(["tcp_pos.y", "tcp_angvel.x", "thing.w"], (-1,) * 6)
    assert signs == [] and unknown == ["tcp_angvel.x", "thing.w"]  # sensor-frame and unknown channels


def test_mirror_states_are_the_cleaning_of_the_reflected_readings(path_planning_policy):
    from armdata.envs import make_env

    ctrl = TXLController(path_planning_policy)
    cfg = ctrl.policy.config
    assert cfg.mirror_signs and cfg.mirror_joint_signs == [-1, 1, 1, -1, 1, -1]  # filled by armdata pretrain
    stats = next(s for s in ctrl.pre.steps if isinstance(s, CleanSensorsProcessorStep)).stats
    env = make_env(policy_env_config(path_planning_policy))
    names = env.unwrapped.sensor_names
    # the raw readings' signs; the sensor-frame channels are not in the state (the cleaning drops them)
    raw_signs = np.array([(mirror_signs_from_names([n], cfg.mirror_joint_signs)[0] or [1])[0] for n in names],
                         dtype=np.float32)
    for seed in (3, 4):
        obs, _ = env.reset(seed=seed)
        ctrl.pre.reset()
        x = ctrl.pre(ctrl.observation(obs))[OBS_STATE]
        ctrl.pre.reset()
        want = ctrl.pre(ctrl.observation(obs * raw_signs))[OBS_STATE]
        got = ctrl.policy.mirror_view.states(x, cfg)
        # the cleaning clips a reading beyond its dataset's range (3 episodes here; mean +- k sigma, then [0, 1]):
        # compare where neither reading was
        r, r_ref = obs[stats.keep], (obs * raw_signs)[stats.keep]
        inside = torch.from_numpy((r >= stats.clip_low) & (r <= stats.clip_high) & (r_ref >= stats.clip_low)
                                  & (r_ref <= stats.clip_high))[None] & (x > 0) & (x < 1) & (want > 0) & (want < 1)
        assert torch.allclose(got[inside], want[inside], atol=1e-5)
        assert int((inside & (torch.tensor(cfg.mirror_signs) < 0)).sum()) >= 3  # mirrored channels among them
        assert not torch.allclose(got, x, atol=1e-3)
        kept = (got > 0) & (got < 1)  # (and where the reflection stayed within the range, twice is none)
        assert torch.allclose(ctrl.policy.mirror_view.states(got, cfg)[kept], x[kept], atol=1e-5)
    env.close()
    bins = torch.tensor([[0, 1, 2, 3, 4, 10, 1]])
    assert ctrl.policy.mirror_view.bins(bins, cfg).tolist() == [[10, 1, 2, 7, 4, 0, 1]]


def _acting(folder, **fields):
    """The folder's weights, acting with `fields`, under a state range symmetric about 0 on the mirrored channels:
    there no reflection leaves the range, so none is clamped and reflecting is exact both ways."""
    trained = TXLPolicy.from_pretrained(folder)
    cfg = copy.deepcopy(trained.config)
    cfg.state_range = [[-max(map(abs, r)), max(map(abs, r))] if s < 0 else r
                       for r, s in zip(cfg.state_range, cfg.mirror_signs)]
    for k, v in fields.items():
        setattr(cfg, k, v)
    cfg.validate_features()
    policy = TXLPolicy(cfg)
    policy.load_state_dict(trained.state_dict())
    return policy.eval()


def test_mirror_acts_on_the_mean_of_both_views_and_acts_mirrored_on_a_mirrored_scene(path_planning_policy):
    mirror = _acting(path_planning_policy, mirror=True)
    mirror_b = copy.deepcopy(mirror)
    plain, plain_m = _acting(path_planning_policy, mirror=False), _acting(path_planning_policy, mirror=False)
    plain_b = copy.deepcopy(plain)
    nvec, cols = mirror.config.action_nvec, mirror.mirror_view.columns(mirror.config, "cpu")
    states = torch.rand(12, mirror.config.state_dim, generator=torch.Generator().manual_seed(0))
    not_equivariant = 0.0
    for t in range(len(states)):  # step after step: each view keeps its own memory and chunk votes
        x = states[t:t + 1]
        xm = mirror.mirror_view.states(x, mirror.config)
        got = mirror.step_scores({OBS_STATE: x})
        # the rule written out, on two one-view copies: one fed the scene, one its mirror image
        p = head_log_probs(plain.step_scores({OBS_STATE: x}), nvec).exp()
        pm = head_log_probs(plain_m.step_scores({OBS_STATE: xm}), nvec).exp()[:, cols]
        assert torch.allclose(got, (0.5 * (p + pm)).log(), atol=1e-5)
        # the mirrored scene gets the mirror image of the scores, exactly
        assert torch.allclose(mirror_b.step_scores({OBS_STATE: xm}), got[:, cols], atol=1e-5)
        not_equivariant = max(not_equivariant, float(
            (head_log_probs(plain_b.step_scores({OBS_STATE: xm}), nvec).exp()[:, cols] - p).abs().max()))
    assert not_equivariant > 1e-3  # one view alone is not: the mirror view is what makes it so
    cmd = mirror.commands_from(states[-1:], got)
    assert cmd.shape == (1, len(nvec))


def test_mirror_refuses_what_it_cannot_reflect(path_planning_policy):
    policy = TXLPolicy.from_pretrained(path_planning_policy)
    for field, value, says in [("mirror_signs", [], "mirror_signs"), ("mirror_signs", [1, -1], "entries"),
                               ("command_deltas", [-0.06, 0.0, 0.03], "symmetric")]:
        cfg = copy.deepcopy(policy.config)
        cfg.mirror = True
        setattr(cfg, field, value)
        with pytest.raises(ConfigError, match=says):
            cfg.validate_features()
    # the closed loop's --policy.mirror override on a folder without the signs (one trained before them)
    cfg = json.loads((path_planning_policy / "config.json").read_text())
    cfg["mirror_signs"], cfg["mirror"] = [], False
    bad = path_planning_policy.parent / "no_signs"
    bad.mkdir(exist_ok=True)
    for f in path_planning_policy.iterdir():
        if f.is_file():
            (bad / f.name).write_bytes(f.read_bytes())
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ConfigError, match="mirror_signs"):
        TXLController(bad, overrides={"mirror": True})
