"""PathPlanning expert: a path around the (static) obstacles, preferably a Cartesian one (the TCP driven straight to
the goal or through vias beside the start-goal line), else a joint-space one (straight, a detour, or OMPL
RRTConnect).

* Demonstrations a policy can learn: the policy sees the start, the goal position and the obstacles, so the plan
  must be a function of those. Vias (`detour_points`) are plain geometry of the start and goal TCP positions:
  Cartesian plans take the first valid one going over the obstacles, then beside, then under, the shortest first
  within each (one way round in most scenes, where the shortest detour alone splits them among 8 directions, a
  choice a policy would have to learn from the obstacles); joint-space detours take the shortest valid one.
  Joint-space goal configurations come from position-only IK from the start and IK seeded from it (the task's
  hidden `goal_q` only as the last resort), never drawn at random.
* Cartesian plans (`method == "cartesian"`, tried first at every clearance in `CART_MARGINS`): resolved-rate
  control of the TCP position (`_cart_step`: damped least squares on joints 1-5, at most `CART_STEP` per step,
  quantised to the nearest bins, no joint above the cruise bin) along the path start -> vias -> goal, heading for
  the pure-pursuit point `CART_LOOKAHEAD` ahead of the TCP's nearest point on it (`Pursuit`). Every command is a
  function of the current command and visible points: unlike a joint-space plan, no hidden joint waypoint to stop
  at, and no hidden "which via is next" either (a progress index a memoryless policy cannot see). The expert acts
  by the same feedback, so it replays the checked plan exactly and answers from wherever a perturbed command left
  the arm.
* Margin: the obstacles are avoided by `MARGINS[0]` (the servos lag the command, and an imitator wanders
  around the plan); a start configuration closer than that keeps its own clearance nearby (`relax_near`), and if no
  plan exists the next smaller margin is tried.
* Goal: only the TCP position counts (within the task's tolerance); joint 6 stays at its start angle (it spins the
  tool about its own axis and never moves the TCP).
* Joint-space fallback, per margin: the direct joint-space line when valid, else the shortest valid detour, else
  RRTConnect (simplified) towards the first `RRT_GOALS` valid goal configurations; `method` says which.
  Direct and detour paths are run point to point (`_ptp`): each joint heads for the next waypoint at the
  cruise bin, on its own, and the motion this makes (not the straight segments) is what is checked; the expert
  acts by feedback on the waypoints. RRT paths are timed along the path instead, slowing near obstacles
  (`_timed`).
* Replanning (`replan = True`, for DAgger labels and on-policy diagnostics): the expert answers from states its
  own plan never visits. Every step it checks that the rest of the plan is still valid from the current command
  (the Cartesian controller's rest, point-to-point to the remaining waypoints, or back onto the RRT path,
  keeping `KEEP_MARGIN`); where not, it plans again from there, exactly as at reset.

Past variants measured and dropped (the reactive field expert, wider Cartesian vias, via-by-via Cartesian
control, the shortest via first): docs/experiments/experts.md.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from armdata.envs.path_planning import PathPlanningEnv
from armdata.experts.base import Expert
from armdata.experts.ik import IKSolver
from armdata.experts.planning import (
    Pursuit,
    ValidityChecker,
    clearance_retime,
    densify,
    detour_paths,
    detour_points,
    episode_seed,
    goal_configs,
    plan_rrt_connect,
    push_clear,
)

MARGINS = (0.06, 0.03, 0.015, 0.006)  # m of obstacle clearance, tried in order (wide first: room for an imitator)
SLOW_CLEARANCE = 0.03  # m: closer than this to an obstacle the plan slows down (to 30% at contact)
RRT_GOALS = 2  # goal configurations RRTConnect is tried towards, per margin
RRT_CHECKS = 20000  # validity checks per RRTConnect run (a deterministic budget)
IK_SEEDS = 12  # position-only IK solutions tried for the goal
GOAL_SHIFT = 0.4  # fraction of the goal tolerance a goal configuration's TCP may sit from the goal
STOP_SHORT = 0.5  # a plan ends where its TCP is within this fraction of the goal tolerance
LONG_PLAN = 0.7  # a plan using more than this fraction of the episode is replanned, keeping the shortest
DETOUR_OFFSETS = (0.1, 0.16, 0.23, 0.3, 0.4)  # m from the start-goal TCP line
DETOUR_DIRECTIONS = 8  # around the line
DETOUR_GOALS = 2  # goal configurations detours are tried towards, per margin
CART_STEP = 0.02  # m: the Cartesian controller moves the TCP at most this far per control step
CART_MARGINS = MARGINS[:3]  # Cartesian plans are preferred at any of these clearances over joint-space plans
CART_LOOKAHEAD = 0.06  # m: the pure-pursuit point lies this far along the Cartesian path beyond the TCP's nearest point
KEEP_MARGIN = 0.015  # m: under `replan`, the plan is kept while its rest keeps this much (or its own, if less)
CRUISE = 0.03  # rad per control step: point-to-point motion moves joints at the largest bin not above this


class PathPlanningExpert(Expert):
    PLANS = ("cartesian", "direct", "detour", "rrt", "none")

    def __init__(self, env: PathPlanningEnv):
        super().__init__(env)
        self.checker = ValidityChecker(env.physics, MARGINS[0], n_spheres=len(env.physics.obstacle_geoms))
        self.ik = IKSolver(env.physics)
        self.plan: np.ndarray = np.zeros((1, 6))  # (T, 6) command target per control step
        self.margin = np.nan  # the margin the plan keeps (nan: no plan)
        self.method = "none"  # how the plan was made: one of PLANS ("none": no plan at any margin)
        self.waypoints: np.ndarray | None = None  # ptp plans: the joint waypoints the commands head for
        self.wp = 0  # index of the waypoint being approached
        self.cruise = float(self.codec.deltas[self.codec.deltas <= CRUISE + 1e-12].max())
        self.replan = False  # plan again from the current command when the rest of the plan is no longer valid
        self.replans = 0  # replans since reset
        self._k = 0  # RRT plans under `replan`: index of the plan step the command is at
        self.targets: np.ndarray | None = None  # Cartesian plans: the TCP targets (vias, then the goal)
        self.pursuit: Pursuit | None = None  # Cartesian plans: the path from the start TCP
        # stop simulating a Cartesian candidate at its first command that none of the margins it could still be
        # chosen at accepts: the same plans, bit for bit (it is rejected at all of them anyway); False simulates
        # every candidate to its end (for the test and benchmark that check the two agree)
        self.stop_doomed = True
        self.classified_only = False  # reset_keeping stopped at knowing the scene is Cartesian: nothing to act on

    @property
    def planned(self) -> bool:
        return bool(np.isfinite(self.margin))

    def reset(self) -> None:
        self._reset(classify=False)

    def reset_keeping(self, keep: tuple[str, ...]) -> str:
        # a build keeping joint-space scenes only needs to know that a scene has a Cartesian plan: its first valid
        # candidate says so, without the search for the widest margin
        return self._reset(classify=bool(keep) and "cartesian" not in keep)

    def plan_kind(self) -> str:
        return self._reset(classify=True)

    def _reset(self, classify: bool) -> str:
        self.replans = 0
        self._plan_from(self.env.command.copy(), classify=classify)
        return self.method

    def _plan_from(self, start: np.ndarray, classify: bool = False) -> None:
        """Plan from command `start`. `classify`: a Cartesian scene is only told apart (`method`), with no plan to
        act on (`desired` refuses), at the first candidate valid at any margin; any other scene is planned in full."""
        task, checker = self.env.task, self.checker
        centres, radii = self._obstacles()
        self._k = 0
        self.classified_only = False
        self.margin, self.plan, self.method = np.nan, np.array([start]), "none"
        self.waypoints, self.wp, self.targets, self.pursuit = None, 1, None, None
        seed = episode_seed(start, task.goal, centres, radii)
        shift = GOAL_SHIFT * task.cfg.goal_tolerance
        rng = np.random.default_rng(seed)
        # goal configurations from what the policy observes (IK from the start first); the task's hidden goal_q
        # only as the last resort
        near, _ok = self.ik.solve(task.goal, None, start, iters=100)
        near[5] = start[5]
        seen = [near, *goal_configs(self.ik, start, near, task.goal, shift, rng, IK_SEEDS)[2:]]
        budget = LONG_PLAN * max(self.env.max_steps - self.env.step_count, 1)
        # Cartesian first: straight, else the first valid detour (over the obstacles first), at the widest
        # clearance that has one
        p_start = self.ik.fk(start)[0]
        cands = [np.zeros((0, 3)), *(pts for pts, _ in detour_points(p_start, task.goal, DETOUR_OFFSETS,
                                                                     DETOUR_DIRECTIONS, up_first=True))]
        # the plan is the first candidate valid at the widest margin any candidate is valid at: once one is valid
        # at CART_MARGINS[k], a later one matters only at a wider margin, and (with `stop_doomed`) its simulation
        # stops at its first command that none of those accepts. The same plan, bit for bit, as simulating every
        # candidate and trying each margin in turn.
        best: tuple[int, np.ndarray, np.ndarray] | None = None  # (index of its margin, vias, commands)
        doomed: dict[int, Callable[[np.ndarray], bool] | None] = {}  # per number of margins still open
        for vias in cands:
            wider = CART_MARGINS if best is None else CART_MARGINS[:best[0]]
            if not wider:
                break
            if len(wider) not in doomed:
                checker.set_spheres(centres, radii)
                doomed[len(wider)] = checker.invalid_at_all(wider, start) if self.stop_doomed else None
            cmds = self._cartesian(start, np.vstack([vias, task.goal[None]]), budget, doomed=doomed[len(wider)])
            for k, margin in enumerate(wider if cmds is not None else ()):
                checker.set_spheres(centres, radii)
                checker.margin = margin
                checker.relax_near(start)
                if checker.path_valid(cmds):
                    best = k, vias, cmds
                    break
            if best is not None and classify:
                self.classified_only = True
                break
        if best is not None:
            k, vias, self.plan = best
            self.margin, self.method = CART_MARGINS[k], "cartesian"
            self.targets = np.vstack([vias, task.goal[None]])
            self.pursuit = self._pursuit(self.targets, p_start)
            return
        for margin in (*MARGINS, 0.0):
            checker.set_spheres(centres, radii)
            checker.margin = margin
            checker.relax_near(start)
            if margin == 0.0:  # last resort: the task's goal_q is collision-free, keep what clearance it has
                checker.relax_near(task.goal_q)
                valid = [task.goal_q] if checker.valid(task.goal_q) else []
            else:
                valid = [near] if checker.valid(near) else []
                valid += sorted((g for g in seen[1:] if checker.valid(g)), key=lambda g: float(np.abs(g - start).max()))
                if not valid:  # every goal configuration hugs an obstacle: look for a clearer one nearby
                    q = push_clear(checker, self.ik, near, task.goal, shift, rng)
                    seen.append(q)
                    valid = [q] if checker.valid(q) else []
            # best: (per-step targets, the waypoints a ptp plan heads for or None), method
            best, method = None, "direct"
            for g in valid:
                if (best := self._ptp_valid(np.array([start, g]))) is not None:
                    break
            for g in valid[:DETOUR_GOALS] if best is None else []:
                best = next((t for p in detour_paths(self.ik, start, g, DETOUR_OFFSETS, DETOUR_DIRECTIONS)
                             if (t := self._ptp_valid(p)) is not None), None)
                if best is not None:
                    method = "detour"
                    break
            attempts = 0
            while (best is None or len(best[0]) > budget) and attempts < 2 * RRT_GOALS:
                g = valid[attempts % RRT_GOALS] if len(valid) > attempts % RRT_GOALS else None
                attempts += 1
                if g is None:
                    continue
                path = plan_rrt_connect(checker, start, g, seed + 7919 * attempts, max_checks=RRT_CHECKS)
                # RRT's many waypoints would make point-to-point motion slow: timed along the path instead
                if path is None or not checker.path_valid(path):
                    continue
                timed = self._timed(path)
                if best is None or len(timed) < len(best[0]):
                    best, method = (timed, None), "rrt"
            if best is not None:
                self.margin, (self.plan, self.waypoints), self.method = margin, best, method
                return
        # no plan at any margin: hold still (the episode times out and is reported failed)

    def _obstacles(self) -> tuple[np.ndarray, np.ndarray]:
        """The obstacles' centres (n, 3) and the radii MuJoCo collides with (the task's radius plus any
        SimConfig.obstacle_margin)."""
        p = self.env.physics
        centres = self.env.task.obstacles[0]
        return centres, p.model.geom_size[p.obstacle_geoms[: len(centres)], 0].copy()

    def _quantised(self, dq: np.ndarray) -> np.ndarray:
        """A resolved-rate joint step (6,) as the bins nearest to it, scaled first so that no joint exceeds the
        cruise bin (near a singularity: slower, never a jump, as point-to-point plans)."""
        n = np.abs(dq).max()
        if n > self.cruise:
            dq = dq * (self.cruise / n)
        return self.codec.deltas[self.codec.encode(dq, False)[:-1]]

    def _feedback_path(self, start: np.ndarray, budget: float, step_fn,
                       doomed: Callable[[np.ndarray], bool] | None = None) -> np.ndarray | None:
        """The commands (T, 6) of feedback `step_fn(cmd) -> (quantised step (6,), TCP distance to the goal, or inf
        while heading for a via)` from `start` until that distance is within STOP_SHORT of the goal tolerance, or
        None when a step is zero first (stuck: a joint limit, a singularity, a stall), `budget` steps pass, or a
        command is `doomed` (`ValidityChecker.invalid_at_all`: no margin would accept the path)."""
        p = self.env.physics
        tol = STOP_SHORT * self.env.task.cfg.goal_tolerance
        cmd = np.array(start, dtype=float)
        out = [cmd.copy()]
        for _ in range(int(budget)):
            step, dist = step_fn(cmd)
            if dist <= tol:
                return np.array(out)
            if not step.any():
                return None
            new = np.clip(cmd + step, p.joint_low, p.joint_high)
            # cmd + (new - cmd), not new: bit for bit the point `path_valid`'s densify puts at the segment's end
            if doomed is not None and doomed(cmd + (new - cmd)):
                return None
            cmd = new
            out.append(cmd.copy())
        return None

    @staticmethod
    def _pursuit(targets: np.ndarray, origin: np.ndarray) -> Pursuit:
        return Pursuit(np.vstack([origin[None], targets]), CART_LOOKAHEAD)

    def _cart_step(self, cmd: np.ndarray, targets: np.ndarray, pursuit: Pursuit) -> tuple[int, np.ndarray, float]:
        """One step of the Cartesian controller from command `cmd` along `pursuit`'s path to `targets`: (index of
        the target being approached, the quantised joint step (6,), TCP distance to that target).
        Resolved-rate control of the TCP position towards the path's pure-pursuit point: what to do is a function
        of the arm's own command and points a policy can see or place (the goal, vias beside the start-goal line),
        never of which via has been passed (the target index is the segment that point lies on)."""
        tcp, J = self.ik.tcp_jacobian(cmd)  # the point depends on where the TCP is: one kinematics pass for both
        point, ti = pursuit.point(tcp)
        _, dq = self.ik.dls_step(tcp, J, point, CART_STEP)
        # not the distance to the pursuit point: where the TCP cuts a sharp via, that point can be right beside it
        # while the goal is still far (a plan that ended there left the rest unchecked)
        dist = float(np.linalg.norm(targets[ti] - tcp))
        return ti, self._quantised(dq), dist

    def _cartesian(self, start: np.ndarray, targets: np.ndarray, budget: float, pursuit: Pursuit | None = None,
                   doomed: Callable[[np.ndarray], bool] | None = None) -> np.ndarray | None:
        """The commands (T, 6) of the Cartesian controller from `start` through `targets` (along `pursuit`'s path;
        by default the one from the TCP at `start`) until the TCP is within STOP_SHORT of the goal tolerance, or
        None when it does not get there within `budget` steps (or a command is `doomed`)."""
        if pursuit is None:
            pursuit = self._pursuit(targets, self.ik.fk(start)[0])
        last = len(targets) - 1

        def step(cmd: np.ndarray) -> tuple[np.ndarray, float]:
            ti, dq, dist = self._cart_step(cmd, targets, pursuit)
            return dq, dist if ti == last else np.inf

        return self._feedback_path(start, budget, step, doomed)

    def _ptp_valid(self, path: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """(per-step command targets, path) of the point-to-point motion along a joint path, or None where that
        motion (not the straight segments) is not valid."""
        if not all(self.checker.valid(q) for q in path[1:]):  # cheap: most rejected paths fail at a waypoint
            return None
        timed = self._ptp(path)
        return (timed, path) if self.checker.path_valid(timed) else None

    def _ptp_step(self, w: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """One point-to-point step from command `cmd` towards waypoint `w`: per joint the bin nearest to what
        remains, at most the cruise bin."""
        return self.codec.deltas[self.codec.encode(np.clip(w - cmd, -self.cruise, self.cruise), False)[:-1]]

    def _ptp(self, path: np.ndarray) -> np.ndarray:
        """Point-to-point timing: every joint heads for the next waypoint at the cruise bin on its own, then
        settles with the bins nearest to what remains; the next waypoint once all joints are there. Each step is
        exactly one bin, so a demonstrated command is a function of (waypoint - command) alone, where timing
        along the line (`_timed`) makes the bins alternate in patterns only the exact plan predicts."""
        p = self.env.physics
        cmd = path[0].astype(float).copy()
        out = [cmd.copy()]
        for w in path[1:]:
            for _ in range(self.env.max_steps):
                step = self._ptp_step(w, cmd)
                if not step.any():  # every joint within half the smallest bin of the waypoint
                    break
                cmd = np.clip(cmd + step, p.joint_low, p.joint_high)
                out.append(cmd.copy())
        return np.array(out)

    def _timed(self, path: np.ndarray) -> np.ndarray:
        """Per-step targets along a path, ending where the TCP first comes within STOP_SHORT of the goal
        tolerance (the servos settle inside it; the last stretch is often the tightest)."""
        dense = densify(path, 0.2 * self.max_step)
        tol = self.env.task.cfg.goal_tolerance
        near = [np.linalg.norm(self.ik.fk(q)[0] - self.env.task.goal) <= STOP_SHORT * tol for q in dense]
        end = near.index(True) + 1 if any(near) else len(dense)
        return clearance_retime(self.checker, dense[:end], self.max_step, SLOW_CLEARANCE)

    def _rest_valid(self, cmd: np.ndarray) -> bool:
        """Whether the rest of the plan, from command `cmd`, keeps KEEP_MARGIN (or the plan's own smaller margin;
        close to an obstacle: moves away from it). Less than the plan's margin, so that a small deviation is
        answered by the same plan: labels stay consistent and replanning (~0.5 s) stays rare."""
        c = self.checker
        c.anchors = c.anchors[:1]  # the plan's own start anchor, if any
        c.margin = min(self.margin, KEEP_MARGIN)
        c.relax_near(cmd)
        if self.targets is not None:
            rest = self._cartesian(cmd, self.targets, max(self.env.max_steps - self.env.step_count, 1), self.pursuit)
            return rest is not None and c.path_valid(rest)
        if self.waypoints is not None:
            return c.path_valid(self._ptp(np.array([cmd, *self.waypoints[self.wp:]])))
        ahead = self.plan[self._k: self._k + 2]
        return bool(np.abs(ahead[0] - cmd).max() <= 2 * self.max_step) and c.path_valid(np.array([cmd, *ahead]))

    def _advance(self, cmd: np.ndarray) -> np.ndarray | None:
        """The feedback step from command `cmd`: the Cartesian controller's, or towards the waypoint `cmd` has not
        reached yet; None for an RRT plan, followed step by step (under `replan`: from its step nearest to `cmd`)."""
        if self.targets is not None:
            return self._cart_step(cmd, self.targets, self.pursuit)[1]
        if self.waypoints is not None:
            while self.wp < len(self.waypoints) - 1 and not self._ptp_step(self.waypoints[self.wp], cmd).any():
                self.wp += 1
            return self._ptp_step(self.waypoints[self.wp], cmd)
        if self.replan:  # RRT: the plan step nearest to the command, a little ahead of the last one
            window = self.plan[self._k: self._k + 10]
            self._k += int(np.argmin(np.abs(window - cmd).max(axis=1)))
        return None

    def desired(self) -> tuple[np.ndarray, bool]:
        if self.classified_only:
            raise RuntimeError("this scene was only classified as Cartesian (reset_keeping, plan_kind), not "
                               "planned: reset() the expert to act in it")
        # feedback on the targets or waypoints, not on time: the same commands as the checked plan when every
        # command is executed as given, and the expert's answer from wherever a perturbed command left the arm
        cmd = self.env.command
        step = self._advance(cmd)
        if self.replan and self.planned and not self._rest_valid(cmd):
            self.replans += 1
            self._plan_from(cmd.copy())
            step = self._advance(cmd)
        if step is not None:
            return cmd + step, False
        k = self._k + 1 if self.replan else self.env.step_count + 1
        return self.plan[min(k, len(self.plan) - 1)], False
