"""DelayedReach expert: hold still at home through the cue and the delay, then reach the cued target top-down."""

from __future__ import annotations

import numpy as np

from armdata.envs.delayed_reach import DelayedReachTask
from armdata.experts.base import Expert, min_jerk
from armdata.experts.ik import IKSolver, topdown_quat


class DelayedReachExpert(Expert):
    def reset(self) -> None:
        env = self.env
        task: DelayedReachTask = env.task
        ik = IKSolver(env.physics)
        self.home = env.command.copy()
        target = task.targets[task.cued]
        tcp0, _ = ik.fk(self.home)
        # the paper's 5-DOF arm cannot point straight down: reach by position only there
        quat = topdown_quat(0.0) if env.config.sim.arm == "spherical_wrist" else None
        n = 25
        q = self.home.copy()
        plan = []
        for s in min_jerk(np.arange(1, n + 1) / n):
            q, _ = ik.solve(tcp0 + s * (target - tcp0), quat, q, iters=30)
            plan.append(q)
        self.reach = self.retime(np.array([self.home] + plan))[1:]
        self.go_step = int(np.ceil(task.go_time * env.config.sim.control_hz))
        self.k = 0

    def desired(self) -> tuple[np.ndarray, bool]:
        k = self.env.step_count - self.go_step
        if k < 0:
            return self.home, False
        return self.reach[min(k, len(self.reach) - 1)], False
