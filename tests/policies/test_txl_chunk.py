"""Action chunks (policy.chunk, ACT's temporal ensembling): the later heads' targets, their loss, the ensemble that
acts on them, and the contracts every policy keeps (one-step cache = full forward, folders round-trip)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from policy_helpers import RAW_NAMES, REPO, TINY_TRAINING, tiny_policy_config

from armdata.cli import main as armdata_main
from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.configuration_txl import ACTING_FIELDS
from policies.txl.data import Episode, iterate_segments
from policies.txl.heads import argmax_commands, head_log_probs
from policies.txl.losses import txl_cross_entropy

NVEC = [11] * 6 + [2]
C = sum(NVEC)


def _policy(chunk=4, seed=0, **kw):
    torch.manual_seed(seed)
    return TXLPolicy(tiny_policy_config(chunk=chunk, mem_len=0, **kw)).eval()


def _step_logits(p: TXLPolicy, states: torch.Tensor) -> torch.Tensor:
    """One acting step of the policy's network (its cached memory) -> logits (B, chunk * C)."""
    return p.actors[0].logits(states, None, p.config)


def test_segments_carry_each_steps_next_commands_across_segment_ends_and_none_past_the_episode():
    rng = np.random.default_rng(0)
    eps = [Episode(np.stack([np.full(n, i), np.arange(n)], 1).astype(np.float32), rng.integers(0, 11, (n, 7)), 0, i)
           for i, n in enumerate([11, 6])]  # state: (episode, step)
    seen = 0
    for batch in iterate_segments(eps, n_lanes=1, seg_len=4, ahead=3):
        later, ok = batch.ahead
        assert later.shape == (1, 4, 3, 7) and ok.shape == (1, 4, 3)
        for s in np.flatnonzero(batch.valid[0]):
            e, t = eps[int(batch.states[0, s, 0])], int(batch.states[0, s, 1])
            for i in range(3):
                assert ok[0, s, i] == (t + 1 + i < len(e))
                if ok[0, s, i]:
                    assert (later[0, s, i] == e.actions[t + 1 + i]).all()
            seen += 1
    assert seen == 17
    assert next(iterate_segments(eps, n_lanes=1, seg_len=4)).ahead is None  # only when asked for


def test_loss_is_the_current_commands_plus_the_weighted_mean_of_the_later_ones():
    p = _policy(chunk=3)
    B, T = 2, 5
    states, actions = torch.rand(B, T, 7), torch.randint(0, 2, (B, T, 7))
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[1, 3:] = False
    later = torch.randint(0, 2, (B, T, 2, 7))
    ok = torch.rand(B, T, 2) < 0.7
    loss, per_head, _ = p.forward_segment(states, actions, valid, None, ahead=(later, ok), ahead_weight=0.5)
    logits, _ = p.model(states)  # (B, T, 3C)
    now, now_heads = txl_cross_entropy(logits[..., :C], actions, NVEC, valid)
    keep = ok & valid[..., None]  # (B, T, 2): the later commands that exist, of real steps
    flat = logits[..., C:].reshape(B, T, 2, C)[keep]  # (n, C)
    ce = sum(torch.nn.functional.cross_entropy(flat[:, j * 11:(j + 1) * 11], later[keep][:, j]) for j in range(6))
    ce = ce + torch.nn.functional.cross_entropy(flat[:, 66:], later[keep][:, 6])
    torch.testing.assert_close(loss, now + 0.5 * ce)
    torch.testing.assert_close(per_head, now_heads)  # the reported loss: the current command's alone
    loss0, _, _ = p.forward_segment(states, actions, valid, None, ahead=(later, ok), ahead_weight=0.0)
    torch.testing.assert_close(loss0, now)
    evaluated, _, _ = p.forward_segment(states, actions, valid, None)  # eval mode (validation): the current CE
    torch.testing.assert_close(evaluated, now)
    p.train()  # training must have the later commands
    with pytest.raises(ValueError, match="next 2 commands"):
        p.forward_segment(states, actions, valid, None)


def test_lerobot_forward_takes_the_later_commands_from_the_same_sequence():
    p = _policy(chunk=3)
    states, actions = torch.rand(1, 6, 7), torch.randint(0, 2, (1, 6, 7))
    loss, info = p.forward({"observation.state": states, "action": actions})
    idx = torch.arange(6)[:, None] + torch.arange(1, 3)
    later, ok = actions[:, idx.clamp(max=5)], (idx < 6)[None]
    want, _, _ = p.forward_segment(states, actions, torch.ones(1, 6, dtype=torch.bool), None, ahead=(later, ok))
    torch.testing.assert_close(loss, want)


def test_acting_averages_what_the_last_chunk_steps_predicted_for_this_one():
    decay = 0.4
    p = _policy(chunk=3, chunk_decay=decay)
    xs = torch.rand(6, 2, 7)  # 6 steps, 2 lanes
    ref = _policy(chunk=3)  # the same weights
    probs = [head_log_probs(_step_logits(ref, x).view(2, 3, C), NVEC).exp() for x in xs]  # (2, 3, C) per step
    p.reset()
    for t, x in enumerate(xs):
        got = p.select_action({"observation.state": x})
        w = {a: np.exp(-decay * a) for a in range(3) if t - a >= 0}
        mix = sum(w[a] * probs[t - a][:, a] for a in w) / sum(w.values())  # (2, C)
        assert torch.equal(got, argmax_commands(mix, NVEC)), t
    p.reset()  # a new episode: only its own first step's prediction
    assert torch.equal(p.select_action({"observation.state": xs[0]}), argmax_commands(probs[0][:, 0], NVEC))
    p.config.chunk_ensemble = False  # an acting field: each step on its current head alone
    p.reset()
    for x in xs:
        assert torch.equal(p.select_action({"observation.state": x}), argmax_commands(_step_logits(ref, x)[:, :C], NVEC))
    assert {"chunk_ensemble", "chunk_decay"} <= set(ACTING_FIELDS)


def test_one_step_cache_equals_the_full_forward_and_folders_round_trip(tmp_path):
    torch.manual_seed(1)
    p = TXLPolicy(tiny_policy_config(chunk=4, mem_len=16)).eval()
    x = torch.rand(2, 12, 7)
    full, _ = p.model(x)
    assert full.shape == (2, 12, 4 * C)
    steps = torch.stack([_step_logits(p, x[:, t]) for t in range(12)], 1)
    torch.testing.assert_close(steps, full, atol=1e-5, rtol=0)
    p.save_pretrained(tmp_path / "chunk")
    q = TXLPolicy.from_pretrained(tmp_path / "chunk").eval()
    assert q.config.chunk == 4
    for pol in (p, q):
        pol.reset()
    for t in range(12):
        s = {"observation.state": x[:, t]}
        assert torch.equal(p.select_action(s), q.select_action(s))


@pytest.mark.parametrize("kw, match", [
    ({"chunk": 0}, "policy.chunk=0"),
    ({"chunk": 2.5}, "policy.chunk=2.5"),
    ({"chunk_ensemble": "yes"}, "policy.chunk_ensemble"),
    ({"chunk_decay": float("inf")}, "policy.chunk_decay"),
])
def test_bad_chunk_settings_are_named(kw, match):
    with pytest.raises(ConfigError, match=match):
        tiny_policy_config(**kw)


def test_pretrain_trains_a_chunk_policy_whose_folder_acts(synthetic_dataset, tmp_path, capsys):
    from policies.txl.folder import load_policy_folder

    out = tmp_path / "policy"
    args = ["pretrain", str(REPO / "recipes/pretrain_grasp.yaml"), f"--dataset={synthetic_dataset}", "--epochs=1",
            f"--output={out}", *TINY_TRAINING, "--policy.chunk=3", "--chunk_weight=0.5"]
    assert armdata_main(args) == 0
    (hist,) = json.loads((out / "training/history.json").read_text())
    assert math.isfinite(hist["train_loss"]) and math.isfinite(hist["val_loss"])
    policy, pre, post = load_policy_folder(out)
    assert policy.config.chunk == 3 and policy.model.head.out_features == 3 * sum(policy.config.action_nvec)
    policy.reset()
    pre.reset()
    raw = torch.zeros(1, len(RAW_NAMES))
    assert post(policy.select_action(pre({"observation.sensors": raw}))).shape == (1, 7)
    capsys.readouterr()
    assert armdata_main([*args[:-1], "--chunk_weight=-1"]) == 2
    assert "chunk_weight=-1.0 is invalid" in capsys.readouterr().err
