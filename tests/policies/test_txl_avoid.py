"""The collision losses of `armdata pretrain`: the unlikelihood of the joint bins that would collide
(`--avoid_weight`) and the shield's veto of the policy's own greedy command (`--veto_weight`, on the states of
`--veto_datasets` too): what counts as colliding, the terms, and that training with them runs end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from policy_helpers import REPO, TINY_TRAINING, tiny_policy_config
from test_txl_kinematics import NAMES, _config
from test_txl_shield import DELTAS, _room, _scene

from armdata.cli import main as armdata_main
from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.data import Episode, iterate_segments
from policies.txl.modeling_txl import argmax_commands, txl_cross_entropy
from policies.txl.train import PretrainConfig, run_epoch

CFG = dict(command_deltas=DELTAS, dropout=0.0)


def _policy(seed=0):
    torch.manual_seed(seed)
    return TXLPolicy(_config(**CFG)).eval()


def _near_scene():
    """A state with a sphere 4.5 cm below the TCP (the gripper a little closer), and a command that holds every
    joint."""
    policy = _policy()
    q = np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0])
    tcp = policy.model.kin(_scene(q, []))[0, -1].numpy()
    state = _scene(q, [(tcp[0], tcp[1], tcp[2] - 0.045 - 0.06, 0.06)])
    hold = torch.full((1, 7), 5, dtype=torch.long)
    hold[:, 6] = 0  # gripper open
    return policy, state, hold


def test_colliding_bins_are_the_single_joint_changes_that_break_the_margin_while_the_command_keeps_it():
    policy, state, hold = _near_scene()
    margin = 0.02
    got = policy.colliding_bins(state, hold, margin)  # (1, 6, 11)
    assert got.shape == (1, 6, 11)
    assert float(_room(policy, state, hold[:, :6])) >= margin
    for j in range(6):
        changed = hold[:, :6].repeat(11, 1)
        changed[:, j] = torch.arange(11)
        want = _room(policy, state, changed) < margin  # (11,)
        assert torch.equal(got[0, j], want), j
    assert 0 < int(got.sum()) < 66  # some bins lead into the sphere, most do not
    # a demonstrated command that itself breaks the margin is not told its neighbours collide
    assert not policy.colliding_bins(state, hold, margin=0.5).any()
    assert not policy.colliding_bins(_scene(np.array([0.0, 1.8, -0.9, 0.0, 0.9, 0.0]), []), hold, margin).any()


def test_avoid_loss_is_the_unlikelihood_of_the_avoided_bins_per_valid_step():
    policy = _policy()
    B, T = 2, 5
    states, actions = torch.rand(B, T, len(NAMES)), torch.randint(0, 2, (B, T, 7))
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 3:] = False
    avoid = torch.rand(B, T, 6, 11) < 0.1
    logits, _ = policy.model(states)
    p = torch.softmax(logits[..., :66].reshape(B, T, 6, 11), -1)
    want = -(torch.log(1 - p) * (avoid & valid[..., None, None])).sum() / valid.sum()
    torch.testing.assert_close(policy.avoid_loss(logits, avoid, valid), want)
    plain, heads, _ = policy.forward_segment(states, actions, valid, None)
    with_avoid, heads2, _ = policy.forward_segment(states, actions, valid, None, avoid=avoid, avoid_weight=2.0)
    torch.testing.assert_close(with_avoid, plain + 2.0 * want)
    torch.testing.assert_close(heads, heads2)  # the reported cross-entropy is unchanged
    off, _, _ = policy.forward_segment(states, actions, valid, None, avoid=avoid, avoid_weight=0.0)
    torch.testing.assert_close(off, plain)


def test_training_with_it_lowers_the_avoided_bins_probability_more_than_without():
    policy, state, hold = _near_scene()
    T = 16
    x = state.expand(T, -1).numpy().copy()
    actions = np.tile(hold.numpy(), (T, 1))
    avoid = policy.colliding_bins(torch.from_numpy(x), torch.from_numpy(actions), 0.02).numpy()
    assert avoid.any()

    def mass_after(weight):
        p = _policy()
        ep = Episode(x, actions, 0, 0, avoid=avoid)
        opt = torch.optim.SGD(p.parameters(), lr=0.05)
        for _ in range(5):
            run_epoch(p, [ep], lanes=1, seg_len=T, optimizer=opt, avoid_weight=weight)
        p.eval()
        with torch.no_grad():
            probs = torch.softmax(p.model(torch.from_numpy(x)[None])[0][0, :, :66].reshape(T, 6, 11), -1)
        return float(probs[torch.from_numpy(avoid)].mean())

    assert mass_after(5.0) < 0.5 * mass_after(0.0)


def test_segments_carry_the_avoided_bins_and_pad_them_false():
    rng = np.random.default_rng(0)
    eps = [Episode(np.zeros((n, 2), np.float32), rng.integers(0, 11, (n, 7)), 0, i, avoid=rng.random((n, 6, 11)) < .5)
           for i, n in enumerate([5, 3])]
    batches = list(iterate_segments(eps, n_lanes=1, seg_len=4))
    got = np.concatenate([b.avoid[0][b.valid[0]] for b in batches])
    assert np.array_equal(got, np.concatenate([e.avoid for e in eps]))
    assert not any(b.avoid[0][~b.valid[0]].any() for b in batches)
    eps_plain = [Episode(e.states, e.actions, 0, e.index) for e in eps]
    assert next(iterate_segments(eps_plain, n_lanes=1, seg_len=4)).avoid is None


def _veto_case(T=6):
    """Steps at the near scene whose logits push the TCP down (joints 2 and 3), into the sphere on some of them."""
    policy, state, _ = _near_scene()
    states = state.expand(T, -1)[None].clone()  # (1, T, D)
    logits = torch.randn(1, T, 68) * 0.1
    logits[0, :, 5:66:11] += 3.0  # hold every joint, likely enough that P(greedy) matters
    logits[0, ::2, 1 * 11] += 4.0  # but on even steps joints 2 and 3 at their largest negative step
    logits[0, ::2, 2 * 11] += 4.0
    return policy, states, logits


def test_veto_loss_is_the_cross_entropy_towards_the_shields_pick_where_the_greedy_command_breaks_the_margin():
    policy, states, logits = _veto_case()
    margin = 0.005
    greedy = argmax_commands(logits[0], policy.config.action_nvec)[:, :6]  # (T, 6)
    vetoed = _room(policy, states[0, :1], greedy) < margin  # (T,)
    assert vetoed.tolist() == [True, False] * 3  # the even steps' commands go into the sphere
    valid = torch.ones(1, 6, dtype=torch.bool)
    valid[0, -1] = False
    policy.config.shield_margin, policy.config.shield_unstick = margin, False
    want = torch.tensor(0.0)
    for t in range(6):
        if vetoed[t] and valid[0, t]:
            policy.reset()  # an episode's first step: the shield has no history
            pick = policy.shielded_commands(states[0, t:t + 1], logits[0, t:t + 1])[0, :6]
            changed = pick != greedy[t]
            assert changed.any()
            lp = torch.log_softmax(logits[0, t, :66].view(6, 11), -1)
            want = want - lp[torch.arange(6), pick][changed].sum()
    want = want / valid.sum()
    torch.testing.assert_close(policy.veto_loss(states, logits, valid, margin), want)


def test_training_with_the_veto_teaches_the_greedy_command_to_keep_the_margin():
    policy, states, logits = _veto_case(T=16)
    T = states.size(1)
    x, actions = states[0].numpy(), np.tile(np.array([5] * 6 + [0]), (T, 1))

    def greedy_room(p):
        with torch.no_grad():
            g = argmax_commands(p.model(torch.from_numpy(x)[None])[0][0], p.config.action_nvec)[:, :6]
        return _room(p, states[0, :1], g)

    with torch.no_grad():  # start from a policy whose greedy command goes into the sphere
        policy.model.head.bias[1 * 11] += 10.0
        policy.model.head.bias[2 * 11] += 10.0
    assert (greedy_room(policy) < 0.005).all()
    opt = torch.optim.Adam(policy.parameters(), lr=0.02)
    ep = Episode(x, actions, 0, 0, imitate=False)  # the veto alone: no command to imitate
    for _ in range(30):
        run_epoch(policy, [ep], lanes=1, seg_len=T, optimizer=opt, veto_weight=1.0, veto_margin=0.005)
    policy.eval()
    assert (greedy_room(policy) >= 0.005).all()


def test_steps_not_imitated_train_the_veto_alone_and_count_in_no_reported_loss():
    torch.manual_seed(0)
    policy = _policy()
    B, T = 2, 5
    states, actions = torch.rand(B, T, len(NAMES)), torch.randint(0, 2, (B, T, 7))
    valid = torch.ones(B, T, dtype=torch.bool)
    imitate = torch.tensor([[True] * T, [False] * T])
    logits, _ = policy.model(states)
    ce, heads = txl_cross_entropy(logits[..., :68], actions, policy.config.action_nvec, valid & imitate)
    loss, per_head, _ = policy.forward_segment(states, actions, valid, None, imitate=imitate)
    torch.testing.assert_close(loss, ce)
    torch.testing.assert_close(per_head, heads)
    veto = policy.veto_loss(states, logits, valid, 0.05)
    none, zeros, _ = policy.forward_segment(states, actions, valid, None, imitate=torch.zeros(B, T, dtype=torch.bool),
                                            veto_weight=2.0, veto_margin=0.05)
    torch.testing.assert_close(none, 2.0 * veto)
    assert not zeros.any()
    eps = [Episode(np.zeros((n, 2), np.float32), np.zeros((n, 7), np.int64), 0, i, imitate=i == 0)
           for i, n in enumerate([5, 3])]
    batch = next(iterate_segments(eps, n_lanes=2, seg_len=4))
    assert batch.imitate.tolist() == [[True] * 4, [False] * 3 + [False]]
    assert next(iterate_segments(eps[:1], n_lanes=1, seg_len=4)).imitate is None  # all imitated: no mask


@pytest.mark.parametrize("kw, words", [(dict(avoid_weight=-1.0), "avoid_weight"), (dict(avoid_margin=0.0), "avoid_margin"),
                                       (dict(avoid_margin=0.5), "<= 0.2 m"), (dict(veto_weight=-1), "veto_weight"),
                                       (dict(veto_margin=0.0), "0 < veto_margin"),
                                       (dict(veto_datasets=["y"]), "unless veto_weight > 0")])
def test_bad_values_are_named(kw, words):
    with pytest.raises(ConfigError, match=next(iter(kw))) as e:
        PretrainConfig(dataset=["x"], **kw)
    assert words in str(e.value)


def test_a_policy_without_the_arm_geometry_cannot_take_it():
    policy = TXLPolicy(tiny_policy_config(state_dim=len(NAMES)))
    with pytest.raises(ConfigError, match="collision loss .* needs policy.kinematics=true"):
        policy.colliding_bins(torch.rand(3, len(NAMES)), torch.zeros(3, 7, dtype=torch.long), 0.02)


def test_pretrain_with_the_collision_loss_end_to_end(path_planning_dataset, tmp_path, capsys):
    out = tmp_path / "policy"
    assert armdata_main(["pretrain", str(REPO / "recipes/pretrain_path_planning.yaml"),
                         f"--dataset={path_planning_dataset}", "--epochs=1", f"--output={out}", *TINY_TRAINING,
                         "--policy.set_dim=8", "--avoid_weight=1", "--avoid_margin=0.05"]) == 0
    assert "collision loss:" in capsys.readouterr().err
    saved = json.loads((out / "training" / "pretrain_config.json").read_text())
    assert saved["avoid_weight"] == 1 and saved["avoid_margin"] == 0.05
    out2 = tmp_path / "veto"  # the veto, on the same episodes again as states that are not imitated
    assert armdata_main(["pretrain", str(REPO / "recipes/pretrain_path_planning.yaml"),
                         f"--dataset={path_planning_dataset}", "--epochs=1", f"--output={out2}", *TINY_TRAINING,
                         "--policy.set_dim=8", "--veto_weight=1", f"--veto_datasets=[{path_planning_dataset}]"]) == 0
    assert "veto loss also on 3 episodes of 1 veto dataset(s)" in capsys.readouterr().err
    meta = json.loads((out2 / "training" / "dataset_meta.json").read_text())
    assert meta["datasets"] == [str(path_planning_dataset)] * 2  # its seeds are not held out either
