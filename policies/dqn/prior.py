"""What the Q-policy reads each step from the pretrained Transformer-XL: its trunk features and its own action.

`PretrainedPrior` is the pretrained folder acting alone (`TXLPolicy.step_scores` then `commands_from` without the
shield: its mixture component, chunk ensembling, mirror view and decoding), step by step with the cached memory,
exposing what `TXLPolicy.select_action` keeps inside:

    h        (B, d)  the trunk's per-step output (the command head's input), this scene's view
    prior    (B, C)  per-bin scores whose per-head argmax is exactly the pretrained command (`prior_scores`)
    proposal (B, A)  that command
    scores   (B, C)  the network's own scores the command was decoded from (log-probabilities after chunk
                     ensembling and the mirror view), kept as `.scores` after each call: what the collision
                     shield ranks the commands it may send instead by

The trunk runs in a `TXLStepper` built on the same network with an identity head, so the stepper returns h itself
(h @ I + 0 is h, bit for bit); the command head is then applied as the stepper applies it (the same addmm on the
same transposed weights), so the scores are those `select_action` computes.

The prior: with `decode: expected` the pretrained command of joint d is the bin nearest u_d, the expected change
plus the residual the last step's rounding left, on the bins' scale (fractional bin index); the prior of bin a is
-|a - u_d| (u_d held within half a bin of the command, so its argmax is that command whatever the rounding), and
the gripper's its log-probabilities. With `decode: argmax` the prior is the scores (log-probabilities) themselves.
After the command actually sent is known, `carry(sent)` updates the decoder's residual as the pretrained decoder
does when its proposal is overruled (a joint that did not get the proposed bin starts afresh).

Shapes: B lanes, D state width, d = d_model, C = sum(action_nvec), A = len(action_nvec), K bins per joint.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor, nn

from policies.txl.acting import ChunkEnsembler, ExpectedDecoder, MirrorView, no_grad
from policies.txl.configuration_txl import TXLConfig
from policies.txl.heads import argmax_commands, head_log_probs, mixture_parts
from policies.txl.network import TransformerXL
from policies.txl.stepper import TXLStepper


def headless(model: TransformerXL) -> TransformerXL:
    """The same network (shared parameters) whose head is the identity map: its stepper returns h (B, d)."""
    d = model.config.d_model
    p = next(model.parameters())
    eye = nn.Linear(d, d).to(device=p.device, dtype=p.dtype)
    with torch.no_grad():
        eye.weight.copy_(torch.eye(d))
        eye.bias.zero_()
    eye.requires_grad_(False)
    out = object.__new__(type(model))
    out.__dict__ = dict(model.__dict__)  # shares config, parameters and submodules ...
    out._modules = {**model._modules, "head": eye}  # ... except the head
    return out


class PretrainedPrior:
    """The pretrained network acting alone, one step per call, for B lanes at once (all reset together).

    `with_prior=False` (a network trained from scratch): only h; prior and proposal are None."""

    def __init__(self, model: TransformerXL, with_prior: bool = True):
        self.model, self.with_prior = model, with_prior
        self.trunk = headless(model)
        self.stepper: TXLStepper | None = None
        self.chunks = ChunkEnsembler()
        self.mirror = MirrorView()
        self.decoder = ExpectedDecoder()
        self.w_head = model.head.weight.detach().t().contiguous()  # as TXLStepper keeps it
        self.b_head = model.head.bias.detach().clone()
        self._pending: tuple[Tensor, Tensor] | None = None  # this step's (proposal, want) until `carry`
        self.scores: Tensor | None = None  # (B, C) the last call's scores (None without a prior)
        self._views = 1  # 2 with the mirror view: the stepper's rows are the lanes, then their reflections

    def reset(self) -> None:
        if self.stepper is not None:
            self.stepper.reset()
        self.chunks.reset()
        self.decoder.reset()
        self._pending = None

    def reset_lanes(self, lanes: Tensor) -> None:
        """Lanes (B,) bool start a new episode at the next call while the others go on (an actor's envs end their
        episodes apart): the same commands as a prior of their own, reset, would give them."""
        rows = lanes.repeat(self._views)  # with the mirror view, lane b's reflection is row B + b
        if self.stepper is not None:
            self.stepper.reset_lanes(rows)
        self.chunks.reset_lanes(rows)
        self.decoder.reset_lanes(lanes)

    def reload(self) -> None:
        """After the trunk's weights changed mid-episode (a trunk that learns, its actors sent new weights): a stepper
        on the new weights that keeps every lane's memory. The cached keys and values were projected by the old
        weights, so the memory is stale until the window has moved past it (R2D2's stale recurrent state); the
        command head is not reread (a Q-policy trained from scratch has no prior)."""
        old = self.stepper
        if old is None:
            return
        new = TXLStepper(self.trunk, batch_size=old.batch_size)
        for a, b in zip(new.layers, old.layers):
            a["kv"] = b["kv"]
        new.t, new.start = old.t, old.start
        self.stepper = new

    def peek(self, states: Tensor, cfg: TXLConfig) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """What `self(states, cfg)` would return, leaving the memory, the chunk votes and the decoder as they were:
        the value of a state no command follows (the last one of an episode cut by its time limit)."""
        snap = self.stepper.snapshot() if self.stepper is not None else None
        votes = None if self.chunks.votes is None else tuple(v.clone() for v in self.chunks.votes)
        t, pending, scores = self.chunks.t, self._pending, self.scores
        out = self(states, cfg)
        if snap is not None:
            self.stepper.restore(snap)
        else:  # the first step: a fresh stepper is where it started
            self.stepper.reset()
        self.chunks.votes, self.chunks.t, self._pending = votes, t, pending
        self.scores = scores
        return out

    @no_grad
    def __call__(self, states: Tensor, cfg: TXLConfig) -> tuple[Tensor, Tensor | None, Tensor | None]:
        """states (B, D) -> (h (B, d), prior (B, C) or None, proposal (B, A) or None)."""
        B = states.size(0)
        mirror = cfg.mirror and self.with_prior
        self._views = 2 if mirror else 1
        if mirror:  # the reflected scene as B more lanes of the same network, each with its own memory
            scale, shift, cols = self.mirror.tools(cfg, states.device)
            states = torch.cat([states, self.mirror.states(states, cfg, (scale, shift))])  # (2B, D)
        if self.stepper is None or self.stepper.batch_size != states.size(0):
            self.stepper = TXLStepper(self.trunk, batch_size=states.size(0))
        with torch.inference_mode():
            hh = self.stepper.step(states)  # (B', d): the identity head returns h
            logits = torch.addmm(self.b_head, hh, self.w_head) if self.with_prior else None  # (B', chunk * C ..)
        # clones out of inference mode (outside a caller's own inference mode): ordinary tensors, which autograd,
        # the chunk votes and the decoder may keep
        h = hh[:B].clone()
        if not self.with_prior:
            return h, None, None
        logits = logits.clone()
        if cfg.mixture > 1:  # the likeliest component's heads, as NetworkActor
            comp, log_pi = mixture_parts(logits, cfg.mixture, cfg.chunk * sum(cfg.action_nvec))
            logits = comp[torch.arange(logits.size(0)), log_pi.argmax(-1)]
        scores = self.chunks(logits, cfg) if cfg.chunk > 1 else logits  # (B', C)
        if mirror:  # the mean of the two views' per-head probabilities, in this scene's frame (step_scores)
            p = head_log_probs(scores, cfg.action_nvec).exp()
            scores = (0.5 * (p[:B] + p[B:, cols])).clamp_min(1e-30).log()
        self.scores = scores
        if cfg.decode == "expected":
            proposal, want = self.decoder.propose(scores, cfg)
            self._pending = (proposal, want)
            return h, prior_scores(scores, proposal, want, cfg), proposal
        return h, scores, argmax_commands(scores, cfg.action_nvec)

    def carry(self, sent: Tensor) -> None:
        """The command sent this step (B, A): the expected decoder's residual for the next one."""
        if self._pending is not None:
            proposal, want = self._pending
            self.decoder.carry(sent if not torch.equal(sent, proposal) else proposal, proposal, want)
            self._pending = None


@functools.lru_cache(maxsize=8)
def _bin_tools(deltas: tuple[float, ...], dtype, device) -> tuple[Tensor, Tensor]:
    """(deltas (K,), bin indices (K,)) as tensors, made once per setting (outside inference mode)."""
    with torch.inference_mode(False):
        return (torch.tensor(deltas, dtype=dtype, device=device),
                torch.arange(len(deltas), dtype=dtype, device=device))


def fractional_bins(want: Tensor, deltas: Tensor) -> Tensor:
    """Joint-target changes (..., n) rad -> positions on the bins' scale (..., n): bin k at deltas[k], linear in
    between, clamped to [0, K - 1]. Its nearest integer is the bin `bucketize(want, midpoints)` picks."""
    K = deltas.numel()
    k = torch.bucketize(want, deltas).clamp(1, K - 1)  # the segment [deltas[k-1], deltas[k]]
    lo, hi = deltas[k - 1], deltas[k]
    return ((k - 1).to(want.dtype) + (want - lo) / (hi - lo)).clamp(0, K - 1)


def prior_scores(scores: Tensor, proposal: Tensor, want: Tensor, cfg: TXLConfig) -> Tensor:
    """The expected decoding as per-bin scores (B, C): joints -|a - u_d| with u_d within 0.49 bins of the proposed
    bin (so the per-head argmax is the proposal), the gripper's log-probabilities."""
    K, B = cfg.action_nvec[0], scores.size(0)
    deltas, bins = _bin_tools(tuple(cfg.command_deltas), scores.dtype, scores.device)
    prop = proposal[:, :6].to(scores.dtype)  # (B, 6)
    u = prop + (fractional_bins(want, deltas) - prop).clamp(-0.49, 0.49)
    joints = -(bins - u[..., None]).abs()  # (B, 6, K)
    rest = head_log_probs(scores, cfg.action_nvec)[:, 6 * K:]
    return torch.cat([joints.reshape(B, 6 * K), rest], dim=-1)
