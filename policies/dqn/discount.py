"""The discount checked against the task's rewards (paper 3.3.3; armdata.config.RewardConfig).

With a per-step time penalty and an episode-ending failure, a low discount can make failing at once worth more
than a slow success, and a high one over a long wait (DelayedReach: up to 990 steps) is what keeps the final
reward visible at the cue. `check_discount(env, gamma)` compares, from an episode's start, the discounted return of

  failing at once       the first step ends the episode: failure + collision (the worst crash, at once)
  the slowest success   nothing until the time threshold, then the time penalty every step, success on the
                        episode's last step (progress rewards, never negative, left out: a lower bound)

and the quickest penalty-free success for reference. `armdata finetune` refuses a discount at which the first is
worth more than the second (tests/finetune/test_discount.py runs it for every recipe, DelayedReach at 90 s too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DiscountCheck:
    gamma: float
    steps: int  # the episode's time limit in steps
    penalty_from: int  # the first step (1-based) that pays the time penalty
    fail_at_once: float
    slowest_success: float
    success_in_time: float  # success on the last step before the penalty starts

    @property
    def ok(self) -> bool:
        return self.slowest_success > self.fail_at_once

    def summary(self) -> str:
        return (f"gamma {self.gamma}: failing at once {self.fail_at_once:.3f} vs the slowest success (step "
                f"{self.steps}, time penalty from step {self.penalty_from}) {self.slowest_success:.3f}; success just "
                f"before the penalty {self.success_in_time:.3f}")


def discounted_returns(rewards, gamma: float) -> np.ndarray:
    """Monte Carlo returns G_t = sum_k gamma^k r_{t+k} of one episode's rewards (T,) -> (T,) float64: the filter
    G_t = r_t + gamma G_{t+1} run backwards."""
    from scipy.signal import lfilter

    r = np.asarray(rewards, dtype=np.float64)
    return lfilter([1.0], [1.0, -gamma], r[::-1])[::-1].copy()


def check_discount(env, gamma: float) -> DiscountCheck:
    """`env` an armdata.config.EnvConfig."""
    r, hz = env.rewards, env.sim.control_hz
    T = env.max_steps
    # step k (1-based) is paid the time penalty when k / hz > time_threshold_s (ArmEnv.step)
    first = math.floor(env.task.time_threshold_s * hz + 1e-9) + 1
    slow = [r.time_penalty if k >= first else 0.0 for k in range(1, T + 1)]
    slow[-1] += r.success
    quick_steps = max(1, min(first - 1, T))
    quick = [0.0] * (quick_steps - 1) + [r.success]
    return DiscountCheck(gamma=gamma, steps=T, penalty_from=first, fail_at_once=r.failure + r.collision,
                         slowest_success=float(discounted_returns(slow, gamma)[0]),
                         success_in_time=float(discounted_returns(quick, gamma)[0]))
