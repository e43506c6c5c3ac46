"""Replay of n-step transitions on frozen-trunk features, and the demonstrations kept beside it.

A transition (made by `actors.NStep`) holds the step's features x (the Transformer-XL trunk's output computed with
the full memory while acting, or the state for the memoryless MLP), the pretrained prior of that step, the command
sent, the n-step discounted reward `ret`, the bootstrap factor `disc` (gamma^m; 0 after a termination), and the
features and prior of the state m steps on. No sequence, no stored memory, no burn-in: with the trunk frozen the
features replayed are exactly those a recompute over the whole history would give.

`Replay` is a ring of fixed capacity (the oldest online transition is overwritten first); the demonstrations live
in their own `Replay`, which is filled once and never overwritten (DQfD). `MixedSampler` draws each batch as
`demo_ratio` demonstrations and the rest online, uniformly within each.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# field -> (dtype, per-row shape as a function of (feature width F, C columns, A actions))
FIELDS = {
    "x": (np.float16, lambda F, C, A: (F,)),
    "prior": (np.float16, lambda F, C, A: (C,)),
    "action": (np.int64, lambda F, C, A: (A,)),
    "ret": (np.float32, lambda F, C, A: ()),
    "disc": (np.float32, lambda F, C, A: ()),
    "x_next": (np.float16, lambda F, C, A: (F,)),
    "prior_next": (np.float16, lambda F, C, A: (C,)),
}


@dataclass
class Batch:
    """Torch tensors of B transitions; `demo` (B,) marks demonstration rows. prior / prior_next are None for a
    Q-head without a prior."""

    x: torch.Tensor
    prior: torch.Tensor | None
    action: torch.Tensor
    ret: torch.Tensor
    disc: torch.Tensor
    x_next: torch.Tensor
    prior_next: torch.Tensor | None
    demo: torch.Tensor


class Replay:
    """A ring of `capacity` transitions of feature width F, C prior columns (0: no prior) and A actions."""

    def __init__(self, capacity: int, feature_dim: int, n_cols: int, n_actions: int):
        self.capacity, self.size, self.next = capacity, 0, 0
        self.with_prior = n_cols > 0
        self.data = {k: np.zeros((capacity, *shape(feature_dim, n_cols, n_actions)), dtype=dt)
                     for k, (dt, shape) in FIELDS.items() if self.with_prior or not k.startswith("prior")}
        self.added = 0  # transitions ever added

    def __len__(self) -> int:
        return self.size

    def add(self, rows: dict[str, np.ndarray]) -> None:
        """Append N transitions (each field (N, ...)); past capacity the oldest are overwritten."""
        n = len(rows["ret"])
        if n == 0:
            return
        if n > self.capacity:  # only the newest fit
            rows = {k: v[-self.capacity:] for k, v in rows.items()}
            n = self.capacity
        idx = (self.next + np.arange(n)) % self.capacity
        for k, arr in self.data.items():
            arr[idx] = rows[k]
        self.next = int((self.next + n) % self.capacity)
        self.size = min(self.size + n, self.capacity)
        self.added += n

    def take(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v[idx] for k, v in self.data.items()}


class MixedSampler:
    """Batches of `batch_size`: round(demo_ratio * batch_size) rows from `demos` (when it holds any), the rest from
    `online`, uniformly with replacement within each, from a seeded generator."""

    def __init__(self, online: Replay, demos: Replay | None, batch_size: int, demo_ratio: float, seed: int):
        self.online, self.demos = online, demos
        self.batch_size, self.demo_ratio = batch_size, demo_ratio
        self.rng = np.random.default_rng(seed)

    def sample(self) -> Batch:
        n_demo = round(self.demo_ratio * self.batch_size) if self.demos is not None and len(self.demos) else 0
        n_online = self.batch_size - n_demo
        parts = []
        if n_online:
            parts.append(self.online.take(self.rng.integers(0, len(self.online), n_online)))
        if n_demo:
            parts.append(self.demos.take(self.rng.integers(0, len(self.demos), n_demo)))
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        demo = np.zeros(self.batch_size, dtype=bool)
        demo[n_online:] = True

        def t(k: str, dtype=torch.float32):
            return torch.from_numpy(rows[k]).to(dtype) if k in rows else None

        return Batch(x=t("x"), prior=t("prior"), action=torch.from_numpy(rows["action"]), ret=t("ret"),
                     disc=t("disc"), x_next=t("x_next"), prior_next=t("prior_next"), demo=torch.from_numpy(demo))


def empty_rows(feature_dim: int, n_cols: int, n_actions: int) -> dict[str, np.ndarray]:
    """Zero transitions in `Replay.add`'s layout (to concatenate onto)."""
    return {k: np.zeros((0, *shape(feature_dim, n_cols, n_actions)), dtype=dt) for k, (dt, shape) in FIELDS.items()
            if n_cols > 0 or not k.startswith("prior")}
