"""The task's scripted expert as a controller (`armdata.eval.controller.Controller`), so that it runs through the
same closed loop as a policy: `evaluate(ExpertController, env_config, seeds)`.

The expert is privileged: it reads the simulator's episode state (`env.task`), not the raw sensor vector it is
given, and it plans at `reset()` for the scene the env has just been reset to.
"""

from __future__ import annotations

import numpy as np


class ExpertController:
    """`make_expert(env)` behind the controller protocol; sees no camera and reads no sensor channel."""

    cameras: tuple[str, ...] = ()
    image_size = None

    def __init__(self, env):
        from armdata.experts import make_expert

        self.expert = make_expert(env)

    def check_channels(self, names: list[str]) -> None:
        """Any channels do: the expert reads the simulator."""

    def reset(self) -> None:
        self.expert.reset()

    def __call__(self, raw: np.ndarray, frames: dict[str, np.ndarray] | None = None) -> np.ndarray:
        return np.asarray(self.expert.act(), dtype=np.int64)  # (A,)
