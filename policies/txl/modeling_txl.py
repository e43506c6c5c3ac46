"""Transformer-XL policy: the LeRobot policy around the network (paper 3.2; LeRobot's modeling_<policy>.py).

Read top to bottom:
  TXLPolicy      LeRobot interface: reset / select_action / forward -> (loss, info), hub-style loading; and
                 `forward_segment`, the segment-recurrent training step `armdata pretrain` uses
  EnsembleMember one more network of an ensemble folder (policy.ensemble > 1)

Where the rest lives:
  network.py     TransformerXL, its layers and the training memory (TXLMemory)
  stepper.py     TXLStepper, one-step inference with cached keys/values
  encoders.py    camera and set encoders;  kinematics.py  D-H forward kinematics and collision capsules
  heads.py       the factorised heads' layout;  losses.py  cross-entropy, chunks, mixture
  acting.py      what select_action composes: NetworkActor, ChunkEnsembler, MirrorView, ExpectedDecoder,
                 CollisionShield

Shapes: B lanes (episodes in parallel), T steps, D state width, C = sum(action_nvec) logits, A = len(action_nvec),
N cameras with frames of 3 x h x w (uint8, or float in [0, 1] as LeRobot passes images).
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor, nn

from armdata.constants import ACTION, COMMAND_BINS, OBS_ENV_STATE, OBS_STATE
from armdata.errors import ConfigError
from policies.txl.acting import CollisionShield, ExpectedDecoder, MirrorView, NetworkActor, no_grad
from policies.txl.configuration_txl import TXLConfig
from policies.txl.files import check_weights, load_config
from policies.txl.heads import argmax_commands, head_log_probs
from policies.txl.losses import chunk_loss, later_commands
from policies.txl.network import TransformerXL, TXLMemory


class TXLPolicy(PreTrainedPolicy):
    """LeRobot policy around `TransformerXL`.

    `select_action` runs one step with the cached memory (`stepper.TXLStepper`): O(mem_len) work per decision,
    never a recompute of the history. Call `reset()` at every episode start (it clears the memory and every acting
    step's state; LeRobot's rollout loops do). `forward(batch)` is the cross-entropy of formula 17 for LeRobot's
    trainer (whole sequences, no memory); `armdata pretrain` trains segment by segment with memory through
    `forward_segment`.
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
        # ensemble > 1: the other networks (state-dict keys members.<i>.model.*), acting with this one's config
        self.members: nn.ModuleList | None = None
        if config.ensemble > 1:
            self.members = nn.ModuleList(EnsembleMember(config) for _ in range(config.ensemble - 1))
        # the acting steps of select_action (acting.py), each with its own state
        self.actors = [NetworkActor(self.model), *(NetworkActor(m.model) for m in self.members or ())]
        self.mirror_view = MirrorView()
        self.decoder = ExpectedDecoder()
        self.collision_shield = CollisionShield(self.model)

    # --- LeRobot interface -------------------------------------------------------------------------------------
    def get_optim_params(self):
        return self.parameters()

    def reset(self) -> None:
        """Episode boundary: clear the memory, the chunk votes, the decoder's residual and the shield's history."""
        for actor in self.actors:
            actor.reset()
        self.decoder.reset()
        self.collision_shield.reset()

    @no_grad
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One decision per lane: batch[OBS_STATE] (B, D) (and each camera's batch[observation.images.<cam>]
        (B, 3, h, w)) -> command bins (B, A) int64."""
        return self.commands_from(batch[OBS_STATE], self.step_scores(batch))

    @no_grad
    def step_scores(self, batch: dict[str, Tensor]) -> Tensor:
        """The first half of `select_action`: one step of every network with its cached memory (and chunk votes),
        with the mirror view as more lanes -> (B, C) scores whose per-head argmax is the greedy command. One
        network alone: its scores; several, or the mirror view: the log of the mean per-head probabilities."""
        cfg = self.config
        states, images = batch[OBS_STATE], self.images_of(batch)
        if len(self.actors) == 1 and not cfg.mirror:
            return self.actors[0](states, images, cfg)
        B, nvec = states.size(0), cfg.action_nvec
        if cfg.mirror:  # the mirror image as B more lanes, each with its own memory and chunk votes
            scale, shift, cols = self.mirror_view.tools(cfg, states.device)
            states = torch.cat([states, self.mirror_view.states(states, cfg, (scale, shift))])  # (2B, D)
        p = [head_log_probs(actor(states, images, cfg), nvec).exp() for actor in self.actors]
        p = p[0] if len(p) == 1 else torch.stack(p).mean(0)  # (the mean of one is itself)
        if cfg.mirror:
            p = 0.5 * (p[:B] + p[B:, cols])  # back in this scene's frame
        return p.clamp_min(1e-30).log()  # (B, C)

    @no_grad
    def commands_from(self, states: Tensor, scores: Tensor) -> Tensor:
        """The second half of `select_action`: states (B, D), scores (B, C) -> command bins (B, A): the argmax per
        head, or with decode="expected" the decoder's; either through the collision shield with policy.shield."""
        cfg = self.config
        proposal = want = None
        if cfg.decode == "expected":
            proposal, want = self.decoder.propose(scores, cfg)
        if cfg.shield:
            out = self.collision_shield(states, scores, cfg, proposal)
        else:
            out = proposal if proposal is not None else argmax_commands(scores, cfg.action_nvec)
        if want is not None:
            self.decoder.carry(out, proposal, want)
        return out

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
        A LeRobotDataset batch of an armdata dataset works as it comes: its `observation.environment_state` is
        joined to `observation.state` (the policy's state, as the preprocessor joins them) and its int64
        `command.bins` are the targets (its float `action` is the joint targets, for stock policies).
        """
        self._check_trainable()
        states = batch[OBS_STATE] if OBS_ENV_STATE not in batch else (
            torch.cat([batch[OBS_STATE], batch[OBS_ENV_STATE]], dim=-1) if OBS_STATE in batch else batch[OBS_ENV_STATE])
        actions, images = batch.get(COMMAND_BINS, batch[ACTION]), self.images_of(batch)
        if states.dim() == 2:
            states, actions = states[:, None], actions[:, None]
            images = None if images is None else images[:, None]
        valid = ~batch["action_is_pad"] if "action_is_pad" in batch else None
        if valid is not None and valid.dim() == 1:
            valid = valid[:, None]
        logits, _ = self.model(states, images=images)
        ahead = later_commands(actions, valid, self.config.chunk) if self.config.chunk > 1 else None
        loss, per_head = self.loss(logits, actions, valid, ahead)
        return loss, {"ce": per_head.sum().item(), **{f"ce_{i}": v for i, v in enumerate(per_head.tolist())}}

    # --- training with segment recurrence ----------------------------------------------------------------------
    def forward_segment(self, states: Tensor, actions: Tensor, valid: Tensor, memory: TXLMemory | None,
                        images: Tensor | None = None, ahead: tuple[Tensor, Tensor] | None = None,
                        ahead_weight: float = 1.0) -> tuple[Tensor, Tensor, TXLMemory]:
        """One training segment with recurrence: (loss, per-head CE (A,) of the current step, memory for the next
        segment).

        states (B, T, D) float; actions (B, T, A) int64; valid (B, T) bool (False = padding after an episode end);
        memory from the previous segment (lanes reset by the caller at episode starts), or None for a fresh one;
        images (B, T, N, 3, h, w) when the policy has cameras; ahead, with chunk > 1: the episode's next chunk - 1
        commands (B, T, chunk - 1, A) and which of them exist (B, T, chunk - 1) (`data.SegmentBatch.ahead`), their
        mean CE added to the loss times ahead_weight (training needs them; validation reports the current CE).
        """
        self._check_trainable()
        if memory is None:
            memory = TXLMemory.empty(self.config, states.size(0), states.device, states.dtype)
        logits, memory = self.model(states, memory, valid, images)
        loss, per_head = self.loss(logits, actions, valid, ahead, ahead_weight)
        return loss, per_head, memory

    def loss(self, logits: Tensor, actions: Tensor, valid: Tensor | None, ahead: tuple[Tensor, Tensor] | None,
             ahead_weight: float = 1.0) -> tuple[Tensor, Tensor]:
        """`losses.chunk_loss` with this policy's heads; in training mode an action-chunk policy needs `ahead`."""
        cfg = self.config
        if cfg.chunk > 1 and self.training and ahead is None:
            raise ValueError(f"policy.chunk={cfg.chunk}: training needs the next {cfg.chunk - 1} commands of each "
                             "step (ahead=(commands (B, T, chunk - 1, A), exist (B, T, chunk - 1)))")
        return chunk_loss(logits, actions, valid, ahead, nvec=cfg.action_nvec, chunk=cfg.chunk, mixture=cfg.mixture,
                          ahead_weight=ahead_weight)

    def _check_trainable(self) -> None:
        if self.members is not None:
            raise ConfigError(f"policy.ensemble={self.config.ensemble}: an ensemble folder acts but does not train; "
                              "train one-network folders (policy.ensemble=1) and join them with `armdata ensemble`")

    @property
    def model_device(self) -> torch.device:
        return next(self.model.parameters()).device

    # --- hub-style folders ---------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: TXLConfig | None = None,
                        strict: bool = True, **kwargs) -> TXLPolicy:
        """Load a policy folder (or Hub repo id), checking it first so that a bad folder says what is wrong.

        Raises `files.PolicyFolderError` for a missing file, unknown or invalid config keys (a removed option at a
        value other than its old default included), a config for another policy type, or weights whose names or
        shapes do not match the config.
        """
        path = Path(pretrained_name_or_path)
        if path.is_dir():
            if config is None:
                config = load_config(path)
            check_weights(path, cls(config))
        return super().from_pretrained(pretrained_name_or_path, config=config, strict=strict, **kwargs)


class EnsembleMember(nn.Module):
    """One more network of an ensemble folder: its `TransformerXL` as `.model`, so its weights are
    members.<i>.model.* beside the first network's model.*."""

    def __init__(self, config: TXLConfig):
        super().__init__()
        one = copy.copy(config)
        one.ensemble = 1
        self.model = TransformerXL(one)


def _nvec_from_dataset_root(root) -> list[int]:
    from policies.txl.data import read_armdata_meta

    if root is None:
        return []
    try:
        return read_armdata_meta(Path(root)).nvec
    except FileNotFoundError:
        return []
