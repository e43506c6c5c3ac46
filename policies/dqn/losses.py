"""The Q-learning losses, as small pure functions (every input explicit).

Action branching (Tavakoli et al. 2018): each branch d has its own Q_d over its bins; the TD target of a
transition is shared by all branches, the mean over branches of each branch's bootstrapped value (formula 19 per
branch, averaged). Double DQN (van Hasselt et al. 2016): the online network picks each branch's next bin (its
greedy command, `modeling_dqn.greedy`, the rule it acts by), the target network values it. n-step returns (formula 18 over n steps) are summed by the actors
(`actors.NStep`): `ret` = sum_{k<m} gamma^k r_{t+k}, `disc` = gamma^m, or 0 where the episode terminated within
those m steps (a time-limit truncation still bootstraps: that is why termination and truncation stay apart).
DQfD's large-margin loss (Hester et al. 2018) on demonstration rows: max_a [Q_d(s, a) + l(a_E, a)] - Q_d(s, a_E)
with l = margin for a != a_E, 0 for a_E.

Shapes: B rows, C = sum(nvec) Q-values in the heads' layout, A = len(nvec) branches.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from policies.dqn.modeling_dqn import branches


def chosen_q(q: Tensor, actions: Tensor, nvec: list[int]) -> Tensor:
    """Q (B, C), actions (B, A) int64 -> Q_d(s, a_d) (B, A)."""
    return branches(q, nvec).gather(-1, actions[..., None]).squeeze(-1)


def greedy_value(q: Tensor, nvec: list[int]) -> Tensor:
    """Q (B, C) -> the mean over branches of max_a Q_d (B,): the state's value under the greedy policy."""
    return branches(q, nvec).amax(-1).mean(-1)


def td_target(q_next_target: Tensor, pick: Tensor, ret: Tensor, disc: Tensor, nvec: list[int]) -> Tensor:
    """Double-DQN n-step target (B,): ret + disc * mean_d Q^target_d(s', pick_d).

    q_next_target (B, C) at the state n steps on; pick (B, A) the command the online network would take there
    (`modeling_dqn.greedy`); ret (B,) the discounted n-step reward; disc (B,) gamma^m, 0 where the episode
    terminated (no bootstrap from a state that does not exist)."""
    value = branches(q_next_target, nvec).gather(-1, pick[..., None]).squeeze(-1)  # (B, A) the target values it
    return ret + disc * value.mean(-1)


def td_loss(q_sa: Tensor, target: Tensor, delta: float = 1.0) -> Tensor:
    """Huber loss per row (B,), averaged over branches: q_sa (B, A), target (B,) shared by the branches."""
    return F.huber_loss(q_sa, target[:, None].expand_as(q_sa), reduction="none", delta=delta).mean(-1)


def margin_loss(q: Tensor, actions: Tensor, nvec: list[int], margin: float) -> Tensor:
    """DQfD's large-margin loss per row (B,), averaged over branches: Q (B, C), the demonstrator's actions (B, A)."""
    qb = branches(q, nvec)  # (B, A, K_max), -inf where a branch has no such bin
    l = torch.full_like(qb, margin).scatter_(-1, actions[..., None], 0.0)
    best = (qb + l).amax(-1)  # (B, A)
    return (best - qb.gather(-1, actions[..., None]).squeeze(-1)).mean(-1)


