"""PathPlanning expert: OMPL RRTConnect in joint space around the (static) obstacles, then constant-speed tracking.

The obstacles are inflated by a margin (the servos lag the command, and the quantised command wanders around the
plan). The goal is a TCP position, so joint 6 (which spins the tool about its own axis and never moves the TCP)
keeps its start angle when that is collision-free: shorter plans. When the start or goal configuration sits closer
to an obstacle than the margin, the next smaller margin is used.
"""

from __future__ import annotations

import zlib

import numpy as np

from armdata.envs.path_planning import PathPlanningEnv
from armdata.experts.base import Expert
from armdata.experts.planning import ArmCapsules, ValidityChecker, densify, plan_rrt_connect

MARGINS = (0.03, 0.02, 0.012, 0.005)  # m of obstacle clearance tried, largest first
PLAN_TRIES = 3  # RRTConnect runs (different seeds) per margin


def episode_seed(*arrays: np.ndarray) -> int:
    """A planner seed fixed by the episode's content (start, goal, obstacles): same episode, same plan."""
    return zlib.crc32(b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in arrays))


def goal_candidates(start: np.ndarray, goal_q: np.ndarray) -> list[np.ndarray]:
    """Goal configurations with the same TCP position: joint 6 kept at its start angle first, then goal_q's."""
    keep6 = goal_q.copy()
    keep6[5] = start[5]
    return [keep6, goal_q.copy()]


class PathPlanningExpert(Expert):
    def __init__(self, env: PathPlanningEnv):
        super().__init__(env)
        self.capsules = ArmCapsules(env.physics)
        self.plan: np.ndarray | None = None  # (T, 6) command target per control step
        self.margin = np.nan
        self.planned = False

    def reset(self) -> None:
        task, p = self.env.task, self.env.physics
        centres, radii = task.obstacles
        # the radius MuJoCo collides with (the task's radius plus any SimConfig.obstacle_margin)
        radii = p.model.geom_size[p.obstacle_geoms[: len(radii)], 0].copy()
        start = self.env.command.copy()
        seed = episode_seed(start, task.goal, centres, radii)
        self.plan, self.margin, self.planned = None, np.nan, False
        path = None
        for margin in MARGINS:
            checker = ValidityChecker(p, self.capsules, margin)
            checker.set_spheres(centres, radii)
            if not checker.valid(start):
                continue
            goals = [g for g in goal_candidates(start, task.goal_q) if checker.valid(g)]
            for goal in goals:  # the direct joint-space line first
                if checker.path_valid(np.array([start, goal])):
                    path = np.array([start, goal])
                    break
            for attempt in range(PLAN_TRIES if path is None else 0):
                for goal in goals:
                    cand = plan_rrt_connect(checker, start, goal, seed + 7919 * attempt)
                    if cand is not None and checker.path_valid(cand):
                        path = cand
                        break
                if path is not None:
                    break
            if path is not None:
                self.margin = margin
                break
        if path is None:  # no plan at any margin: hold still (the episode times out and is reported failed)
            path = np.array([start])
        else:
            self.planned = True
        self.plan = densify(path, self.max_step)

    def desired(self) -> tuple[np.ndarray, bool]:
        k = min(self.env.step_count + 1, len(self.plan) - 1)
        return self.plan[k], False
