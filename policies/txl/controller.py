"""Transformer-XL policy folders as controllers (`armdata.eval.controller.Controller`): raw sensor readings in,
one discrete command out, through each folder's preprocessor, policy and postprocessor.

- `FolderController`: what every folder's controller shares (the Q-policy's `DQNController` too).
- `TXLController`: one folder (`armdata pretrain --output`), optionally with acting-only overrides.
- `EnsembleController`: several folders of one task acting as one controller.
- `acting_config`: a folder's config with acting-only fields (`ACTING_FIELDS`) changed and checked.
- `load_controller(path, acting)`: the loader `armdata build --dagger.policy=...` is handed by the command line.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from armdata.constants import OBS_SENSORS, OBS_STATE


class FolderController:
    """What a controller over a policy folder shares: the sensor-channel check and the per-episode reset of the
    policy and its preprocessor (`policy`, `pre` and `sensor_names` set by the subclass)."""

    sensor_names: list[str] | None = None

    def check_channels(self, names: list[str]) -> None:
        """ValueError unless an environment's sensor channels `names` are the ones the policy was trained on."""
        if self.sensor_names is not None and list(names) != self.sensor_names:
            raise ValueError(f"the policy was trained on sensor channels {self.sensor_names}, the environment has "
                             f"{list(names)}")

    def reset(self) -> None:
        self.policy.reset()
        self.pre.reset()


class TXLController(FolderController):
    """raw sensor vector (D_raw,) (and, for a policy with cameras, their frames) -> command (A,) int64, through the
    folder's preprocessor, policy, postprocessor.

    Per decision it runs the two processor pipelines fused (`processor_txl.FusedProcessors`: exactly what their
    steps do, without LeRobot's per-call machinery), where the folder's pipelines are the ones this project saves;
    `pipeline_call` is the same decision through the generic LeRobot pipelines, the reference (the route for any
    other pipeline, and the baseline of benchmarks/decision_time.py; tests/policies/test_fast_path.py checks that
    both give the same commands)."""

    def __init__(self, policy_dir: str | Path, device: str = "cpu", overrides: dict | None = None):
        """`overrides`: acting-only config fields (ACTING_FIELDS, e.g. {"shield": True}) set on the loaded policy."""
        from policies.txl.folder import load_policy_folder
        from policies.txl.processor_txl import CleanSensorsProcessorStep, FusedProcessors

        self.policy, self.pre, self.post = load_policy_folder(Path(policy_dir), device=device)
        if overrides:
            self.policy.config = acting_config(self.policy.config, overrides, self.post)
        clean = [s for s in self.pre.steps if isinstance(s, CleanSensorsProcessorStep)]
        stats = clean[0].stats if clean else None
        self.sensor_names = list(stats.names_in) if stats is not None else None
        cfg = self.policy.config
        self.cameras: list[str] = list(cfg.cameras)  # render these every step and pass them to __call__
        self.image_size = (cfg.image_shape[2], cfg.image_shape[1]) if cfg.cameras else None  # (width, height)
        self.fused = FusedProcessors.of(self.pre, self.post, cfg)  # None: other pipelines, run generically

    keep_output = False  # True (a recording loop sets it): keep each call's per-head probabilities for `output()`

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """`frames`: camera -> (h, w, 3) uint8 image (`render`), for a policy with cameras."""
        import torch

        with torch.inference_mode():  # (once here, not per step of select_action; cheaper small ops too)
            batch = self.batch(raw, frames)
            if not self.keep_output:
                return self.command(self.policy.select_action(batch))
            from policies.txl.heads import head_log_probs

            scores = self.policy.step_scores(batch)  # select_action in its two halves, keeping the scores
            self._probs = head_log_probs(scores, self.policy.config.action_nvec).exp()[0].numpy()  # (C,)
            return self.command(self.policy.commands_from(batch[OBS_STATE], scores))

    def pipeline_call(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """`__call__` (without `keep_output`) through the generic LeRobot pipelines: the reference route."""
        return self.post(self.policy.select_action(self.pre(self.observation(raw, frames))))[0].numpy()

    def batch(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> dict:
        """The preprocessor's batch for one observation (fused where it can be)."""
        if self.fused is None or np.ndim(raw) != 1:
            return self.pre(self.observation(raw, frames))
        return self.fused.batch(raw, self._images(frames) if self.cameras else None)

    def command(self, action) -> np.ndarray:
        """The postprocessor's command (A,) of select_action's (1, A) (fused where it can be)."""
        if self.fused is None:
            return self.post(action)[0].numpy()
        return self.fused.command(action)

    def output(self) -> tuple[str, list[np.ndarray]] | None:
        """With `keep_output`: the last call's command probabilities, one (K_d,) array per head (joints, gripper)."""
        probs = getattr(self, "_probs", None)
        if probs is None:
            return None
        bounds = np.cumsum([0, *self.policy.config.action_nvec])
        return "command_probs", [probs[a:b] for a, b in zip(bounds[:-1], bounds[1:])]

    def observation(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> dict:
        """The raw batch the preprocessor takes: the sensor vector and, for a policy with cameras, its frames."""
        import torch

        obs = {OBS_SENSORS: torch.as_tensor(np.asarray(raw, dtype=np.float32))}
        if self.cameras:
            for key, img in zip(self.policy.config.image_keys, self._images(frames)):
                obs[key] = img
        return obs

    def _images(self, frames: dict[str, np.ndarray] | None) -> list:
        """Each camera's frame as LeRobot passes images: float (3, h, w) in [0, 1]."""
        import torch

        missing = [c for c in self.cameras if frames is None or c not in frames]
        if missing:
            raise ValueError(f"this policy sees cameras {self.cameras}: pass their frames (missing {missing})")
        return [torch.from_numpy(np.ascontiguousarray(frames[c].transpose(2, 0, 1))).float() / 255.0
                for c in self.cameras]


class EnsembleController:
    """Several policy folders of one task acting as one controller (the `TXLController` interface).

    Each step every member cleans the raw readings with its own preprocessor and scores the step as its
    `select_action` would (`TXLPolicy.step_scores`: its memory, its chunk ensemble); the command is the per-head
    argmax of the mean over members of each head's probabilities, through the first member's shield when it acts
    with one (`TXLPolicy.commands_from`) and its postprocessor. Members must read the same sensor channels and
    cameras, and share the command bins and a factorised head (else a ConfigError naming the folder). Why: the
    closed loop's failures differ between training seeds more than their success rates do."""

    def __init__(self, policy_dirs: list[str | Path], device: str = "cpu", overrides: dict | None = None):
        from armdata.errors import ConfigError

        if len(policy_dirs) < 2:
            raise ConfigError(f"an ensemble needs at least 2 policy folders, got {len(policy_dirs)}")
        self.members = [TXLController(d, device=device, overrides=overrides) for d in policy_dirs]
        first, cfg0 = self.members[0], self.members[0].policy.config
        for d, m in zip(policy_dirs, self.members):
            cfg = m.policy.config
            for what, mine, ref in [("sensor channels", m.sensor_names, first.sensor_names),
                                    ("cameras", (m.cameras, m.image_size), (first.cameras, first.image_size)),
                                    ("command heads (action_nvec)", list(cfg.action_nvec), list(cfg0.action_nvec)),
                                    ("command bins (command_deltas)", list(cfg.command_deltas),
                                     list(cfg0.command_deltas))]:
                if mine != ref:
                    raise ConfigError(f"{d} does not fit the ensemble: its {what} are {mine}, those of "
                                      f"{policy_dirs[0]} {ref}")
        self.policy = first.policy  # (its config: the ensemble's cameras, shield and command heads)
        self.cameras, self.image_size, self.sensor_names = first.cameras, first.image_size, first.sensor_names

    def check_channels(self, names: list[str]) -> None:
        self.members[0].check_channels(names)

    def reset(self) -> None:
        for m in self.members:
            m.reset()

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        import torch

        from policies.txl.heads import head_log_probs

        nvec = self.policy.config.action_nvec
        probs, states = [], None
        with torch.inference_mode():
            for m in self.members:  # (each cleans the raw readings with its own preprocessor)
                batch = m.batch(raw, frames)
                states = batch[OBS_STATE] if states is None else states  # the first member's, for its shield
                probs.append(head_log_probs(m.policy.step_scores(batch), nvec).exp())  # (1, C)
            mean = torch.stack(probs).mean(0).clamp_min(1e-30).log()  # (1, C) log of the members' mean probabilities
            return self.members[0].command(self.policy.commands_from(states, mean))


def acting_config(cfg, overrides: dict, post=None):
    """A copy of TXLConfig `cfg` with acting-only fields changed (checked like any config). A folder saved before
    the config kept its command deltas gets them from its postprocessor's codec (`post`)."""
    import dataclasses

    from armdata.errors import ConfigError
    from policies.txl.configuration_txl import ACTING_FIELDS
    from policies.txl.processor_txl import CommandBinsProcessorStep

    bad = sorted(set(overrides) - set(ACTING_FIELDS))
    if bad:
        raise ConfigError(f"policy fields {bad} are invalid here: allowed {list(ACTING_FIELDS)} (the others are "
                          "the trained model's)")
    changes = dict(overrides)
    if not cfg.command_deltas and post is not None:
        codecs = [s.codec for s in post.steps if isinstance(s, CommandBinsProcessorStep) and s.codec]
        if codecs:
            changes["command_deltas"] = [float(x) for x in codecs[0]["deltas"]]
    new = dataclasses.replace(cfg, **changes)
    if new.shield:
        new.check_shield()
    if new.mirror:
        new.check_mirror()
    return new


def load_controller(path: str | Path, acting: dict | None = None) -> TXLController:
    """The `armdata.eval.controller.ControllerLoader` of Transformer-XL folders: folder `path` acting with the
    acting-only fields `acting` (ConfigError naming a field that is not one). Module-level, so that it pickles by
    reference into `armdata build`'s worker processes."""
    return TXLController(str(path), overrides=dict(acting or {}))
