"""A fine-tuned folder as an `armdata.eval.controller.Controller`: raw sensor readings in, one command out.

`load_controller(path, acting)` is the `ControllerLoader` `armdata eval FOLDER` is handed for folders of type
"txl_dqn" (armdata/cli.py dispatches on the folder's config type). A Q-policy acts by the per-branch argmax of its
Q-values (the pretrained acting pipeline is inside Q, as its prior); its acting-only fields are the collision
shield's (`Q_ACTING_FIELDS`: e.g. `--policy.shield=false`, the Q-policy alone).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from armdata.errors import ConfigError
from policies.txl.controller import FolderController, acting_config


class DQNController(FolderController):
    """raw (D_raw,) -> command (A,) int64 through the folder's preprocessor (fused, as `TXLController` does),
    `DQNPolicy.select_action` and the postprocessor's bin check."""

    cameras: tuple[str, ...] = ()
    image_size = None

    def __init__(self, policy, pre, post):
        from policies.txl.processor_txl import FusedProcessors

        if policy.config.cameras:
            raise ConfigError(f"a Q-policy with cameras ({policy.config.cameras}) is not supported")
        self.policy, self.pre, self.post = policy, pre, post
        self.fused = FusedProcessors.of(pre, post, policy.config)
        self.sensor_names = list(self.fused.clean.stats.names_in) if self.fused is not None else None

    @classmethod
    def from_folder(cls, path: str | Path, overrides: dict | None = None) -> DQNController:
        """`overrides`: shield fields (`Q_ACTING_FIELDS`) set on the loaded policy (ConfigError naming any other)."""
        from policies.dqn.configuration_dqn import Q_ACTING_FIELDS
        from policies.dqn.folder import load_folder

        policy, pre, post = load_folder(path)
        if overrides:
            bad = sorted(set(overrides) - set(Q_ACTING_FIELDS))
            if bad:
                raise ConfigError(f"--policy.{bad[0]} is invalid for the Q-policy folder {str(path)!r}: allowed "
                                  f"{', '.join(Q_ACTING_FIELDS)} (the others make the prior its Q-values read)")
            policy.config = acting_config(policy.config, overrides, post)
        return cls(policy, pre, post)

    @property
    def keep_output(self) -> bool:
        """True (a recording loop sets it): keep each call's Q-values for `output()`."""
        return self.policy.keep_q

    @keep_output.setter
    def keep_output(self, on: bool) -> None:
        self.policy.keep_q = bool(on)

    def output(self) -> tuple[str, list[np.ndarray]] | None:
        """With `keep_output`: the last call's Q-values, one (K_d,) array per branch (joints, gripper)."""
        q = self.policy.last_q
        if q is None:
            return None
        q = q[0].float().numpy()
        bounds = np.cumsum([0, *self.policy.config.action_nvec])
        return "q_values", [q[a:b] for a, b in zip(bounds[:-1], bounds[1:])]

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        import torch

        from armdata.constants import OBS_SENSORS

        with torch.inference_mode():
            if self.fused is not None:
                return self.fused.command(self.policy.select_action(self.fused.batch(raw)))
            batch = self.pre({OBS_SENSORS: torch.as_tensor(np.asarray(raw, dtype=np.float32))})
            return self.post(self.policy.select_action(batch))[0].numpy()


def load_controller(path: str | Path, acting: dict | None = None) -> DQNController:
    """The `ControllerLoader` of fine-tuned folders, acting with the shield fields `acting` (module-level: it
    pickles by reference into eval workers)."""
    return DQNController.from_folder(path, acting)
