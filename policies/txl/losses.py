"""Pretraining losses: cross-entropy on the discretised joint commands (paper formula 17), with action chunks
and the mixture head. Pure functions: every input is an argument, nothing is read from a policy.

Shapes: B lanes, T steps, A = len(nvec) action dimensions, C = sum(nvec) logits per command, n = chunk - 1 later
commands per step, M mixture components.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from policies.txl.heads import equal_heads, head_log_probs, head_offsets, mixture_parts


def txl_cross_entropy(logits: Tensor, target: Tensor, nvec: list[int], valid: Tensor | None = None
                      ) -> tuple[Tensor, Tensor]:
    """Formula 17 per action dimension: loss = sum over dimensions of the mean CE over valid steps (the negative
    log-likelihood of the whole command under the factorised model).

    logits (B, T, C) with C = sum(nvec); target (B, T, A) int64 class per head; valid (B, T) bool or None.
    Returns (loss scalar, per-head mean CE (A,), detached).
    """
    C, A = logits.size(-1), target.size(-1)
    if C != sum(nvec) or A != len(nvec):
        raise ValueError(f"logits have {C} classes and targets {A} heads, but nvec {nvec} needs "
                         f"{sum(nvec)} and {len(nvec)}")
    flat, tgt = logits.reshape(-1, C), target.reshape(-1, A)
    if valid is not None:
        keep = valid.reshape(-1)
        flat, tgt = flat[keep], tgt[keep]
    N = flat.size(0)
    if N == 0:
        raise ValueError("txl_cross_entropy: no valid steps in the batch")
    # equal-sized leading heads (the joints) in one call, the rest (the gripper) one by one: ce (N, A)
    k0, n_eq = equal_heads(nvec)
    ce = [F.cross_entropy(flat[:, :n_eq * k0].reshape(N, n_eq, k0).transpose(1, 2), tgt[:, :n_eq],
                          reduction="none")]
    off = n_eq * k0
    for i in range(n_eq, A):
        ce.append(F.cross_entropy(flat[:, off:off + nvec[i]], tgt[:, i], reduction="none")[:, None])
        off += nvec[i]
    per_head = torch.cat(ce, dim=1).mean(0)
    return per_head.sum(), per_head.detach()


def chunk_loss(logits: Tensor, actions: Tensor, valid: Tensor | None, ahead: tuple[Tensor, Tensor] | None, *,
               nvec: list[int], chunk: int, mixture: int = 1, ahead_weight: float = 1.0) -> tuple[Tensor, Tensor]:
    """logits (B, T, chunk * C) (or the mixture's (B, T, M * chunk * C + M)) -> (loss, per-head CE (A,) of the
    current step): formula 17 on the current command, plus ahead_weight times the mean CE of the later ones over
    every (step, offset) that exists. `ahead`: the episode's next chunk - 1 commands (B, T, n, A) and which exist
    (B, T, n); None skips that term (validation reports the current command's CE alone)."""
    if mixture > 1:
        return mixture_loss(logits, actions, valid, ahead, nvec=nvec, chunk=chunk, mixture=mixture,
                            ahead_weight=ahead_weight)
    C, n = sum(nvec), chunk - 1
    loss, per_head = txl_cross_entropy(logits[..., :C], actions, nvec, valid)
    if n == 0 or ahead is None:
        return loss, per_head
    later, ok = ahead
    if valid is not None:
        ok = ok & valid[..., None]
    if bool(ok.any()):
        B, T = actions.shape[:2]
        later_logits = logits[..., C:].reshape(B, T * n, C)  # (B, T * n, C): each step's offsets 1..n in turn
        aux, _ = txl_cross_entropy(later_logits, later.reshape(B, T * n, -1), nvec, ok.reshape(B, T * n))
        loss = loss + ahead_weight * aux
    return loss, per_head


def mixture_loss(logits: Tensor, actions: Tensor, valid: Tensor | None, ahead: tuple[Tensor, Tensor] | None, *,
                 nvec: list[int], chunk: int, mixture: int, ahead_weight: float = 1.0) -> tuple[Tensor, Tensor]:
    """policy.mixture = M > 1: logits (B, T, M * chunk * C + M) -> (loss, per-head CE (A,) of the current step under
    the mixture's marginals). Per step, -log sum_m pi_m exp(l_m0 + ahead_weight * mean_a l_ma): l_m0 the current
    command's log-likelihood under component m, l_ma the later ones' that exist, so one component must explain the
    whole chunk (with M = 1 this is the factorised sum). Without `ahead` the current command's alone, comparable to
    the factorised head's summed CE."""
    n = chunk - 1
    C, B, T = sum(nvec), actions.size(0), actions.size(1)
    comp, log_pi = mixture_parts(logits, mixture, chunk * C)  # (B, T, M, chunk * C), (B, T, M)
    M = comp.size(2)
    logp = head_log_probs(comp.unflatten(-1, (n + 1, C)), nvec)  # (B, T, M, chunk, C)
    offsets = torch.tensor(head_offsets(nvec), device=actions.device)  # (A,) each head's first column
    cols = (actions + offsets)[:, :, None, :].expand(B, T, M, -1)  # (B, T, M, A)
    now = logp[:, :, :, 0].gather(-1, cols)  # (B, T, M, A) log p_m(current bin) per head
    total = log_pi + now.sum(-1)  # (B, T, M)
    if ahead is not None and n > 0:
        later, ok = ahead  # (B, T, n, A), (B, T, n)
        if valid is not None:
            ok = ok & valid[..., None]
        lcols = (later + offsets)[:, :, None].expand(B, T, M, n, -1)  # (B, T, M, n, A)
        ll = logp[:, :, :, 1:].gather(-1, lcols).sum(-1)  # (B, T, M, n)
        okf = ok[:, :, None].to(ll.dtype)
        total = total + ahead_weight * (ll * okf).sum(-1) / okf.sum(-1).clamp_min(1)
    nll = -torch.logsumexp(total, -1)  # (B, T)
    keep = torch.ones(B, T, dtype=torch.bool, device=actions.device) if valid is None else valid
    if not bool(keep.any()):
        raise ValueError("mixture_loss: no valid steps in the batch")
    loss = nll[keep].mean()
    with torch.no_grad():  # per head: the mixture's marginal of the current bin
        per_head = -torch.logsumexp(log_pi[..., None] + now, 2)[keep].mean(0)  # (A,)
    return loss, per_head


def later_commands(actions: Tensor, valid: Tensor | None, chunk: int) -> tuple[Tensor, Tensor]:
    """The chunk - 1 later commands of each step of whole sequences: actions (B, T, A) -> (commands (B, T, n, A),
    exist (B, T, n)), for `chunk_loss`'s `ahead` where the batch holds whole sequences (LeRobot's trainer path)."""
    T, n = actions.size(1), chunk - 1
    idx = torch.arange(T, device=actions.device)[:, None] + torch.arange(1, n + 1, device=actions.device)
    ok = (idx < T).expand(actions.size(0), -1, -1)  # (B, T, n)
    idx = idx.clamp(max=T - 1)
    if valid is not None:
        ok = ok & valid[:, idx]
    return actions[:, idx], ok
