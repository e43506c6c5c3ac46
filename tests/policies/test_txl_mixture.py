"""policy.mixture: a mixture of factorised heads over the whole chunk. Its loss is the chunk's joint likelihood (a
factorised head's sum when the components agree), it learns a command that is one of two whole modes where one
factorised head can only spread each joint over both, it acts on the likeliest component, a one-head folder seeds
it, and its folders round-trip."""

from __future__ import annotations

import copy
import json
import math

import pytest
import torch
from policy_helpers import tiny_policy_config

from armdata.errors import ConfigError
from policies.txl import TXLPolicy
from policies.txl.train import grown_mixture

NVEC = [11] * 6 + [2]


def _policy(mixture=1, chunk=3, seed=0, **kw):
    torch.manual_seed(seed)
    return TXLPolicy(tiny_policy_config(chunk=chunk, mem_len=0, mixture=mixture, **kw)).eval()


def _step(p, states):
    """One acting step of the policy's network (its cached memory) -> the likeliest component's logits."""
    return p.actors[0].logits(states, None, p.config)


def _batch(seed=0, B=3, T=6, chunk=3):
    g = torch.Generator().manual_seed(seed)
    states = torch.rand(B, T, 7, generator=g)
    actions = torch.randint(0, 11, (B, T, 7), generator=g)
    actions[..., 6] = torch.randint(0, 2, (B, T), generator=g)
    later = torch.randint(0, 11, (B, T, chunk - 1, 7), generator=g)
    later[..., 6] = 0
    ok = torch.rand(B, T, chunk - 1, generator=g) > 0.3
    valid = torch.ones(B, T, dtype=torch.bool)
    valid[0, -2:] = False
    return states, actions, later, ok, valid


def test_config_checks_and_refusals_name_the_field():
    assert tiny_policy_config().mixture == 1
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ConfigError, match="policy.mixture"):
            tiny_policy_config(mixture=bad)


def test_identical_components_give_the_one_heads_likelihood_and_commands():
    one = _policy(mixture=1)
    mix = _policy(mixture=3, seed=1)
    mix.load_state_dict(grown_mixture(one.state_dict(), 3, noise=0.0))
    states, actions, later, ok, valid = _batch()
    lo, _ = one.model(states)
    lm, _ = mix.model(states)
    assert lm.shape[-1] == 3 * lo.shape[-1] + 3
    # validation (eval, no later commands): the current command's NLL, the factorised sum of per-head CE
    l1, h1 = one.loss(lo, actions, valid, None)
    l3, h3 = mix.loss(lm, actions, valid, None)
    assert torch.allclose(l1, l3, atol=1e-5) and torch.allclose(h1, h3, atol=1e-5)
    assert torch.allclose(h3.sum(), l3, atol=1e-5)
    # training: per step, the current command plus the mean over the later ones that exist
    mix.train()
    lt, _ = mix.loss(lm, actions, valid, (later, ok))
    logp = torch.log_softmax(lo.unflatten(-1, (3, 6 * 11 + 2))[..., :66].unflatten(-1, (6, 11)), -1)
    lg = torch.log_softmax(lo.unflatten(-1, (3, 68))[..., 66:], -1)
    def ll(b, t, k, cmd):  # log-likelihood of command cmd at chunk offset k of step (b, t), one head's model
        return sum(logp[b, t, k, j, cmd[j]] for j in range(6)) + lg[b, t, k, cmd[6]]

    want = []
    for b in range(3):
        for t in range(6):
            if not valid[b, t]:
                continue
            later_ll = [ll(b, t, k + 1, later[b, t, k]) for k in range(2) if ok[b, t, k]]
            want.append(-(ll(b, t, 0, actions[b, t]) + (sum(later_ll) / len(later_ll) if later_ll else 0.0)))
    assert torch.allclose(lt, torch.stack(want).mean(), atol=1e-4)
    # acting: the same logits step by step (the likeliest component is a copy)
    one.reset(), mix.reset()
    for _ in range(4):
        s = torch.rand(2, 7)
        assert torch.allclose(_step(one, s), _step(mix, s), atol=1e-6)


def test_the_mixture_learns_two_whole_modes_that_one_factorised_head_spreads():
    """Every joint moves together, up on a coin flip and down otherwise, whatever the state: one factorised head
    can do no better than log 2 per joint (6 log 2 per command); two components need only log 2 for the coin."""
    g = torch.Generator().manual_seed(0)
    B, T = 16, 8
    nll = {}
    for M in (1, 2):
        p = _policy(mixture=M, chunk=1, seed=0, dropout=0.0).train()
        opt = torch.optim.Adam(p.parameters(), lr=3e-3)
        for _ in range(300):
            states = torch.rand(B, T, 7, generator=g)
            up = torch.rand(B, T, 1, generator=g) > 0.5
            actions = torch.where(up, 8, 2).expand(B, T, 7).clone()
            actions[..., 6] = 0
            loss, _, _ = p.forward_segment(states, actions, torch.ones(B, T, dtype=torch.bool), None)
            opt.zero_grad()
            loss.backward()
            opt.step()
        p.eval()
        states = torch.rand(B, T, 7, generator=g)
        up = torch.rand(B, T, 1, generator=g) > 0.5
        actions = torch.where(up, 8, 2).expand(B, T, 7).clone()
        actions[..., 6] = 0
        logits, _ = p.model(states)
        nll[M] = p.loss(logits, actions, None, None)[0].item()
    assert nll[1] > 6 * math.log(2) - 0.05  # the factorised bound
    assert nll[2] < math.log(2) + 0.3  # near the coin's entropy
    # and it acts on one whole mode: all six joints up or all down, never a mix
    p.reset()
    cmd = p.select_action({"observation.state": torch.rand(32, 7, generator=g)})
    assert ((cmd[:, :6] == 8).all(1) | (cmd[:, :6] == 2).all(1)).all()


def test_a_mixture_folder_round_trips_and_a_one_head_folder_seeds_it(tmp_path):
    from policies.txl.train import init_weights

    mix = _policy(mixture=2)
    mix.save_pretrained(tmp_path / "mix")
    assert json.loads((tmp_path / "mix" / "config.json").read_text())["mixture"] == 2
    back = TXLPolicy.from_pretrained(tmp_path / "mix").eval()
    s = torch.rand(2, 7)
    mix.reset(), back.reset()
    assert torch.equal(_step(mix, s), _step(back, s))

    one = _policy(mixture=1, seed=3)
    one.save_pretrained(tmp_path / "one")
    grown = _policy(mixture=4, seed=5)
    init_weights(grown, tmp_path / "one")
    w, w1 = grown.model.head.weight.detach(), one.model.head.weight.detach()
    n = w1.size(0)
    assert w.shape == (4 * n + 4, w1.size(1))
    for k in range(4):  # each component near the head it was copied from, none equal to another
        assert torch.allclose(w[k * n:(k + 1) * n], w1, atol=0.5 * float(w1.std()))
    assert not torch.equal(w[:n], w[n:2 * n])
    assert torch.equal(w[4 * n:], torch.zeros(4, w.size(1)))
    # only one head grows into a mixture: other mixtures must match
    grown.save_pretrained(tmp_path / "four")
    cfg = copy.deepcopy(grown.config)
    cfg.mixture = 3
    with pytest.raises(ConfigError, match="mixture: folder 4, recipe 3"):
        init_weights(TXLPolicy(cfg), tmp_path / "four")
