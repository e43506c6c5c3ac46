"""Pre- and post-processing of the Transformer-XL policy, as LeRobot processor pipelines.

The policy folder alone turns raw sensor readings into commands, so both pipelines carry the dataset's
transforms in their saved files (JSON; nothing pickled):

  policy_preprocessor.json   rename -> txl_clean_sensors -> add batch dim -> device -> normalizer
      `txl_clean_sensors` holds the dataset's `CleaningStats` (armdata.cleaning, paper 3.1) and applies them
      causally with `OnlineCleaner` (one per lane): raw `observation.sensors` (NaN = dropped reading) ->
      `observation.state` in [0, 1]. An observation without the raw vector (a dataset batch) passes through, its
      `observation.state` and `observation.environment_state` joined into the one state vector the policy reads
      (a dataset's robot and task channels, armdata.dataset.layout). A lane whose `observation.episode_step` is 0
      (lerobot-eval's env plugin sends it) starts a new episode: its cleaner is reset first. The normalizer is
      IDENTITY for every feature type: the state is already normalised
      (formula 5) and the actions are int64 bins.
  policy_postprocessor.json  unnormalizer -> txl_command_bins -> device cpu
      `txl_command_bins` holds the command codec (`CommandCodec.to_dict()`: K, bin deltas in rad per step) and
      checks that every head's class is in range; `joint_deltas()` turns a command into rad.

Call `preprocessor.reset()` together with `policy.reset()` at each episode start (the cleaner keeps the last
valid reading of each channel).

`FusedProcessors` does what both pipelines do to one observation and one command, without LeRobot's generic
per-call machinery (transitions, dict copies, per-step type checks: ~0.2-0.4 ms a decision on this machine,
docs/experiments/decision_time.md). It exists only for the pipelines above, as saved (`FusedProcessors.of` says
None for any other); `policies.txl.controller.TXLController` acts through it and keeps the pipelines as the
reference (tests/policies/test_fast_path.py checks the two agree bit for bit).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.configs.types import FeatureType, NormalizationMode
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyActionProcessorStep,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from armdata.actions import CommandCodec
from armdata.cleaning import CleaningStats, OnlineCleaner
from armdata.constants import ACTION, COMMAND_BINS, OBS_ENV_STATE, OBS_EPISODE_STEP, OBS_SENSORS, OBS_STATE
from policies.txl.configuration_txl import TXLConfig


@ProcessorStepRegistry.register("txl_clean_sensors")
@dataclass
class CleanSensorsProcessorStep(ObservationProcessorStep):
    """Raw sensor vector -> cleaned, normalised state, causally, with the dataset's cleaning statistics."""

    cleaning: dict | None = None  # CleaningStats.to_dict() of the training dataset
    raw_key: str = OBS_SENSORS
    state_key: str = OBS_STATE
    _cleaners: list[OnlineCleaner] = field(default_factory=list, init=False, repr=False)

    def __post_init__(self):
        self.stats = CleaningStats.from_dict(self.cleaning) if self.cleaning else None

    def get_config(self) -> dict[str, Any]:
        return {"cleaning": self.cleaning, "raw_key": self.raw_key, "state_key": self.state_key}

    def observation(self, observation: dict) -> dict:
        if not (self.raw_key in observation and self.stats is not None):
            parts = [k for k in (self.state_key, OBS_ENV_STATE) if k in observation]
            if parts:  # a dataset batch: the robot's channels and the task's, joined in channel order
                joined = torch.cat([observation.pop(k) for k in parts], dim=-1)
                observation[self.state_key] = joined  # the task's channels now live in the state alone
                return observation
        if self.raw_key not in observation:
            raise KeyError(f"observation has neither {self.state_key!r} nor raw {self.raw_key!r} "
                           f"(keys: {sorted(observation)})")
        if self.stats is None:
            raise ValueError(f"this preprocessor has no cleaning statistics, so it cannot turn raw {self.raw_key!r}"
                             f" into {self.state_key!r}; pass {self.state_key!r} directly")
        raw = observation[self.raw_key]
        raw = raw.detach().cpu().numpy() if isinstance(raw, torch.Tensor) else np.asarray(raw)
        rows = raw[None] if raw.ndim == 1 else raw
        while len(self._cleaners) < len(rows):
            self._cleaners.append(OnlineCleaner(self.stats))
        step = observation.get(OBS_EPISODE_STEP)
        if step is not None:  # lanes at the first step of an episode forget the last one's readings
            for i in np.flatnonzero(np.asarray(torch.as_tensor(step).reshape(len(rows), -1)[:, 0]) == 0):
                self._cleaners[i].reset()
        state = np.stack([c(r) for c, r in zip(self._cleaners, rows)])  # (B, D_out) float32
        observation[self.state_key] = torch.from_numpy(state[0] if raw.ndim == 1 else state)
        return observation

    def reset(self) -> None:
        for c in self._cleaners:
            c.reset()

    def transform_features(self, features):
        if self.stats is not None:
            obs = features.setdefault(PipelineFeatureType.OBSERVATION, {})
            obs[self.state_key] = PolicyFeature(type=FeatureType.STATE, shape=(len(self.stats.names_out),))
        return features


@ProcessorStepRegistry.register("txl_command_bins")
@dataclass
class CommandBinsProcessorStep(PolicyActionProcessorStep):
    """Checks the policy's command bins against the codec it was trained with, which it keeps."""

    codec: dict | None = None  # CommandCodec.to_dict()

    def __post_init__(self):
        self.command_codec = CommandCodec.from_dict(self.codec) if self.codec else None
        self._nvec = None if self.command_codec is None else np.asarray(self.command_codec.nvec, dtype=np.int64)

    def get_config(self) -> dict[str, Any]:
        return {"codec": self.codec}

    def action(self, action: PolicyAction) -> PolicyAction:
        if self.command_codec is not None:
            self.check_bins(action)
        return action

    def check_bins(self, action: torch.Tensor | np.ndarray) -> None:
        """ValueError unless `action` (..., A), a tensor or (the fused postprocessor's) a numpy array, holds int64
        bins within the codec's class counts."""
        if self.command_codec is None:
            return
        nvec = self._nvec
        dtype = action.dtype if isinstance(action, torch.Tensor) else torch.from_numpy(action).dtype
        if dtype != torch.int64 or action.shape[-1] != len(nvec):
            raise ValueError(f"expected int64 command bins (..., {len(nvec)}), got {dtype} {tuple(action.shape)}")
        high = torch.as_tensor(nvec, device=action.device) if isinstance(action, torch.Tensor) else nvec
        if (action < 0).any() or (action >= high).any():
            raise ValueError(f"command bins {action.tolist()} out of range [0, {nvec.tolist()})")

    def joint_deltas(self, action) -> tuple[np.ndarray, bool]:
        """(joint target change in rad (n_joints,), gripper closed) of one command (A,)."""
        return self.command_codec.decode(np.asarray(action))

    def transform_features(self, features):
        return features


class FusedProcessors:
    """The saved pre- and postprocessor of a policy folder on one observation, fused (see the module docstring).

    `batch(raw, images)`: raw sensor vector (D_raw,) (and each camera's float (3, h, w) frame) -> the batch
    `select_action` reads, {observation.state: (1, D) float32, observation.images.<cam>: (1, 3, h, w)}, as the
    preprocessor makes it: the clean step's own cleaner (so `preprocessor.reset()` resets it), then the batch
    dimension; rename (empty map), device (cpu, no dtype) and normaliser (IDENTITY) change nothing. (The
    pipeline's batch also carries the raw vector, which the policy does not read.)
    `command(action)`: select_action's (1, A) int64 -> the command (A,) int64, as the postprocessor then [0]: the
    command-bin checks; unnormaliser (IDENTITY) and device (cpu) change nothing."""

    def __init__(self, clean: CleanSensorsProcessorStep, bins: CommandBinsProcessorStep, image_keys: list[str]):
        self.clean, self.bins, self.image_keys = clean, bins, list(image_keys)
        if not clean._cleaners:
            clean._cleaners.append(OnlineCleaner(clean.stats))
        self.cleaner = clean._cleaners[0]  # lane 0's: the one the pipeline uses for a single observation

    @classmethod
    def of(cls, pre, post, config: TXLConfig) -> FusedProcessors | None:
        """The fused pair for pipelines `pre`, `post` of `config`'s policy, or None unless they are exactly the
        ones `make_txl_pre_post_processors` makes (on the cpu, identity normalisation, no hooks, no renames)."""
        from lerobot.processor import (
            AddBatchDimensionProcessorStep,
            DeviceProcessorStep,
            NormalizerProcessorStep,
            RenameObservationsProcessorStep,
            UnnormalizerProcessorStep,
        )

        def identity(step, action: bool) -> bool:
            for key, feat in step.features.items():
                if (feat.type == FeatureType.ACTION) != action:
                    continue
                mode = step.norm_map.get(feat.type, NormalizationMode.IDENTITY)
                if mode != NormalizationMode.IDENTITY and key in step._tensor_stats:
                    return False
            return True

        def on_cpu(step) -> bool:
            return str(step.device) == "cpu" and step.float_dtype is None

        try:
            s, t = list(pre.steps), list(post.steps)
            ok = (len(s) == 5 and len(t) == 3 and str(config.device) == "cpu"
                  and not (pre.before_step_hooks or pre.after_step_hooks or post.before_step_hooks
                           or post.after_step_hooks)
                  and type(s[0]) is RenameObservationsProcessorStep and not s[0].rename_map
                  and type(s[1]) is CleanSensorsProcessorStep and s[1].stats is not None
                  and (s[1].raw_key, s[1].state_key) == (OBS_SENSORS, OBS_STATE)
                  and type(s[2]) is AddBatchDimensionProcessorStep
                  and type(s[3]) is DeviceProcessorStep and on_cpu(s[3])
                  and type(s[4]) is NormalizerProcessorStep and identity(s[4], action=False)
                  and type(t[0]) is UnnormalizerProcessorStep and identity(t[0], action=True)
                  and type(t[1]) is CommandBinsProcessorStep
                  and type(t[2]) is DeviceProcessorStep and on_cpu(t[2]))
        except AttributeError:  # a pipeline of other steps
            return None
        return cls(s[1], t[1], config.image_keys if config.cameras else []) if ok else None

    def batch(self, raw: np.ndarray, images: list[torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        state = self.cleaner(np.asarray(raw, dtype=np.float32))  # (D,) float32
        batch = {OBS_STATE: torch.from_numpy(state).unsqueeze(0)}
        for key, img in zip(self.image_keys, images or ()):
            batch[key] = img.unsqueeze(0) if img.dim() == 3 else img
        return batch

    def command(self, action: torch.Tensor) -> np.ndarray:
        out = action.numpy()
        self.bins.check_bins(out)
        return out[0]


def make_txl_pre_post_processors(
    config: TXLConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    *,
    cleaning: CleaningStats | dict | None = None,
    codec: CommandCodec | dict | None = None,
    dataset_meta: Any | None = None,
) -> tuple[PolicyProcessorPipeline, PolicyProcessorPipeline]:
    """LeRobot's factory convention (`processor_<name>.make_<type>_pre_post_processors`).

    `cleaning` and `codec` default to the ones in the dataset's meta/armdata.json when `dataset_meta` (LeRobot's
    LeRobotDatasetMetadata, whose `root` is an armdata dataset) is given.
    """
    if (cleaning is None or codec is None) and dataset_meta is not None and getattr(dataset_meta, "root", None):
        from policies.txl.data import read_armdata_meta

        try:
            m = read_armdata_meta(dataset_meta.root)
            cleaning = m.cleaning if cleaning is None else cleaning
            codec = m.codec if codec is None else codec
        except FileNotFoundError:
            pass
    if isinstance(cleaning, CleaningStats):
        cleaning = cleaning.to_dict()
    if isinstance(codec, CommandCodec):
        codec = codec.to_dict()
    if codec is not None and config.action_nvec and list(CommandCodec.from_dict(codec).nvec) != config.action_nvec:
        raise ValueError(f"command codec classes {CommandCodec.from_dict(codec).nvec.tolist()} do not match "
                         f"policy.action_nvec {config.action_nvec}")
    s = make_default_policy_processor_steps(config, dataset_stats)
    pre, post = make_policy_processor_pipelines(
        input_steps=[s.rename_observations, CleanSensorsProcessorStep(cleaning=cleaning), s.add_batch_dim,
                     s.to_device, s.normalize],
        output_steps=[s.unnormalize, CommandBinsProcessorStep(codec=codec), s.to_cpu],
    )
    pre.to_transition = bins_as_action
    return pre, post


def bins_as_action(batch: dict) -> dict:
    """LeRobot's batch -> transition, with a dataset batch's int64 `command.bins` as the action the policy learns
    (lerobot-train's batch carries the float joint targets as `action`, for stock policies, and the transition keeps
    no other column)."""
    from lerobot.processor.converters import batch_to_transition

    if COMMAND_BINS in batch:
        batch = {**batch, ACTION: batch[COMMAND_BINS]}
    return batch_to_transition(batch)
