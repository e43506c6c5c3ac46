"""The factorised command heads' layout: C = sum(action_nvec) logits, one softmax per action dimension.

Every head of the policy (the current command, each chunk offset, each mixture component) is laid out the same
way: head j's K_j logits start at column `head_offsets(nvec)[j]`. The joints come first and share one K, so one
reshaped op serves them all (`equal_heads`); the gripper follows.
"""

from __future__ import annotations

import torch
from torch import Tensor


def head_offsets(nvec: list[int]) -> list[int]:
    """Each head's first column in the factorised (..., C) layout: [0, K_1, K_1 + K_2, ...]."""
    return [sum(nvec[:j]) for j in range(len(nvec))]


def equal_heads(nvec: list[int]) -> tuple[int, int]:
    """(K, n): the first n heads all have K classes (the joints), so one reshaped op serves them all."""
    k0 = nvec[0]
    return k0, next((i for i, k in enumerate(nvec) if k != k0), len(nvec))


def head_log_probs(logits: Tensor, nvec: list[int]) -> Tensor:
    """(..., C) logits -> (..., C) log-probabilities, normalised within each head."""
    k0, n_eq = equal_heads(nvec)
    lead = logits.shape[:-1]
    out = [torch.log_softmax(logits[..., :n_eq * k0].reshape(*lead, n_eq, k0), -1).reshape(*lead, n_eq * k0)]
    off = n_eq * k0
    for k in nvec[n_eq:]:
        out.append(torch.log_softmax(logits[..., off:off + k], -1))
        off += k
    return torch.cat(out, dim=-1)


def argmax_commands(logits: Tensor, nvec: list[int]) -> Tensor:
    """(..., C) logits -> (..., A) int64: the most likely class of each head."""
    out = []
    k0, n_eq = equal_heads(nvec)
    lead = logits.shape[:-1]
    out.append(logits[..., :n_eq * k0].reshape(*lead, n_eq, k0).argmax(-1))
    off = n_eq * k0
    for k in nvec[n_eq:]:
        out.append(logits[..., off:off + k].argmax(-1, keepdim=True))
        off += k
    return torch.cat(out, dim=-1)


def mixture_parts(logits: Tensor, mixture: int, width: int) -> tuple[Tensor, Tensor]:
    """policy.mixture = M > 1: the head's output (..., M * width + M), width = chunk * C -> (component logits
    (..., M, width), log mixture weights (..., M))."""
    comp = logits[..., :mixture * width].unflatten(-1, (mixture, width))
    return comp, torch.log_softmax(logits[..., mixture * width:], -1)
