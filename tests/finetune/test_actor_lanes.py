"""An actor steps all its lanes through the trunk at once, each lane's episodes ending on their own: every lane must
get what a prior of its own, reset at its episode starts, would give it (features, prior, command), and a look at
a final state (`peek`) must leave no trace."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from finetune_helpers import REPO

from policies.dqn.actors import ActorSpec, Worker
from policies.dqn.prior import PretrainedPrior
from policies.txl.modeling_txl import TXLPolicy

RESETS = ({0}, {0, 13}, {0, 7, 29})  # per lane, the steps its episodes start at
STEPS = 40


def _check_lanes_match(folder) -> None:
    policy = TXLPolicy.from_pretrained(str(folder))
    policy.eval()
    cfg = policy.config
    gen = torch.Generator().manual_seed(0)
    states = torch.rand(STEPS, len(RESETS), cfg.state_dim, generator=gen)
    together = PretrainedPrior(policy.model)
    alone = [PretrainedPrior(policy.model) for _ in RESETS]
    nudged = 0
    for t in range(STEPS):
        fresh = torch.tensor([t in r for r in RESETS])
        if t > 0 and fresh.any():
            together.reset_lanes(fresh)
        for b in np.flatnonzero(fresh.numpy()):
            alone[b].reset()
        if t == 20:  # a look at other states in between changes nothing after it
            together.peek(torch.rand(len(RESETS), states.size(-1), generator=gen), cfg)
        peeked = together.peek(states[t], cfg)
        h, prior, proposal = together(states[t], cfg)
        for x, y in zip(peeked, (h, prior, proposal)):
            assert torch.equal(x, y)
        sent = proposal.clone()
        if t % 5 == 4:  # another command than the proposal: the decoder's residual restarts for that joint
            sent[:, 0] = (sent[:, 0] + 1) % cfg.action_nvec[0]
            nudged += 1
        together.carry(sent)
        for b in range(len(RESETS)):
            hb, pb, qb = alone[b](states[t, b:b + 1], cfg)
            torch.testing.assert_close(h[b], hb[0], atol=1e-5, rtol=0)
            torch.testing.assert_close(prior[b], pb[0], atol=1e-4, rtol=0)
            assert torch.equal(proposal[b], qb[0]), f"lane {b}, step {t}"
            alone[b].carry(sent[b:b + 1])
    assert nudged


def test_lanes_stepping_together_act_as_lanes_with_a_prior_each(tiny_policy):
    _check_lanes_match(tiny_policy)  # a 16-step memory: the window wraps within an episode


@pytest.mark.parametrize("name", ["path_planning", "delayed_reach"])
def test_lanes_together_match_with_the_mirror_view_and_a_long_memory(name):
    _check_lanes_match(REPO / "pretrained" / name)  # mirror view and chunks; GTrXL with a 1024-step window


def test_a_worker_runs_expert_demonstrations_and_q_rounds_with_lanes_side_by_side(tiny_policy, tmp_path):
    from policies.dqn.actors import Exploration
    from policies.dqn.folder import grow_from_txl, save_folder
    from policies.dqn.train import Setup, parse

    cfg = parse(str(REPO / "recipes/finetune_grasp.yaml"), [f"--policy={tiny_policy}", "--lanes=3"])
    setup = Setup.of(cfg)
    save_folder(tmp_path / "q", *grow_from_txl(str(tiny_policy)))
    worker = Worker(ActorSpec(policy_dir=str(tmp_path / "q"), env=setup.env, gamma=cfg.gamma, n_step=cfg.n_step,
                              lanes=3, seed=0), 0, 1)
    try:
        demos = worker.demos(2)
        assert len(demos.episodes) == 6 and all(e.demo for e in demos.episodes)
        assert sorted(e.seed for e in demos.episodes) == sorted({e.seed for e in demos.episodes})
        assert demos.demo_steps == sum(e.steps for e in demos.episodes)
        rnd = worker.collect(None, Exploration("nudge", 0.0), 150)
        assert rnd.steps == 3 * 150 and rnd.episodes  # every lane stepped each time; episodes ended apart
        assert rnd.agree[0] == rnd.agree[1]  # no exploration: the greedy command is the pretrained one
    finally:
        worker.close()
