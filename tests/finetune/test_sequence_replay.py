"""A Q-policy that trains its own Transformer-XL (init=scratch) replays whole episodes: the n-step returns of a
trace are the actors' (`NStep`), a sampled sequence stays inside one episode with its burn-in and bootstrap
states, the learner's recompute over a sequence from its episode's start gives the Q-values acting computed step by
step, new trunk weights keep the lanes' memory, and a scratch run's trunk learns while a pretrained one's does not."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from finetune_helpers import GRASP_RECIPE, REPO, TINY_RUN

from armdata.cli import main
from armdata.errors import ConfigError
from policies.dqn.actors import NStep
from policies.dqn.folder import grow_from_txl, load_folder
from policies.dqn.prior import PretrainedPrior
from policies.dqn.sequences import EpisodeReplay, SequenceSampler, Trace, TrunkQ, check_window, returns


def _trace(T: int, truncated: bool, episode: int = 0, demo: bool = False, seed: int = 0) -> Trace:
    """States (T + 1, 3): [episode, step, noise]; rewards random."""
    rng = np.random.default_rng(seed)
    states = np.stack([np.full(T + 1, episode), np.arange(T + 1), rng.random(T + 1)], -1).astype(np.float32)
    return Trace(states=states, actions=rng.integers(0, 5, (T, 2)), rewards=rng.normal(size=T).astype(np.float32),
                 truncated=truncated, demo=demo)


@pytest.mark.parametrize("truncated", [False, True])
def test_a_traces_nstep_returns_are_the_actors(truncated):
    n, gamma = 4, 0.9
    tr = returns(_trace(13, truncated), n, gamma)
    ns = NStep(n, gamma)
    for t in range(13):
        ns.observe(tr.states[t], None)
        ns.act(tr.states[t], None, tr.actions[t], float(tr.rewards[t]))
    ns.end(not truncated, tr.states[13] if truncated else None, None)
    rows = ns.take()
    assert len(rows) == 13
    for t, (x, _, command, ret, disc, x_next, _) in enumerate(rows):
        assert np.array_equal(x, tr.states[t]) and np.array_equal(command, tr.actions[t])
        assert ret == pytest.approx(tr.ret[t], abs=1e-5) and disc == pytest.approx(tr.disc[t], abs=1e-6)
        if disc > 0:  # the bootstrap state is the one NStep bootstraps from
            assert np.array_equal(x_next, tr.states[t + tr.ahead[t]])
    assert (tr.disc[-4:] == 0).all() != truncated  # a termination never bootstraps, a time limit does


def test_sequences_stay_inside_one_episode_with_their_burn_in_and_bootstrap_states():
    n, burn_in, seq_len = 3, 5, 4
    online = EpisodeReplay(capacity=35, n_step=n, gamma=0.9)
    online.add([_trace(T, trunc, episode=e, seed=e) for e, (T, trunc) in enumerate([(9, True), (2, False),
                                                                                     (17, False), (12, True)])])
    assert len(online) == 31 and [int(e.states[0, 0]) for e in online.episodes] == [1, 2, 3]  # the oldest dropped
    demos = EpisodeReplay(capacity=100, n_step=n, gamma=0.9)
    demos.add([_trace(6, False, episode=9, demo=True)])
    sampler = SequenceSampler(online, demos, batch_size=16, demo_ratio=0.25, seq_len=seq_len, burn_in=burn_in,
                              seed=0)
    firsts = set()
    for _ in range(50):
        b = sampler.sample()
        S, L, _ = b.states.shape
        assert (S, L) == (4, burn_in + seq_len + n)
        flat = b.states.flatten(0, 1)
        for i in range(S):
            row = b.states[i]
            real = int((row[:, 1] > 0).sum() + (row[0, 1] == 0))  # steps held (step 0 included), then zeros
            ep, steps = row[:real, 0], row[:real, 1]
            assert (ep == ep[0]).all() and torch.equal(steps, steps[0] + torch.arange(real, dtype=steps.dtype))
            learn = torch.nonzero(b.learn[i]).flatten()
            assert 1 <= len(learn) <= seq_len and torch.equal(learn, learn[0] + torch.arange(len(learn)))
            assert learn[0] == burn_in or steps[0] == 0  # a full burn-in, or from the episode's start
            firsts.add(int(steps[learn[0]]))
        # each learning step's bootstrap index points at the state `ahead` steps on, in the same row
        learn_rows = torch.nonzero(b.learn)
        step_of = flat[:, 1]
        assert torch.equal(b.boot // L, learn_rows[:, 0])
        assert (step_of[b.boot] > b.states[learn_rows[:, 0], learn_rows[:, 1], 1]).all()
        assert b.demo.sum() == (b.states[-1, :, 0] == 9)[b.learn[-1]].sum() > 0  # one of 4 sequences: a demo
    assert {0, 1, 2, 10} <= firsts  # starts spread over the episodes


def test_the_learner_recomputes_what_acting_computed_from_an_episodes_start():
    policy, _, _ = grow_from_txl(REPO / "pretrained" / "grasp", "scratch", seed=3)
    cfg = policy.config
    assert cfg.gating == "gru" and not cfg.q_prior and cfg.dropout == 0
    states = torch.rand(30, 2, cfg.state_dim, generator=torch.Generator().manual_seed(0))
    prior = PretrainedPrior(policy.model, with_prior=False)
    acted = []
    for t in range(30):
        h, _, _ = prior(states[t], cfg)
        acted.append(policy.q(h))
    acted = torch.stack(acted, 1)  # (2, 30, C)
    with torch.no_grad():
        learnt = TrunkQ(policy)(states.transpose(0, 1))  # (2, 30, C)
    torch.testing.assert_close(learnt, acted, atol=2e-4, rtol=1e-4)


def test_new_trunk_weights_keep_the_lanes_memory():
    policy, _, _ = grow_from_txl(REPO / "pretrained" / "grasp", "scratch", seed=1)
    cfg = policy.config
    states = torch.rand(12, 2, cfg.state_dim, generator=torch.Generator().manual_seed(1))
    a, b = PretrainedPrior(policy.model, False), PretrainedPrior(policy.model, False)
    for t in range(12):
        if t == 6:
            b.reload()  # the same weights: the memory carries over exactly
            assert b.stepper.t == a.stepper.t == 6
        assert torch.equal(a(states[t], cfg)[0], b(states[t], cfg)[0])
    with torch.no_grad():
        policy.model.layers[0].ff.fc1.weight.mul_(1.5)
    b.reload()
    assert not torch.equal(a(states[0], cfg)[0], b(states[0], cfg)[0])  # new weights act at once


def test_a_sequence_longer_than_the_trunks_window_is_refused_naming_the_fields(tiny_policy, tmp_path, capsys):
    assert check_window(0, 32, 16, 10) == 0  # memoryless: no burn-in
    assert check_window(256, 32, 16, 10) == 32
    with pytest.raises(ConfigError, match="exceeds its window of mem_len"):
        check_window(16, 32, 16, 10)
    assert main(["finetune", str(GRASP_RECIPE), f"--policy={tiny_policy}", f"--output={tmp_path / 'x'}",
                 *TINY_RUN, "--init=scratch", "--explore=uniform", "--eps_start=1.0", "--burn_in=32"]) == 2
    assert "burn_in=32, seq_len=16, n_step=3 are invalid for this trunk" in capsys.readouterr().err


def _updates(out) -> int:
    import json

    return json.loads((out / "training" / "history.json").read_text())[-1]["updates"]


def test_a_scratch_run_trains_its_trunk_and_a_pretrained_run_leaves_it(tiny_policy, tmp_path):
    # (whole episodes reach the sequence replay as they end: 320 steps on 2 lanes end at least one each)
    for init, extra in (("scratch", ["--explore=uniform", "--eps_start=1.0", "--burn_in=4", "--seq_len=8"]),
                        ("pretrained", [])):
        out = tmp_path / init
        assert main(["finetune", str(GRASP_RECIPE), f"--policy={tiny_policy}", f"--output={out}", *TINY_RUN,
                     f"--init={init}", "--env_steps=320", "--eval_every=320", *extra]) == 0
        assert _updates(out) > 0
        start, _, _ = grow_from_txl(tiny_policy, init, seed=0)
        tuned, _, _ = load_folder(out)
        moved = [k for k, v in tuned.model.state_dict().items() if not torch.equal(v, start.model.state_dict()[k])]
        if init == "scratch":
            assert any(k.startswith("layers.") for k in moved) and tuned.config.gating == "gru"
        else:
            assert moved == []


def test_a_worker_sends_whole_episodes_and_acts_with_the_trunk_weights_it_is_sent(tiny_policy, tmp_path):
    from policies.dqn.actors import ActorSpec, Exploration, Worker
    from policies.dqn.folder import save_folder
    from policies.dqn.train import Setup, parse

    cfg = parse(str(GRASP_RECIPE), [f"--policy={tiny_policy}", "--init=scratch", "--explore=uniform",
                                    "--eps_start=1.0"])
    setup = Setup.of(cfg)
    policy, pre, post = grow_from_txl(tiny_policy, "scratch", seed=0)
    save_folder(tmp_path / "q", policy, pre, post)
    worker = Worker(ActorSpec(policy_dir=str(tmp_path / "q"), env=setup.env, gamma=cfg.gamma, n_step=cfg.n_step,
                              lanes=2, seed=0, episodes=True), 0, 1)
    try:
        rnd = worker.collect(None, Exploration("uniform", 1.0), 130)  # Grasp's 120-step limit: each lane ends one
        assert rnd.traces and not rnd.rows  # whole episodes, no n-step rows
        for tr, ep in zip(rnd.traces, [e for e in rnd.episodes if not e.demo]):
            assert len(tr) == ep.steps and tr.states.shape == (ep.steps + 1, policy.config.state_dim)
            assert tr.actions.shape == (ep.steps, len(policy.config.action_nvec)) and tr.truncated == ep.truncated
            assert float(tr.rewards.sum()) == pytest.approx(ep.ret, abs=1e-4)
        with torch.no_grad():
            policy.model.inp.weight.mul_(2.0)
        t = worker.prior.stepper.t
        worker.collect({"q": policy.q.state_dict(), "model": policy.model.state_dict()}, Exploration("uniform", 1.0),
                       1)
        assert torch.equal(worker.prior.stepper.w_inp, policy.model.inp.weight.t())  # acts with the new weights
        assert worker.prior.stepper.t == t + 1  # ... keeping the lanes' memory
    finally:
        worker.close()


def test_a_resumed_scratch_run_goes_on_from_its_checkpoints_trunk(tiny_policy, tmp_path):
    out = tmp_path / "scratch"
    args = ["finetune", str(GRASP_RECIPE), f"--policy={tiny_policy}", f"--output={out}", *TINY_RUN, "--init=scratch",
            "--explore=uniform", "--eps_start=1.0", "--burn_in=4", "--seq_len=8", "--env_steps=320",
            "--eval_every=320"]
    assert main(args) == 0 and _updates(out) > 0
    ckpt, _, _ = load_folder(out / "checkpoints" / "step_000000320" / "pretrained_model")
    assert main([*args, "--resume=true"]) == 0  # nothing left to do: the folder is the checkpoint's policy again
    resumed, _, _ = load_folder(out)
    start, _, _ = grow_from_txl(tiny_policy, "scratch", seed=0)
    for k, v in resumed.model.state_dict().items():
        assert torch.equal(v, ckpt.model.state_dict()[k]), k
    assert any(not torch.equal(v, start.model.state_dict()[k]) for k, v in resumed.model.state_dict().items())
