"""Contracts of the autoregressive action head (policy.action_head: autoregressive)."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import tiny_policy_config

from armdata.constants import OBS_STATE
from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.modeling_txl import argmax_commands, txl_cross_entropy

NVEC = [11] * 6 + [2]


def _policy(seed: int = 0, scramble: bool = True, **kw) -> TXLPolicy:
    """A tiny autoregressive policy; `scramble` gives W non-zero values (it starts at zero: factorised)."""
    torch.manual_seed(seed)
    p = TXLPolicy(tiny_policy_config(action_head="autoregressive", ar_dim=16, **kw)).eval()
    if scramble:
        with torch.no_grad():
            p.model.ar.out.normal_(0, 1.0)
    return p


def _offsets():
    return [sum(NVEC[:j]) for j in range(len(NVEC))]


def test_fresh_autoregressive_head_equals_the_factorised_model():
    """W starts at zero: the same initial weights give the factorised logits, whatever the conditioning bins."""
    torch.manual_seed(0)
    fact = TXLPolicy(tiny_policy_config()).eval()
    ar = _policy(scramble=False)
    ar.model.load_state_dict(fact.model.state_dict(), strict=False)
    x, a = torch.rand(2, 9, 7), torch.randint(0, 2, (2, 9, 7))
    with torch.no_grad():
        torch.testing.assert_close(ar.model(x, actions=a)[0], fact.model(x)[0], rtol=0, atol=0)


def test_each_dimension_depends_only_on_the_bins_before_it():
    p = _policy()
    x = torch.rand(3, 5, 7)
    a = torch.randint(0, 2, (3, 5, 7))
    with torch.no_grad():
        ref = p.model(x, actions=a)[0]
        for k in range(len(NVEC)):
            b = a.clone()
            b[..., k] = (b[..., k] + 1) % NVEC[k]
            out = p.model(x, actions=b)[0]
            for j, o in enumerate(_offsets()):
                changed = not torch.equal(out[..., o:o + NVEC[j]], ref[..., o:o + NVEC[j]])
                assert changed == (j > k), f"changing dimension {k} {'did not change' if j > k else 'changed'} {j}"


def test_greedy_logits_equal_the_teacher_forced_logits_of_the_greedy_command():
    p = _policy()
    x = torch.rand(4, 6, 7)
    with torch.no_grad():
        greedy = p.model(x)[0]
        a = argmax_commands(greedy, NVEC)
        torch.testing.assert_close(p.model(x, actions=a)[0], greedy, atol=1e-5, rtol=0)


@pytest.mark.parametrize("mem_len", [16, 0])
def test_select_action_step_by_step_matches_full_sequence_forward(mem_len):
    p = _policy(mem_len=mem_len)
    x = torch.rand(3, 12, 7)
    with torch.no_grad():
        full = p.model(x)[0] if mem_len else torch.cat([p.model(x[:, t:t + 1])[0] for t in range(12)], 1)
    p.reset()
    steps = torch.stack([p.step_logits(x[:, t]) for t in range(12)], 1)
    assert (steps - full).abs().max().item() < 1e-5
    p.reset()
    acts = torch.stack([p.select_action({OBS_STATE: x[:, t]}) for t in range(12)], 1)
    assert torch.equal(acts, argmax_commands(full, NVEC))


def test_folder_round_trip_keeps_the_head(tmp_path):
    p = _policy()
    p.save_pretrained(tmp_path / "ar")
    loaded = TXLPolicy.from_pretrained(tmp_path / "ar")
    assert loaded.config.action_head == "autoregressive" and loaded.config.ar_dim == 16
    x, a = torch.rand(2, 8, 7), torch.randint(0, 2, (2, 8, 7))
    with torch.no_grad():
        torch.testing.assert_close(loaded.model(x, actions=a)[0], p.model(x, actions=a)[0], rtol=0, atol=0)
        torch.testing.assert_close(loaded.model(x)[0], p.model(x)[0], rtol=0, atol=0)


def test_learns_a_dependency_between_joints_that_factorised_heads_cannot():
    """Joint 1's bin copies joint 0's, which is a coin flip the state does not show: a factorised model cannot do
    better than log 2 on joint 1; the autoregressive one learns the copy."""
    def train(head: str) -> float:
        torch.manual_seed(0)
        p = TXLPolicy(tiny_policy_config(action_head=head, ar_dim=16, mem_len=0, dropout=0.0))
        opt = torch.optim.Adam(p.parameters(), lr=1e-2)
        g = torch.Generator().manual_seed(1)
        for _ in range(150):
            x = torch.rand(8, 4, 7, generator=g)
            a = torch.full((8, 4, 7), 5)
            a[..., 0] = torch.randint(4, 6, (8, 4), generator=g)
            a[..., 1] = a[..., 0]
            a[..., 6] = 0
            logits, _ = p.model(x, actions=a)
            loss, per_head = txl_cross_entropy(logits, a, NVEC)
            opt.zero_grad()
            loss.backward()
            opt.step()
        return per_head[1].item()

    fact, ar = train("factorised"), train("autoregressive")
    assert fact > 0.6, fact  # ~log 2 = 0.69
    assert ar < 0.1, ar


def test_bad_action_head_is_named():
    with pytest.raises(ConfigError, match="policy.action_head"):
        tiny_policy_config(action_head="chain")
    with pytest.raises(ConfigError, match="policy.ar_dim"):
        tiny_policy_config(action_head="autoregressive", ar_dim=0)
