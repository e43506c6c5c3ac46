"""The pieces of the Q-learning, against hand-computed values: the Q-head's start (the prior's argmax), the
per-branch layout, the double-DQN n-step target, Huber TD, DQfD's margin, n-step returns with termination kept
apart from truncation, training seeds, exploration."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from armdata.eval.seeds import HELD_OUT_SEED
from policies.dqn.actors import Exploration, NStep, TrainingSeeds, run_seeds
from policies.dqn.discount import discounted_returns
from policies.dqn.losses import chosen_q, greedy_value, margin_loss, td_loss, td_target
from policies.dqn.modeling_dqn import QHead, branch_columns, branches, centred, greedy
from policies.txl.heads import argmax_commands

NVEC = [11] * 6 + [2]
C = sum(NVEC)


def test_the_q_head_starts_with_the_priors_argmax_in_every_branch():
    torch.manual_seed(0)
    head = QHead(32, NVEC, hidden=64, branch_hidden=16, tau=0.7, prior=True)
    x, prior = torch.randn(4096, 32), torch.randn(4096, C) * 3
    q = head(x, prior)
    assert q.shape == (4096, C)
    assert torch.equal(argmax_commands(q, NVEC), argmax_commands(prior, NVEC))
    # the dueling decomposition: each branch's mean over its bins is the shared state value
    qb, m = branches(q, NVEC, fill=0.0), branches(torch.ones(1, C), NVEC, fill=0.0)
    means = (qb * m).sum(-1) / m.sum(-1)  # (B, A)
    torch.testing.assert_close(means, means[:, :1].expand_as(means), rtol=0, atol=1e-5)


def test_without_a_prior_every_bin_starts_equal_and_learning_moves_the_greedy_bin():
    torch.manual_seed(0)
    head = QHead(8, NVEC, hidden=16, branch_hidden=8, tau=1.0, prior=False)
    x = torch.randn(5, 8)
    q = head(x)
    assert torch.equal(q, q[:, :1].expand_as(q))  # V alone
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    want = torch.full((5, 7), 3)
    want[:, -1] = 1
    for _ in range(50):
        loss = margin_loss(head(x), want, NVEC, 0.8).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.equal(argmax_commands(head(x), NVEC), want)


def test_branches_and_columns_are_the_heads_layout():
    x = torch.arange(C, dtype=torch.float32)[None]
    b = branches(x, NVEC)
    assert b.shape == (1, 7, 11)
    assert torch.equal(b[0, 2], torch.arange(22, 33, dtype=torch.float32))
    assert torch.equal(b[0, 6, :2], torch.tensor([66.0, 67.0])) and torch.isinf(b[0, 6, 2:]).all()
    assert torch.equal(b.flatten(1)[:, branch_columns(NVEC)], x)
    c = centred(branches(x, NVEC, 0.0), branches(torch.ones(1, C), NVEC, 0.0) > 0)
    assert float(c[0, 0].sum()) == pytest.approx(0.0, abs=1e-6) and float(c[0, 6, 0]) == -0.5


def _q(rows: list[list[float]]) -> torch.Tensor:
    """Q rows given per branch as lists, joints first (11 values) then the gripper (2)."""
    return torch.tensor([sum(r, []) for r in rows])


def test_double_dqn_target_values_the_online_pick_with_the_target_averaged_over_branches():
    target = torch.zeros(2, C)
    for d in range(6):
        target[:, d * 11 + 4] = 2.0 + d  # the target values the picked bin 4 at 2 + d ...
        target[:, d * 11 + 9] = 50.0  # ... whatever its own max
    target[:, 66 + 1] = 3.0
    pick = torch.tensor([[4] * 6 + [1]] * 2)
    value = (sum(2.0 + d for d in range(6)) + 3.0) / 7
    ret, disc = torch.tensor([1.0, 1.0]), torch.tensor([0.9, 0.0])  # the second terminated: no bootstrap
    y = td_target(target, pick, ret, disc, NVEC)
    torch.testing.assert_close(y, torch.tensor([1.0 + 0.9 * value, 1.0]))


def test_the_greedy_rule_keeps_the_pretrained_bin_unless_another_is_better_by_the_margin():
    q = torch.zeros(1, C)
    pretrained = torch.tensor([[5] * 6 + [0]])
    q[0, 0 * 11 + 7] = 0.5  # joint 1: bin 7 better by 0.5
    q[0, 1 * 11 + 2] = 1.5  # joint 2: bin 2 better by 1.5
    q[0, 66 + 1] = 2.0  # gripper: closing better by 2
    assert greedy(q, pretrained, NVEC, 1.0).tolist() == [[5, 2, 5, 5, 5, 5, 1]]
    assert greedy(q, pretrained, NVEC, 0.0).tolist() == [[7, 2, 5, 5, 5, 5, 1]]  # argmax; a tie keeps the pretrained
    assert greedy(q, None, NVEC, 1.0).tolist() == [[7, 2, 0, 0, 0, 0, 1]]  # no prior: argmax


def test_td_loss_is_huber_per_branch_and_chosen_q_gathers_each_branchs_bin():
    q = torch.arange(C, dtype=torch.float32)[None]
    a = torch.tensor([[0, 1, 2, 3, 4, 5, 1]])
    q_sa = chosen_q(q, a, NVEC)
    torch.testing.assert_close(q_sa, torch.tensor([[0.0, 12.0, 24.0, 36.0, 48.0, 60.0, 67.0]]))
    loss = td_loss(torch.tensor([[0.0, 0.5, 3.0]]), torch.tensor([0.0]), delta=1.0)
    torch.testing.assert_close(loss, torch.tensor([(0.0 + 0.125 + 2.5) / 3]))


def test_margin_loss_is_zero_only_when_the_demonstrated_bin_leads_by_the_margin():
    q = torch.zeros(1, C)
    a = torch.zeros(1, 7, dtype=torch.int64)
    assert float(margin_loss(q, a, NVEC, 0.8)) == pytest.approx(0.8)  # a tie costs the margin in every branch
    for d in range(6):
        q[0, d * 11] = 1.0
    q[0, 66] = 1.0
    assert float(margin_loss(q, a, NVEC, 0.8)) == pytest.approx(0.0)
    q[0, 66] = 0.5  # the gripper's demonstrated bin leads by 0.5 < 0.8
    assert float(margin_loss(q, a, NVEC, 0.8)) == pytest.approx(0.3 / 7)


def test_greedy_value_is_the_mean_of_the_branch_maxima():
    q = torch.zeros(1, C)
    q[0, 3], q[0, 66 + 1] = 7.0, 14.0
    assert float(greedy_value(q, NVEC)) == pytest.approx(21.0 / 7)


def _run_nstep(n, gamma, rewards, terminated):
    ns = NStep(n, gamma)
    for t, r in enumerate(rewards):
        ns.observe(np.array([float(t)]), None)
        ns.act(np.array([float(t)]), None, np.zeros(7, np.int64), r)
    final = np.array([float(len(rewards))])
    ns.end(terminated, None if terminated else final, None)
    return ns.take()


def test_nstep_returns_bootstrap_through_a_time_limit_and_not_through_a_termination():
    rewards, g = [1.0, 2.0, 3.0, 4.0], 0.5
    for terminated in (True, False):
        rows = _run_nstep(2, g, rewards, terminated)
        assert [float(r[0][0]) for r in rows] == [0, 1, 2, 3]  # every step, in order
        ret = [r[3] for r in rows]
        assert ret == pytest.approx([1 + g * 2, 2 + g * 3, 3 + g * 4, 4])
        nxt = [float(r[5][0]) for r in rows]
        disc = [r[4] for r in rows]
        assert nxt[:2] == [2.0, 3.0] and disc[:2] == pytest.approx([g ** 2, g ** 2])  # complete windows
        if terminated:  # the tail has nothing to bootstrap from
            assert disc[2:] == [0.0, 0.0]
        else:  # the state after the time limit still has a value: gamma^m of it
            assert nxt[2:] == [4.0, 4.0] and disc[2:] == pytest.approx([g ** 2, g])


def test_discounted_returns():
    np.testing.assert_allclose(discounted_returns([1.0, 0.0, 2.0], 0.5), [1.5, 1.0, 2.0])


def test_training_seeds_skip_the_recorded_ones_and_stay_below_the_held_out_range():
    seeds = TrainingSeeds(10, exclude=[10, 12, 13, 2_000_000])
    assert [seeds[i] for i in range(4)] == [11, 14, 15, 16]
    online, demo = run_seeds(3, exclude=[])
    a = {online[i] for i in range(5000)}
    b = {demo[i] for i in range(500)}
    assert not a & b and max(a | b) < HELD_OUT_SEED and len(a) == 5000
    with pytest.raises(ValueError, match="held-out range"):
        TrainingSeeds(HELD_OUT_SEED - 2)[5]


def test_nudges_move_joints_by_one_bin_within_range_and_uniform_is_a_separate_mode():
    rng = np.random.default_rng(0)
    greedy = np.array([[0, 10, 5, 5, 5, 5, 0]] * 2000)
    out = Exploration("nudge", eps=0.5)(greedy, NVEC, rng)
    diff = out - greedy
    assert set(np.unique(np.abs(diff[:, :6]))) == {0, 1}
    assert (out[:, :6] >= 0).all() and (out[:, :6] <= 10).all()
    assert 0.4 < (diff[:, 2] != 0).mean() < 0.6 and (diff[:, 6] == 0).all()  # no gripper flips by default
    assert np.array_equal(Exploration("nudge", eps=0.0)(greedy, NVEC, rng), greedy)
    uni = Exploration("uniform", eps=1.0)(greedy, NVEC, rng)
    assert len(np.unique(uni[:, 2])) == 11
