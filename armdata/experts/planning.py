"""Planning helpers shared by the obstacle experts: a conservative arm geometry, a joint-space validity checker,
OMPL RRTConnect, and a space-time (path-velocity) planner for obstacles moving along known segments.

* `ArmGeometry` poses the arm's collision geoms (capsules, cylinders, boxes) per configuration and gives exact
  point-to-geom distances, so clearance from obstacle spheres is a vectorised numpy expression.
* `ValidityChecker`: MuJoCo decides arm-world and arm-arm contact (exact geometry, obstacles ignored); `ArmGeometry`
  decides obstacle clearance with a margin, because the servos lag the command and the quantised command wanders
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
from armdata.sim.scene import PARK, SceneSpec

_CAPSULE, _CYLINDER, _BOX = int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER), int(
    mujoco.mjtGeom.mjGEOM_BOX)


# --- geometry --------------------------------------------------------------------------------------------------
class ArmGeometry:
    """The arm's collision geoms (capsules, cylinders, boxes) posed per configuration, and exact distances from
    points to them, so clearance from obstacle spheres is a numpy expression instead of a MuJoCo collision pass."""

    def __init__(self, physics: ArmPhysics):
        m = physics.model
        self.p = physics
        self.data = mujoco.MjData(m)  # scratch
        self.geoms = np.flatnonzero(physics.is_arm_geom)
        self.type = m.geom_type[self.geoms].astype(int)
        bad = [m.geom(g).name for g, t in zip(self.geoms, self.type) if t not in (_CAPSULE, _CYLINDER, _BOX)]
        if bad:
            raise ValueError(f"arm geoms {bad} are not capsules, cylinders or boxes: ArmGeometry cannot bound them")
        self.size = m.geom_size[self.geoms].copy()  # (G, 3)
        self.rbound = m.geom_rbound[self.geoms].copy()  # (G,) radius of a ball about the centre holding the geom
        # geoms of the first link never leave the base column; the table margin applies to the others
        link1 = m.body("link1").id
        self.table_checked = np.array([m.geom_bodyid[g] != link1 for g in self.geoms])

    def from_data(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """Geom centres (G, 3) and rotation matrices (G, 3, 3) of the configuration whose kinematics `data` holds."""
        return data.geom_xpos[self.geoms].copy(), data.geom_xmat[self.geoms].reshape(-1, 3, 3).copy()

    def poses(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Geom centres (N, G, 3) and rotations (N, G, 3, 3) for joint configurations qs (N, 6)."""
        p, d = self.p, self.data
        qs = np.atleast_2d(qs)
        C = np.empty((len(qs), len(self.geoms), 3))
        R = np.empty((len(qs), len(self.geoms), 3, 3))
        d.qpos[p.finger_qpos: p.finger_qpos + 2] = p.finger_open
        for n, q in enumerate(qs):
            d.qpos[p.qpos_idx] = q
            mujoco.mj_kinematics(p.model, d)
            C[n], R[n] = self.from_data(d)
        return C, R

    def distance(self, P: np.ndarray, C: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Exact distance (0 inside) from points to geoms: P (..., G, S, 3), C (..., G, 1, 3), R (..., G, 1, 3, 3)
        broadcast together, the geom axis second from the end of the result (..., G, S)."""
        L = np.einsum("...ji,...j->...i", R, P - C)  # points in the geom frames
        return self.local_distance(L, np.arange(len(self.geoms))[:, None])

    def local_distance(self, L: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Exact distance (0 inside) from points L (..., 3), in the frames of geoms g (...) (indices into
        `geoms`, broadcast against L's leading axes), to those geoms."""
        size = self.size[g]  # (..., 3)
        typ = self.type[g]
        a = np.abs(L)
        # box
        d_box = np.linalg.norm(np.maximum(a - size, 0.0), axis=-1)
        # cylinder (radius size0, half height size1) and capsule (radius size0, half length size1)
        rho = np.hypot(L[..., 0], L[..., 1])
        dz = np.maximum(a[..., 2] - size[..., 1], 0.0)
        d_cyl = np.hypot(np.maximum(rho - size[..., 0], 0.0), dz)
        d_cap = np.maximum(np.hypot(rho, dz) - size[..., 0], 0.0)
        return np.where(typ == _BOX, d_box, np.where(typ == _CYLINDER, d_cyl, d_cap))

    def clearance(self, centres: np.ndarray, radii: np.ndarray, C: np.ndarray, R: np.ndarray) -> float:
        """Smallest gap (m) between the spheres (n, 3), (n,) and one configuration's geoms C (G, 3), R (G, 3, 3)."""
        if len(radii) == 0:
            return np.inf
        d = self.distance(centres[None, :, :], C[:, None, :], R[:, None, :, :])  # (G, n)
        return float((d - radii[None, :]).min())

    def lowest_z(self, C: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(G,) lowest world z of each geom (exact for capsules and boxes, for cylinders too)."""
        s = self.size
        # per type: support point in direction -z; R[:, 2, :] is the world z row in geom coordinates
        rz = R[:, 2, :]  # (G, 3): world z of each local axis
        box = np.sum(np.abs(rz) * s, axis=1)
        cap = np.abs(rz[:, 2]) * s[:, 1] + s[:, 0]
        cyl = np.abs(rz[:, 2]) * s[:, 1] + s[:, 0] * np.hypot(rz[:, 0], rz[:, 1])
        down = np.where(self.type == _BOX, box, np.where(self.type == _CYLINDER, cyl, cap))
        return C[:, 2] - down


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
    """Joint configurations free of the table (by `table_margin`), the base, the arm itself, and obstacle spheres
    (by `margin`, or less near a `relax_near` anchor), all decided by MuJoCo's collision pass on a private copy of
    the scene whose spheres carry a collision margin, so that their exact distances come back as contacts.

    The spheres (`set_spheres`) are fixed obstacles, points sampled along a moving obstacle's sweep, or a snapshot
    of moving ones; up to `capacity` of them.
    """

    def __init__(self, physics: ArmPhysics, capacity: int, margin: float, table_margin: float = 0.005,
                 max_radius: float = 0.5):
        """`margin` may be lowered later (attribute), not raised: sphere distances are reported up to it + 2 cm.
        Spheres may not exceed `max_radius`: MuJoCo's bounding volumes come from the compiled size."""
        self.max_radius = max_radius
        spec = SceneSpec(n_obstacles=capacity, obstacle_radius=max_radius)
        self.p = ArmPhysics(physics.arm, float(physics.model.opt.timestep), spec)
        m = self.p.model
        self.margin = margin
        self.table_margin = table_margin
        self.capacity = capacity
        m.geom_conaffinity[self.p.obstacle_geoms] = 0  # spheres touch the arm only, not each other
        self.sphere_margin = max(margin, 0.0) + 0.02
        m.geom_margin[self.p.obstacle_geoms] = self.sphere_margin
        m.geom_margin[m.geom("table").id] = table_margin
        self.data = mujoco.MjData(m)
        self.anchors: list[tuple[np.ndarray, float, float]] = []  # (q, clearance kept, slope)
        self.checks = 0
        self.set_spheres(np.zeros((0, 3)), np.zeros(0))

    def set_spheres(self, centres: np.ndarray, radii: np.ndarray) -> None:
        centres = np.asarray(centres, dtype=float).reshape(-1, 3)
        radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(centres),))
        if len(centres) > self.capacity:
            raise ValueError(f"{len(centres)} spheres given, the checker was built for at most {self.capacity}")
        if len(radii) and radii.max() > self.max_radius:
            raise ValueError(f"sphere radius {radii.max():.3f} m exceeds the checker's max_radius "
                             f"{self.max_radius:.3f} m")
        p, m, d = self.p, self.p.model, self.data
        n = len(centres)
        d.mocap_pos[p.obstacle_mocap] = PARK
        d.mocap_pos[p.obstacle_mocap[:n]] = centres
        m.geom_size[p.obstacle_geoms[:n], 0] = radii
        m.geom_rbound[p.obstacle_geoms[:n]] = radii
        m.geom_contype[p.obstacle_geoms] = 0
        m.geom_contype[p.obstacle_geoms[:n]] = 2
        self.anchors = []

    def relax_near(self, q: np.ndarray, slope: float = 0.1) -> None:
        """Let configurations near q keep only the clearance q itself has (a start or goal closer to an obstacle
        than `margin`): within ||dq||_inf the required clearance grows back to `margin` at `slope` m per rad."""
        c = self.clearance(q)
        if c < self.margin:
            self.anchors.append((np.array(q, dtype=float), max(c - 0.001, 0.0), slope))

    def required(self, q: np.ndarray) -> float:
        """The clearance (m) configuration q must keep: `margin`, or less near a `relax_near` anchor."""
        req = self.margin
        for qa, ca, slope in self.anchors:
            req = min(req, ca + slope * float(np.abs(q - qa).max()))
        return req

    def _collide(self, q: np.ndarray) -> tuple[bool, float]:
        """(touches the world or itself, smallest obstacle clearance up to the sphere margin) at q."""
        p, d = self.p, self.data
        d.qpos[p.qpos_idx] = q
        d.qpos[p.finger_qpos: p.finger_qpos + 2] = p.finger_open
        mujoco.mj_kinematics(p.model, d)
        mujoco.mj_collision(p.model, d)
        clear = self.sphere_margin
        if d.ncon == 0:
            return False, clear
        arm, obs = p.is_arm_geom, p.is_obstacle_geom
        for (g1, g2), dist in zip(d.contact.geom[: d.ncon].tolist(), d.contact.dist[: d.ncon].tolist()):
            if obs[g1] or obs[g2]:
                clear = min(clear, dist)
            elif arm[g1] or arm[g2]:  # arm-arm, or arm-table within the table margin, or arm-base
                return True, clear
        return False, clear

    def clearance(self, q: np.ndarray) -> float:
        """Smallest obstacle clearance (m) of configuration q, capped at the sphere margin."""
        return self._collide(q)[1]

    def valid(self, q: np.ndarray) -> bool:
        self.checks += 1
        hit, clear = self._collide(q)
        return not hit and clear >= self.required(q)

    def path_valid(self, path: np.ndarray, step: float = 0.01) -> bool:
        """Whether every configuration of the joint path, densified to `step` rad per joint, is valid."""
        return all(self.valid(q) for q in densify(path, step))


def clearance_retime(checker: ValidityChecker, path: np.ndarray, max_step: float, slow_clearance: float,
                     min_speed: float = 0.3) -> np.ndarray:
    """Per-control-step targets (T, 6) along a joint path: at most `max_step` rad per joint and step, slowing
    linearly to `min_speed` of that where the path's obstacle clearance falls from `slow_clearance` to 0 (servo
    lag and command quantisation both shrink with speed)."""
    dense = densify(path, 0.2 * max_step)
    clear = np.array([checker.clearance(q) for q in dense])
    speed = max_step * np.clip(clear / slow_clearance, min_speed, 1.0)
    seg = np.abs(np.diff(dense, axis=0)).max(axis=1)
    # time (control steps) of each dense point; a segment runs at the slower of its two ends' speeds
    t = np.concatenate([[0.0], np.cumsum(seg / np.minimum(speed[:-1], speed[1:]))])
    n = int(np.ceil(t[-1]))
    ts = np.minimum(np.arange(n + 1, dtype=float), t[-1])
    out = np.stack([np.interp(ts, t, dense[:, j]) for j in range(dense.shape[1])], axis=1)
    out[-1] = path[-1]
    return out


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

    def sweep_points(self, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Spheres covering each obstacle's whole sweep: centres (N, 3) no further apart than `spacing`, radii
        (N,) grown to cover the gaps, and the obstacle each belongs to (N,)."""
        centres, radii, owner = [], [], []
        for o, (a, b, r) in enumerate(zip(self.a, self.b, self.radius)):
            n = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing)) + 1)
            s = np.linspace(0, 1, n)[:, None]
            centres.append(a + s * (b - a))
            radii.append(np.full(n, r + 0.5 * np.linalg.norm(b - a) / (n - 1)))
            owner.append(np.full(n, o))
        return np.concatenate(centres), np.concatenate(radii), np.concatenate(owner)


class SpaceTimePlanner:
    """Earliest collision-free timing of a fixed joint path among `SegmentObstacles` (path-velocity decomposition).

    The path is densified (`densify`) so that one index is at most `max_step / sub` rad per joint; a control step
    moves at most `sub` indices forward or back, or waits. State (k, i) means the command equals path[i] after k
    control steps. It is accepted when path[i] clears every obstacle by its margin at all times in
    [t_k - window[0], t_k + window[1]]: the step during which the command jumps there (the servos start moving at
    t_{k-1}) and the servo lag after it. Every index passed over during a step is checked the same way. Arrival
    needs the last index to stay accepted for `hold_steps` more steps (the servos catch up meanwhile).
    """

    def __init__(self, geometry: ArmGeometry, obstacles: SegmentObstacles, dt: float, horizon: int,
                 max_step: float, sub: int = 3, window: tuple[float, float] = (0.1, 0.15),
                 s_spacing: float = 0.005, time_res: float = 0.01, hold_steps: int = 3):
        self.geom = geometry
        self.obs = obstacles
        self.dt = dt
        self.horizon = horizon
        self.max_step = max_step
        self.sub = sub
        self.window = window
        self.hold_steps = hold_steps
        n_obs = len(obstacles.a)
        lengths = np.linalg.norm(obstacles.b - obstacles.a, axis=1)
        self.n_s = max(2, int(np.ceil(lengths.max() / s_spacing)) + 1)
        self.s_grid = np.linspace(0.0, 1.0, self.n_s)
        # the obstacles' segment parameter on a fine time grid, and the range of grid indices each control
        # step's window covers (widened by one grid cell each side: s moves continuously between samples)
        K = horizon + hold_steps + 2
        times = np.arange(-window[0], K * dt + window[1] + time_res, time_res)
        s_idx = self.obs.s(np.maximum(times, 0.0)) * (self.n_s - 1)  # (T, n)
        self.lo = np.zeros((K, n_obs), dtype=int)
        self.hi = np.zeros_like(self.lo)
        for k in range(K):
            sel = (times >= k * dt - window[0] - 1e-9) & (times <= k * dt + window[1] + 1e-9)
            self.lo[k] = np.maximum(np.floor(s_idx[sel].min(axis=0)).astype(int) - 1, 0)
            self.hi[k] = np.minimum(np.ceil(s_idx[sel].max(axis=0)).astype(int) + 1, self.n_s - 1)

    def densify(self, path: np.ndarray) -> np.ndarray:
        return densify(path, self.max_step / self.sub)

    def clear_table(self, path: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """(horizon + hold_steps + 2, M) bool: whether state (k, i) keeps margin[i] (M,) over its time window."""
        C, R = self.geom.poses(path)  # (M, G, 3), (M, G, 3, 3)
        M, G = C.shape[:2]
        ok = np.ones((len(self.lo), M), dtype=bool)
        for o in range(len(self.obs.a)):
            a, b, r = self.obs.a[o], self.obs.b[o], self.obs.radius[o]
            # only (index, geom) pairs whose bounding sphere comes near the sweep can be blocked
            near = point_segment_distance(C, a, b) - self.geom.rbound[None, :] - r < margin[:, None]  # (M, G)
            ii, gg = np.nonzero(near)
            if len(ii) == 0:
                continue
            P = a + self.s_grid[:, None] * (b - a)  # (S, 3)
            Rg = R[ii, gg][:, None]  # (n, 1, 3, 3)
            L = np.einsum("nsji,nsj->nsi", Rg, P[None] - C[ii, gg][:, None])  # (n, S, 3) in the geom frames
            d = self.geom.local_distance(L, gg[:, None])  # (n, S)
            hit = (d - r < margin[ii][:, None]).astype(int)
            blocked = np.zeros((M, self.n_s), dtype=int)
            np.add.at(blocked, ii, hit)
            cs = np.concatenate([np.zeros((M, 1), dtype=int), np.cumsum(blocked > 0, axis=1)], axis=1)  # (M, S+1)
            hits = cs[:, self.hi[:, o] + 1] - cs[:, self.lo[:, o]]  # (M, K)
            ok &= (hits == 0).T
        return ok

    def plan(self, path: np.ndarray, margin: np.ndarray) -> np.ndarray | None:
        """Per-control-step command targets (k_arrive + 1, 6), starting with path[0], or None within the horizon.

        `path` (M, 6) is the densified geometric path from the current configuration, which is taken as clear
        now; `margin` (M,) the clearance each of its configurations must keep.
        """
        idx = self.search(self.clear_table(path, margin))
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
