"""DynamicObstacles expert: plan in space-time with the obstacles' known trajectories (path-velocity decomposition).

Reactive avoidance does not work here (shared/notes/mujoco-arm.md section 5), so the expert plans the whole
motion at reset:

1. Goal configurations: the task's `goal_q` (also with joint 6 at its start angle: it spins the tool about its own
   axis and never moves the TCP) and position-only IK solutions with the TCP near the goal; those free of the
   table and the arm itself, closest to the start first.
2. Geometric candidates, cheapest and most promising first (`_candidates`): direct joint-space lines; RRTConnect
   paths that keep clear of every obstacle's whole sweep (a capsule), first by the margin (safe at any speed),
   then merely outside it (timing handles the rest); RRTConnect paths around snapshots of the obstacles at
   several times; paths outside all sweeps but one.
3. `SpaceTimePlanner` times each candidate: the earliest arrival over (control step, path index), moving forward,
   waiting or backing up, each state checked against the obstacles over the substep times it covers plus the servo
   lag, with a clearance margin. The first candidate that arrives within the episode is executed.
   A candidate that cannot is timed again with the margin relaxed near the goal too (the task guarantees only
   that `goal_q` itself is clear at all times, by no margin).
4. If no candidate arrives, all again with a smaller margin, then with a smaller margin and shorter time windows
   (`TIERS`).

The start configuration keeps only its own clearance nearby (the margin grows back with joint distance): the task
samples it clear at all times, but not by any margin.
"""

from __future__ import annotations

import numpy as np

from armdata.envs.dynamic_obstacles import DynamicObstaclesEnv
from armdata.experts.base import Expert
from armdata.experts.ik import IKSolver
from armdata.experts.planning import (
    ArmGeometry,
    SegmentObstacles,
    SpaceTimePlanner,
    ValidityChecker,
    episode_seed,
    goal_configs,
    plan_rrt_connect,
)

# (m of obstacle clearance kept in space-time, s of time window before / after each state), tried in order: the
# last tier, for episodes the conservative ones cannot solve, trusts the servo-lag estimate more (~0.05 s, notes)
TIERS = ((0.03, (0.1, 0.15)), (0.015, (0.1, 0.15)), (0.01, (0.05, 0.1)))
RELAX_SLOPE = 0.15  # m of required clearance regained per rad away from the start (and goal) configuration
SNAPSHOT_TIMES = (0.0, 2.0, 4.0, 1.0, 3.0, 6.0)  # s: obstacle snapshots the geometric planner plans around
RRT_CHECKS = 6000  # validity checks per RRTConnect run (a deterministic budget)
HOLD_STEPS = 3  # control steps the goal must stay clear after the command arrives
IK_SEEDS = 6  # extra position-only IK goal configurations
GOAL_SHIFT = 0.4  # fraction of the goal tolerance an IK goal's TCP may sit from the goal
LINES = 3  # direct lines tried (to the nearest goal configurations)
_MAX_SWEEP = 1.0  # m: longest obstacle sweep the geometric planner's checker has room for (the task's is 0.7)


class DynamicObstaclesExpert(Expert):
    # the kind of the executed geometric candidate (`method`): a direct joint-space line, an RRTConnect path clear of
    # every sweep (by the margin, or merely outside it), of all sweeps but one, or around a snapshot of the obstacles
    PLANS = ("line", "sweeps", "sweeps-touching", "sweeps-but", "snapshot", "none")

    def __init__(self, env: DynamicObstaclesEnv):
        super().__init__(env)
        p = env.physics
        self.geometry = ArmGeometry(p)
        self.ik = IKSolver(p)
        self.radius = float(p.model.geom_size[p.obstacle_geoms[0], 0])  # as MuJoCo collides (incl. sim margin)
        n = len(p.obstacle_geoms)
        self.checker = ValidityChecker(p, TIERS[0][0], n_spheres=n, n_capsules=n, max_radius=self.radius + 0.01,
                                       max_half_length=_MAX_SWEEP / 2)
        self.plan: np.ndarray = np.zeros((1, 6))  # (T, 6) command target per control step
        self.margin = np.nan  # the margin the executed plan keeps (nan: no plan)
        self.candidate = ""  # which geometric candidate was executed
        self.method = "none"  # its kind, one of PLANS ("none": no plan arrives in time)

    @property
    def planned(self) -> bool:
        return bool(np.isfinite(self.margin))

    def reset(self) -> None:
        env, task, ck = self.env, self.env.task, self.checker
        start = env.command.copy()
        obstacles = SegmentObstacles(task.seg_a, task.seg_b, self.radius, task.obstacle_positions)
        seed = episode_seed(start, task.goal, task.seg_a, task.seg_b, task.speed, task.phase)
        rng = np.random.default_rng(seed)
        ck.set_obstacles()
        goals = goal_configs(self.ik, start, task.goal_q, task.goal, GOAL_SHIFT * task.cfg.goal_tolerance, rng,
                             IK_SEEDS)
        goals = sorted((g for g in goals if ck.valid(g)), key=lambda g: float(np.abs(g - start).max()))
        self.plan, self.margin, self.candidate, self.method = np.array([start]), np.nan, "", "none"
        if not goals:
            return  # no goal configuration free of the table and the arm itself: hold still (reported failed)
        cache: dict[str, np.ndarray | None] = {}
        planners: dict[tuple[float, float], SpaceTimePlanner] = {}
        for margin, window in TIERS:
            if window not in planners:
                planners[window] = SpaceTimePlanner(self.geometry, obstacles, env.dt, env.max_steps - HOLD_STEPS - 1,
                                                    self.max_step, window=window, hold_steps=HOLD_STEPS)
            st = planners[window]
            for kind, name, path in self._candidates(start, goals, obstacles, margin, seed, cache):
                dense = st.densify(path)
                for relax_goal in (False, True):
                    # the task's goal_q (unlike other goal configurations) is clear at all times too
                    ends = (True, relax_goal and bool(np.array_equal(path[-1], task.goal_q)))
                    timed = st.plan(dense, self._margins(dense, margin, relax_goal), ends)
                    if timed is not None:
                        self.plan, self.margin, self.candidate, self.method = timed, margin, name, kind
                        return
        # nothing arrives in time: hold still (the episode times out and is reported failed)

    def _margins(self, dense: np.ndarray, margin: float, relax_goal: bool) -> np.ndarray:
        """(M,) clearance each configuration of a densified path must keep: `margin`, less near start (and goal)."""
        d = np.abs(dense - dense[0]).max(axis=1)
        if relax_goal:
            d = np.minimum(d, np.abs(dense - dense[-1]).max(axis=1))
        return np.minimum(margin, RELAX_SLOPE * d)

    def _candidates(self, start: np.ndarray, goals: list[np.ndarray], obstacles: SegmentObstacles, margin: float,
                    seed: int, cache: dict):
        """Geometric joint paths (kind, name, (N, 6)) from start to a goal, generated lazily in order (RRT results
        are cached by name across margins)."""
        ck = self.checker
        ck.set_obstacles()
        ck.margin = margin
        for n, g in enumerate(goals[:LINES]):
            line = np.array([start, g])
            if ck.path_valid(line):
                yield "line", f"line{n}", line
        a, b, r = obstacles.a, obstacles.b, obstacles.radius
        sweeps = {"seg_a": a, "seg_b": b, "seg_radii": r}
        sets = [("sweeps", "sweeps", sweeps, margin), ("sweeps-touching", "sweeps-touching", sweeps, 0.0)]
        sets += [("snapshot", f"snapshot{t:g}s", {"centres": obstacles.positions(t), "radii": r}, margin)
                 for t in SNAPSHOT_TIMES[:3]]
        for o in range(len(a) if len(a) > 1 else 0):
            keep = np.arange(len(a)) != o
            sets.append(("sweeps-but", f"sweeps-but-{o}", {"seg_a": a[keep], "seg_b": b[keep], "seg_radii": r[keep]},
                         0.0))
        sets += [("snapshot", f"snapshot{t:g}s", {"centres": obstacles.positions(t), "radii": r}, margin)
                 for t in SNAPSHOT_TIMES[3:]]
        for k, (kind, name, obs, rrt_margin) in enumerate(sets):
            key = f"{name}@{rrt_margin}"
            if key not in cache:
                ck.set_obstacles(**obs)
                ck.margin = rrt_margin
                ck.relax_near(start, RELAX_SLOPE)
                goal = next((g for g in goals if ck.valid(g)), None)
                if goal is None:  # every goal near or inside these obstacles: the nearest keeps what it has
                    goal = goals[0]
                    ck.relax_near(goal, RELAX_SLOPE)
                path = plan_rrt_connect(ck, start, goal, seed + 7919 * k, max_checks=RRT_CHECKS)
                cache[key] = path if path is not None and ck.path_valid(path) else None
            if cache[key] is not None:
                yield kind, name, cache[key]

    def desired(self) -> tuple[np.ndarray, bool]:
        k = min(self.env.step_count + 1, len(self.plan) - 1)
        return self.plan[k], False
