"""Transformer-XL policy: sensor-state sequence -> factorised joint-command logits (paper 3.2).

Z. Dai et al., "Transformer-XL: Attentive Language Models Beyond a Fixed-Length Context", ACL 2019
(arXiv 1901.02860): relative positional attention with the global biases u, v and the relative-shift trick,
sinusoidal relative encodings, segment-level recurrence with a stop-gradient memory. Optional GRU gating from
E. Parisotto et al., "Stabilizing Transformers for Reinforcement Learning", ICML 2020 (GTrXL).
The reference is kimiyoung/transformer-xl `mem_transformer.py` (RelPartialLearnableMultiHeadAttn); deviations
are commented where they happen.

Read top to bottom:
  TXLPolicy         LeRobot wrapper: reset / select_action / forward -> (loss, info), hub-style loading
  TransformerXL     the core nn.Module: forward(states, memory, images, actions) -> (logits, memory)
  AutoregressiveHead  optional: each action dimension's logits also conditioned on the bins of the ones before it
  ImageEncoder      optional: camera frame -> features, joined to the state before the input projection
  SetEncoder        optional: the state's sets (e.g. obstacle slots) -> pooled features, joined likewise
  ArmKinematics     optional: joint targets -> D-H frame origins and TCP in metres, joined likewise and given to
                    the SetEncoder for each element's offset and clearance to every link (and, optionally, that
                    clearance's joint-space gradient); optionally the goal's offset from the TCP and J^T of it
  TXLLayer, RelMultiHeadAttention, PositionwiseFF, GRUGate, SinusoidalEmbedding   its layers
  TXLMemory         per-layer stop-gradient memory of the training forward, with per-lane validity
  TXLStepper        one-step inference with cached keys/values in preallocated ring buffers
  txl_cross_entropy, argmax_commands, rel_shift   pure helpers

Shapes: B lanes (episodes in parallel), T steps in the segment, M memory steps, K = M + T keys, D state width,
d = d_model, H heads of width dh, C = sum(action_nvec) logits, A = len(action_nvec) action dimensions,
N cameras with frames of 3 x h x w (uint8, or float in [0, 1] as LeRobot passes images).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from armdata.constants import ACTION, OBS_STATE
from armdata.errors import ConfigError
from policies.txl.configuration_txl import TXLConfig

# ================================================================================================================
# Policy wrapper
# ================================================================================================================


class TXLPolicy(PreTrainedPolicy):
    """LeRobot policy around `TransformerXL`.

    `select_action` runs one step with the cached memory (`TXLStepper`): O(mem_len) work per decision, never a
    recompute of the history. Call `reset()` at every episode start (it clears the memory; LeRobot's rollout
    loops do). `forward(batch)` is the cross-entropy of formula 17 for LeRobot's trainer (whole sequences, no
    memory); `armdata pretrain` trains segment by segment with memory through `forward_segment`.
    """

    config_class = TXLConfig
    name = "txl"

    def __init__(self, config: TXLConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        if not isinstance(config, TXLConfig):
            raise TypeError(f"TXLPolicy needs a TXLConfig (policy type 'txl'), got {type(config).__name__} "
                            f"(policy type {getattr(config, 'type', '?')!r})")
        super().__init__(config)
        if not config.action_nvec and dataset_meta is not None:  # lerobot's make_policy on an armdata dataset
            config.action_nvec = _nvec_from_dataset_root(getattr(dataset_meta, "root", None))
        config.validate_features()
        self.model = TransformerXL(config)
        self._stepper: TXLStepper | None = None
        self._stepper_version: tuple | None = None
        self._shield_key: tuple | None = None  # the setting the shield's constants were built for
        self._tools_key: tuple | None = None  # the setting the collision check's constants were built for
        self._shield_history: Tensor | None = None  # (B, h, 6) the shield's last joint targets, this episode
        self._chunk_votes: tuple[Tensor, Tensor] | None = None  # (B, chunk, C) weighted probabilities, (B, chunk)
        self._residual: Tensor | None = None  # (B, 6) rad: decode="expected"'s rounding left over, this episode
        self._decode_key: tuple | None = None  # the setting expected_commands' constants were built for
        self._mirror_key: tuple | None = None  # the setting the mirror image's constants were built for
        self._mirror_cache: tuple[Tensor, Tensor, Tensor] | None = None  # (D,) scale, (D,) shift, (C,) columns
        # ensemble > 1: the other networks, each a one-network TXLPolicy of this config (its own stepper and chunk
        # votes), acting with this one's acting fields (`step_scores`)
        self.members: nn.ModuleList | None = None
        if config.ensemble > 1:
            one = copy.copy(config)
            one.ensemble = 1
            self.members = nn.ModuleList(TXLPolicy(one) for _ in range(config.ensemble - 1))

    # --- LeRobot interface -------------------------------------------------------------------------------------
    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        """Clear the memory (episode boundary) and the shield's history. Cached fused weights are rebuilt if the
        weights changed."""
        self._shield_history = None
        self._chunk_votes = None
        self._residual = None
        for m in self.members or ():
            m.reset()
        if self._stepper is not None and self._stepper_version == self._weights_version():
            self._stepper.reset()
        else:
            self._stepper = None

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One decision per lane: batch[OBS_STATE] (B, D) (and each camera's batch[observation.images.<cam>]
        (B, 3, h, w)) -> command bins (B, A) int64 (argmax per head; with the autoregressive head, each given the
        bins chosen before it; with action chunks, of the ensembled probabilities, `chunk_logits`; with the shield,
        `shielded_commands`)."""
        return self.commands_from(batch[OBS_STATE], self.step_scores(batch))

    @torch.no_grad()
    def step_scores(self, batch: dict[str, Tensor]) -> Tensor:
        """The first half of `select_action`: one step with the cached memory (and the chunk ensemble's votes) ->
        (B, C) scores whose per-head argmax is the greedy command: logits, or with action chunks the ensembled
        log-probabilities. An ensemble of policies (`closed_loop.EnsembleController`) averages these; so does an
        ensemble folder (config.ensemble > 1): the log of its networks' mean per-head probabilities."""
        states, images = batch[OBS_STATE], self.images_of(batch)
        if self.members is None and not self.config.mirror:
            return self.network_scores(states, images)
        B, nvec = states.size(0), self.config.action_nvec
        if self.config.mirror:  # the mirror image as B more lanes, each with its own memory and chunk votes
            states = torch.cat([states, self.mirror_states(states)])  # (2B, D)
        probs = []  # (B or 2B, C) per network
        for net in (self, *(self.members or ())):
            net.config = self.config  # the acting fields set on the ensemble (chunk_decay, ...) hold for every network
            probs.append(head_log_probs(net.network_scores(states, images), nvec).exp())
        p = torch.stack(probs).mean(0)
        if self.config.mirror:
            p = 0.5 * (p[:B] + p[B:, self.mirror_columns()])  # the mirror view's bins back in this scene's frame
        return p.clamp_min(1e-30).log()  # (B, C)

    @torch.no_grad()
    def network_scores(self, states: Tensor, images: Tensor | None = None) -> Tensor:
        """This one network's step (its memory, its chunk votes): states (B, D) -> (B, C) logits, or with action
        chunks the ensembled log-probabilities."""
        logits = self.step_logits(states, images)
        return self.chunk_logits(logits) if self.config.chunk > 1 else logits

    # --- mirror image (policy.mirror, armdata pretrain --mirror_augment) -------------------------------------------
    def _mirror_tools(self, device) -> tuple[Tensor, Tensor, Tensor]:
        cfg = self.config
        key = (tuple(cfg.mirror_signs), tuple(cfg.mirror_joint_signs), tuple(map(tuple, cfg.state_range)),
               tuple(cfg.action_nvec), str(device))
        if self._mirror_key != key:
            cfg.check_mirror()
            s = torch.tensor(cfg.mirror_signs, dtype=torch.float32)
            low, high = torch.tensor(cfg.state_range, dtype=torch.float32).unbind(-1)
            span = high - low
            # the cleaning's x = (raw - low) / span (0 where span is 0): raw -> -raw is x -> -x - 2 low / span
            flip = (s < 0) & (span > 0)
            scale = torch.where(flip, -1.0, 1.0)
            shift = torch.where(flip, -2 * low / torch.where(span > 0, span, 1.0), 0.0)
            cols = torch.arange(sum(cfg.action_nvec))
            for j, (start, k) in enumerate(zip(head_offsets(cfg.action_nvec), cfg.action_nvec)):
                if j < len(cfg.mirror_joint_signs) and cfg.mirror_joint_signs[j] < 0:
                    cols[start:start + k] = cols[start:start + k].flip(0)  # bin i <-> bin K - 1 - i
            self._mirror_cache = (scale.to(device), shift.to(device), cols.to(device))
            self._mirror_key = key
        return self._mirror_cache

    def mirror_states(self, states: Tensor) -> Tensor:
        """(..., D) normalised states -> those of the scene reflected in the base's x-z plane (y -> -y, the arm's
        mirrored joints turned the other way): what the cleaning makes of the reflected raw readings, clamped to
        [0, 1] as it clamps a reading beyond its dataset's range."""
        scale, shift, _ = self._mirror_tools(states.device)
        return torch.addcmul(shift, states, scale).clamp_(0.0, 1.0)

    def mirror_columns(self) -> Tensor:
        """(C,) column order that turns per-head scores of the mirror image into this scene's (and back)."""
        return self._mirror_tools(self.model_device)[2]

    def mirror_bins(self, actions: Tensor) -> Tensor:
        """(..., A) command bins -> the mirror image's (a mirrored joint's bin i becomes K - 1 - i)."""
        cfg = self.config
        self._mirror_tools(actions.device)
        out = actions.clone()
        for j, sgn in enumerate(cfg.mirror_joint_signs):
            if sgn < 0:
                out[..., j] = cfg.action_nvec[j] - 1 - actions[..., j]
        return out

    @property
    def model_device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.no_grad()
    def commands_from(self, states: Tensor, scores: Tensor) -> Tensor:
        """The second half of `select_action`: states (B, D), scores (B, C) -> command bins (B, A): the argmax per
        head, or with decode="expected" `expected_commands`; either through `shielded_commands` with the shield."""
        proposal = want = None
        if self.config.decode == "expected":
            proposal, want = self.expected_commands(scores)
        if self.config.shield:
            out = self.shielded_commands(states, scores, proposal)
        else:
            out = proposal if proposal is not None else argmax_commands(scores, self.config.action_nvec)
        if want is not None:
            # what rounding left carries to the next step; a joint the shield overruled starts afresh
            kept = out[:, :6] == proposal[:, :6]
            self._residual = torch.where(kept, want - self._decode_deltas[out[:, :6]], 0.0)
        return out

    @torch.no_grad()
    def expected_commands(self, scores: Tensor) -> tuple[Tensor, Tensor]:
        """decode="expected": scores (B, C) -> (command bins (B, A), wanted joint-target changes (B, 6) rad).

        Each joint wants its expected change under the step's probabilities, sum_k p_k deltas_k, plus the residual
        the last step's rounding left (`commands_from` keeps it); its bin is the one nearest to that, as the
        expert's `CommandCodec.encode` rounds. Error diffusion: over an episode the executed changes sum to the
        expected ones within half a bin, where argmax would round every step the same way. The gripper keeps its
        argmax."""
        cfg = self.config
        K, B = cfg.action_nvec[0], scores.size(0)
        key = (tuple(cfg.command_deltas), scores.device, scores.dtype)
        if self._decode_key != key:
            if len(cfg.command_deltas) != K:
                raise ConfigError(f"policy.decode='expected' needs command_deltas of the {K} bins per joint, got "
                                  f"{len(cfg.command_deltas)} values (armdata pretrain fills them)")
            self._decode_deltas = torch.tensor(cfg.command_deltas, dtype=scores.dtype, device=scores.device)
            self._decode_edges = 0.5 * (self._decode_deltas[1:] + self._decode_deltas[:-1])  # (K - 1,) ascending
            self._decode_key = key
        p = torch.softmax(scores[:, :6 * K].reshape(B, 6, K), -1)  # (B, 6, K)
        want = p @ self._decode_deltas  # (B, 6) rad
        if self._residual is not None and self._residual.shape == want.shape:
            want = want + self._residual
        out = argmax_commands(scores, cfg.action_nvec)  # (B, A): the gripper's bin
        out[:, :6] = torch.bucketize(want, self._decode_edges)
        return out, want

    def images_of(self, batch: dict[str, Tensor]) -> Tensor | None:
        """The cameras' frames of a batch stacked on a camera axis: (..., 3, h, w) each -> (..., N, 3, h, w)."""
        if not self.config.cameras:
            return None
        missing = [k for k in self.config.image_keys if k not in batch]
        if missing:
            raise KeyError(f"this policy sees cameras {self.config.cameras}: the batch lacks {missing} "
                           f"(keys: {sorted(batch)})")
        return torch.stack([batch[k] for k in self.config.image_keys], dim=-4)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, 1, A): this policy decides one step at a time (it advances the memory like select_action)."""
        return self.select_action(batch)[:, None]

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Cross-entropy on whole sequences without memory (LeRobot trainer path).

        batch[OBS_STATE] (B, T, D) or (B, D); batch[ACTION] (B, T, A) or (B, A); optional "action_is_pad" (B, T).
        """
        self._check_trainable()
        states, actions, images = batch[OBS_STATE], batch[ACTION], self.images_of(batch)
        if states.dim() == 2:
            states, actions = states[:, None], actions[:, None]
            images = None if images is None else images[:, None]
        valid = ~batch["action_is_pad"] if "action_is_pad" in batch else None
        if valid is not None and valid.dim() == 1:
            valid = valid[:, None]
        logits, _ = self.model(states, images=images, actions=actions)
        ahead = None
        if self.config.chunk > 1:  # the later commands of the same sequence, shifted in
            T, n = actions.size(1), self.config.chunk - 1
            idx = torch.arange(T, device=actions.device)[:, None] + torch.arange(1, n + 1, device=actions.device)
            ok = (idx < T).expand(actions.size(0), -1, -1)  # (B, T, n)
            idx = idx.clamp(max=T - 1)
            if valid is not None:
                ok = ok & valid[:, idx]
            ahead = (actions[:, idx], ok)
        loss, per_head = self.chunk_loss(logits, actions, valid, None, ahead)
        return loss, {"ce": per_head.sum().item(), **{f"ce_{i}": v for i, v in enumerate(per_head.tolist())}}

    # --- Transformer-XL training and inference -----------------------------------------------------------------
    def forward_segment(self, states: Tensor, actions: Tensor, valid: Tensor, memory: TXLMemory | None,
                        weight: Tensor | None = None, images: Tensor | None = None,
                        ahead: tuple[Tensor, Tensor] | None = None, ahead_weight: float = 1.0,
                        avoid: Tensor | None = None, avoid_weight: float = 0.0,
                        veto_weight: float = 0.0, veto_margin: float = 0.005, imitate: Tensor | None = None
                        ) -> tuple[Tensor, Tensor, TXLMemory]:
        """One training segment with recurrence: (loss, per-head CE (A,) of the current step, memory for the next
        segment).

        states (B, T, D) float; actions (B, T, A) int64; valid (B, T) bool (False = padding after an episode end);
        memory from the previous segment (lanes reset by the caller at episode starts), or None for a fresh one;
        weight (B, T, A) per-step, per-head loss weights (see `txl_cross_entropy`); images (B, T, N, 3, h, w) when
        the policy has cameras; ahead, with chunk > 1: the episode's next chunk - 1 commands (B, T, chunk - 1, A)
        and which of them exist (B, T, chunk - 1) (`data.SegmentBatch.ahead`), their mean CE added to the loss
        times ahead_weight; avoid (B, T, 6, K) bool, the joint bins that would collide (`colliding_bins`), their
        `avoid_loss` added times avoid_weight; veto_weight > 0: `veto_loss` at veto_margin added times it;
        imitate (B, T) bool: the steps whose commands the cross-entropy (and per_head) counts, of the valid ones
        (the others train the veto alone; with none, per_head is zeros).
        """
        self._check_trainable()
        if self.config.mixture > 1 and (avoid_weight > 0 or veto_weight > 0):
            raise ConfigError(f"policy.mixture={self.config.mixture} is invalid with avoid_weight={avoid_weight} / "
                              f"veto_weight={veto_weight}: those losses read one factorised head (allowed: 0)")
        if memory is None:
            memory = TXLMemory.empty(self.config, states.size(0), states.device, states.dtype)
        logits, memory = self.model(states, memory, valid, images, actions)
        ce_valid = valid  # chunk_loss masks the later commands by it too
        if imitate is not None:
            ce_valid = imitate if valid is None else valid & imitate
        if ce_valid is None or bool(ce_valid.any()):
            loss, per_head = self.chunk_loss(logits, actions, ce_valid, weight, ahead, ahead_weight)
        else:  # nothing imitated here: the veto alone
            loss, per_head = logits.sum() * 0.0, logits.new_zeros(len(self.config.action_nvec))
        if avoid is not None and avoid_weight > 0:
            loss = loss + avoid_weight * self.avoid_loss(logits, avoid, valid)
        if veto_weight > 0:
            loss = loss + veto_weight * self.veto_loss(states, logits, valid, veto_margin)
        return loss, per_head, memory

    def _check_trainable(self) -> None:
        if self.members is not None:
            raise ConfigError(f"policy.ensemble={self.config.ensemble}: an ensemble folder acts but does not train; "
                              "train one-network folders (policy.ensemble=1) and join them with `armdata ensemble`")

    def veto_loss(self, states: Tensor, logits: Tensor, valid: Tensor | None, margin: float) -> Tensor:
        """The shield's corrections as a loss: states (B, T, D), logits (B, T, >= C) -> the cross-entropy towards the
        command the shield would pick instead (`_shield_choose` at `margin`, as on an episode's first step: no
        history, no unstick), on the joints it changes, summed over the steps whose greedy joint command (the argmax
        per joint, as the policy acts) brings the arm's capsules within `margin` m of an obstacle, per valid step.
        What the shield does at acting time, trained into the weights on the states given (the policy's own, from
        `veto_datasets`, are where it acts)."""
        self.check_collision_loss("the veto loss (veto_weight > 0)")
        self._shield_tools(states)
        cfg = self.config
        nvec, K = cfg.action_nvec, cfg.action_nvec[0]
        B, T = logits.shape[:2]
        flat_s, flat_l = states.reshape(B * T, -1), logits[..., :sum(nvec)].reshape(B * T, -1).detach()
        with torch.no_grad():
            q = self.model.kin.joint_angles(flat_s)  # (BT, 6) rad
            greedy = argmax_commands(flat_l, nvec)[:, :6]
            centres, radii = self.model.sets.spheres(flat_s)
            vetoed = self._capsules(self._targets_after(q, greedy), centres, radii) < margin  # (BT,)
            if valid is not None:
                vetoed &= valid.reshape(-1)
            idx = vetoed.nonzero()[:, 0]  # (V,)
            target = self._shield_choose(flat_s[idx], flat_l[idx], q[idx], q[idx, None], False, margin)[:, :6]
            changed = target != greedy[idx]  # (V, 6): the joints the shield moves otherwise
        n = valid.sum() if valid is not None else torch.tensor(B * T)
        lp = torch.log_softmax(logits[..., :6 * K].reshape(B * T, 6, K)[idx], -1)  # (V, 6, K)
        nll = -lp.gather(-1, target[..., None])[..., 0]  # (V, 6)
        return torch.where(changed, nll, 0.0).sum() / n.clamp_min(1)

    def avoid_loss(self, logits: Tensor, avoid: Tensor, valid: Tensor | None) -> Tensor:
        """Unlikelihood of the colliding bins: logits (B, T, >= 6K) (the current command's joint heads first),
        avoid (B, T, 6, K) bool -> sum of -log(1 - p_j(b)) over the avoided (j, b), per valid step. The labels
        only say which command is right; this says which neighbours of it are wrong, where a bin's step decides
        a collision (the demonstrations keep clear of obstacles, so they never show it)."""
        B, T, _, K = avoid.shape
        lp = torch.log_softmax(logits[..., :6 * K].reshape(B, T, 6, K), -1)
        nll = -torch.log1p(-lp.exp().clamp(max=1 - 1e-6))  # (B, T, 6, K) -log(1 - p)
        if valid is not None:
            avoid = avoid & valid[..., None, None]
        n = valid.sum() if valid is not None else torch.tensor(B * T)
        return torch.where(avoid, nll, 0.0).sum() / n.clamp_min(1)

    def chunk_loss(self, logits: Tensor, actions: Tensor, valid: Tensor | None, weight: Tensor | None,
                   ahead: tuple[Tensor, Tensor] | None, ahead_weight: float = 1.0) -> tuple[Tensor, Tensor]:
        """logits (B, T, chunk * C) -> (loss, per-head CE (A,) of the current step): formula 17 on the current
        command, plus ahead_weight times the mean CE of the later ones over every (step, offset) that exists. In
        eval mode without `ahead` (validation, which reports the current command's CE alone) that term is skipped."""
        nvec, n = self.config.action_nvec, self.config.chunk - 1
        C = sum(nvec)
        with_later = n > 0 and (ahead is not None or self.training)
        if with_later and ahead is None:
            raise ValueError(f"policy.chunk={self.config.chunk}: training needs the next {n} commands of each step "
                             "(ahead=(commands (B, T, chunk - 1, A), exist (B, T, chunk - 1)))")
        if self.config.mixture > 1:
            return self.mixture_loss(logits, actions, valid, weight, ahead if with_later else None, ahead_weight)
        loss, per_head = txl_cross_entropy(logits[..., :C], actions, nvec, valid, weight)
        if not with_later:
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

    def mixture_loss(self, logits: Tensor, actions: Tensor, valid: Tensor | None, weight: Tensor | None,
                     ahead: tuple[Tensor, Tensor] | None, ahead_weight: float = 1.0) -> tuple[Tensor, Tensor]:
        """policy.mixture > 1: logits (B, T, M * chunk * C + M) -> (loss, per-head CE (A,) of the current step under
        the mixture's marginals). Per step, -log sum_m pi_m exp(l_m0 + ahead_weight * mean_a l_ma): l_m0 the current
        command's log-likelihood under component m, l_ma the later ones' that exist, so one component must explain
        the whole chunk (with M = 1 this is `chunk_loss`'s factorised sum). Without `ahead` (validation; `chunk_loss`
        decides) the current command's alone, comparable to the factorised head's summed CE."""
        if weight is not None:
            raise ConfigError(f"policy.mixture={self.config.mixture} trains on each step's joint likelihood: per-head "
                              "loss weights (change_weight, clearance_weight, start_weight) are allowed only at 1")
        nvec, n = self.config.action_nvec, self.config.chunk - 1
        C, B, T = sum(nvec), actions.size(0), actions.size(1)
        comp, log_pi = self.mixture_parts(logits)  # (B, T, M, chunk * C), (B, T, M)
        M = comp.size(2)
        logp = head_log_probs(comp.unflatten(-1, (n + 1, C)), nvec)  # (B, T, M, chunk, C)
        offsets = torch.tensor(head_offsets(nvec), device=actions.device)  # (A,) each head's first column
        cols = (actions + offsets)[:, :, None, :].expand(B, T, M, -1)  # (B, T, M, A)
        now = logp[:, :, :, 0].gather(-1, cols)  # (B, T, M, A) log p_m(current bin) per head
        total = log_pi + now.sum(-1)  # (B, T, M)
        if ahead is not None:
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

    @torch.no_grad()
    def chunk_logits(self, logits: Tensor) -> Tensor:
        """Temporal ensembling of action chunks: this step's logits (B, chunk * C) -> (B, C) log-probabilities.

        Step t's command is chosen from sum_a w_a p_{t-a}(offset a) / sum_a w_a over the steps t - a of this
        episode that predicted it (a < chunk), w_a = exp(-chunk_decay * a), per head. Without chunk_ensemble, this
        step's current-command logits. `reset()` forgets the votes."""
        cfg = self.config
        nvec, k = cfg.action_nvec, cfg.chunk
        C, B = sum(nvec), logits.size(0)
        if not cfg.chunk_ensemble:
            return logits[:, :C]
        p = head_log_probs(logits.view(B, k, C), nvec).exp()  # (B, k, C): what this step says of steps t .. t+k-1
        w = torch.exp(-cfg.chunk_decay * torch.arange(k, device=logits.device, dtype=logits.dtype))  # (k,) by age
        votes = self._chunk_votes
        if votes is None or votes[0].size(0) != B:
            votes = (torch.zeros_like(p), torch.zeros(B, k, device=p.device, dtype=p.dtype))
        acc, wsum = votes[0] + w[:, None] * p, votes[1] + w  # offset a of this step is a steps old when used
        now = acc[:, 0] / wsum[:, :1]  # (B, C)
        self._chunk_votes = (torch.cat([acc[:, 1:], torch.zeros_like(acc[:, :1])], 1),
                             torch.cat([wsum[:, 1:], torch.zeros_like(wsum[:, :1])], 1))
        return now.clamp_min(1e-30).log()

    @torch.no_grad()
    def min_clearance(self, states: Tensor) -> Tensor:
        """Normalised states (..., D) -> (...,) m: the smallest clearance (distance - radius) between an obstacle
        and a segment between the joint targets' arm points (`SetEncoder.nearest`), as the policy's input sees it.
        Needs kinematics and a set of spheres (set_inputs)."""
        model = self.model
        if model.kin is None or model.sets is None or not model.sets.geometry:
            raise ValueError("min_clearance needs policy.kinematics=true and a set input (policy.set_inputs)")
        _, clear, _ = model.sets.nearest(states, model.kin(states))  # (..., N, S)
        return clear.flatten(-2).amin(-1)

    def check_collision_loss(self, what: str) -> None:
        """ConfigError naming what keeps a collision-based loss (`what`) from working with this policy."""
        problems = [p for p in self.config.shield_problems() if "shield_topk" not in p]  # the shield's needs, but k
        if problems:
            raise ConfigError(f"{what} is invalid for this policy: "
                              + "; ".join(p.replace("shield needs", "it needs") for p in problems))

    def _collision_tools(self, states: Tensor) -> None:
        """Build the capsules, the bins' joint steps and the joint ranges (the shield's and `colliding_bins`'
        check) for states' device and dtype, once per setting."""
        cfg, dev = self.config, states.device
        key = (tuple(cfg.command_deltas), dev, states.dtype)
        if self._tools_key == key:
            return
        self._tools_key = key
        self._capsules = ArmCapsules(self.model.kin, cfg.kin_arm).to(dev)
        self._deltas = torch.tensor(cfg.command_deltas, dtype=states.dtype, device=dev)
        # the env clips joint targets to the joints' ranges: a command past a limit moves nothing there
        from armdata.sim.scene import JOINT_RANGE_DEG

        self._joint_range = torch.tensor(JOINT_RANGE_DEG, dtype=states.dtype, device=dev).deg2rad().T  # (2, 6)

    def _targets_after(self, q: Tensor, bins: Tensor) -> Tensor:
        """Joint targets q (..., 6) rad and joint bins (..., 6) -> the next joint targets, clipped to the joints'
        ranges as the env clips them (a command past a limit moves nothing there)."""
        lo, hi = self._joint_range
        return torch.clamp(q + self._deltas[bins], lo, hi)

    @torch.no_grad()
    def colliding_bins(self, states: Tensor, actions: Tensor, margin: float) -> Tensor:
        """The negatives of the collision loss (`avoid_loss`): states (T, D) normalised, commands (T, A) ->
        (T, 6, K) bool, True where setting joint j of the command to bin b (the other joints as commanded)
        brings the arm's capsules within `margin` m of an obstacle while the command itself keeps it. Steps
        whose own command breaks the margin have none (the demonstration is not told it collides)."""
        self.check_collision_loss("the collision loss (avoid_weight > 0)")
        K = self.config.action_nvec[0]
        self._collision_tools(states)
        T, dev = states.size(0), states.device
        q = self.model.kin.joint_angles(states)  # (T, 6) rad
        centres, radii = self.model.sets.spheres(states)  # (T, N, 3), (T, N)
        j = torch.arange(6 * K, device=dev) // K
        cand = actions[:, None, :6].repeat(1, 1 + 6 * K, 1)  # (T, 1 + 6K, 6): the command, then each change
        cand[:, 1 + torch.arange(6 * K, device=dev), j] = torch.arange(6 * K, device=dev) % K
        nxt = self._targets_after(q[:, None], cand)  # (T, 1 + 6K, 6)
        n = cand.size(1)
        room = self._capsules(nxt, centres[:, None].expand(-1, n, -1, -1), radii[:, None].expand(-1, n, -1))
        bad = (room[:, 1:] < margin) & (room[:, :1] >= margin)  # (T, 6K)
        return bad.view(T, 6, K)

    @torch.no_grad()
    def shielded_commands(self, states: Tensor, logits: Tensor, proposal: Tensor | None = None) -> Tensor:
        """The collision shield (config.shield): states (B, D), factorised logits (B, C) -> command bins (B, A).

        The greedy command (the argmax, or `proposal` (B, A) when given: decode="expected"), unless its joint targets
        bring the arm's capsules within shield_margin of an obstacle. Then the most likely (sum of the joints'
        log-probabilities) of the candidates that keep the margin, taken in this order:
          1. of the k^6 commands made of each joint's k most likely bins (k = shield_topk; holding the joint
             replaces the k-th when it is not among them), one that leads to joint targets not among the last
             shield_history ones (so not holding still: a memoryless policy in an unchanged state would ask for
             the blocked command again, for ever);
          2. of the 6 K commands that move one joint by any bin and hold the others, likewise (a way back out when
             every likely command goes on towards the obstacle);
          3. of the k^6, any (holding still included);
          4. none keeps the margin: the k^6 command with the most room.
        Joint targets are clipped to the joints' ranges, as the env clips them, so a command past a limit is
        checked (and counted as a revisit) where it really leaves the arm. The gripper keeps its greedy bin.
        `reset()` forgets the history."""
        cfg = self.config
        self._shield_tools(states)
        q = self.model.kin.joint_angles(states)  # (B, 6) rad
        B = states.size(0)
        hist = self._shield_history
        hist = q[:, None] if hist is None or hist.size(0) != B else torch.cat([hist, q[:, None]], 1)
        self._shield_history = hist = hist[:, -cfg.shield_history:]  # (B, h, 6), now included
        return self._shield_choose(states, logits, q, hist, cfg.shield_unstick, cfg.shield_margin, proposal)

    def _shield_tools(self, states: Tensor) -> None:
        """The shield's constants for states' device and dtype, checked and built once per setting."""
        cfg = self.config
        k, K, dev = cfg.shield_topk, cfg.action_nvec[0] if cfg.action_nvec else 0, states.device
        key = (k, tuple(cfg.command_deltas), dev, states.dtype)
        if self._shield_key == key:
            return
        cfg.check_shield()
        self._collision_tools(states)
        self._combos = torch.cartesian_prod(*[torch.arange(k, device=dev)] * 6)  # (M, 6) ranks
        single = torch.full((6 * K, 6), K // 2, device=dev)  # (S, 6): one joint moves by any bin
        single[torch.arange(6 * K), torch.arange(6 * K) // K] = torch.arange(6 * K, device=dev) % K
        self._singles = single
        self._shield_key = key

    def _shield_choose(self, states: Tensor, logits: Tensor, q: Tensor, hist: Tensor, unstick: bool,
                       margin: float, proposal: Tensor | None = None) -> Tensor:
        """The shield's rule (`shielded_commands`) for states (B, D), logits (B, C), their joint targets q (B, 6) and
        the last joint targets hist (B, h, 6) (q included), at `margin` m -> command bins (B, A); `proposal`
        (B, A) replaces the argmax as the command checked first."""
        cfg, model, dev = self.config, self.model, states.device
        k, K, B = cfg.shield_topk, cfg.action_nvec[0], states.size(0)
        greedy = argmax_commands(logits, cfg.action_nvec) if proposal is None else proposal  # (B, A)

        def revisits(targets: Tensor, T: list[Tensor]) -> Tensor:  # (B, n, 6) -> (B, n): one of the last again
            # (the bins are discrete: a revisited target is equal up to rounding); T: the targets' transforms
            back = ((targets.unsqueeze(2) - hist.unsqueeze(1)).abs().amax(-1) < 1e-5).any(-1)
            if cfg.shield_fresh > 0:  # or the TCP back near where one of them had it
                tcp = model.kin.flange_tcp(T[-1])  # (B, n, 3)
                near = (tcp.unsqueeze(2) - model.kin.tcp(hist).unsqueeze(1)).norm(dim=-1)
                back |= (near < cfg.shield_fresh).any(-1)
            return back

        centres, radii = model.sets.spheres(states)  # (B, N, 3), (B, N)
        then = self._targets_after(q, greedy[:, :6])  # (B, 6)
        T_then = model.kin.transforms(then)  # posed once, for the capsules and the TCP
        passes = self._capsules(then, centres, radii, T_then) >= margin  # (B,)
        if unstick:  # going back to a recent target (holding still included) is a stall
            passes &= ~revisits(then.unsqueeze(1), [t.unsqueeze(1) for t in T_then])[:, 0]
        if bool(passes.all()):
            return greedy  # the usual case: one check, not k^6 + 6 K
        lp = torch.log_softmax(logits[:, :6 * K].view(B, 6, K), -1)  # (B, 6, K)
        top_bin = lp.topk(k, -1).indices  # (B, 6, k), most likely first
        held = (top_bin == K // 2).any(-1)  # (B, 6)
        top_bin[..., -1] = torch.where(held, top_bin[..., -1], K // 2)
        joint = torch.arange(6, device=dev)
        M = len(self._combos)
        bins = torch.cat([top_bin[:, joint, self._combos], self._singles.expand(B, -1, -1)], 1)  # (B, M + S, 6)
        score = lp.gather(-1, bins.transpose(1, 2)).sum(1)  # (B, M + S)
        nxt = self._targets_after(q.unsqueeze(1), bins)  # (B, M + S, 6)
        n = bins.size(1)
        T_nxt = model.kin.transforms(nxt)
        room = self._capsules(nxt, centres.unsqueeze(1).expand(-1, n, -1, -1),
                              radii.unsqueeze(1).expand(-1, n, -1), T_nxt)  # (B, M + S) m
        ok = room >= margin
        fresh = ~revisits(nxt, T_nxt)  # (B, M + S)
        top = torch.arange(n, device=dev) < M
        tiers = torch.stack([ok & fresh & top, ok & fresh & ~top, ok & top], 1)  # (B, 3, M + S)
        first = tiers.any(-1).float().argmax(-1)  # (B,) the first tier with a candidate
        pick = tiers[torch.arange(B), first]  # (B, M + S)
        best = torch.where(pick.any(-1), torch.where(pick, score, -torch.inf).argmax(-1),
                           torch.where(top, room, -torch.inf).argmax(-1))
        # a lane whose greedy command passed keeps it
        chosen = torch.where(passes[:, None], greedy[:, :6], bins[torch.arange(B), best])  # (B, 6)
        return torch.cat([chosen, greedy[:, 6:]], dim=-1)

    @torch.no_grad()
    def step_logits(self, states: Tensor, images: Tensor | None = None) -> Tensor:
        """One step with the cached memory: states (B, D) (and images (B, N, 3, h, w)) -> logits (B, chunk * C),
        the current command's first. Lanes = rows of `states`."""
        if states.dim() != 2:
            raise ValueError(f"select_action takes one observation per lane, {OBS_STATE} of shape (B, D); "
                             f"got {tuple(states.shape)}")
        if self._stepper is None or self._stepper.batch_size != states.size(0):
            self._stepper = TXLStepper(self.model, batch_size=states.size(0))
            self._stepper_version = self._weights_version()
        with torch.inference_mode():
            logits = self._stepper.step(states, images)
        if self.config.mixture > 1:  # the likeliest component's heads
            comp, log_pi = self.mixture_parts(logits)  # (B, M, chunk * C), (B, M)
            logits = comp[torch.arange(comp.size(0)), log_pi.argmax(-1)]
        return logits

    def mixture_parts(self, logits: Tensor) -> tuple[Tensor, Tensor]:
        """policy.mixture > 1: the head's output (..., M * chunk * C + M) -> (component logits (..., M, chunk * C),
        log mixture weights (..., M))."""
        M, n = self.config.mixture, self.config.chunk * sum(self.config.action_nvec)
        comp = logits[..., :M * n].unflatten(-1, (M, n))
        return comp, torch.log_softmax(logits[..., M * n:], -1)

    def _weights_version(self) -> tuple:
        # Tensor._version counts in-place writes (optimizer steps, load_state_dict): a cheap "weights changed" test.
        return tuple(p._version for p in self.parameters())

    # --- hub-style folders ---------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: TXLConfig | None = None,
                        strict: bool = True, **kwargs) -> TXLPolicy:
        """Load a policy folder (or Hub repo id), checking it first so that a bad folder says what is wrong.

        Raises `PolicyFolderError` for a missing file, unknown or invalid config keys, a config for another policy
        type, or weights whose names or shapes do not match the config.
        """
        from policies.txl.folder import check_weights, load_config

        path = Path(pretrained_name_or_path)
        if path.is_dir():
            if config is None:
                config = load_config(path)
            check_weights(path, cls(config))
        return super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, **kwargs)


def _nvec_from_dataset_root(root) -> list[int]:
    from policies.txl.data import read_armdata_meta

    if root is None:
        return []
    try:
        return read_armdata_meta(Path(root)).nvec
    except FileNotFoundError:
        return []


# ================================================================================================================
# Core model
# ================================================================================================================


class TransformerXL(nn.Module):
    def __init__(self, config: TXLConfig):
        super().__init__()
        self.config = config
        d, H, dh = config.d_model, config.n_heads, config.d_head
        self.encoder = ImageEncoder(config.image_dim) if config.cameras else None
        self.frame = BaseFrame(config) if config.kin_frame == "base" else None
        self.kin = ArmKinematics(config) if config.kinematics else None
        self.sets = SetEncoder(config) if config.set_inputs else None
        self.capsules = ArmCapsules(self.kin, config.kin_arm) if config.kin_capsules else None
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
        self.ar = AutoregressiveHead(config) if config.action_head == "autoregressive" else None

    def inputs(self, states: Tensor, images: Tensor | None = None) -> Tensor:
        """The input vector of each step: states (..., D) and images (..., N, 3, h, w) -> (..., D [+ N * image_dim]
        [+ 3 * 7 arm points] [+ 10 (+ 6) goal features] [+ 2 * set_dim])."""
        if self.frame is not None:
            states = self.frame(states)  # every reader below sees the scene from joint 1's heading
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
            caps = None
            if self.capsules is not None:
                with torch.no_grad():
                    caps = self.capsules.clearances(self.kin.joint_angles(states), *self.sets.spheres(states))
            parts.append(self.sets(states, points, axes, caps))
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def forward(self, states: Tensor, memory: TXLMemory | None = None, valid: Tensor | None = None,
                images: Tensor | None = None, actions: Tensor | None = None) -> tuple[Tensor, TXLMemory | None]:
        """states (B, T, D) (and images (B, T, N, 3, h, w) with cameras) -> logits (B, T, chunk * C) and the next
        segment's memory (None when memory is None).

        With the autoregressive head, dimension j's logits are conditioned on actions (B, T, A) (the expert's bins:
        teacher forcing), or without them on the greedy choice of each dimension before j, as when acting.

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
        logits = self.head(h)  # (B, T, chunk * C)
        if self.ar is not None:
            logits = self.ar(h, logits, actions)
        if memory is None:
            return logits, None
        if valid is None:
            valid = torch.ones(B, T, dtype=torch.bool, device=states.device)
        return logits, memory.update(hids, valid)


class AutoregressiveHead(nn.Module):
    """Makes action dimension j's logits depend on the bins a_i of the dimensions i < j (chain rule):

        logits_j = head(h)_j + W_j GELU(P_j h + sum_{i<j} E_i[a_i])

    A factorised head takes each joint's most likely bin on its own: where the demonstrations go two ways (round an
    obstacle on the left or over it) it can mix the joints of both. Training feeds the expert's bins (one parallel
    pass); acting decides the dimensions in order, feeding each greedy choice to the next (A small steps). W starts
    at zero, so training starts from the factorised model.
    """

    def __init__(self, config: TXLConfig):
        super().__init__()
        nvec, w = list(config.action_nvec), config.ar_dim
        self.nvec, A, kmax = nvec, len(nvec), max(nvec)
        self.proj = nn.Linear(config.d_model, A * w)  # every P_j in one matmul
        self.emb = nn.Embedding(max(1, sum(nvec[:-1])), w)  # E_i[a] at row offset_i + a; the last dimension feeds none
        self.out = nn.Parameter(torch.zeros(A, w, kmax))  # W_j, padded to the widest dimension
        offsets = head_offsets(nvec)
        self.offsets = offsets
        self.register_buffer("emb_offset", torch.tensor(offsets[:-1], dtype=torch.long), persistent=False)
        # (j, k) of the padded (A, kmax) grid for each of the C logits, in the factorised layout
        self.register_buffer("flat", torch.tensor([j * kmax + k for j, n in enumerate(nvec) for k in range(n)]),
                             persistent=False)

    def forward(self, h: Tensor, base: Tensor, actions: Tensor | None = None) -> Tensor:
        """h (..., d) the final hidden state, base (..., C) its factorised logits, actions (..., A) int64 or None
        (greedy) -> logits (..., C), dimension j's conditioned on the bins of dimensions < j."""
        pre = self.proj(h).unflatten(-1, (len(self.nvec), -1))  # (..., A, w)
        if actions is None:
            return self.greedy(pre, base)
        e = self.emb(actions[..., :-1] + self.emb_offset)  # (..., A-1, w)
        prefix = F.pad(e.cumsum(-2), (0, 0, 1, 0))  # (..., A, w): at j the sum over i < j
        z = F.gelu(pre + prefix)
        corr = torch.einsum("...aw,awk->...ak", z, self.out).flatten(-2)[..., self.flat]  # (..., C)
        return base + corr

    def greedy(self, pre: Tensor, base: Tensor) -> Tensor:
        """pre (..., A, w), base (..., C) -> logits (..., C) with each dimension conditioned on the argmax of the
        ones before it (so the argmax of the result is the greedy command)."""
        out, acc = base.clone(), torch.zeros_like(pre[..., 0, :])
        for j, (o, k) in enumerate(zip(self.offsets, self.nvec)):
            lj = base[..., o:o + k] + F.gelu(pre[..., j, :] + acc) @ self.out[j, :, :k]  # (..., k)
            out[..., o:o + k] = lj
            if j + 1 < len(self.nvec):
                acc = acc + self.emb(lj.argmax(-1) + o)
        return out


class ImageEncoder(nn.Module):
    """A camera frame -> `dim` features: three strided convolutions (no batch norm: a decision must not depend on
    the batch), a 4 x 4 average pool that keeps where things are, one linear map. Small on purpose: it runs once per
    decision on one CPU thread."""

    def __init__(self, dim: int, width: int = 32):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, width // 2, 5, stride=2, padding=2), nn.ReLU(),  # (w/2, h/2, w/2)
            nn.Conv2d(width // 2, width, 3, stride=2, padding=1), nn.ReLU(),  # (w, h/4, w/4)
            nn.Conv2d(width, width, 3, stride=2, padding=1), nn.ReLU(),  # (w, h/8, w/8)
            nn.AdaptiveAvgPool2d(4),  # (w, 4, 4)
        )
        self.out = nn.Linear(width * 16, dim)

    def forward(self, frames: Tensor) -> Tensor:
        """frames (F, 3, h, w), uint8 or float in [0, 1] -> (F, dim)."""
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        return self.out(self.conv((x - 0.5) * 4.0).flatten(1))  # centred, roughly unit scale


class SetEncoder(nn.Module):
    """The elements of the state's sets (config.set_index rows, e.g. one obstacle's x, y, z, r) -> 2 * set_dim
    pooled features, the same whatever slot an element is in (DeepSets, Zaheer et al. 2017): each element with the
    context (the state outside the sets) passes one shared two-layer MLP, then mean and max over elements.

    With the arm's points (ArmKinematics), each element also gets, per link segment, the offset (m) from the
    segment's nearest point to the element's centre and the clearance (distance - radius): what collision
    avoidance depends on, which the MLP would otherwise have to compute from joint angles through six rotations.
    With kin_clearance_gradient, also d(clearance)/dq of its nearest segment: which way each joint turns away.
    """

    def __init__(self, config: TXLConfig):
        super().__init__()
        self.register_buffer("index", torch.tensor(config.set_index), persistent=False)  # (N, E)
        self.register_buffer("context", torch.tensor(config.set_context_index), persistent=False)  # (Dc,)
        n, E = config.set_dim, len(config.set_index[0])
        self.geometry = config.kinematics
        if self.geometry:
            f = config.set_fields
            centre = self.index[:, [f.index("x"), f.index("y"), f.index("z")]]  # (N, 3)
            radius = self.index[:, f.index("r")] if "r" in f else torch.empty(0, dtype=torch.long)  # empty: points
            register_metric(self, "centre", centre, config.state_range)
            register_metric(self, "radius", radius, config.state_range)
            E += 4 * ArmKinematics.n_segments
        self.gradient = config.kin_clearance_gradient
        if self.gradient:
            E += 6
        if config.kin_capsules:
            from armdata.sim.scene import collision_capsules

            E += len(collision_capsules(config.kin_arm))
        self.elem = nn.Linear(E, n)
        self.ctx = nn.Linear(len(config.set_context_index), n, bias=False)  # once per step, not per element
        self.out = nn.Linear(n, n)

    def forward(self, states: Tensor, points: Tensor | None = None, axes: Tensor | None = None,
                capsules: Tensor | None = None) -> Tensor:
        """states (..., D) [, points (..., 8, 3) m [, joint axes (..., 6, 3) [, each element's clearance to each
        arm capsule (..., N, G) m (`ArmCapsules.clearances`)]]] -> (..., 2 * set_dim)."""
        elems = states[..., self.index]  # (..., N, E)
        if self.geometry:
            with torch.no_grad():
                off, clear, near = self.nearest(states, points)  # (..., N, S, 3), (..., N, S), (..., N, S, 3)
                geometry = [self.packed(off, clear)]  # (..., N, 4S)
                if self.gradient:
                    geometry.append(self.clearance_gradient(off, clear, near, points, axes))  # (..., N, 6)
                if capsules is not None:
                    geometry.append(capsules)  # (..., N, G)
            elems = torch.cat([elems, *geometry], dim=-1)  # (..., N, E + 4S [+ 6] [+ G])
        h = F.relu(self.elem(elems) + self.ctx(states[..., self.context]).unsqueeze(-2))  # (..., N, n)
        h = F.relu(self.out(h))
        return torch.cat([h.mean(-2), h.amax(-2)], dim=-1)

    def clearances(self, states: Tensor, points: Tensor) -> Tensor:
        """(..., N, 4S): per element and link segment (consecutive arm points), offset (3) and clearance (1)."""
        return self.packed(*self.nearest(states, points)[:2])

    @staticmethod
    def packed(off: Tensor, clear: Tensor) -> Tensor:
        """(..., N, S, 3) offsets and (..., N, S) clearances -> (..., N, 4S), segment by segment."""
        return torch.cat([off, clear.unsqueeze(-1)], dim=-1).flatten(-2)

    def spheres(self, states: Tensor) -> tuple[Tensor, Tensor | None]:
        """-> each element's centre (..., N, 3) m and radius (..., N) m (None for elements without one)."""
        centre = torch.addcmul(self.centre_low, states[..., self.centre], self.centre_span)
        if not self.radius.numel():
            return centre, None
        return centre, torch.addcmul(self.radius_low, states[..., self.radius], self.radius_span)

    def nearest(self, states: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """-> per element and link segment, the offset (..., N, S, 3) m from the segment's nearest point to the
        element's centre, the clearance (..., N, S): distance - radius, and that nearest point (..., N, S, 3)."""
        centre, r = self.spheres(states)  # (..., N, 3), (..., N)
        p, q = points[..., :-1, :], points[..., 1:, :]  # segment ends (..., S, 3)
        off, t = segment_offsets(centre, p, q)  # (..., N, S, 3): nearest point of each segment -> centre
        dist = off.norm(dim=-1)  # (..., N, S)
        if r is not None:
            # an empty slot (radius 0, centre at the origin) reads as nothing near: no offset, 1 m clear
            present = (r > 0).unsqueeze(-1)
            off = off * present.unsqueeze(-1)
            dist = torch.where(present, dist - r.unsqueeze(-1), torch.ones_like(dist))
        return off, dist, p.unsqueeze(-3) + t.unsqueeze(-1) * (q - p).unsqueeze(-3)

    def clearance_gradient(self, off: Tensor, clear: Tensor, near: Tensor, points: Tensor, axes: Tensor
                           ) -> Tensor:
        """-> (..., N, 6): d(clearance)/d(q_i) to each element's nearest link segment s, in m/rad: how turning
        each joint moves the arm away from it. The nearest point x = o_s + t (o_{s+1} - o_s) moves with joints
        1..s+1 by z_{i-1} x (x - o_{i-1}) (for joint s+1 that equals t z_s x (o_{s+1} - o_s)), and t's own change
        adds nothing at the minimum; n = (x - centre) / |x - centre|. An empty slot (no offset) gets 0."""
        s = clear.argmin(-1, keepdim=True)  # (..., N, 1)
        pick = s.unsqueeze(-1).expand(*s.shape, 3)
        o = off.gather(-2, pick).squeeze(-2)  # (..., N, 3): x -> centre
        x = near.gather(-2, pick).squeeze(-2)  # (..., N, 3)
        n = -o / o.norm(dim=-1, keepdim=True).clamp_min(1e-9)  # away from the element
        cols = position_jacobian(points.unsqueeze(-3), axes.unsqueeze(-3), x)  # (..., N, 6, 3)
        moves = torch.arange(6, device=s.device) <= s  # (..., N, 6): joints 1..s+1 move segment s
        return (cols * n.unsqueeze(-2)).sum(-1) * moves


def segment_offsets(points: Tensor, p: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """points (..., N, 3) and segments p -> q (..., S, 3) -> the offset from each segment's nearest point to each
    point (..., N, S, 3), and where along the segment that nearest point lies, t in [0, 1] (..., N, S)."""
    seg = q - p
    rel = points.unsqueeze(-2) - p.unsqueeze(-3)  # (..., N, S, 3)
    t = ((rel * seg.unsqueeze(-3)).sum(-1) / (seg * seg).sum(-1).clamp_min(1e-9).unsqueeze(-2)).clamp(0, 1)
    return rel - t.unsqueeze(-1) * seg.unsqueeze(-3), t


def register_metric(module: nn.Module, name: str, index: Tensor, state_range: list[list[float]]) -> None:
    """Buffers `name` (state indices), `name_low` and `name_span`: their values in physical units are
    `low + state * span` (formula 5 inverted; torch.addcmul(low, states[..., index], span))."""
    rng = torch.tensor(state_range, dtype=torch.float32)[index]  # (*index.shape, 2)
    module.register_buffer(name, index, persistent=False)
    module.register_buffer(f"{name}_low", rng[..., 0], persistent=False)
    module.register_buffer(f"{name}_span", rng[..., 1] - rng[..., 0], persistent=False)


def position_jacobian(points: Tensor, axes: Tensor, x: Tensor) -> Tensor:
    """Arm points (..., 8, 3), joint axes (..., 6, 3), a point x (..., 3) carried by all six joints -> the columns
    dx/dq_i (..., 6, 3) = z_{i-1} x (x - o_{i-1}): joint i turns about z_{i-1} through o_{i-1} = points[i-1]."""
    return torch.linalg.cross(axes, x.unsqueeze(-2) - points[..., :6, :], dim=-1)


class BaseFrame(nn.Module):
    """policy.kin_frame "base": normalised state (..., D) -> the same state seen from the frame turned with joint 1's
    target q1: each pair (x, y) rotated by -k q1 (k = 1 for positions and velocities, 4 for the cos4/sin4 of a yaw
    with 90-degree symmetry) and joint 1's angle channels shifted by -q1, so joint 1's target reads 0. Values are
    normalised back with the same ranges (formula 5) and may leave [0, 1]. The scene turned about the base's axis
    together with the arm gives the same output."""

    def __init__(self, config: TXLConfig):
        super().__init__()
        pairs = torch.tensor(config.kin_frame_pairs, dtype=torch.long).view(-1, 3)
        register_metric(self, "q1", torch.tensor(config.kin_joint_index[0]), config.state_range)  # ()
        register_metric(self, "xy", pairs[:, :2], config.state_range)  # (P, 2)
        self.register_buffer("mult", pairs[:, 2].float(), persistent=False)  # (P,)
        register_metric(self, "angle", torch.tensor(config.kin_frame_angles, dtype=torch.long), config.state_range)
        for name in ("xy", "angle"):  # formula 5's scale, 0 for a constant channel (as armdata.cleaning has it)
            span = getattr(self, f"{name}_span")
            self.register_buffer(f"{name}_scale", torch.where(span > 0, 1 / span.clamp_min(1e-12), 0.0),
                                 persistent=False)

    def forward(self, states: Tensor) -> Tensor:
        q1 = torch.addcmul(self.q1_low, states[..., self.q1], self.q1_span).unsqueeze(-1)  # (..., 1) rad
        v = torch.addcmul(self.xy_low, states[..., self.xy], self.xy_span)  # (..., P, 2) physical
        c, s = (q1 * self.mult).cos().unsqueeze(-1), (q1 * self.mult).sin().unsqueeze(-1)  # (..., P, 1)
        x, y = v[..., 0:1], v[..., 1:2]
        turned = torch.cat([c * x + s * y, c * y - s * x], dim=-1)  # Rz(-k q1) (x, y)
        out = states.clone()
        out[..., self.xy] = (turned - self.xy_low) * self.xy_scale
        a = torch.addcmul(self.angle_low, states[..., self.angle], self.angle_span) - q1  # (..., G) rad
        out[..., self.angle] = (a - self.angle_low) * self.angle_scale
        return out


KIN_GOAL_SOFT = 0.05  # m: the goal offset's saturation (policy.kin_goal); half its gain at 5 cm


class ArmKinematics(nn.Module):
    """Normalised state (..., D) -> the arm points of the joint targets (..., 8, 3), in metres: the base, the D-H
    frame origins {1..6} (paper Table 2, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); armdata.sim.dh) and the
    TCP, TCP_OFFSET along the flange's z. The joint targets, not the measured angles: those would show the servo
    lag, and with it the last command."""

    n_points = 7  # moving points: frames {1..6} and the TCP
    n_segments = 7  # base -> {1} -> ... -> {6} -> TCP
    n_goal = 10  # goal features: saturated offset (3), distance (1), Jacobian-transpose step (6)
    n_goal_step = 6  # with kin_goal_step: the damped-least-squares step

    @classmethod
    def goal_width(cls, config: TXLConfig) -> int:
        """How many goal features `goal_features` returns for this config (0 without kin_goal)."""
        return (cls.n_goal + (cls.n_goal_step if config.kin_goal_step else 0)) if config.kin_goal else 0

    def __init__(self, config: TXLConfig):
        super().__init__()
        from armdata.sim.dh import TABLES
        from armdata.sim.scene import TCP_OFFSET

        table = TABLES[config.kin_arm]
        register_metric(self, "joint", torch.tensor(config.kin_joint_index), config.state_range)  # (6,)
        # T_i = base + cos(theta_i) Kc + sin(theta_i) Ks: rows 0-1 of Rz(theta) Tz(d) Tx(a) Rx(alpha) are linear in
        # (cos, sin), rows 2-3 constant; three (6, 4, 4) constants make each step one multiply-add
        d, a = torch.tensor(table.d), torch.tensor(table.a)
        ca, sa = torch.tensor(table.alpha).cos(), torch.tensor(table.alpha).sin()
        base, kc, ks = torch.zeros(6, 4, 4), torch.zeros(6, 4, 4), torch.zeros(6, 4, 4)
        kc[:, 0, 0], kc[:, 0, 3], kc[:, 1, 1], kc[:, 1, 2] = 1, a, ca, -sa
        ks[:, 0, 1], ks[:, 0, 2], ks[:, 1, 0], ks[:, 1, 3] = -ca, sa, 1, a
        base[:, 2, 1], base[:, 2, 2], base[:, 2, 3], base[:, 3, 3] = sa, ca, d, 1
        for name, t in (("base", base), ("kc", kc), ("ks", ks)):
            self.register_buffer(name, t.float(), persistent=False)
        self.tcp_offset = TCP_OFFSET
        if config.kin_goal:
            register_metric(self, "goal", torch.tensor(config.kin_goal_index), config.state_range)  # (3,)
        self.goal_step = float(config.kin_goal_step)
        if self.goal_step:  # lambda^2 I of the damped least squares, built once
            self.register_buffer("goal_damping_eye", config.kin_goal_damping ** 2 * torch.eye(3), persistent=False)

    def forward(self, states: Tensor) -> Tensor:
        return self.frames(states)[0]

    def joint_angles(self, states: Tensor) -> Tensor:
        """Normalised states (..., D) -> the joint targets (..., 6) in rad."""
        return torch.addcmul(self.joint_low, states[..., self.joint], self.joint_span)

    def frames(self, states: Tensor) -> tuple[Tensor, Tensor]:
        """-> the points (..., 8, 3) and the joint axes z_0..z_5 (..., 6, 3): joint i turns about z_{i-1}."""
        T = self.transforms(self.joint_angles(states))  # T_1..T_6, (..., 4, 4) each
        z0 = torch.zeros_like(T[0][..., :3, 3])
        z0[..., 2] = 1.0  # the base frame is the world's: joint 1 turns about world z
        origins = [torch.zeros_like(z0), *(t[..., :3, 3] for t in T)]
        origins.append(self.flange_tcp(T[5]))
        axes = [z0, *(t[..., :3, 2] for t in T[:5])]
        return torch.stack(origins, dim=-2), torch.stack(axes, dim=-2)  # (..., 8, 3), (..., 6, 3)

    def transforms(self, q: Tensor) -> list[Tensor]:
        """Joint angles (..., 6) rad -> the D-H frames T_1..T_6 in the world, (..., 4, 4) each: T_i = A_1 ... A_i
        with A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
        q = q[..., None, None]
        A = torch.addcmul(torch.addcmul(self.base, q.cos(), self.kc), q.sin(), self.ks)  # (..., 6, 4, 4)
        T = [A[..., 0, :, :]]
        for i in range(1, 6):
            T.append(T[-1] @ A[..., i, :, :])
        return T

    def tcp(self, q: Tensor) -> Tensor:
        """Joint angles (..., 6) rad -> the TCP (..., 3) m."""
        return self.flange_tcp(self.transforms(q)[-1])

    def flange_tcp(self, t6: Tensor) -> Tensor:
        """The flange's frame T_6 (..., 4, 4) -> the TCP (..., 3), TCP_OFFSET along its z axis."""
        return t6[..., :3, 3] + self.tcp_offset * t6[..., :3, 2]

    def goal_features(self, states: Tensor, points: Tensor, axes: Tensor) -> Tensor:
        """-> (..., 10 [+ 6]): g = e / (|e| + KIN_GOAL_SOFT) for the TCP's offset e to the goal (a unit vector far
        off, linear with gain 1 / KIN_GOAL_SOFT near it), |e| in m, and J^T g with J the TCP's position Jacobian
        (column i = z_{i-1} x (tcp - o_{i-1})): the joint-space step of resolved-rate control towards the goal.
        With kin_goal_step s: also the damped-least-squares step J^T (J J^T + lambda^2 I)^-1 v for v = e capped at
        s metres, divided by s (rad / m): the step itself, where J^T g is only its direction's first guess."""
        tcp = points[..., -1, :]  # (..., 3)
        e = torch.addcmul(self.goal_low, states[..., self.goal], self.goal_span) - tcp  # (..., 3)
        dist = e.norm(dim=-1, keepdim=True)  # (..., 1)
        g = e / (dist + KIN_GOAL_SOFT)
        J = position_jacobian(points, axes, tcp)  # (..., 6, 3) columns
        parts = [g, dist, (J * g[..., None, :]).sum(-1)]
        if self.goal_step:
            v = e * (self.goal_step / dist.clamp_min(self.goal_step))  # (..., 3): at most goal_step m
            jjt = J.transpose(-1, -2) @ J  # (..., 3, 3): J J^T for the (3, 6) Jacobian
            w = torch.linalg.solve(jjt + self.goal_damping_eye.to(J.dtype), v.unsqueeze(-1))  # (..., 3, 1)
            parts.append((J @ w).squeeze(-1) / self.goal_step)  # (..., 6): J^T w
        return torch.cat(parts, dim=-1)


class ArmCapsules(nn.Module):
    """Joint angles (..., 6) rad -> the smallest distance (m) between the arm and a set of spheres, through the
    capsules that contain every arm geom of the simulated scene (`armdata.sim.scene.collision_capsules`, gripper
    open). The capsules are conservative: within a few mm of MuJoCo's distance and almost never above it.
    It is the collision check of the shield (`TXLPolicy.shielded_commands`)."""

    def __init__(self, kin: ArmKinematics, arm: str):
        super().__init__()
        from armdata.sim.scene import collision_capsules

        caps = collision_capsules(arm)
        self.kin = [kin]  # (a list: not a submodule, so its buffers are not registered twice)
        self.register_buffer("frame", torch.tensor([c[0] for c in caps]), persistent=False)  # (G,)
        self.register_buffer("p", torch.tensor([c[1] for c in caps], dtype=torch.float32), persistent=False)
        self.register_buffer("q", torch.tensor([c[2] for c in caps], dtype=torch.float32), persistent=False)
        self.register_buffer("radius", torch.tensor([c[3] for c in caps], dtype=torch.float32), persistent=False)

    def ends(self, q: Tensor, transforms: list[Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """q (..., 6) rad (and its `ArmKinematics.transforms`, if already made) -> the capsules' ends in the world
        (..., G, 3) twice."""
        base = torch.eye(4, dtype=q.dtype, device=q.device).expand(*q.shape[:-1], 4, 4)  # {0}
        T = self.kin[0].transforms(q) if transforms is None else transforms
        frames = torch.stack([base, *T], dim=-3)  # (..., 7, 4, 4): {0}..{6}
        F = frames[..., self.frame, :, :]  # (..., G, 4, 4): D-H frame {i} for body i + 1, {6} for the gripper
        # body i + 1 is {i} turned by its own joint about z: turn the local ends first (the flange has no joint)
        c = F.new_ones(*q.shape[:-1], 7)
        s_ = F.new_zeros(*q.shape[:-1], 7)
        c[..., :6], s_[..., :6] = q.cos(), q.sin()
        c, s_ = c[..., self.frame], s_[..., self.frame]  # (..., G)

        def world(v: Tensor) -> Tensor:  # local ends (G, 3) -> (..., G, 3)
            turned = torch.stack([c * v[:, 0] - s_ * v[:, 1], s_ * v[:, 0] + c * v[:, 1],
                                  v[:, 2].expand_as(c)], dim=-1)
            return (F[..., :3, :3] @ turned.unsqueeze(-1)).squeeze(-1) + F[..., :3, 3]

        return world(self.p), world(self.q)

    def forward(self, q: Tensor, centres: Tensor, radii: Tensor, transforms: list[Tensor] | None = None) -> Tensor:
        """q (..., 6) rad, sphere centres (..., N, 3) m and radii (..., N) m (0 = an empty slot) -> (...,) m."""
        return self.clearances(q, centres, radii, transforms).flatten(-2).amin(-1)

    def clearances(self, q: Tensor, centres: Tensor, radii: Tensor, transforms: list[Tensor] | None = None
                   ) -> Tensor:
        """-> (..., N, G) m: each sphere's distance to each capsule's surface; an empty slot reads 1 m."""
        off, _ = segment_offsets(centres, *self.ends(q, transforms))  # (..., N, G, 3)
        dist = off.norm(dim=-1) - self.radius - radii.unsqueeze(-1)
        return torch.where((radii > 0).unsqueeze(-1), dist, torch.ones_like(dist))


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


# ================================================================================================================
# Memory of the training forward
# ================================================================================================================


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


# ================================================================================================================
# One-step inference with cached keys/values
# ================================================================================================================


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
      (`sdpa=True` uses scaled_dot_product_attention with the positional scores as its mask instead; measured
      slower at this size on one CPU thread: benchmarks/decision_latency.py.)
    Weights are copied at construction: build a new stepper (TXLPolicy.reset does) after changing them.
    """

    def __init__(self, model: TransformerXL, batch_size: int = 1, mem_len: int | None = None,
                 sdpa: bool = False):
        cfg = model.config
        self.batch_size, self.gru, self.sdpa = batch_size, cfg.gating == "gru", sdpa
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
            self.ar = copy.deepcopy(model.ar)  # its own weights, like everything above
            # additive mask over the window while fewer than W steps exist: slice [n, n + W) of [-inf]*W + [0]*W
            self._ramp = torch.cat([torch.full((W,), float("-inf"), device=dev, dtype=dt),
                                    torch.zeros(W, device=dev, dtype=dt)])
        self.d = cfg.d_model
        self.t = 0

    def reset(self) -> None:
        self.t = 0  # stale buffer entries stay finite and are masked until overwritten

    def step(self, x: Tensor, images: Tensor | None = None) -> Tensor:
        """x (B, D) (and images (B, N, 3, h, w) with cameras) -> logits (B, chunk * C) of this step; appends the
        step to every layer's key/value buffer."""
        B, H, dh, W, d = self.batch_size, self.H, self.dh, self.W, self.d
        HD = H * dh
        s = self.t % W
        n = self.t + 1  # steps in the window, once >= W the window is full and unmasked
        mask = self._ramp[n:n + W] if n < W else None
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
            if self.sdpa:  # softmax(qu k^T + bd) v in one fused kernel; the scale is already in qu and bd
                a = F.scaled_dot_product_attention(qu, win[:, :, :dh], win[:, :, dh:], attn_mask=bd, scale=1.0)
            else:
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
        logits = torch.addmm(self.b_head, h, self.w_head)  # (B, chunk * C)
        return logits if self.ar is None else self.ar(h, logits)


def _gru_gate(x: Tensor, y: Tensor, w: tuple[Tensor, Tensor, Tensor, Tensor]) -> Tensor:
    w_y, u_x, u_g, bg = w
    wr, wz, wg = torch.mm(y, w_y).chunk(3, dim=-1)
    ur, uz = torch.mm(x, u_x).chunk(2, dim=-1)
    r = torch.sigmoid(wr + ur)
    z = torch.sigmoid(wz + uz - bg)
    hh = torch.tanh(wg + torch.mm(r * x, u_g))
    return x + z * (hh - x)


# ================================================================================================================
# Helpers
# ================================================================================================================


def rel_shift(x: Tensor) -> Tensor:
    """Relative-shift trick (Dai et al. App. B): row i of x (..., T, K) holds scores against distances K-1..0;
    the result holds at [i, j] the score against distance i + (K - T) - j (entries with j > i + K - T are junk and
    must be masked). Pad a zero column on the left, view (K+1, T), drop the first row, view back."""
    *lead, T, K = x.shape
    x = F.pad(x, (1, 0))  # (..., T, K+1)
    return x.view(*lead, K + 1, T)[..., 1:, :].reshape(*lead, T, K)


def txl_cross_entropy(logits: Tensor, target: Tensor, nvec: list[int], valid: Tensor | None = None,
                      weight: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Formula 17 per action dimension: loss = sum over dimensions of the mean CE over valid steps.

    The sum is the negative log-likelihood of the whole command, under the factorised model or, with the
    autoregressive head's teacher-forced logits, by the chain rule.
    logits (B, T, C) with C = sum(nvec); target (B, T, A) int64 class per head; valid (B, T) bool or None;
    weight (B, T, A) float or None: the loss then takes each head's weighted mean instead (sum w CE / sum w).
    Returns (loss scalar, per-head mean CE (A,), unweighted, detached: comparable whatever the weights).
    """
    C, A = logits.size(-1), target.size(-1)
    if C != sum(nvec) or A != len(nvec):
        raise ValueError(f"logits have {C} classes and targets {A} heads, but nvec {nvec} needs "
                         f"{sum(nvec)} and {len(nvec)}")
    flat, tgt = logits.reshape(-1, C), target.reshape(-1, A)
    w = None if weight is None else weight.reshape(-1, A).to(flat.dtype)
    if valid is not None:
        keep = valid.reshape(-1)
        flat, tgt = flat[keep], tgt[keep]
        w = None if w is None else w[keep]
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
    ce = torch.cat(ce, dim=1)
    per_head = ce.mean(0)
    loss = per_head.sum() if w is None else ((w * ce).sum(0) / w.sum(0).clamp_min(1e-12)).sum()
    return loss, per_head.detach()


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
    out, off = [], 0
    k0, n_eq = equal_heads(nvec)
    lead = logits.shape[:-1]
    out.append(logits[..., :n_eq * k0].reshape(*lead, n_eq, k0).argmax(-1))
    off = n_eq * k0
    for k in nvec[n_eq:]:
        out.append(logits[..., off:off + k].argmax(-1, keepdim=True))
        off += k
    return torch.cat(out, dim=-1)
