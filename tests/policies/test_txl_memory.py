"""Memory over long episodes: what DelayedReach needs, at a size a test can train.

Each synthetic episode shows a binary cue for its first 5 steps only; for its last 20 of 160 steps the first joint's
command is one bin for one cue and another bin for the other. Only a policy whose memory spans the episode can know
which: trained the way `recipes/pretrain_delayed_reach.yaml` trains (GTrXL gating, warm-up, gradient clipping,
segments of one episode in one lane with the memory carried between them), it learns the cue, the memoryless control
cannot, and the validation loss does not rise after it has fallen.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from policy_helpers import tiny_policy_config

from policies.txl.data import Episode
from policies.txl.modeling_txl import TXLPolicy
from policies.txl.train import run_epoch

T, GO = 160, 20  # steps per episode; steps at the end whose command depends on the cue


def _cue_episodes(n: int, seed: int) -> list[Episode]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        cue = i % 2  # balanced: a policy without memory can do no better than ln 2 on the cue-dependent steps
        s = np.zeros((T, 3), np.float32)
        s[:, 0] = 0.5
        s[:5, 0] = cue  # the cue, then gone from the observation
        s[T - GO:, 1] = 1.0  # the go signal
        s[:, 2] = rng.random(T)  # a distractor channel
        a = np.full((T, 7), 5, np.int64)  # hold
        a[:, 6] = 0
        a[T - GO:, 0] = 2 if cue else 8
        out.append(Episode(s, a, 0, i))
    rng.shuffle(out)
    return out


def _train(mem_len: int, epochs: int) -> list[dict]:
    torch.manual_seed(0)
    policy = TXLPolicy(tiny_policy_config(state_dim=3, mem_len=mem_len, gating="gru", dropout=0.0))
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    train, val = _cue_episodes(24, 0), _cue_episodes(8, 1)
    hist, steps = [], 0
    for epoch in range(epochs):
        tr = run_epoch(policy, train, lanes=8, seg_len=16, optimizer=optimizer, grad_clip=1.0, epoch=epoch,
                       warmup=20, step0=steps)
        steps += tr["steps"]
        va = run_epoch(policy, val, lanes=8, seg_len=16)
        hist.append({"train": tr["loss"], "val": va["loss"], "val_first_joint": va["per_head"][0]})
    return hist


@pytest.fixture(scope="module")
def with_memory() -> list[dict]:
    return _train(mem_len=256, epochs=9)  # 256 > 160: the cue's steps stay in every layer's memory


def test_memory_spanning_the_episode_learns_a_cue_140_steps_back_and_the_memoryless_control_cannot(with_memory):
    chance = GO / T * math.log(2)  # per-step mean over the episode of the cue-dependent steps' cross-entropy
    without = _train(mem_len=0, epochs=4)
    assert without[-1]["val_first_joint"] > 0.5 * chance  # it can only guess the cue
    assert with_memory[-1]["val_first_joint"] < 0.1 * chance
    assert with_memory[-1]["val_first_joint"] < 0.1 * without[-1]["val_first_joint"]


def test_validation_loss_on_long_episodes_does_not_rise_after_it_has_fallen(with_memory):
    vals = [h["val"] for h in with_memory]
    assert all(math.isfinite(v) for v in vals) and vals[-1] < 0.05 * vals[0]
    best = np.minimum.accumulate(vals)
    assert all(v <= 1.25 * b + 1e-3 for v, b in zip(vals, best)), vals  # no divergence once it has learned


def test_warm_up_raises_the_learning_rate_linearly_then_restores_it():
    policy = TXLPolicy(tiny_policy_config(state_dim=3, mem_len=8, dropout=0.0))
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-3)
    seen = []
    step = optimizer.step

    def spy(*a, **k):
        seen.append(optimizer.param_groups[0]["lr"])
        return step(*a, **k)

    optimizer.step = spy
    eps = _cue_episodes(2, 0)
    out = run_epoch(policy, eps, lanes=2, seg_len=50, optimizer=optimizer, warmup=10, step0=2)
    assert out["steps"] == 4 and np.allclose(seen, [3e-4, 4e-4, 5e-4, 6e-4])
    assert optimizer.param_groups[0]["lr"] == 1e-3
    seen.clear()
    run_epoch(policy, eps, lanes=2, seg_len=50, optimizer=optimizer, warmup=10, step0=10)
    assert np.allclose(seen, [1e-3] * 4)
