"""Contracts of the Transformer-XL core: relative shift, recurrence, cached stepping, loss."""

from __future__ import annotations

import pytest
import torch
from policy_helpers import tiny_policy_config

from armdata.constants import OBS_STATE
from policies.txl import TXLPolicy
from policies.txl.heads import argmax_commands
from policies.txl.losses import txl_cross_entropy
from policies.txl.network import TXLMemory, rel_shift
from policies.txl.stepper import TXLStepper

GATINGS = ["residual", "gru"]


def _policy(seed: int = 0, **kw) -> TXLPolicy:
    torch.manual_seed(seed)
    return TXLPolicy(tiny_policy_config(**kw)).eval()


def _step_logits(p: TXLPolicy, states: torch.Tensor) -> torch.Tensor:
    """One acting step of the policy's network (its cached memory) -> logits."""
    return p.actors[0].logits(states, None, p.config)


def test_rel_shift_aligns_each_query_with_its_relative_distance():
    T, M = 5, 3
    K = T + M
    x = torch.randn(2, 3, T, K)  # row i: scores against distances K-1, ..., 0
    y = rel_shift(x)
    for i in range(T):
        for j in range(i + M + 1):  # the causal (unmasked) part
            distance = i + M - j
            torch.testing.assert_close(y[..., i, j], x[..., i, K - 1 - distance], rtol=0, atol=0)


@pytest.mark.parametrize("gating", GATINGS)
def test_select_action_step_by_step_matches_full_sequence_forward(gating):
    """Feeding an episode step by step (cached memory) gives the full-sequence forward's logits within 1e-5."""
    p = _policy(gating=gating, mem_len=64)
    x = torch.rand(3, 50, 7)  # 3 lanes, 50 steps <= mem_len
    with torch.no_grad():
        full, _ = p.model(x)
    p.reset()
    steps = torch.stack([_step_logits(p, x[:, t]) for t in range(x.size(1))], 1)
    assert (steps - full).abs().max().item() < 1e-5
    p.reset()  # reset clears the memory: the first steps again
    torch.testing.assert_close(_step_logits(p, x[:, 0]), full[:, 0], atol=1e-5, rtol=0)


@pytest.mark.parametrize("gating,mem_len", [(g, 6) for g in GATINGS] + [("residual", 0)])
def test_stepper_with_short_memory_matches_transformer_xl_recurrence(gating, mem_len):
    """mem_len < steps seen: the ring buffer holds exactly the memory the training forward carries (mem_len 0:
    none, every step is decided from its own input alone)."""
    p = _policy(gating=gating, mem_len=mem_len)
    x = torch.rand(2, 25, 7)
    mem = TXLMemory.empty(p.config, 2)
    stepper = TXLStepper(p.model, batch_size=2)
    with torch.no_grad():
        for t in range(x.size(1)):
            ref, mem = p.model(x[:, t:t + 1], mem)
            torch.testing.assert_close(stepper.step(x[:, t]), ref[:, 0], atol=1e-5, rtol=0)
            assert mem.length <= mem_len
    if mem_len == 0:  # no memory: a step's logits do not depend on what came before, in a segment either
        fresh, _ = p.model(x[:, -1:], TXLMemory.empty(p.config, 2))
        torch.testing.assert_close(stepper.step(x[:, -1]), fresh[:, 0], atol=1e-5, rtol=0)
        with torch.no_grad():
            seg, _ = p.model(x, TXLMemory.empty(p.config, 2))
            alone = torch.cat([p.model(x[:, t:t + 1])[0] for t in range(x.size(1))], 1)
        torch.testing.assert_close(seg, alone, atol=1e-5, rtol=0)


def test_stepper_with_a_full_window_matches_the_full_forward():
    p = _policy(mem_len=32)
    x = torch.rand(1, 40, 7)
    with torch.no_grad():
        full, _ = p.model(x[:, :33])
        st = TXLStepper(p.model, 1)
        out = torch.stack([st.step(x[:, t]) for t in range(33)], 1)
    assert (out - full).abs().max().item() < 1e-5


def test_segments_with_memory_equal_one_forward_over_the_episode():
    p = _policy(mem_len=40)
    x = torch.rand(2, 36, 7)
    with torch.no_grad():
        full, _ = p.model(x)
        mem = TXLMemory.empty(p.config, 2)
        parts = []
        for s in range(0, 36, 12):
            out, mem = p.model(x[:, s:s + 12], mem)
            parts.append(out)
    torch.testing.assert_close(torch.cat(parts, 1), full, atol=1e-5, rtol=0)


def test_reset_lane_forgets_the_previous_episode_and_padding_never_enters_memory():
    p = _policy(mem_len=20)
    a, b = torch.rand(1, 10, 7), torch.rand(1, 10, 7)
    with torch.no_grad():
        alone, _ = p.model(b)
        # lane 0 plays `a` (padded after 6 steps), then is reset and plays `b`; lane 1 plays `b` from scratch
        mem = TXLMemory.empty(p.config, 2)
        valid = torch.ones(2, 10, dtype=torch.bool)
        valid[0, 6:] = False
        _, mem = p.model(torch.cat([a, b]), mem, valid)
        mem.reset_lanes(torch.tensor([True, False]))
        out, _ = p.model(torch.cat([b, b]), mem)
    torch.testing.assert_close(out[0], alone[0], atol=1e-5, rtol=0)
    assert not torch.allclose(out[1], alone[0], atol=1e-3)  # lane 1 did see its memory


def test_memory_is_stop_gradient():
    p = _policy(mem_len=8).train()
    x = torch.rand(2, 8, 7, requires_grad=True)
    mem = TXLMemory.empty(p.config, 2)
    _, mem = p.model(x, mem)
    assert all(not m.requires_grad for m in mem.hids)
    out, _ = p.model(torch.rand(2, 8, 7), mem)
    out.sum().backward()
    assert x.grad is None  # no gradient reaches the previous segment's inputs


def test_gru_gate_starts_close_to_identity():
    """GTrXL's b_g = 2 makes z ~ 0.12: each layer starts near the identity map (a near-Markovian policy)."""
    p = _policy(gating="gru")
    gate = p.model.layers[0].gate1
    x, y = torch.randn(4, 32), torch.randn(4, 32)
    z = torch.sigmoid(gate.w(y).chunk(3, -1)[1] + gate.u(x).chunk(2, -1)[1] - gate.bg)
    assert z.mean().item() < 0.25


def test_cross_entropy_is_the_sum_over_heads_of_the_mean_nll_over_valid_steps():
    nvec = [3, 3, 2]
    logits = torch.randn(2, 4, sum(nvec))
    target = torch.stack([torch.randint(0, k, (2, 4)) for k in nvec], -1)
    valid = torch.tensor([[1, 1, 1, 0], [1, 1, 0, 0]], dtype=torch.bool)
    loss, per_head = txl_cross_entropy(logits, target, nvec, valid)
    ref, off = [], 0
    for h, k in enumerate(nvec):
        lp = torch.log_softmax(logits[..., off:off + k], -1)
        nll = -lp.gather(-1, target[..., h:h + 1])[..., 0]
        ref.append(nll[valid].mean())
        off += k
    torch.testing.assert_close(per_head, torch.stack(ref))
    torch.testing.assert_close(loss, torch.stack(ref).sum())
    with pytest.raises(ValueError, match="nvec"):
        txl_cross_entropy(logits, target, [3, 3, 3], valid)


def test_select_action_returns_int64_bins_in_range_and_argmax_matches_logits():
    p = _policy()
    x = torch.rand(4, 7)
    a = p.select_action({OBS_STATE: x})
    assert a.dtype == torch.int64 and a.shape == (4, 7)
    assert (a[:, :6] < 11).all() and (a[:, 6] < 2).all() and (a >= 0).all()
    p.reset()
    logits = _step_logits(p, x)
    torch.testing.assert_close(argmax_commands(logits, p.config.action_nvec), a)
    with pytest.raises(ValueError, match="one observation per lane"):
        p.select_action({OBS_STATE: torch.rand(2, 3, 7)})


def test_reset_rebuilds_cached_weights_after_training():
    p = _policy()
    x = torch.rand(1, 7)
    before = _step_logits(p, x)
    with torch.no_grad():
        p.model.head.bias.add_(1.0)  # an in-place weight change, as an optimizer step makes
    p.reset()
    after = _step_logits(p, x)
    torch.testing.assert_close(after, before + 1.0, atol=1e-5, rtol=0)


def test_lerobot_forward_returns_loss_and_logging_dict():
    p = _policy().train()
    batch = {OBS_STATE: torch.rand(3, 7), "action": torch.zeros(3, 7, dtype=torch.int64)}
    loss, info = p.forward(batch)
    loss.backward()
    assert loss.dim() == 0 and isinstance(info["ce"], float) and len([k for k in info if k.startswith("ce_")]) == 7


def test_bad_config_values_name_the_field():
    from armdata.errors import ConfigError

    for kw, field in [({"gating": "lstm"}, "policy.gating"), ({"mem_len": -1}, "policy.mem_len"),
                      ({"dropout": 1.5}, "policy.dropout"), ({"action_nvec": [11, 1]}, "policy.action_nvec")]:
        with pytest.raises(ConfigError, match=field):
            tiny_policy_config(**kw)
