"""The collision shield (policy.shield): the arm's capsules, and the command chosen when the greedy one comes too
close to an obstacle."""

from __future__ import annotations

import itertools
import json

import mujoco
import numpy as np
import pytest
import torch
from policy_helpers import copy_folder
from test_txl_kinematics import NAMES, _config, _normalise

from armdata.actions import ActionConfig, CommandCodec
from armdata.errors import ConfigError
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec
from policies.txl import TXLPolicy
from policies.txl.closed_loop import acting_config, evaluate_closed_loop, held_out_seeds, policy_env_config
from policies.txl.modeling_txl import ArmCapsules, ArmKinematics, argmax_commands

DELTAS = [float(x) for x in CommandCodec(ActionConfig()).deltas]
SHIELD = dict(shield=True, command_deltas=DELTAS, shield_margin=0.01, shield_topk=3)


@pytest.mark.parametrize("arm", ["spherical_wrist", "paper"])
def test_capsules_contain_the_mujoco_arm_geoms(arm):
    """Against MuJoCo's own distances: never more room than there is (1 mm for the distance solver), and at most
    a few cm less (the capsules round off boxes and motor cylinders)."""
    physics = ArmPhysics(arm, 0.002, SceneSpec(n_obstacles=1, obstacle_radius=0.05))
    m, d = physics.model, physics.data
    caps = ArmCapsules(ArmKinematics(_config(kin_arm=arm)), arm)
    sphere = int(physics.obstacle_geoms[0])
    arm_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and g != sphere
                 and m.body_mocapid[m.geom_bodyid[g]] < 0]
    rng = np.random.default_rng(0)
    gaps = []
    for _ in range(150):
        q = rng.uniform(np.maximum(physics.joint_low, -3), np.minimum(physics.joint_high, 3))
        d.qpos[physics.qpos_idx] = q
        d.qpos[physics.finger_qpos: physics.finger_qpos + 2] = physics.finger_open
        mujoco.mj_kinematics(m, d)
        near = d.xpos[int(rng.integers(2, m.nbody))]  # beside some part of the arm
        d.mocap_pos[m.body_mocapid[m.geom_bodyid[sphere]]] = near + rng.uniform(-0.15, 0.15, 3)
        mujoco.mj_kinematics(m, d)
        true = min(mujoco.mj_geomDistance(m, d, sphere, g, 1.0, None) for g in arm_geoms)
        if true >= 1.0:  # beyond distmax: not measured
            continue
        ours = float(caps(torch.tensor(q, dtype=torch.float32), torch.tensor(d.geom_xpos[sphere][None],
                          dtype=torch.float32), torch.tensor([m.geom_size[sphere][0]], dtype=torch.float32)))
        gaps.append(true - ours)
    gaps = np.array(gaps)
    assert len(gaps) > 100
    assert gaps.min() > -1e-3, gaps.min()
    assert gaps.max() < 0.05, gaps.max()
    assert np.median(gaps) < 0.015


def _scene(q: np.ndarray, obstacles: list[tuple[float, float, float, float]]) -> torch.Tensor:
    state = np.zeros(len(NAMES))
    state[:6] = q
    state[6:9] = (0.5, 0.0, 0.3)
    for k, o in enumerate(obstacles):
        state[9 + 4 * k: 13 + 4 * k] = o
    return _normalise(state)[None]


def _room(policy: TXLPolicy, state: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Room (m) at the joint targets that joint bins (M, 6) lead to from `state` (1, D)."""
    model = policy.model
    q = model.kin.joint_angles(state) + torch.tensor(DELTAS)[bins]
    sets = model.sets
    centres = torch.addcmul(sets.centre_low, state[:, sets.centre], sets.centre_span)
    radii = torch.addcmul(sets.radius_low, state[:, sets.radius], sets.radius_span)
    caps = ArmCapsules(model.kin, "spherical_wrist")
    return caps(q, centres.expand(len(bins), -1, -1), radii.expand(len(bins), -1))


def test_shield_keeps_the_greedy_command_with_room_and_is_off_by_default():
    torch.manual_seed(0)
    policy = TXLPolicy(_config(**SHIELD)).eval()
    state = _scene(np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0]), [(0.2, 0.6, 0.3, 0.05)])  # far to the side
    logits = torch.randn(1, 6 * 11 + 2)
    assert float(_room(policy, state, argmax_commands(logits, policy.config.action_nvec)[:, :6])) > 0.1
    assert torch.equal(policy.shielded_commands(state, logits), argmax_commands(logits, policy.config.action_nvec))
    assert TXLPolicy(_config()).config.shield is False


@pytest.mark.parametrize("radius, inside", [(0.05, -0.02), (0.17, 0.11)])
def test_shield_takes_the_most_likely_command_with_room_or_else_the_most_room(radius, inside):
    """A sphere whose surface is 2 cm past where the greedy command takes the TCP (`inside` = -0.02), or which holds where
    the TCP is now (its surface 11 cm past the greedy target): brute force over the candidate commands (each
    joint's 3 most likely bins, or 2 and hold) gives the same choice. In the second case no candidate keeps the
    margin, and the shield takes the one with the most room."""
    torch.manual_seed(1)
    policy = TXLPolicy(_config(**SHIELD)).eval()
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    logits = torch.randn(1, 6 * 11 + 2) * 0.1
    for j in (1, 2):
        logits[0, j * 11] += 5.0  # joints 2 and 3 strongly one way: the TCP goes down
    greedy = argmax_commands(logits, policy.config.action_nvec)
    now = policy.model.kin(_scene(q, []))[0, -1].numpy()
    then = policy.model.kin(_scene(q + np.array(DELTAS)[greedy[0, :6].numpy()], []))[0, -1].numpy()
    u = (then - now) / np.linalg.norm(then - now)
    state = _scene(q, [(*(then + u * (radius - inside)), radius)])
    chosen = policy.shielded_commands(state, logits)

    lp = torch.log_softmax(logits[0, :66].view(6, 11), -1)
    cands = []
    for j in range(6):
        top = lp[j].topk(3).indices.tolist()
        cands.append(top if 5 in top else top[:2] + [5])
    bins = torch.tensor(list(itertools.product(*cands)))
    score = lp[torch.arange(6), bins].sum(-1)
    room = _room(policy, state, bins)
    assert float(_room(policy, state, greedy[:, :6])) < 0.01  # the greedy command would come too close
    ok = room >= 0.01
    want = bins[torch.where(ok, score, -torch.inf).argmax()] if ok.any() else bins[room.argmax()]
    assert bool(ok.any()) == (inside < 0)
    assert torch.equal(chosen[0, :6], want)
    assert chosen[0, 6] == greedy[0, 6]  # the gripper is never overruled
    assert not torch.equal(chosen, greedy)


def test_select_action_goes_through_the_shield_only_when_it_is_on():
    torch.manual_seed(2)
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    on, off = TXLPolicy(_config(**SHIELD)).eval(), TXLPolicy(_config()).eval()
    off.load_state_dict(on.state_dict())
    state = _scene(q, [(0.55, 0.0, 0.12, 0.08)])
    a_off = off.select_action({"observation.state": state})
    a_on = on.select_action({"observation.state": state})
    on.reset()
    assert torch.equal(a_on, on.shielded_commands(state, on.step_logits(state)))
    assert torch.equal(a_off, argmax_commands(off.step_logits(state), off.config.action_nvec))


def test_bad_shield_configs_are_named():
    with pytest.raises(ConfigError, match="kinematics"):
        TXLPolicy(_config(kinematics=False, kin_arm="", state_range=[], kin_joint_index=[], set_inputs=[],
                          set_index=[], set_fields=[], **SHIELD))
    with pytest.raises(ConfigError, match="action_head"):
        TXLPolicy(_config(action_head="autoregressive", **SHIELD))
    with pytest.raises(ConfigError, match="command_deltas"):
        TXLPolicy(_config(**{**SHIELD, "command_deltas": []}))
    with pytest.raises(ConfigError, match="shield_topk"):
        _config(**{**SHIELD, "shield_topk": 1})
    with pytest.raises(ConfigError, match="shield_margin"):
        _config(**{**SHIELD, "shield_margin": -0.01})
    with pytest.raises(ConfigError, match="exceeds"):
        TXLPolicy(_config(**{**SHIELD, "shield_topk": 12}))


def test_a_trained_folder_acts_with_the_shield_from_the_command_line(path_planning_policy, tmp_path):
    """`--policy.shield=true` on a folder trained without it: the deltas come from its postprocessor when its
    config predates them; only acting fields may change."""
    from policies.txl.folder import load_policy_folder

    old = copy_folder(path_planning_policy, tmp_path / "old")
    cfg = json.loads((old / "config.json").read_text())
    assert cfg["command_deltas"] == pytest.approx(DELTAS)  # armdata pretrain fills them
    cfg.pop("command_deltas")
    (old / "config.json").write_text(json.dumps(cfg))
    policy, _, post = load_policy_folder(old)
    assert policy.config.command_deltas == []
    new = acting_config(policy.config, {"shield": True, "shield_margin": 0.02}, post)
    assert new.shield and new.shield_margin == 0.02 and new.command_deltas == pytest.approx(DELTAS)
    assert policy.config.shield is False  # a copy
    with pytest.raises(ConfigError, match="d_model"):
        acting_config(policy.config, {"d_model": 8}, post)

    env_cfg = policy_env_config(old)
    seeds = held_out_seeds(2)
    res = evaluate_closed_loop(old, env_cfg, seeds, policy_overrides={"shield": True})
    assert len(res.episodes) == 2 and [e.seed for e in res.episodes] == seeds
