"""Scripted experts: privileged planners that emit the same discrete commands the policy will learn.

An expert plans a joint-space trajectory with the privileged episode state (`env.task`), then every control step
returns `codec.encode_tracking(desired_q, env.command, gripper)`: the bins that move the env's integrated command
target towards the plan. Quantisation error therefore never accumulates. Plans respect the largest bin
(`actions.max_delta` per step), so the command can keep up with them.
"""

from __future__ import annotations

import abc

import numpy as np

from armdata.envs.base import ArmEnv


class Expert(abc.ABC):
    # the kinds of plan `reset()` can make, read from `self.method` after it (a build can keep some kinds only:
    # the recipe's `plans`); empty for an expert with one kind of plan
    PLANS: tuple[str, ...] = ()

    def __init__(self, env: ArmEnv):
        self.env = env
        self.codec = env.codec
        # plans move each joint at most this far per control step: a margin under the largest bin
        self.max_step = 0.8 * env.config.actions.max_delta

    @abc.abstractmethod
    def reset(self) -> None:
        """Plan for the episode the env has just been reset to."""

    def reset_keeping(self, keep: tuple[str, ...]) -> str:
        """`reset()` for a caller that keeps only scenes planned as one of `keep` (all, when empty), then the kind
        of plan made (`method`, "" for an expert with one kind). An expert may stop planning a scene as soon as it
        knows that its kind is not kept; such a scene has no plan to act on."""
        self.reset()
        return str(getattr(self, "method", "")) if self.PLANS else ""

    def plan_kind(self) -> str:
        """The kind of plan `reset()` would make for this scene ("" for an expert with one kind), for a caller that
        never lets the expert act in it (a diagnostic by kind of scene); an expert may tell it apart without a
        plan to act on."""
        return self.reset_keeping(())

    @abc.abstractmethod
    def desired(self) -> tuple[np.ndarray, bool]:
        """(desired joint targets (6,), gripper closed) for the current control step."""

    def act(self) -> np.ndarray:
        q, grip = self.desired()
        return self.codec.encode_tracking(q, self.env.command, grip)

    def retime(self, waypoints: np.ndarray) -> np.ndarray:
        """Resample a joint path (N, 6) into per-control-step targets moving at most `max_step` per joint."""
        out = [waypoints[0]]
        for a, b in zip(waypoints[:-1], waypoints[1:]):
            n = max(1, int(np.ceil(np.abs(b - a).max() / self.max_step)))
            s = np.arange(1, n + 1)[:, None] / n
            out.extend(a + s * (b - a))
        return np.array(out)


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling of s in [0, 1]."""
    return 10 * s**3 - 15 * s**4 + 6 * s**5
