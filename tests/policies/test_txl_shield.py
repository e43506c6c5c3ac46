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
from armdata.sim.scene import JOINT_RANGE_DEG, SceneSpec
from policies.txl import TXLPolicy
from policies.txl.closed_loop import acting_config, evaluate_closed_loop, held_out_seeds, policy_env_config
from policies.txl.heads import argmax_commands
from policies.txl.kinematics import ArmCapsules, ArmKinematics

DELTAS = [float(x) for x in CommandCodec(ActionConfig()).deltas]
SHIELD = dict(shield=True, command_deltas=DELTAS, shield_margin=0.01, shield_topk=3)
LOW, HIGH = np.deg2rad(np.array(JOINT_RANGE_DEG, dtype=np.float32)).T  # the env clips joint targets to these


def _shielded(policy: TXLPolicy, states: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """The policy's collision shield on the greedy command of `logits` (with its history)."""
    return policy.collision_shield(states, logits, policy.config)


def _next(q, bins):
    """The joint targets that command bins lead to from targets q, clipped as the env clips them."""
    return np.clip(q + np.array(DELTAS)[bins], LOW, HIGH)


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
    q = torch.as_tensor(_next(model.kin.joint_angles(state).numpy(), bins.numpy()), dtype=torch.float32)
    centres, radii = model.sets.spheres(state)
    caps = ArmCapsules(model.kin, "spherical_wrist")
    return caps(q, centres.expand(len(bins), -1, -1), radii.expand(len(bins), -1))


def test_shield_keeps_the_greedy_command_with_room_and_is_off_by_default():
    torch.manual_seed(0)
    policy = TXLPolicy(_config(**SHIELD)).eval()
    state = _scene(np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0]), [(0.2, 0.6, 0.3, 0.05)])  # far to the side
    logits = torch.randn(1, 6 * 11 + 2)
    assert float(_room(policy, state, argmax_commands(logits, policy.config.action_nvec)[:, :6])) > 0.1
    assert torch.equal(_shielded(policy, state, logits), argmax_commands(logits, policy.config.action_nvec))
    assert TXLPolicy(_config()).config.shield is False


def _reference(policy: TXLPolicy, state: torch.Tensor, logits: torch.Tensor, history: list[np.ndarray]):
    """The shield's rule written out candidate by candidate: -> (command bins (6,), tier 1-4)."""
    lp = torch.log_softmax(logits[0, :66].view(6, 11), -1)
    greedy = lp.argmax(-1)
    q = policy.model.kin.joint_angles(state)[0].numpy()
    margin = policy.config.shield_margin
    if float(_room(policy, state, greedy[None])) >= margin:
        return greedy, 0
    per_joint = []
    for j in range(6):
        top = lp[j].topk(3).indices.tolist()
        per_joint.append(top if 5 in top else top[:2] + [5])
    top = [list(c) for c in itertools.product(*per_joint)]
    singles = [[b if i == j else 5 for i in range(6)] for j in range(6) for b in range(11)]
    seen = [*history, q][-policy.config.shield_history:]

    def fresh(c):
        return all(np.abs(_next(q, c) - h).max() >= 1e-5 for h in seen)

    room = dict(zip(map(tuple, top + singles), _room(policy, state, torch.tensor(top + singles)).tolist()))
    score = {tuple(c): float(lp[torch.arange(6), torch.tensor(c)].sum()) for c in top + singles}
    for tier, group in ((1, [c for c in top if fresh(c)]), (2, [c for c in singles if fresh(c)]), (3, top)):
        ok = [c for c in group if room[tuple(c)] >= margin]
        if ok:
            return torch.tensor(max(ok, key=lambda c: score[tuple(c)])), tier
    return torch.tensor(max(top, key=lambda c: room[tuple(c)])), 4


def _blocked(radius: float, inside: float):
    """A policy, a state and logits that push the TCP down (joints 2 and 3 strongly one way) into a sphere whose
    surface is `-inside` m past the greedy command's TCP target."""
    torch.manual_seed(1)
    policy = TXLPolicy(_config(**SHIELD)).eval()
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    logits = torch.randn(1, 6 * 11 + 2) * 0.1
    for j in (1, 2):
        logits[0, j * 11] += 5.0
    greedy = argmax_commands(logits, policy.config.action_nvec)
    now = policy.model.kin(_scene(q, []))[0, -1].numpy()
    then = policy.model.kin(_scene(q + np.array(DELTAS)[greedy[0, :6].numpy()], []))[0, -1].numpy()
    u = (then - now) / np.linalg.norm(then - now)
    return policy, q, logits, [(*(then + u * (radius - inside)), radius)]


@pytest.mark.parametrize("radius, inside, tier", [(0.05, -0.02, 1), (0.17, 0.11, 4)])
def test_shield_takes_the_most_likely_command_with_room_or_else_the_most_room(radius, inside, tier):
    """A sphere 2 cm past where the greedy command takes the TCP, or one that holds where the TCP is now (its surface
    11 cm past the greedy target): the written-out rule gives the same choice, from the top-3 commands in the first
    case and, in the second, where no candidate keeps the margin, the one with the most room."""
    policy, q, logits, obstacles = _blocked(radius, inside)
    state = _scene(q, obstacles)
    greedy = argmax_commands(logits, policy.config.action_nvec)
    assert float(_room(policy, state, greedy[:, :6])) < 0.01  # the greedy command would come too close
    chosen = _shielded(policy, state, logits)
    want, got_tier = _reference(policy, state, logits, [])
    assert got_tier == tier
    assert torch.equal(chosen[0, :6], want)
    assert chosen[0, 6] == greedy[0, 6]  # the gripper is never overruled
    assert not torch.equal(chosen, greedy)


def test_shield_never_stands_still_in_front_of_an_obstacle_and_reset_forgets():
    """Fed its own next joint targets with the same logits (a policy that always asks for the blocked command), the
    shield follows the written-out rule with its history step by step, keeps the margin every step, never goes
    back to a target of the last shield_history steps while another candidate keeps the margin, and does not stand
    still. After reset() it decides as a fresh policy does."""
    policy, q, logits, obstacles = _blocked(0.05, -0.02)
    history, tiers = [], []
    for _ in range(40):
        state = _scene(q, obstacles)
        want, tier = _reference(policy, state, logits, history)
        chosen = _shielded(policy, state, logits)[0, :6]
        assert torch.equal(chosen, want)
        tiers.append(tier)
        history.append(q.copy())
        q = q + np.array(DELTAS)[chosen.numpy()]
        assert float(_room(policy, _scene(q, obstacles), torch.full((1, 6), 5))) >= policy.config.shield_margin
    assert set(tiers) <= {0, 1, 2}  # a fresh candidate with room every step
    assert 2 in tiers or 1 in tiers
    visited = np.array(history)
    assert len({tuple(np.round(v, 6)) for v in visited}) == len(visited)  # never the same targets twice
    policy.reset()
    fresh = TXLPolicy(_config(**SHIELD)).eval()
    fresh.load_state_dict(policy.state_dict())
    state = _scene(q, obstacles)
    assert torch.equal(_shielded(policy, state, logits), _shielded(fresh, state, logits))


def test_when_only_holding_still_keeps_the_margin_the_shield_moves_one_joint_out():
    """The rule's order, with the room given: only raising joint 2 keeps the margin (or holding still, which changes
    nothing). No top-3 command raises it, so the shield takes the most likely one-joint move that does; without
    the history it would hold still, and ask again next step."""
    torch.manual_seed(3)
    policy = TXLPolicy(_config(**SHIELD)).eval()
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    state = _scene(q, [(0.5, 0.0, 0.1, 0.05)])
    logits = torch.zeros(1, 6 * 11 + 2)
    logits[0, :66].view(6, 11)[:, 4:7] += 3.0  # every joint: hold or one bin either way
    logits[0, 11: 14] += 6.0  # joint 2: down, down, down
    logits[0, 11 + 7] += 4.0  # of the ways up, bin 7 is the most likely (4 against 3)
    _shielded(policy, state, logits)  # builds the shield's constants

    class Room(torch.nn.Module):
        def forward(self, nxt, centres, radii, transforms=None):  # (B, M, 6) next targets -> (B, M): raise joint 2,
            # or hold still
            d = nxt - torch.as_tensor(q, dtype=nxt.dtype)
            return torch.where((d[..., 1] > 1e-6) | (d.abs().amax(-1) < 1e-6), 1.0, -1.0)

    policy.collision_shield.capsules = Room()
    policy.reset()
    chosen = _shielded(policy, state, logits)[0]
    assert chosen[:6].tolist() == [5, 7, 5, 5, 5, 5]


def test_unstick_moves_a_policy_that_holds_still_and_is_off_by_default():
    """Far from every obstacle, a policy that asks to hold still: the shield lets it (the margin is kept), unless
    shield_unstick, which takes the most likely top-3 command that goes somewhere new, step after step."""
    torch.manual_seed(4)
    q0 = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    obstacles = [(0.2, 0.6, 0.3, 0.05)]
    logits = torch.randn(1, 6 * 11 + 2) * 0.1
    logits[0, :66].view(6, 11)[:, 5] += 4.0  # hold, every joint
    for unstick in (False, True):
        policy = TXLPolicy(_config(**SHIELD, shield_unstick=unstick)).eval()
        q, history = q0.copy(), []
        for _ in range(5):
            chosen = _shielded(policy, _scene(q, obstacles), logits)[0, :6]
            if not unstick:
                assert chosen.tolist() == [5] * 6
                continue
            lp = torch.log_softmax(logits[0, :66].view(6, 11), -1)
            top = [lp[j].topk(3).indices.tolist() for j in range(6)]
            seen = [*history, q]
            fresh = [c for c in itertools.product(*top)
                     if all(np.abs(q + np.array(DELTAS)[list(c)] - h).max() >= 1e-5 for h in seen)]
            want = max(fresh, key=lambda c: float(lp[torch.arange(6), torch.tensor(c)].sum()))
            assert chosen.tolist() == list(want)
            history.append(q.copy())
            q = q + np.array(DELTAS)[chosen.numpy()]
    assert TXLPolicy(_config(**SHIELD)).config.shield_unstick is False


def test_a_lane_reset_apart_acts_as_a_fresh_shield_and_the_others_go_on():
    """Two lanes (an actor's envs end their episodes apart), a policy that asks to hold still, shield_unstick: each
    lane chooses as a one-lane shield of its own. Lane 0 then starts a new episode where its first began: after
    reset_lanes it takes its first command again (a fresh history), which its old history would count as a revisit;
    lane 1 goes on with its history."""
    torch.manual_seed(4)
    logits = torch.randn(1, 6 * 11 + 2) * 0.1
    logits[0, :66].view(6, 11)[:, 5] += 4.0  # hold, every joint
    obstacles = [(0.2, 0.6, 0.3, 0.05)]  # far to the side: only the revisits decide
    both, one = (TXLPolicy(_config(**SHIELD, shield_unstick=True)).eval() for _ in range(2))
    alone = [TXLPolicy(_config(**SHIELD, shield_unstick=True)).eval() for _ in range(2)]
    q = [np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0]), np.array([0.5, 1.5, -0.6, 0.2, 0.7, 0.1])]
    first = None
    for _ in range(3):
        got = _shielded(both, torch.cat([_scene(x, obstacles) for x in q]), logits.expand(2, -1))
        for lane in range(2):
            assert got[lane].tolist() == _shielded(alone[lane], _scene(q[lane], obstacles), logits)[0].tolist()
        first = got[0, :6].clone() if first is None else first
        q = [x + np.array(DELTAS)[got[i, :6].numpy()] for i, x in enumerate(q)]
    q[0] = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    both.collision_shield.reset_lanes(torch.tensor([True, False]))
    alone[0].reset()
    got = _shielded(both, torch.cat([_scene(x, obstacles) for x in q]), logits.expand(2, -1))
    assert got[0, :6].tolist() == first.tolist()
    assert got[0].tolist() == _shielded(alone[0], _scene(q[0], obstacles), logits)[0].tolist()
    assert got[1].tolist() == _shielded(alone[1], _scene(q[1], obstacles), logits)[0].tolist()
    # without the reset, lane 0's history holds where its first command led: that command is a revisit now
    q_back = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    assert _shielded(one, _scene(q_back, obstacles), logits)[0, :6].tolist() == first.tolist()
    _shielded(one, _scene(q_back + np.array(DELTAS)[first.numpy()], obstacles), logits)
    assert _shielded(one, _scene(q_back, obstacles), logits)[0, :6].tolist() != first.tolist()


def test_a_command_past_a_joint_limit_counts_as_holding_still():
    """At joint 1's upper limit the env clips a command that turns it further to no move at all: with
    shield_unstick the shield sees that as holding still and takes a command that moves."""
    q = np.array([HIGH[0], 1.8, -0.9, 0.0, 0.9, 0.0])
    torch.manual_seed(5)
    logits = torch.randn(1, 6 * 11 + 2) * 0.1  # no ties
    logits[0, :66].view(6, 11)[:, 5] += 4.0  # hold, every joint ...
    logits[0, 10] += 8.0  # ... but joint 1 at its largest step up, past its limit
    policy = TXLPolicy(_config(**SHIELD, shield_unstick=True)).eval()
    state = _scene(q, [(0.2, 0.6, 0.3, 0.05)])  # far to the side: the margin is kept whatever is chosen
    greedy = argmax_commands(logits, policy.config.action_nvec)
    assert greedy[0, 0] == 10 and np.abs(_next(q, greedy[0, :6].numpy()) - q).max() < 1e-6  # a no-op
    chosen = _shielded(policy, state, logits)[0, :6].numpy()
    assert np.abs(_next(q, chosen) - q).max() > 1e-3
    lp = torch.log_softmax(logits[0, :66].view(6, 11), -1)
    fresh = [c for c in itertools.product(*[lp[j].topk(3).indices.tolist() for j in range(6)])
             if np.abs(_next(q, list(c)) - q).max() >= 1e-5]
    assert list(chosen) == list(max(fresh, key=lambda c: float(lp[torch.arange(6), torch.tensor(c)].sum())))


def test_shield_fresh_counts_a_turn_about_the_tcp_as_standing_still():
    """Joint 6 turns the gripper about the TCP's own axis: new joint targets, but the TCP stays where it is. With
    shield_fresh the shield takes a command that moves the TCP instead (without it, the turn passes)."""
    torch.manual_seed(6)
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    logits = torch.randn(1, 6 * 11 + 2) * 0.1
    logits[0, :66].view(6, 11)[:5, 5] += 4.0  # hold joints 1-5 ...
    logits[0, 5 * 11 + 7] += 4.0  # ... and turn joint 6
    state = _scene(q, [(0.2, 0.6, 0.3, 0.05)])  # far to the side: the margin is kept whatever is chosen
    greedy = argmax_commands(logits, TXLPolicy(_config(**SHIELD)).config.action_nvec)[0, :6]
    kin = TXLPolicy(_config(**SHIELD)).model.kin
    tcp = lambda bins: kin.tcp(torch.tensor(_next(q, bins), dtype=torch.float32))  # noqa: E731
    assert float((tcp(greedy.numpy()) - tcp(np.full(6, 5))).norm()) < 1e-6  # the turn leaves the TCP in place
    loose = TXLPolicy(_config(**SHIELD, shield_unstick=True)).eval()
    assert torch.equal(_shielded(loose, state, logits)[0, :6], greedy)
    strict = TXLPolicy(_config(**SHIELD, shield_unstick=True, shield_fresh=0.001)).eval()
    chosen = _shielded(strict, state, logits)[0, :6].numpy()
    assert float((tcp(chosen) - tcp(np.full(6, 5))).norm()) >= 0.001
    lp = torch.log_softmax(logits[0, :66].view(6, 11), -1)
    fresh = [c for c in itertools.product(*[lp[j].topk(3).indices.tolist() for j in range(6)])
             if float((tcp(list(c)) - tcp(np.full(6, 5))).norm()) >= 0.001]
    assert list(chosen) == list(max(fresh, key=lambda c: float(lp[torch.arange(6), torch.tensor(c)].sum())))


def test_shield_lanes_decide_as_one_lane_each():
    """A batch of a blocked lane and a free one: each gets the command it gets alone."""
    policy, q, logits, obstacles = _blocked(0.05, -0.02)
    blocked, free = _scene(q, obstacles), _scene(q, [(0.2, 0.6, 0.3, 0.05)])
    hold = logits.clone()
    hold[0, :66].view(6, 11)[:, 5] += 20.0  # the free lane asks to hold still (not a stall without unstick)
    both = _shielded(policy, torch.cat([blocked, free]), torch.cat([logits, hold]))
    policy.reset()
    one = _shielded(policy, blocked, logits)
    policy.reset()
    other = _shielded(policy, free, hold)
    assert torch.equal(both, torch.cat([one, other]))
    assert other[0, :6].tolist() == [5] * 6 and not torch.equal(one, argmax_commands(logits, [11] * 6 + [2]))


def test_select_action_goes_through_the_shield_only_when_it_is_on():
    torch.manual_seed(2)
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    on, off = TXLPolicy(_config(**SHIELD)).eval(), TXLPolicy(_config()).eval()
    off.load_state_dict(on.state_dict())
    state = _scene(q, [(0.55, 0.0, 0.12, 0.08)])
    a_off = off.select_action({"observation.state": state})
    a_on = on.select_action({"observation.state": state})
    on.reset()
    assert torch.equal(a_on, _shielded(on, state, on.actors[0].logits(state, None, on.config)))
    assert torch.equal(a_off, argmax_commands(off.actors[0].logits(state, None, off.config), off.config.action_nvec))


def test_bad_shield_configs_are_named():
    with pytest.raises(ConfigError, match="kinematics"):
        TXLPolicy(_config(kinematics=False, kin_arm="", state_range=[], kin_joint_index=[], set_inputs=[],
                          set_index=[], set_fields=[], **SHIELD))
    with pytest.raises(ConfigError, match="command_deltas"):
        TXLPolicy(_config(**{**SHIELD, "command_deltas": []}))
    with pytest.raises(ConfigError, match="shield_topk"):
        _config(**{**SHIELD, "shield_topk": 1})
    with pytest.raises(ConfigError, match="shield_margin"):
        _config(**{**SHIELD, "shield_margin": -0.01})
    with pytest.raises(ConfigError, match="shield_fresh"):
        _config(**{**SHIELD, "shield_fresh": -0.001})
    with pytest.raises(ConfigError, match="exceeds"):
        TXLPolicy(_config(**{**SHIELD, "shield_topk": 12}))


def test_a_trained_folder_acts_with_the_shield_from_the_command_line(path_planning_policy, tmp_path, capsys):
    """`--policy.shield=true` on a folder trained without it: the deltas come from its postprocessor when its
    config predates them; only acting fields may change."""
    from policies.txl.folder import load_policy_folder

    old = copy_folder(path_planning_policy, tmp_path / "old")
    cfg = json.loads((old / "config.json").read_text())
    assert cfg["command_deltas"] == pytest.approx(DELTAS)  # armdata pretrain fills them
    assert cfg["control_period"] == pytest.approx(0.1)  # and this: 1 / the dataset's fps (10)
    assert cfg["shield"] is True and cfg["shield_unstick"] is True  # the PathPlanning recipe acts with it
    for k in ("command_deltas", "mirror", "mirror_signs", "mirror_joint_signs"):  # as a folder saved before them
        cfg.pop(k)
    cfg["shield"] = cfg["shield_unstick"] = False
    (old / "config.json").write_text(json.dumps(cfg))
    policy, _, post = load_policy_folder(old)
    assert policy.config.command_deltas == []
    new = acting_config(policy.config, {"shield": True, "shield_margin": 0.02}, post)
    assert new.shield and new.shield_margin == 0.02 and new.command_deltas == pytest.approx(DELTAS)
    assert policy.config.shield is False  # a copy
    with pytest.raises(ConfigError, match="d_model"):
        acting_config(policy.config, {"d_model": 8}, post)

    from policies.txl.closed_loop import main as closed_loop_main

    for bad, named in (("--policy.d_model=8", "d_model"), ("--policy.shield_topk=1", "shield_topk")):
        with pytest.raises(SystemExit) as e:
            closed_loop_main([f"--policy={old}", "--episodes=1", bad])
        assert e.value.code == 2
        assert named in capsys.readouterr().err
    env_cfg = policy_env_config(old)
    seeds = held_out_seeds(2)
    res = evaluate_closed_loop(old, env_cfg, seeds, policy_overrides={"shield": True})
    assert len(res.episodes) == 2 and [e.seed for e in res.episodes] == seeds
