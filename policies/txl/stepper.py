"""One-step inference for acting: the Transformer-XL one step at a time with cached keys and values.

`TXLStepper` gives the same logits as `network.TransformerXL.forward` over the whole history (tests check it), in
O(mem_len) work per decision instead of a recompute: benchmarks/decision_latency.py measures each of its levers.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from policies.txl.network import TransformerXL


class TXLStepper:
    """`TransformerXL` one step at a time, for acting: O(mem_len) per step, no recompute.

    At inference the memory is stop-gradient and the weights are fixed, so the keys and values of a cached step
    never change: each layer keeps them in a preallocated buffer instead of re-projecting hidden states (the
    reference implementation's evaluation path) or growing a cache with torch.cat (which copies it every step).

    * Double-written ring buffer: step t goes to slots s = t mod W and s + W of a (2W)-slot buffer, so the last W
      steps are always the contiguous slice [s + 1, s + W] in time order (oldest first), W = mem_len + 1 (the
      memory plus the current step, as in training).
    * Time order in the window means the relative distances are fixed (W-1, ..., 0): the positional keys
      W_kR R and the scale are projected once per layer.
    * Fused: one matmul gives (q + u), (q + v), k and v (u, v and 1/sqrt(dh) folded into the weights and bias);
      the content scores are added onto the positional ones by baddbmm; residual adds fold into addmm.
    Weights are copied at construction: build a new stepper (TXLPolicy.reset does) after changing them.
    """

    def __init__(self, model: TransformerXL, batch_size: int = 1, mem_len: int | None = None):
        cfg = model.config
        self.batch_size, self.gru = batch_size, cfg.gating == "gru"
        self.H, self.dh = cfg.n_heads, cfg.d_head
        self.W = W = (cfg.mem_len if mem_len is None else mem_len) + 1
        H, dh, HD = self.H, self.dh, cfg.n_heads * cfg.d_head
        p = next(model.parameters())
        dev, dt = p.device, p.dtype
        s = 1.0 / math.sqrt(dh)
        self.inputs = model.inputs  # [state, image, set features]: the encoders run once per step, as in training
        with torch.no_grad():
            self.w_inp, self.b_inp = model.inp.weight.t().contiguous(), model.inp.bias.clone()
            dist = torch.arange(W - 1, -1, -1, device=dev, dtype=dt)  # window position w has distance W-1-w
            r = model.pos_emb(dist)  # (W, d)
            self.layers = []
            for layer in model.layers:
                at = layer.attn
                wq = at.q_net.weight * s  # (HD, d)
                wk, wv = at.kv_net.weight.view(2, H, dh, -1).unbind(0)  # (H, dh, d) each
                wkv = torch.cat([wk, wv], 1).reshape(2 * HD, -1)  # per head [k | v] -> one (H, 2dh) row write
                w_in = torch.cat([wq, wq, wkv], 0).t().contiguous()  # (d, 4HD)
                b_in = torch.cat([(model.u * s).reshape(-1), (model.v * s).reshape(-1),
                                  torch.zeros(2 * HD, device=dev, dtype=dt)])
                rk = at.r_net(r).view(W, H, dh).permute(1, 2, 0).contiguous()  # (H, dh, W)
                L = {"w_in": w_in, "b_in": b_in, "rk": rk, "w_o": at.o_net.weight.t().contiguous(),
                     "kv": torch.zeros(H * batch_size, 2 * W, 2 * dh, device=dev, dtype=dt),
                     "w1": layer.ff.fc1.weight.t().contiguous(), "b1": layer.ff.fc1.bias.clone(),
                     "w2": layer.ff.fc2.weight.t().contiguous(), "b2": layer.ff.fc2.bias.clone(),
                     "n1": (layer.norm1.weight.clone(), layer.norm1.bias.clone()),
                     "n2": (layer.norm2.weight.clone(), layer.norm2.bias.clone())}
                if self.gru:
                    for g in ("gate1", "gate2"):
                        gate = getattr(layer, g)
                        L[g] = (gate.w.weight.t().contiguous(), gate.u.weight.t().contiguous(),
                                gate.ug.weight.t().contiguous(), gate.bg.clone())
                self.layers.append(L)
            self.out_norm = ((model.out_norm.weight.clone(), model.out_norm.bias.clone())
                             if self.gru else None)
            self.w_head, self.b_head = model.head.weight.t().contiguous(), model.head.bias.clone()
            # additive mask over the window while fewer than W steps exist: slice [n, n + W) of [-inf]*W + [0]*W
            self._ramp = torch.cat([torch.full((W,), float("-inf"), device=dev, dtype=dt),
                                    torch.zeros(W, device=dev, dtype=dt)])
        self.d = cfg.d_model
        self.t = 0
        self.start: Tensor | None = None  # (B,) the step each lane's episode began, once lanes reset apart
        self._offsets = torch.arange(W, device=dev)

    def reset(self) -> None:
        self.t = 0  # stale buffer entries stay finite and are masked until overwritten
        self.start = None

    def reset_lanes(self, lanes: Tensor) -> None:
        """Lanes (B,) bool start a new episode at the next step while the others go on: every lane keeps stepping
        at the same window slot, and a lane's steps before its reset are masked out of its window (they leave
        it as the window moves on), which is the window a fresh stepper would have."""
        if self.start is None:
            with torch.inference_mode(False):  # an ordinary tensor, which later resets may write outside it
                self.start = torch.zeros(self.batch_size, dtype=torch.long, device=self._offsets.device)
        self.start[lanes] = self.t

    def snapshot(self) -> tuple:
        """What the next `step` overwrites, for `restore` after it (a look at one step without taking it)."""
        s = self.t % self.W
        return self.t, [(L["kv"][:, s].clone(), L["kv"][:, s + self.W].clone()) for L in self.layers]

    def restore(self, snap: tuple) -> None:
        t, slots = snap
        s = t % self.W
        for L, (a, b) in zip(self.layers, slots):
            L["kv"][:, s] = a
            L["kv"][:, s + self.W] = b
        self.t = t

    def _mask(self) -> Tensor | None:
        """The additive mask over the window, (W,) for all lanes or (H*B, 1, W) per lane; None when every lane
        has W steps or more."""
        if self.start is None:
            n = self.t + 1  # steps in the window, once >= W the window is full and unmasked
            return self._ramp[n:n + self.W] if n < self.W else None
        n = (self.t + 1 - self.start).clamp_(max=self.W)  # (B,) steps of each lane's episode in the window
        if bool((n >= self.W).all()):
            return None
        m = self._ramp[n[:, None] + self._offsets]  # (B, W)
        return m.expand(self.H, -1, -1).reshape(self.H * self.batch_size, 1, self.W)  # rows head-major, as buf

    def step(self, x: Tensor, images: Tensor | None = None) -> Tensor:
        """x (B, D) (and images (B, N, 3, h, w) with cameras) -> logits (B, chunk * C) of this step; appends the
        step to every layer's key/value buffer."""
        B, H, dh, W, d = self.batch_size, self.H, self.dh, self.W, self.d
        HD = H * dh
        s = self.t % W
        mask = self._mask()
        h = torch.addmm(self.b_inp, self.inputs(x, images), self.w_inp)  # (B, d)
        for L in self.layers:
            hin = F.layer_norm(h, (d,), *L["n1"]) if self.gru else h
            proj = torch.addmm(L["b_in"], hin, L["w_in"])  # (B, 4HD) = [(q+u)s | (q+v)s | per head (k | v)]
            if B == 1:  # the latency path: head-major views without transposes
                qu, qv = proj[0, :HD].view(H, 1, dh), proj[0, HD:2 * HD].view(H, 1, dh)
                kv = proj[0, 2 * HD:].view(H, 2 * dh)
            else:
                qu = proj[:, :HD].view(B, H, dh).transpose(0, 1).reshape(H * B, 1, dh)
                qv = proj[:, HD:2 * HD].view(B, H, dh).transpose(0, 1)  # (H, B, dh)
                kv = proj[:, 2 * HD:].view(B, H, 2 * dh).transpose(0, 1).reshape(H * B, 2 * dh)
            buf = L["kv"]  # (H*B, 2W, 2dh)
            buf[:, s] = kv
            buf[:, s + W] = kv
            win = buf[:, s + 1:s + 1 + W]  # (H*B, W, 2dh), oldest first, this step last
            bd = torch.bmm(qv, L["rk"]).view(H * B, 1, W)  # positional terms (b) + (d), already scaled
            if mask is not None:
                bd = bd + mask
            score = torch.baddbmm(bd, qu, win[:, :, :dh].transpose(1, 2))  # + content terms (a) + (c)
            a = torch.bmm(torch.softmax(score, dim=-1), win[:, :, dh:])  # (H*B, 1, dh)
            a = a.view(1, HD) if B == 1 else a.view(H, B, dh).transpose(0, 1).reshape(B, HD)
            if not self.gru:
                h = F.layer_norm(torch.addmm(h, a, L["w_o"]), (d,), *L["n1"])
                f = torch.addmm(L["b1"], h, L["w1"]).relu_()
                h = F.layer_norm(torch.addmm(h, f, L["w2"]).add_(L["b2"]), (d,), *L["n2"])
            else:
                h = _gru_gate(h, torch.mm(a, L["w_o"]).relu_(), L["gate1"])
                f = torch.addmm(L["b1"], F.layer_norm(h, (d,), *L["n2"]), L["w1"]).relu_()
                h = _gru_gate(h, torch.addmm(L["b2"], f, L["w2"]).relu_(), L["gate2"])
        if self.out_norm is not None:
            h = F.layer_norm(h, (d,), *self.out_norm)
        self.t += 1
        return torch.addmm(self.b_head, h, self.w_head)  # (B, chunk * C), or the mixture's


def _gru_gate(x: Tensor, y: Tensor, w: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
    w_y, u_x, u_g, bg = w
    wr, wz, wg = torch.mm(y, w_y).chunk(3, dim=-1)
    ur, uz = torch.mm(x, u_x).chunk(2, dim=-1)
    r = torch.sigmoid(wr + ur)
    z = torch.sigmoid(wz + uz - bg)
    hh = torch.tanh(wg + torch.mm(r * x, u_g))
    return x + z * (hh - x)
