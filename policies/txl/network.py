"""The Transformer-XL network (paper 3.2): state sequence -> factorised command logits.

Z. Dai et al., "Transformer-XL: Attentive Language Models Beyond a Fixed-Length Context", ACL 2019
(arXiv 1901.02860): relative positional attention with the global biases u, v and the relative-shift trick,
sinusoidal relative encodings, segment-level recurrence with a stop-gradient memory. Optional GRU gating from
E. Parisotto et al., "Stabilizing Transformers for Reinforcement Learning", ICML 2020 (GTrXL).
The reference is kimiyoung/transformer-xl `mem_transformer.py` (RelPartialLearnableMultiHeadAttn); deviations
are commented where they happen.

Read top to bottom:
  TransformerXL     forward(states, memory, valid, images) -> (logits, memory); `inputs` joins the encoders'
                    features (encoders.py, kinematics.py) to the state before the input projection
  TXLLayer, RelMultiHeadAttention, PositionwiseFF, GRUGate, SinusoidalEmbedding   its layers
  TXLMemory         per-layer stop-gradient memory of the training forward, with per-lane validity
  rel_shift         the relative-shift trick
One step at a time, for acting, is `stepper.TXLStepper`.

Shapes: B lanes (episodes in parallel), T steps in the segment, M memory steps, K = M + T keys, D state width,
d = d_model, H heads of width dh, C = sum(action_nvec) logits, N cameras with frames of 3 x h x w.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.txl.configuration_txl import TXLConfig
from policies.txl.encoders import ImageEncoder, SetEncoder
from policies.txl.kinematics import ArmKinematics


class TransformerXL(nn.Module):
    def __init__(self, config: TXLConfig):
        super().__init__()
        self.config = config
        d, H, dh = config.d_model, config.n_heads, config.d_head
        self.encoder = ImageEncoder(config.image_dim) if config.cameras else None
        self.kin = ArmKinematics(config) if config.kinematics else None
        self.sets = SetEncoder(config) if config.set_inputs else None
        n_in = (config.state_dim + len(config.cameras) * config.image_dim
                + (3 * ArmKinematics.n_points if config.kinematics else 0)
                + ArmKinematics.goal_width(config)
                + (2 * config.set_dim if config.set_inputs else 0))
        self.inp = nn.Linear(n_in, d)  # [state, image, arm, set features] -> d (no sqrt(d) scale: not a lookup)
        self.pos_emb = SinusoidalEmbedding(d)
        # u and v of Dai et al. 3.3, shared by all layers as in the reference implementation (r_w_bias, r_r_bias)
        self.u = nn.Parameter(torch.randn(H, dh) * 0.02)
        self.v = nn.Parameter(torch.randn(H, dh) * 0.02)
        self.layers = nn.ModuleList(TXLLayer(config) for _ in range(config.n_layers))
        self.drop = nn.Dropout(config.dropout)
        # GTrXL's reordering leaves the residual stream un-normalised: normalise it once before the heads
        self.out_norm = nn.LayerNorm(d) if config.gating == "gru" else nn.Identity()
        # all factorised heads in one matmul, split by nvec; with chunks, offset 0 (this step) first, then 1 .. chunk-1
        # mixture > 1: mixture * chunk * C component logits, then the mixture * 1 weights' logits (`mixture_parts`)
        M = config.mixture
        self.head = nn.Linear(d, M * config.chunk * sum(config.action_nvec) + (M if M > 1 else 0))

    def inputs(self, states: Tensor, images: Tensor | None = None) -> Tensor:
        """The input vector of each step: states (..., D) and images (..., N, 3, h, w) -> (..., D [+ N * image_dim]
        [+ 3 * 7 arm points] [+ 10 goal features] [+ 2 * set_dim])."""
        parts = [states]
        if self.encoder is not None:
            if images is None:
                raise ValueError(f"this model sees cameras {self.config.cameras}: pass their images (..., N, 3, h, w)")
            n = len(self.config.cameras)
            if tuple(images.shape[-4:]) != (n, *self.config.image_shape):
                raise ValueError(f"images have shape {tuple(images.shape)}; expected (..., {n}, "
                                 f"{', '.join(map(str, self.config.image_shape))}) for cameras {self.config.cameras}")
            lead = images.shape[:-3]  # (..., N)
            feats = self.encoder(images.reshape(-1, *images.shape[-3:])).view(*lead[:-1], n * self.config.image_dim)
            parts.append(feats.to(states.dtype))
        points = axes = None
        if self.kin is not None:
            with torch.no_grad():  # fixed geometry of an input: nothing to learn, no backward to pay for
                points, axes = self.kin.frames(states)  # (..., 8, 3): base, frames {1..6}, TCP; (..., 6, 3)
                parts.append(points[..., 1:, :].flatten(-2))  # the base never moves
                if self.config.kin_goal:
                    parts.append(self.kin.goal_features(states, points, axes))  # (..., goal_width)
        if self.sets is not None:
            parts.append(self.sets(states, points))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def forward(self, states: Tensor, memory: TXLMemory | None = None, valid: Tensor | None = None,
                images: Tensor | None = None) -> tuple[Tensor, TXLMemory | None]:
        """states (B, T, D) (and images (B, T, N, 3, h, w) with cameras) -> logits (B, T, chunk * C) and the next
        segment's memory (None when memory is None).

        Without memory this is a plain causal forward over the T steps (the full-sequence reference for tests and
        the full-recompute baseline). `valid` (B, T) marks real steps; padded ones never enter the memory as keys.
        """
        B, T, _ = states.shape
        if memory is not None:
            memory = memory.trimmed()  # after lane resets, the oldest steps may be invisible to every lane
        M = 0 if memory is None else memory.length
        h = self.drop(self.inp(self.inputs(states, images)))  # (B, T, d)
        # relative distances of the K = M + T keys, oldest first: K-1, ..., 0 (rel_shift aligns them per query)
        pos = torch.arange(M + T - 1, -1, -1, device=states.device, dtype=states.dtype)
        r = self.drop(self.pos_emb(pos))  # (K, d)
        allowed = torch.ones(T, M + T, dtype=torch.bool, device=states.device).tril(M)  # key j <= query i + M
        if self.config.mem_len == 0:  # memoryless: every step decided from its own input, as the stepper does
            allowed = allowed & torch.ones_like(allowed).triu(M)
        if memory is None:
            allowed = allowed[None]  # (1, T, K)
        else:
            keys_valid = torch.cat([memory.valid, torch.ones(B, T, dtype=torch.bool, device=states.device)], 1)
            allowed = allowed[None] & keys_valid[:, None, :]  # (B, T, K); a query always sees itself
        hids = []
        for i, layer in enumerate(self.layers):
            hids.append(h)  # memory of layer i = its input (Dai et al. 3.2: h^{n-1})
            h = layer(h, None if memory is None else memory.hids[i], r, self.u, self.v, allowed)
        h = self.drop(self.out_norm(h))
        logits = self.head(h)  # (B, T, chunk * C), or the mixture's (B, T, M * chunk * C + M)
        if memory is None:
            return logits, None
        if valid is None:
            valid = torch.ones(B, T, dtype=torch.bool, device=states.device)
        return logits, memory.update(hids, valid)


class TXLLayer(nn.Module):
    """One Transformer-XL layer: relative MHA and position-wise FFN, each with a residual (or GRU gate) and norm."""

    def __init__(self, config: TXLConfig):
        super().__init__()
        d = config.d_model
        self.gru = config.gating == "gru"
        self.attn = RelMultiHeadAttention(d, config.n_heads, config.d_head, config.dropatt)
        self.ff = PositionwiseFF(d, config.d_inner, config.dropout)
        self.norm1 = nn.LayerNorm(d)
        self.norm2 = nn.LayerNorm(d)
        self.drop = nn.Dropout(config.dropout)
        if self.gru:
            self.gate1 = GRUGate(d, config.gate_bias)
            self.gate2 = GRUGate(d, config.gate_bias)

    def forward(self, h: Tensor, mem: Tensor | None, r: Tensor, u: Tensor, v: Tensor, allowed: Tensor) -> Tensor:
        """h (B, T, d), mem (B, M, d) or None, r (K, d), u/v (H, dh), allowed (B|1, T, K) -> (B, T, d)."""
        if not self.gru:  # Dai et al.: o = LayerNorm(Linear(a) + h); h' = LayerNorm(FFN(o) + o)
            h = self.norm1(h + self.drop(self.attn(h, mem, r, u, v, allowed)))
            return self.norm2(h + self.ff(h))
        # GTrXL: LayerNorm on the submodule input (memory included), ReLU on its output, gate instead of residual
        y = self.attn(self.norm1(h), None if mem is None else self.norm1(mem), r, u, v, allowed)
        h = self.gate1(h, F.relu(self.drop(y)))
        return self.gate2(h, F.relu(self.ff(self.norm2(h))))


class RelMultiHeadAttention(nn.Module):
    """Relative multi-head attention, Dai et al. 3.3 (the reference's RelPartialLearnableMultiHeadAttn).

    score_ij = (q_i + u) . k_j  [terms (a) + (c)]  +  (q_i + v) . W_kR R_{i-j}  [terms (b) + (d)], scaled by
    1/sqrt(dh). Queries come from the segment only; keys and values from [SG(memory), segment].
    """

    def __init__(self, d_model: int, n_heads: int, d_head: int, dropatt: float):
        super().__init__()
        self.n_heads, self.d_head = n_heads, d_head
        self.q_net = nn.Linear(d_model, n_heads * d_head, bias=False)
        self.kv_net = nn.Linear(d_model, 2 * n_heads * d_head, bias=False)
        self.r_net = nn.Linear(d_model, n_heads * d_head, bias=False)  # W_kR
        self.o_net = nn.Linear(n_heads * d_head, d_model, bias=False)
        self.dropatt = nn.Dropout(dropatt)
        self.scale = 1.0 / math.sqrt(d_head)

    def forward(self, h: Tensor, mem: Tensor | None, r: Tensor, u: Tensor, v: Tensor, allowed: Tensor) -> Tensor:
        B, T, _ = h.shape
        H, dh = self.n_heads, self.d_head
        cat = h if mem is None else torch.cat([mem, h], 1)  # (B, K, d); mem is already detached (stop-gradient)
        K = cat.size(1)
        q = self.q_net(h).view(B, T, H, dh).transpose(1, 2)  # (B, H, T, dh)
        k, val = self.kv_net(cat).view(B, K, 2, H, dh).permute(2, 0, 3, 1, 4).unbind(0)  # 2 x (B, H, K, dh)
        rk = self.r_net(r).view(K, H, dh).transpose(0, 1)  # (H, K, dh)
        ac = (q + u[:, None]) @ k.transpose(-1, -2)  # (B, H, T, K)
        bd = rel_shift((q + v[:, None]) @ rk.transpose(-1, -2)[None])  # (B, H, T, K)
        score = (ac + bd) * self.scale
        score = score.masked_fill(~allowed[:, None], float("-inf"))
        p = self.dropatt(torch.softmax(score, dim=-1))
        a = (p @ val).transpose(1, 2).reshape(B, T, H * dh)  # (B, T, H*dh)
        return self.o_net(a)


class PositionwiseFF(nn.Module):
    """Formula 15: FFN(x) = ReLU(x W1 + b1) W2 + b2, with dropout after each linear map (as the reference)."""

    def __init__(self, d_model: int, d_inner: int, dropout: float):
        super().__init__()
        self.fc1 = nn.Linear(d_model, d_inner)
        self.fc2 = nn.Linear(d_inner, d_model)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop(self.fc2(self.drop(F.relu(self.fc1(x)))))


class GRUGate(nn.Module):
    """GTrXL's gate g(x, y): x the residual stream, y the submodule output (Parisotto et al. 3.2).

    r = s(W_r y + U_r x); z = s(W_z y + U_z x - b_g); h = tanh(W_g y + U_g (r * x)); g = (1 - z) * x + z * h.
    """

    def __init__(self, d: int, bias: float):
        super().__init__()
        self.w = nn.Linear(d, 3 * d, bias=False)  # W_r, W_z, W_g (on y)
        self.u = nn.Linear(d, 2 * d, bias=False)  # U_r, U_z (on x)
        self.ug = nn.Linear(d, d, bias=False)  # U_g (on r * x)
        self.bg = nn.Parameter(torch.full((d,), float(bias)))

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        wr, wz, wg = self.w(y).chunk(3, dim=-1)
        ur, uz = self.u(x).chunk(2, dim=-1)
        r = torch.sigmoid(wr + ur)
        z = torch.sigmoid(wz + uz - self.bg)
        hh = torch.tanh(wg + self.ug(r * x))
        return x + z * (hh - x)


class SinusoidalEmbedding(nn.Module):
    """R of Dai et al.: [sin(p / 10000^(2i/d)), cos(p / 10000^(2i/d))] for relative distances p (no parameters)."""

    def __init__(self, d: int):
        super().__init__()
        self.register_buffer("inv_freq", 1.0 / (10000 ** (torch.arange(0.0, d, 2.0) / d)), persistent=False)

    def forward(self, pos: Tensor) -> Tensor:
        x = pos[:, None] * self.inv_freq[None].to(pos.dtype)  # (K, d/2)
        return torch.cat([x.sin(), x.cos()], dim=-1)  # (K, d)


@dataclass
class TXLMemory:
    """Stop-gradient memory: up to `max_len` (mem_len) past inputs of every layer, per lane, with a validity mask.

    hids: n_layers x (B, M, d); valid (B, M) bool, M <= max_len. A lane whose episode ends is `reset` (all
    invalid) so that the next episode never attends to it. Steps that are invalid in every lane are dropped from the
    old end (they would only be masked), so short episodes do not pay for a long mem_len; relative distances are
    unchanged by this, and the result is exactly the same.
    """

    hids: list[Tensor]
    valid: Tensor
    max_len: int

    @classmethod
    def empty(cls, config: TXLConfig, batch_size: int, device=None, dtype=torch.float32) -> TXLMemory:
        d = config.d_model
        return cls([torch.zeros(batch_size, 0, d, device=device, dtype=dtype) for _ in range(config.n_layers)],
                   torch.zeros(batch_size, 0, dtype=torch.bool, device=device), config.mem_len)

    @property
    def length(self) -> int:
        return self.valid.size(1)

    def update(self, hids: list[Tensor], valid: Tensor) -> TXLMemory:
        """Append the segment (per-layer inputs (B, T, d), valid (B, T)) and keep the last max_len steps, detached."""
        M = self.max_len
        with torch.no_grad():
            # the last M steps; [:, T - M:] rather than [:, -M:], which would keep everything for M = 0
            new = [(c := torch.cat([m, h], 1))[:, max(c.size(1) - M, 0):].detach() for m, h in zip(self.hids, hids)]
            v = torch.cat([self.valid, valid], 1)
            return TXLMemory(new, v[:, max(v.size(1) - M, 0):], M).trimmed()

    def trimmed(self) -> TXLMemory:
        """Drop the oldest steps that no lane may attend to."""
        any_valid = self.valid.any(0)
        first = int(any_valid.float().argmax()) if bool(any_valid.any()) else self.length
        if first == 0:
            return self
        return TXLMemory([m[:, first:] for m in self.hids], self.valid[:, first:], self.max_len)

    def reset_lanes(self, lanes: Tensor) -> None:
        """Forget lanes (B,) bool in place: they start a new episode."""
        if lanes.any():
            self.valid[lanes] = False
            for m in self.hids:
                m[lanes] = 0.0


def rel_shift(x: Tensor) -> Tensor:
    """Relative-shift trick (Dai et al. App. B): row i of x (..., T, K) holds scores against distances K-1..0;
    the result holds at [i, j] the score against distance i + (K - T) - j (entries with j > i + K - T are junk and
    must be masked). Pad a zero column on the left, view (K+1, T), drop the first row, view back."""
    *lead, T, K = x.shape
    x = F.pad(x, (1, 0))  # (..., T, K+1)
    return x.view(*lead, K + 1, T)[..., 1:, :].reshape(*lead, T, K)
