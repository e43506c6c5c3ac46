"""Planning helpers shared by the obstacle experts: a conservative arm geometry, a joint-space validity checker,
OMPL RRTConnect, and a space-time (path-velocity) planner for obstacles moving along known segments.

* `ArmCapsules` bounds every arm geom by a capsule (a cylinder's or a box's circumscribing capsule), so distances
  to obstacle spheres are cheap numpy expressions that never under-estimate contact.
* `ValidityChecker`: MuJoCo decides arm-world and arm-arm contact (exact geometry, obstacles ignored); the capsules
  decide obstacle clearance with a margin, because the servos lag the command and the quantised command wanders
  around the plan by ~0.01 rad (shared/notes/mujoco-arm.md section 5).
* `plan_rrt_connect`: OMPL RRTConnect in joint space. Deterministic: OMPL's seed generator is re-seeded before any
  planner object exists, and planning stops after a fixed number of validity checks instead of a wall-clock time.
* `SpaceTimePlanner`: path-velocity decomposition. Along a fixed joint path it searches (control step, path
  index) for the earliest arrival, moving forward, waiting or backing up, checking each state against the
  obstacles over a time window around it (the substeps the command is active for, plus the servo lag).
"""

from __future__ import annotations

import mujoco
import numpy as np

from armdata.sim.physics import ArmPhysics

_CAPSULE, _CYLINDER, _BOX = int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(
    mujoco.mjtGeom.mjGEOM_BOX)


# --- geometry --------------------------------------------------------------------------------------------------
class ArmCapsules:
    """Capsules that contain the arm's collision geoms: segment end points (world) and radii, per configuration."""

    def __init__(self, physics: ArmPhysics):
        m = physics.model
        self.p = physics
        self.data = mujoco.MjData(m)  # scratch
        self.geoms = np.flatnonzero(physics.is_arm_geom)
        axis, half, radius = [], [], []
        for g in self.geoms:
            size, typ = m.geom_size[g], int(m.geom_type[g])
            if typ in (_CAPSULE, _CYLINDER):  # a cylinder lies inside the capsule on the same segment
                axis.append((0.0, 0.0, 1.0))
                half.append(size[1])
                radius.append(size[0])
            elif typ == _BOX:  # segment along the longest side, radius the half-diagonal of the other two
                k = int(np.argmax(size))
                e = np.zeros(3)
                e[k] = 1.0
                axis.append(e)
                half.append(size[k])
                radius.append(float(np.linalg.norm(np.delete(size, k))))
            else:
                raise ValueError(f"arm geom {m.geom(g).name!r} has type {typ}: only capsule, cylinder and box "
                                 "are bounded by ArmCapsules")
        self.local_axis = np.array(axis)  # (G, 3)
        self.half = np.array(half)  # (G,)
        self.radius = np.array(radius)  # (G,)
        # geoms below the shoulder never leave the base column; the table margin applies to the others
        link1 = m.body("link1").id
        self.table_checked = np.array([m.geom_bodyid[g] != link1 for g in self.geoms])

    def from_data(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Segment end points (G, 3), (G, 3) of the configuration whose kinematics `data` holds."""
        c = data.geom_xpos[self.geoms]
        R = data.geom_xmat[self.geoms].reshape(-1, 3, 3)
        ax = np.einsum("gij,gj->gi", R, self.local_axis) * self.half[:, None]
        return c - ax, c + ax

    def segments(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment end points (N, G, 3), (N, G, 3) for joint configurations qs (N, 6)."""
        p, d = self.p, self.data
        qs = np.atleast_2d(qs)
        A = np.empty((len(qs), len(self.geoms), 3))
        B = np.empty_like(A)
        d.qpos[p.finger_qpos: p.finger_qpos + 2] = p.finger_open
        for n, q in enumerate(qs):
            d.qpos[p.qpos_idx] = q
            mujoco.mj_kinematics(p.model, d)
            A[n], B[n] = self.from_data(d)
        return A, B


def point_segment_distance(P: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distance from points P (..., 3) to segments A-B (..., 3), broadcast over the leading axes."""
    AB = B - A
    AP = P - A
    t = np.clip(np.sum(AP * AB, axis=-1) / np.maximum(np.sum(AB * AB, axis=-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(AP - t[..., None] * AB, axis=-1)


def densify(path: np.ndarray, step: float) -> np.ndarray:
    """Insert points along a joint path (N, 6) so that no joint moves more than `step` between neighbours."""
    out = [path[0]]
    for a, b in zip(path[:-1], path[1:]):
        n = max(1, int(np.ceil(np.abs(b - a).max() / step)))
        s = np.arange(1, n + 1)[:, None] / n
        out.extend(a + s * (b - a))
    return np.array(out)


# --- static validity ---------------------------------------------------------------------------------------------
class ValidityChecker:
    """Joint configurations free of the world and the arm itself (exact, MuJoCo) and of obstacle spheres by at
    least `margin` (capsule bound). `spheres` is a list of (centres (n, 3), radii (n,)) to avoid: fixed obstacles,
    or points sampled along a moving obstacle's sweep."""

    def __init__(self, physics: ArmPhysics, capsules: ArmCapsules, margin: float, table_margin: float = 0.005):
        self.p = physics
        self.caps = capsules
        self.data = mujoco.MjData(physics.model)  # scratch: obstacles parked, so MuJoCo sees only world and arm
        self.margin = margin
        self.table_margin = table_margin
        self.centres = np.zeros((0, 3))
        self.radii = np.zeros(0)
        self.checks = 0

    def set_spheres(self, centres: np.ndarray, radii: np.ndarray) -> None:
        self.centres = np.asarray(centres, dtype=float).reshape(-1, 3)
        self.radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(self.centres),)).copy()

    def clearance(self, q: np.ndarray) -> float:
        """Smallest obstacle clearance (m, capsule bound) of configuration q; inf without obstacles."""
        a, b = self.caps.segments(q)
        return self._clearance(a[0], b[0])

    def _clearance(self, a: np.ndarray, b: np.ndarray) -> float:
        if len(self.radii) == 0:
            return np.inf
        d = point_segment_distance(self.centres[None, :, :], a[:, None, :], b[:, None, :])  # (G, n)
        return float((d - self.caps.radius[:, None] - self.radii[None, :]).min())

    def valid(self, q: np.ndarray) -> bool:
        self.checks += 1
        if self.p.config_collides(q, self.data, obstacles=False):
            return False
        a, b = self.caps.from_data(self.data)
        low = np.minimum(a[:, 2], b[:, 2]) - self.caps.radius
        if np.any(low[self.caps.table_checked] < self.table_margin):
            return False
        return self._clearance(a, b) >= self.margin

    def path_valid(self, path: np.ndarray, step: float = 0.01) -> bool:
        """Whether every configuration of the joint path, densified to `step` rad per joint, is valid."""
        return all(self.valid(q) for q in densify(path, step))


# --- OMPL ----------------------------------------------------------------------------------------------------
def plan_rrt_connect(checker: ValidityChecker, start: np.ndarray, goal: np.ndarray, seed: int,
                     max_checks: int = 30000, resolution: float = 0.002) -> np.ndarray | None:
    """A simplified joint path (N, 6) from start to goal through configurations `checker` accepts, or None.

    Deterministic for a given seed: OMPL's RNG seed generator is re-seeded here, before the planner, its sampler
    and the path simplifier (each of which draws its own RNG seed) are created; and planning ends after
    `max_checks` validity checks rather than after a wall-clock time.
    """
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    p = checker.p
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)  # the re-seed warns that earlier RNGs keep their seeds: ours are all new
    try:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
        space = ob.RealVectorStateSpace(6)
        bounds = ob.RealVectorBounds(6)
        for j in range(6):
            bounds.setLow(j, float(p.joint_low[j]))
            bounds.setHigh(j, float(p.joint_high[j]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        q = np.empty(6)

        def valid(state) -> bool:
            for j in range(6):
                q[j] = state[j]
            return checker.valid(q)

        ss.setStateValidityChecker(valid)
        ss.getSpaceInformation().setStateValidityCheckingResolution(resolution)
        s, g = space.allocState(), space.allocState()
        for j in range(6):
            s[j], g[j] = float(start[j]), float(goal[j])
        ss.setStartAndGoalStates(s, g)
        ss.setPlanner(og.RRTConnect(ss.getSpaceInformation()))
        budget = checker.checks + max_checks
        status = ss.solve(ob.PlannerTerminationCondition(lambda: checker.checks > budget))
        if not ss.haveExactSolutionPath():
            del status
            return None
        ss.simplifySolution()  # duration 0: simplifyMax, a fixed amount of work (deterministic)
        path = ss.getSolutionPath()
        out = np.array([[path.getState(i)[j] for j in range(6)] for i in range(path.getStateCount())])
    finally:
        ou.setLogLevel(level)
    out[0], out[-1] = start, goal
    return out


# --- space-time ------------------------------------------------------------------------------------------------
class SegmentObstacles:
    """Spheres that move back and forth along known straight segments: position = a + s(t) (b - a)."""

    def __init__(self, seg_a: np.ndarray, seg_b: np.ndarray, radius: np.ndarray, positions):
        """`positions(t) -> (n, 3)` gives the centres at time t; they must lie on the segments."""
        self.a = np.asarray(seg_a, dtype=float)
        self.b = np.asarray(seg_b, dtype=float)
        self.radius = np.broadcast_to(np.asarray(radius, dtype=float), (len(self.a),)).copy()
        self.positions = positions

    def s(self, times: np.ndarray) -> np.ndarray:
        """(T, n) segment parameter of each obstacle at each time."""
        ab = self.b - self.a
        P = np.array([self.positions(float(t)) for t in times])  # (T, n, 3)
        return np.clip(np.einsum("tnk,nk->tn", P - self.a, ab) / np.sum(ab * ab, axis=1), 0.0, 1.0)

    def sweep_points(self, spacing: float) -> tuple[np.ndarray, np.ndarray]:
        """Points along each sweep, no further apart than `spacing`, with radii grown to cover the gaps."""
        centres, radii = [], []
        for a, b, r in zip(self.a, self.b, self.radius):
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing)) + 1)
            s = np.linspace(0, 1, n)[:, None]
            centres.append(a + s * (b - a))
            radii.append(np.full(n, r + 0.5 * np.linalg.norm(b - a) / (n - 1)))
        return np.concatenate(centres), np.concatenate(radii)


class SpaceTimePlanner:
    """Earliest collision-free timing of a fixed joint path among `SegmentObstacles`.

    The path is densified so that one index is at most `max_step / sub` rad per joint; a control step moves at
    most `sub` indices (forward or back) or waits. State (k, i) means the command equals path[i] after k control
    steps. It is accepted when path[i] clears every obstacle by `margin` at all times in
    [t_k - window[0], t_k + window[1]], covering the step during which the command jumps there (the servos start
    moving at t_{k-1}) and the servo lag after it. Every index passed over during a step is checked the same way.
    """

    def __init__(self, capsules: ArmCapsules, obstacles: SegmentObstacles, dt: float, horizon: int,
                 max_step: float, margin: float, sub: int = 3, window: tuple[float, float] = (0.1, 0.15),
                 s_spacing: float = 0.005, time_res: float = 0.01, hold_steps: int = 3):
        self.caps = capsules
        self.obs = obstacles
        self.dt = dt
        self.horizon = horizon
        self.max_step = max_step
        self.margin = margin
        self.sub = sub
        self.window = window
        self.hold_steps = hold_steps
        n_obs = len(obstacles.a)
        lengths = np.linalg.norm(obstacles.b - obstacles.a, axis=1)
        self.n_s = max(2, int(np.ceil(lengths.max() / s_spacing)) + 1)
        self.s_grid = np.linspace(0.0, 1.0, self.n_s)
        # the obstacles' segment parameter on a fine time grid, and the range of grid indices each control
        # step's window covers (widened by one grid cell each side: s moves continuously between samples)
        T = (horizon + hold_steps + 2) * dt + window[1]
        times = np.arange(-window[0], T + time_res, time_res)
        s_idx = self.obs.s(np.maximum(times, 0.0)) * (self.n_s - 1)  # (T, n)
        self.lo = np.zeros((horizon + hold_steps + 2, n_obs), dtype=int)
        self.hi = np.zeros_like(self.lo)
        for k in range(horizon + hold_steps + 2):
            t = k * dt
            sel = (times >= t - window[0] - 1e-9) & (times <= t + window[1] + 1e-9)
            self.lo[k] = np.maximum(np.floor(s_idx[sel].min(axis=0)).astype(int) - 1, 0)
            self.hi[k] = np.minimum(np.ceil(s_idx[sel].max(axis=0)).astype(int) + 1, self.n_s - 1)

    def clear_table(self, path: np.ndarray) -> np.ndarray:
        """(horizon + hold_steps + 2, M) bool: state (k, i) keeps the margin over its time window."""
        A, B = self.caps.segments(path)  # (M, G, 3)
        M = len(path)
        K = len(self.lo)
        ok = np.ones((K, M), dtype=bool)
        rg = self.caps.radius[None, :, None]  # (1, G, 1)
        for o in range(len(self.obs.a)):
            P = self.obs.a[o] + self.s_grid[:, None] * (self.obs.b[o] - self.obs.a[o])  # (S, 3)
            d = point_segment_distance(P[None, None], A[:, :, None], B[:, :, None])  # (M, G, S)
            blocked = ((d - rg - self.obs.radius[o]) < self.margin).any(axis=1)  # (M, S)
            cs = np.concatenate([np.zeros((M, 1), dtype=int), np.cumsum(blocked, axis=1)], axis=1)  # (M, S+1)
            hits = cs[:, self.hi[:, o] + 1] - cs[:, self.lo[:, o]]  # (M, K)
            ok &= (hits == 0).T
        return ok

    def densify(self, path: np.ndarray) -> np.ndarray:
        return densify(path, self.max_step / self.sub)

    def plan(self, path: np.ndarray) -> np.ndarray | None:
        """Per-control-step command targets (k_arrive + 1, 6), starting with path[0], or None within the horizon.

        `path` is the geometric path (already densified with `densify`); it must start at the current
        configuration, which is assumed clear now.
        """
        ok = self.clear_table(path)
        idx = self.search(ok)
        return None if idx is None else path[idx]

    def search(self, ok: np.ndarray) -> np.ndarray | None:
        """Breadth-first over control steps: the path indices (k_arrive + 1,) of the earliest arrival, or None."""
        M = ok.shape[1]
        reach = np.zeros(M, dtype=bool)
        reach[0] = True
        parents = []
        ar = np.arange(M)
        for k in range(self.horizon):
            V = ok[k + 1]
            new = np.zeros(M, dtype=bool)
            par = np.full(M, -1)
            # forward moves, fastest first, so that reconstructed plans prefer progress to waiting
            chains = []
            f = reach
            for _d in range(self.sub):
                f = np.concatenate([[False], f[:-1]]) & V  # f[j]: reach[j - d] and V on j-d+1 .. j
                chains.append(f)
            for d in range(self.sub, 0, -1):
                m = chains[d - 1] & ~new
                par[m] = ar[m] - d
                new |= m
            m = reach & V & ~new
            par[m] = ar[m]
            new |= m
            b = reach
            for d in range(1, self.sub + 1):
                b = np.concatenate([b[1:], [False]]) & V
                m = b & ~new
                par[m] = ar[m] + d
                new |= m
            parents.append(par)
            reach = new
            if not reach.any():
                return None
            if reach[M - 1] and ok[k + 2: k + 2 + self.hold_steps, M - 1].all():
                out = [M - 1]
                for par in reversed(parents):
                    out.append(par[out[-1]])
                return np.array(out[::-1])
        return None
