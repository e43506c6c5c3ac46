"""Pretraining throughput: Transformer-XL (segments with memory) vs an equally sized torch.nn.TransformerEncoder.

    python benchmarks/train_throughput.py [--dataset out/grasp] [--seconds 20] [--threads 0]

Both models see the same segment batches (`lanes` episodes x `segment_len` steps, from `policies.txl.data`) and do
the same training step: forward, cross-entropy of formula 17 over the valid steps, backward, gradient clipping,
Adam. They have the same width, depth, heads and FFN (TXLConfig defaults) and the same input projection and
factorised heads; the encoder uses absolute sinusoidal positions and a causal mask inside each segment and has no
memory (it cannot see past the segment), the Transformer-XL attends to mem_len cached states as well.
Samples = valid (non-padding) steps. Without --dataset, random states and commands of DelayedReach's width.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
from torch import nn

from armdata.constants import ACTION, OBS_STATE
from policies.txl import TXLConfig, TXLPolicy
from policies.txl.data import Episode, iterate_segments
from policies.txl.losses import txl_cross_entropy
from policies.txl.network import TXLMemory


class EncoderBaseline(nn.Module):
    """torch.nn.TransformerEncoder with the TXL policy's input projection and heads (post-LN, like TrXL)."""

    def __init__(self, cfg: TXLConfig, state_dim: int):
        super().__init__()
        d = cfg.d_model
        self.inp = nn.Linear(state_dim, d)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, cfg.d_inner, cfg.dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.n_layers, enable_nested_tensor=False)
        self.head = nn.Linear(d, sum(cfg.action_nvec))
        inv = 1.0 / (10000 ** (torch.arange(0.0, d, 2.0) / d))
        pos = torch.arange(4096.0)[:, None] * inv[None]
        self.register_buffer("pe", torch.cat([pos.sin(), pos.cos()], -1), persistent=False)

    def forward(self, x):
        T = x.size(1)
        mask = nn.Transformer.generate_square_subsequent_mask(T, device=x.device)
        h = self.inp(x) + self.pe[:T]
        return self.head(self.encoder(h, mask=mask, is_causal=True))


def _episodes(dataset: str | None, state_dim: int, n: int = 64) -> tuple[list[Episode], int]:
    if dataset:
        from policies.txl.data import load_datasets

        _, per = load_datasets([dataset])
        eps = [e for p in per for e in p]
        return eps, eps[0].states.shape[1]
    rng = np.random.default_rng(0)
    eps = []
    for i in range(n):
        T = int(rng.integers(60, 200))
        acts = np.concatenate([rng.integers(0, 11, (T, 6)), rng.integers(0, 2, (T, 1))], 1).astype(np.int64)
        eps.append(Episode(rng.random((T, state_dim), dtype=np.float32), acts, 0, i))
    return eps, state_dim


def bench(steps: dict, batches, seconds: float, rounds: int = 4) -> dict:
    """Samples/s of each `step(batch) -> n_valid` over the batches (cycled), `seconds` per model in total, in
    interleaved rounds so that a busy spell of a shared machine hits both models."""
    acc = {name: [0, 0, 0.0] for name in steps}  # samples, steps, seconds
    pos = dict.fromkeys(steps, 0)
    for step in steps.values():  # warm-up
        for b in batches[:3]:
            step(b)
    for _ in range(rounds):
        for name, step in steps.items():
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < seconds / rounds:
                acc[name][0] += step(batches[pos[name] % len(batches)])
                acc[name][1] += 1
                pos[name] += 1
            acc[name][2] += time.perf_counter() - t0
    return {name: (n / dt, dt / k * 1e3, k) for name, (n, k, dt) in acc.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default=None)
    ap.add_argument("--seconds", type=float, default=20.0, help="timed seconds per model")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--lanes", type=int, default=16)
    ap.add_argument("--segment-len", type=int, default=32)
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    from lerobot.configs.types import FeatureType, PolicyFeature

    eps, D = _episodes(args.dataset, 42)
    cfg = TXLConfig(action_nvec=[11] * 6 + [2],
                    input_features={OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(D,))},
                    output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,))})
    torch.manual_seed(0)
    txl = TXLPolicy(cfg).train()
    base = EncoderBaseline(cfg, D).train()
    batches = list(iterate_segments(eps, args.lanes, args.segment_len))
    tensors = [(torch.from_numpy(b.states), torch.from_numpy(b.actions), torch.from_numpy(b.valid),
                torch.from_numpy(b.reset), b.n_valid) for b in batches]

    opt_t = torch.optim.Adam(txl.parameters(), 1e-3)
    memory = [TXLMemory.empty(cfg, len(batches[0].reset))]

    def txl_step(b):
        x, a, v, reset, n = b
        memory[0].reset_lanes(reset)
        loss, _, memory[0] = txl.forward_segment(x, a, v, memory[0])
        opt_t.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(txl.parameters(), 1.0)
        opt_t.step()
        return n

    opt_b = torch.optim.Adam(base.parameters(), 1e-3)

    def base_step(b):
        x, a, v, _, n = b
        loss, _ = txl_cross_entropy(base(x), a, cfg.action_nvec, v)
        opt_b.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(base.parameters(), 1.0)
        opt_b.step()
        return n

    p_t = sum(p.numel() for p in txl.parameters())
    p_b = sum(p.numel() for p in base.parameters())
    print(f"batches: {args.lanes} lanes x {args.segment_len} steps ({len(batches)} segment batches, "
          f"{sum(b.n_valid for b in batches)} valid steps, {'dataset ' + args.dataset if args.dataset else 'random'}"
          f"), state width {D}; torch {torch.__version__}, {torch.get_num_threads()} thread(s)")
    res = bench({"txl": txl_step, "enc": base_step}, tensors, args.seconds)
    rows = [(f"Transformer-XL, mem_len {cfg.mem_len} (keys per query <= {cfg.mem_len + args.segment_len})", p_t,
             *res["txl"]),
            (f"nn.TransformerEncoder, no memory (keys per query <= {args.segment_len})", p_b, *res["enc"])]
    print(f"\n{'model':<62} | {'params':>7} | {'samples/s':>9} | {'ms/step':>7} | {'steps':>5}")
    print("-" * 104)
    for name, params, sps, ms, k in rows:
        print(f"{name:<62} | {params / 1e3:>6.0f}k | {sps:>9.0f} | {ms:>7.1f} | {k:>5}")
    print(f"ratio Transformer-XL / encoder: {rows[0][2] / rows[1][2]:.2f}")
    assert all(math.isfinite(r[2]) for r in rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
