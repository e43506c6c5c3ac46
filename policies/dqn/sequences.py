"""Deep Q-learning that trains its own Transformer-XL (`armdata finetune --init=scratch`): sequence replay.

With the trunk frozen (`init=pretrained`) a replayed feature is exactly what acting computed, so replay holds
features (replay.py). A trunk that learns changes every feature as it learns, so here replay holds what the
features are made from, and the learner recomputes them (R2D2, Kapturowski et al. 2019, on a Transformer-XL):

    Trace           one finished episode: its cleaned states (the last observation's included), the commands sent,
                    the rewards, and its n-step returns, bootstrap factors and offsets (as `actors.NStep` sums them)
    EpisodeReplay   whole episodes, the oldest dropped first past `capacity` steps (the demonstrations: their own,
                    never dropped)
    SequenceSampler a batch of `batch_size // seq_len` sequences: `seq_len` consecutive steps of one episode that
                    learn, up to `burn_in` steps before them as context and up to `n_step` after them for the
                    bootstrap; never across an episode's start or end
    TrunkQ          the trunk and the Q-head as one network: states (S, L, D) -> Q (S, L, C), a plain causal forward
                    from each sequence's first step (zero memory: R2D2's zero-state start, the burn-in giving the
                    steps that learn their context)
    SequenceLearner the `train.Learner` update on those sequences: double-DQN n-step TD and DQfD's margin on the
                    learning steps, the online and target networks each run once over the whole sequence

The actors act with the same trunk through its cached memory (`prior.PretrainedPrior`), its weights sent with the
Q-head's every round (`PretrainedPrior.reload` keeps the lanes' memory across the new weights). What acting sees
and what the learner recomputes match where the sequence starts at its episode's start; elsewhere the learner's
context is the burn-in only (the zero-state approximation), which is why sequence + burn-in must fit the trunk's
window (`check_window`).

Shapes: S sequences, L = burn_in + seq_len + n_step steps each (padded at the end), D state width, C = sum(nvec)
Q-values, A = len(nvec) branches, N learning steps of a batch.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from armdata.errors import ConfigError
from policies.dqn.train import Learner


@dataclass
class Trace:
    """One finished episode of T steps."""

    states: np.ndarray  # (T + 1, D) float32: the cleaned state of every step, then of the observation after the last
    actions: np.ndarray  # (T, A) int64: the commands sent
    rewards: np.ndarray  # (T,) float32
    truncated: bool  # ended by the time limit (its last state still has a value), not by a termination
    demo: bool = False
    ret: np.ndarray | None = None  # (T,) the n-step discounted reward from each step (`returns`)
    disc: np.ndarray | None = None  # (T,) gamma^m, or 0 where the episode terminated within the m steps
    ahead: np.ndarray | None = None  # (T,) m: the bootstrap state is step t + m

    def __len__(self) -> int:
        return len(self.rewards)


def returns(trace: Trace, n: int, gamma: float) -> Trace:
    """Fill the trace's n-step fields: from step t, m = min(n, T - t) rewards summed (formula 18 over m steps), the
    bootstrap state t + m (the last observation when t + m = T), disc = gamma^m unless the episode terminated there."""
    T = len(trace)
    t = np.arange(T)
    m = np.minimum(n, T - t)
    powers = gamma ** np.arange(n + 1)
    padded = np.concatenate([trace.rewards.astype(np.float64), np.zeros(n)])
    windows = np.lib.stride_tricks.sliding_window_view(padded, n)[:T]  # (T, n): r_t .. r_{t+n-1}, zeros past T
    trace.ret = (windows * powers[:n]).sum(-1).astype(np.float32)
    ends = t + m == T
    trace.disc = np.where(ends & ~trace.truncated, 0.0, powers[m]).astype(np.float32)
    trace.ahead = m.astype(np.int64)
    return trace


class EpisodeReplay:
    """Whole episodes, `capacity` steps at most (the oldest episode dropped first; the newest is always kept)."""

    def __init__(self, capacity: int, n_step: int, gamma: float):
        self.capacity, self.n_step, self.gamma = capacity, n_step, gamma
        self.episodes: deque[Trace] = deque()
        self.steps = 0
        self._ends: np.ndarray | None = None  # each episode's end in the steps held, rebuilt after a change

    def __len__(self) -> int:
        return self.steps

    def add(self, traces: list[Trace]) -> None:
        for tr in traces:
            if len(tr) == 0:
                continue
            self.episodes.append(returns(tr, self.n_step, self.gamma))
            self.steps += len(tr)
        while self.steps > self.capacity and len(self.episodes) > 1:
            self.steps -= len(self.episodes.popleft())
        self._ends = None

    def pick(self, rng: np.random.Generator, k: int) -> list[tuple[Trace, int]]:
        """k (episode, step) pairs, uniform over the steps held."""
        if self._ends is None:
            self._ends = np.cumsum([len(e) for e in self.episodes])
        flat = rng.integers(0, self.steps, k)
        ep = np.searchsorted(self._ends, flat, side="right")
        return [(self.episodes[e], int(f - self._ends[e] + len(self.episodes[e]))) for e, f in zip(ep, flat)]


@dataclass
class SequenceBatch:
    """S sequences (torch). `learn` marks the steps with a loss; for each of them, in `learn`'s row-major order
    (N,): the command sent, its n-step return and bootstrap factor, and the flat index (into S * L) of its bootstrap
    state."""

    states: Tensor  # (S, L, D)
    learn: Tensor  # (S, L) bool
    action: Tensor  # (N, A) int64
    ret: Tensor  # (N,)
    disc: Tensor  # (N,)
    boot: Tensor  # (N,) int64
    demo: Tensor  # (N,) bool: a demonstration's step


class SequenceSampler:
    """`batch_size // seq_len` sequences per batch, round(demo_ratio * that) of them from `demos` (when it holds
    any), each starting at a step drawn uniformly over the steps held, from a seeded generator."""

    def __init__(self, online: EpisodeReplay, demos: EpisodeReplay | None, batch_size: int, demo_ratio: float,
                 seq_len: int, burn_in: int, seed):
        self.online, self.demos = online, demos
        self.n_seq = max(1, batch_size // seq_len)
        self.demo_ratio, self.seq_len, self.burn_in = demo_ratio, seq_len, burn_in
        self.rng = np.random.default_rng(seed)

    def sample(self) -> SequenceBatch:
        n_demo = round(self.demo_ratio * self.n_seq) if self.demos is not None and len(self.demos) else 0
        picks = self.online.pick(self.rng, self.n_seq - n_demo)
        if n_demo:
            picks += self.demos.pick(self.rng, n_demo)
        n = self.online.n_step
        L = self.burn_in + self.seq_len + n
        D = picks[0][0].states.shape[1]
        states = np.zeros((len(picks), L, D), dtype=np.float32)
        learn = np.zeros((len(picks), L), dtype=bool)
        action, ret, disc, boot, demo = [], [], [], [], []
        for i, (tr, t0) in enumerate(picks):
            s0 = max(0, t0 - self.burn_in)  # the sequence's first step: burn-in clipped at the episode's start
            t1 = min(t0 + self.seq_len, len(tr))  # learning steps [t0, t1)
            end = t1 - 1 + int(tr.ahead[t1 - 1])  # the last bootstrap state (<= T, the last observation)
            states[i, :end + 1 - s0] = tr.states[s0:end + 1]
            learn[i, t0 - s0:t1 - s0] = True
            action.append(tr.actions[t0:t1])
            ret.append(tr.ret[t0:t1])
            disc.append(tr.disc[t0:t1])
            boot.append(i * L + np.arange(t0, t1) - s0 + tr.ahead[t0:t1])
            demo.append(np.full(t1 - t0, tr.demo))
        return SequenceBatch(states=torch.from_numpy(states), learn=torch.from_numpy(learn),
                             action=torch.from_numpy(np.concatenate(action)).long(),
                             ret=torch.from_numpy(np.concatenate(ret)), disc=torch.from_numpy(np.concatenate(disc)),
                             boot=torch.from_numpy(np.concatenate(boot)), demo=torch.from_numpy(np.concatenate(demo)))


def check_window(mem_len: int, burn_in: int, seq_len: int, n_step: int) -> int:
    """The burn-in the sampler uses: 0 for a memoryless trunk (each step sees only itself); otherwise `burn_in`,
    with ConfigError when a sequence would be longer than the trunk's window (mem_len + 1 steps), beyond which the
    learner's plain causal forward would see steps acting never attends to."""
    if mem_len == 0:
        return 0
    if burn_in + seq_len + n_step > mem_len + 1:
        raise ConfigError(f"burn_in={burn_in}, seq_len={seq_len}, n_step={n_step} are invalid for this trunk: a "
                          f"sequence of {burn_in + seq_len + n_step} steps exceeds its window of mem_len + 1 = "
                          f"{mem_len + 1}; allowed burn_in + seq_len + n_step <= {mem_len + 1}")
    return burn_in


class TrunkQ(nn.Module):
    """The Q-policy's Transformer-XL trunk (its own modules, trained) and Q-head as one network over sequences."""

    def __init__(self, policy):
        super().__init__()
        from policies.dqn.prior import headless

        self.trunk = headless(policy.model)  # shares the policy's trunk parameters; returns h instead of logits
        self.qnet = policy.q
        self.trunk.requires_grad_(True)
        self.trunk.head.requires_grad_(False)  # the identity

    @property
    def head(self):
        return self.qnet.head

    def forward(self, states: Tensor) -> Tensor:
        """states (S, L, D) -> Q (S, L, C), each step from the steps of its sequence up to it."""
        h, _ = self.trunk(states)  # (S, L, d)
        S, L = states.shape[:2]
        return self.qnet(h.flatten(0, 1)).view(S, L, -1)

    def value_parameters(self) -> list[nn.Parameter]:
        """What learns in the value warm-up: the trunk, the head's body and the state value."""
        return [p for p in self.trunk.parameters() if p.requires_grad] + self.qnet.value_parameters()


class SequenceLearner(Learner):
    """`Learner` on `SequenceBatch`es: the online network and the target network each run once over the batch's
    sequences; the learning steps give the TD rows (the online network's own Q at each bootstrap state picks the
    command, double DQN) and the demonstrations' margin rows."""

    def rows(self, batch: SequenceBatch):
        from policies.dqn.losses import td_target
        from policies.dqn.modeling_dqn import greedy

        q_all = self.q(batch.states).flatten(0, 1)  # (S * L, C)
        q = q_all[batch.learn.flatten()]  # (N, C)
        with torch.no_grad():
            nxt = q_all.detach()[batch.boot]  # (N, C) the online network at each bootstrap state
            pick = greedy(nxt, None, self.nvec, 0.0)
            y = td_target(self.target(batch.states).flatten(0, 1)[batch.boot], pick, batch.ret, batch.disc,
                          self.nvec)
        return q, y

    def state_values(self, batch: SequenceBatch) -> Tensor:
        h, _ = self.q.trunk(batch.states)
        head = self.q.head
        return head.value(head.body(h[batch.learn]))
