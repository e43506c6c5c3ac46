"""The controller protocol: what drives an environment in closed loop (`armdata.eval.evaluate`, DAgger builds).

A controller is anything with these five members: a Transformer-XL policy folder (`policies.txl.controller`), a
fine-tuned Q-policy, a scripted baseline, the task's expert (`armdata.eval.expert.ExpertController`). The loop
calls, per episode:

    controller.check_channels(env.unwrapped.sensor_names)   # once, before the first episode
    env.reset(seed=s); controller.reset()                  # every episode start (after the env's reset)
    command = controller(obs, render_frames(env, controller))   # every step: (D_raw,) float -> (A,) int64

`ControllerLoader` is how a command line hands armdata a way to load controllers without armdata importing the
package that defines them (`armdata build --dagger.policy=...`, `armdata eval FOLDER`): a module-level function,
so that it pickles by reference into worker processes; `FolderController` is a policy folder loaded by one, as the
factory `evaluate` calls in each worker.

Optional, for recordings (`armdata eval --rerun`): a controller with a `keep_output` attribute and an `output()`
method keeps, while `keep_output` is True, what it scored at its last call: `output()` -> (kind, one (K_d,) array
per action dimension), kind "command_probs" (per-joint command probabilities) or "q_values".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Controller(Protocol):
    """Raw sensor readings in, one discrete command out; state (memory, a plan) kept between the calls of one
    episode."""

    cameras: Sequence[str]  # the cameras it sees: the loop renders them every step (empty: none)
    image_size: tuple[int, int] | None  # (width, height) of those frames; None without cameras

    def reset(self) -> None:
        """Start an episode: forget the previous one. Called right after the env's reset, before the first call."""

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """The command for this step: `raw` (D_raw,) float raw sensor vector (NaN = a dropped reading), `frames`
        camera -> (h, w, 3) uint8 for each of `cameras` -> (A,) int64 command bins (gripper last)."""

    def check_channels(self, names: list[str]) -> None:
        """ValueError unless an environment's sensor channels `names` are the ones this controller reads."""


ControllerLoader = Callable[[str, dict], Controller]  # (folder, acting overrides) -> Controller


@dataclass(frozen=True)
class FolderController:
    """A controller factory (`evaluate(FolderController(load, folder), ...)`): the policy folder `folder` loaded by
    `loader` with the acting-only fields `acting`, once per process that calls it. It pickles (the loader by
    reference), so `evaluate(..., workers=N)` sends it to each worker."""

    loader: ControllerLoader
    folder: str
    acting: dict = field(default_factory=dict)

    def __call__(self, env=None) -> Controller:
        return self.loader(str(self.folder), dict(self.acting))


def render_frames(env, controller: Controller) -> dict[str, np.ndarray] | None:
    """The frames `controller` sees, rendered from `env` now: camera -> (h, w, 3) uint8; None without cameras."""
    if not controller.cameras:
        return None
    width, height = controller.image_size
    return {c: env.unwrapped.render_camera(c, width, height) for c in controller.cameras}
