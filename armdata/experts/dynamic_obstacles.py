"""DynamicObstacles expert: plan in space-time with the obstacles' known trajectories (path-velocity decomposition).

Reactive avoidance does not work here (shared/notes/mujoco-arm.md section 5), so the expert plans the whole
motion at reset:

1. Geometric candidates, in order: the direct joint-space line to each goal configuration; RRTConnect paths that
   avoid every obstacle's whole sweep (safe at any speed); RRTConnect paths around snapshots of the obstacles at
   several times; RRTConnect paths avoiding all but one sweep. All are free of the table and the arm itself.
2. `SpaceTimePlanner` times each candidate: the earliest arrival over (control step, path index) moving forward,
   waiting or backing up, each state checked against the obstacles over the substep times it covers plus the servo
   lag, with a clearance margin. The first candidate that arrives within the episode is executed.
3. If none arrives, the same again with the margin relaxed near the goal too (the task guarantees only that the
   goal configuration itself is clear at all times), then with the smaller margin.

Start and goal configurations keep only their own clearance nearby (the margin grows back with joint distance):
the task samples them clear at all times, but not by any margin.
"""

from __future__ import annotations

import numpy as np

from armdata.envs.dynamic_obstacles import DynamicObstaclesEnv
from armdata.experts.base import Expert
from armdata.experts.path_planning import episode_seed
from armdata.experts.planning import (ArmGeometry, SegmentObstacles, SpaceTimePlanner, ValidityChecker,
                                      plan_rrt_connect)

MARGINS = (0.03, 0.015)  # m of obstacle clearance, tried in order
RELAX_SLOPE = 0.15  # m of required clearance regained per rad away from the start (and goal) configuration
SNAPSHOT_TIMES = (0.0, 2.0, 4.0)  # s: obstacle snapshots the geometric planner also plans around
RRT_CHECKS = 8000  # validity checks per RRTConnect run (a deterministic budget)
HOLD_STEPS = 3  # control steps the goal must stay clear after the command arrives
_MAX_SWEEP = 1.0  # m: longest obstacle sweep the geometric planner's checker has room for (the task's is 0.7)


class DynamicObstaclesExpert(Expert):
    def __init__(self, env: DynamicObstaclesEnv):
        super().__init__(env)
        p = env.physics
        self.geometry = ArmGeometry(p)
        self.radius = float(p.model.geom_size[p.obstacle_geoms[0], 0])  # as MuJoCo collides (incl. sim margin)
        self.n_max = len(p.obstacle_geoms)
        self.checker = ValidityChecker(p, MARGINS[0], n_spheres=self.n_max, n_capsules=self.n_max,
                                       max_radius=self.radius + 0.01, max_half_length=_MAX_SWEEP / 2)
        self.plan: np.ndarray = np.zeros((1, 6))  # (T, 6) command target per control step
        self.margin = np.nan  # the margin the executed plan keeps (nan: no plan)
        self.candidate = ""  # which geometric candidate was executed

    @property
    def planned(self) -> bool:
        return bool(np.isfinite(self.margin))

    def reset(self) -> None:
        env, task = self.env, self.env.task
        start = env.command.copy()
        obstacles = SegmentObstacles(task.seg_a, task.seg_b, self.radius, task.obstacle_positions)
        seed = episode_seed(start, task.goal, task.seg_a, task.seg_b, task.speed, task.phase)
        st = SpaceTimePlanner(self.geometry, obstacles, env.dt, env.max_steps - HOLD_STEPS - 1, self.max_step,
                              hold_steps=HOLD_STEPS)
        goal6 = task.goal_q.copy()
        goal6[5] = start[5]  # joint 6 spins the tool about its axis: it never moves the TCP
        goals = [goal6, task.goal_q.copy()]
        self.plan, self.margin, self.candidate = np.array([start]), np.nan, ""
        cache: dict[str, np.ndarray | None] = {}
        for margin in MARGINS:
            for relax_goal in (False, True):
                for name, path in self._candidates(start, goals, obstacles, margin, seed, cache):
                    dense = st.densify(path)
                    timed = st.plan(dense, self._margins(dense, margin, relax_goal))
                    if timed is not None:
                        self.plan, self.margin, self.candidate = timed, margin, name
                        return
        # nothing arrives in time: hold still (the episode times out and is reported failed)

    def _margins(self, dense: np.ndarray, margin: float, relax_goal: bool) -> np.ndarray:
        """(M,) clearance each configuration of a densified path must keep: `margin`, less near start (and goal)."""
        d = np.abs(dense - dense[0]).max(axis=1)
        if relax_goal:
            d = np.minimum(d, np.abs(dense - dense[-1]).max(axis=1))
        return np.minimum(margin, RELAX_SLOPE * d)

    def _candidates(self, start, goals, obstacles: SegmentObstacles, margin: float, seed: int, cache: dict):
        """Geometric joint paths (name, (N, 6)) from start to a goal, lazily, cheapest first (cached by name)."""
        ck = self.checker

        def get(name, obstacles, goal, k):
            if name not in cache:
                ck.set_obstacles(**obstacles)
                ck.margin = margin
                ck.relax_near(start, RELAX_SLOPE)
                if not ck.valid(goal):
                    ck.relax_near(goal, RELAX_SLOPE)
                path = plan_rrt_connect(ck, start, goal, seed + 7919 * k, max_checks=RRT_CHECKS)
                cache[name] = path if path is not None and ck.path_valid(path) else None
            return cache[name]

        ck.set_obstacles()
        for n, g in enumerate(goals):
            line = np.array([start, g])
            if ck.valid(g) and ck.path_valid(line):
                yield f"line{n}", line
        a, b, r = obstacles.a, obstacles.b, obstacles.radius
        sets = [("sweeps", {"seg_a": a, "seg_b": b, "seg_radii": r})]
        for t in SNAPSHOT_TIMES:
            sets.append((f"snapshot{t:g}s", {"centres": obstacles.positions(t), "radii": r}))
        for o in range(len(a) if len(a) > 1 else 0):
            keep = np.arange(len(a)) != o
            sets.append((f"sweeps-but-{o}", {"seg_a": a[keep], "seg_b": b[keep], "seg_radii": r[keep]}))
        for k, (name, obs) in enumerate(sets):
            path = get(f"{name}@{margin}", obs, goals[0], k)
            if path is not None:
                yield name, path

    def desired(self) -> tuple[np.ndarray, bool]:
        k = min(self.env.step_count + 1, len(self.plan) - 1)
        return self.plan[k], False
