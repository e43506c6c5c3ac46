"""Planning helpers shared by the obstacle experts: exact clearances, a joint-space validity checker, OMPL
RRTConnect, and a space-time (path-velocity) planner for obstacles moving along known segments.

* `ValidityChecker`: MuJoCo's collision pass on a private copy of the scene decides contact with the table, the
  base and the arm itself, and - through a collision margin on sphere and capsule obstacle slots - the exact
  clearance from obstacles, which must exceed a margin: the servos lag the command and the quantised command
  wanders around the plan by ~0.01 rad (shared/notes/mujoco-arm.md section 5).
* `ArmGeometry` poses the arm's collision geoms (capsules, cylinders, boxes) per configuration and gives exact
  point-to-geom distances as numpy expressions, for the space-time planner's batched checks.
* `plan_rrt_connect`: OMPL RRTConnect in joint space. Deterministic: OMPL's seed generator is re-seeded before any
  planner object exists, and planning stops after a fixed number of validity checks instead of a wall-clock time.
* `SpaceTimePlanner`: path-velocity decomposition. Along a fixed joint path it searches (control step, path
  index) for the earliest arrival, moving forward, waiting or backing up, checking each state against the
  obstacles over a time window around it (the substeps the command is active for, plus the servo lag).
* `detour_points` / `Pursuit`: candidate vias beside the straight TCP line, and pure pursuit along a TCP path
  (where to head from a position, without a progress index), for the Cartesian plans.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Callable

import mujoco
import numpy as np

from armdata.experts.ik import IKSolver
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import PARK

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
    """Joint configurations free of the table (by `table_margin`), the base, the arm itself, and obstacles (by
    `margin`, or less near a `relax_near` anchor), all decided by MuJoCo's collision pass on a private copy of the
    scene whose obstacles carry a collision margin, so that their exact distances come back as contacts.

    Obstacles are `n_spheres` sphere slots (fixed obstacles, a snapshot of moving ones) and `n_capsules` capsule
    slots (the volume a sphere sweeps along a segment). Unused slots are switched off, so they cost nothing.
    """

    def __init__(self, physics: ArmPhysics, margin: float, n_spheres: int, n_capsules: int = 0,
                 table_margin: float = 0.005, max_radius: float = 0.5, max_half_length: float = 0.5):
        """`margin` may be lowered later (attribute), not raised: obstacle distances are reported up to it + 2 cm.
        Sizes may not exceed `max_radius` / `max_half_length`: MuJoCo's bounding volumes come from the compiled
        sizes."""
        self.margin = margin
        self.table_margin = table_margin
        self.max_radius, self.max_half_length = max_radius, max_half_length
        self.obstacle_margin = max(margin, 0.0) + 0.02
        spec = mujoco.MjSpec.from_string(physics.xml)
        for k in range(n_spheres + n_capsules):
            body = spec.worldbody.add_body(name=f"_slot{k}", mocap=True, pos=PARK)
            sphere = k < n_spheres
            # compiled collidable (contype 2: the arm only) and at full size: MuJoCo derives the body-level
            # filter and the bounding volumes at compile time
            body.add_geom(
                name=f"_slot{k}", type=mujoco.mjtGeom.mjGEOM_SPHERE if sphere else mujoco.mjtGeom.mjGEOM_CAPSULE,
                size=[max_radius, 0.0 if sphere else max_half_length, 0.0], contype=2, conaffinity=0,
                margin=self.obstacle_margin)
        spec.geom("table").margin = table_margin
        for k in range(len(physics.obstacle_geoms)):  # the scene's own obstacles stay out of the way
            spec.geom(f"obstacle{k}").contype = 0
            spec.geom(f"obstacle{k}").conaffinity = 0
        self.model = m = spec.compile()
        self.data = mujoco.MjData(m)
        self.qpos_idx, self.finger_qpos, self.finger_open = physics.qpos_idx, physics.finger_qpos, physics.finger_open
        self.joint_low, self.joint_high = physics.joint_low, physics.joint_high
        self.sphere_geoms = np.array([m.geom(f"_slot{k}").id for k in range(n_spheres)], dtype=int)
        self.capsule_geoms = np.array([m.geom(f"_slot{k}").id for k in range(n_spheres, n_spheres + n_capsules)],
                                      dtype=int)
        self.sphere_mocap = np.array([m.body_mocapid[m.geom_bodyid[g]] for g in self.sphere_geoms], dtype=int)
        self.capsule_mocap = np.array([m.body_mocapid[m.geom_bodyid[g]] for g in self.capsule_geoms], dtype=int)
        arm_bodies = {m.body(f"link{i + 1}").id for i in range(6)} | {
            m.body(n).id for n in ("gripper", "finger_left", "finger_right")}
        self.is_arm = [int(m.geom_bodyid[g]) in arm_bodies for g in range(m.ngeom)]
        self.is_obstacle = [False] * m.ngeom
        for g in (*self.sphere_geoms, *self.capsule_geoms):
            self.is_obstacle[int(g)] = True
        self.anchors: list[tuple[np.ndarray, float, float]] = []  # (q, clearance kept, slope)
        self.checks = 0
        self.set_obstacles()

    def set_obstacles(self, centres: np.ndarray | None = None, radii: np.ndarray | None = None,
                      seg_a: np.ndarray | None = None, seg_b: np.ndarray | None = None,
                      seg_radii: np.ndarray | None = None) -> None:
        """Spheres (centres (n, 3), radii (n,)) and capsules (segments seg_a-seg_b (c, 3), seg_radii (c,)) to
        avoid, replacing the previous ones; clears the `relax_near` anchors."""
        m, d = self.model, self.data
        centres = np.zeros((0, 3)) if centres is None else np.asarray(centres, dtype=float).reshape(-1, 3)
        radii = np.broadcast_to(np.asarray(0.0 if radii is None else radii, dtype=float), (len(centres),))
        seg_a = np.zeros((0, 3)) if seg_a is None else np.asarray(seg_a, dtype=float).reshape(-1, 3)
        seg_b = np.zeros((0, 3)) if seg_b is None else np.asarray(seg_b, dtype=float).reshape(-1, 3)
        seg_r = np.broadcast_to(np.asarray(0.0 if seg_radii is None else seg_radii, dtype=float), (len(seg_a),))
        half = 0.5 * np.linalg.norm(seg_b - seg_a, axis=1)
        for what, n, cap in (("spheres", len(centres), len(self.sphere_geoms)),
                             ("capsules", len(seg_a), len(self.capsule_geoms))):
            if n > cap:
                raise ValueError(f"{n} {what} given, the checker was built with {cap} {what} slots")
        if (len(radii) and radii.max() > self.max_radius) or (len(seg_r) and seg_r.max() > self.max_radius):
            raise ValueError(f"an obstacle radius exceeds the checker's max_radius {self.max_radius:.3f} m")
        if len(half) and half.max() > self.max_half_length:
            raise ValueError(f"a segment half length {half.max():.3f} m exceeds the checker's max_half_length "
                             f"{self.max_half_length:.3f} m")
        for geoms, mocap, n in ((self.sphere_geoms, self.sphere_mocap, len(centres)),
                                (self.capsule_geoms, self.capsule_mocap, len(seg_a))):
            bodies = m.geom_bodyid[geoms]
            m.geom_contype[geoms] = 0
            m.geom_contype[geoms[:n]] = 2
            m.body_contype[bodies] = 0  # unused slots drop out of the broadphase too
            m.body_contype[bodies[:n]] = 2
            d.mocap_pos[mocap] = PARK
        n = len(centres)
        d.mocap_pos[self.sphere_mocap[:n]] = centres
        m.geom_size[self.sphere_geoms[:n], 0] = radii
        m.geom_rbound[self.sphere_geoms[:n]] = radii
        for k, (a, b, r, h) in enumerate(zip(seg_a, seg_b, seg_r, half)):
            g, mc = self.capsule_geoms[k], self.capsule_mocap[k]
            d.mocap_pos[mc] = 0.5 * (a + b)
            quat = np.array([1.0, 0.0, 0.0, 0.0])
            if h > 1e-9:  # rotate local z onto the segment
                mujoco.mju_quatZ2Vec(quat, (b - a) / (2 * h))
            d.mocap_quat[mc] = quat
            m.geom_size[g, :2] = r, h
            m.geom_rbound[g] = r + h
        self.anchors = []

    def set_spheres(self, centres: np.ndarray, radii: np.ndarray) -> None:
        """Sphere obstacles only (see `set_obstacles`)."""
        self.set_obstacles(centres, radii)

    def relax_near(self, q: np.ndarray, slope: float = 0.1) -> None:
        """Let configurations near q keep only the clearance q itself has (a start or goal closer to an obstacle
        than `margin`, or even inside one: then nearby configurations may be as deep, and must get out of it as
        they move away): the required clearance grows back to `margin` at `slope` m per rad of ||dq||_inf."""
        hit, c = self.probe(q)
        if not hit and c < self.margin:
            self.anchors.append((np.array(q, dtype=float), c - 0.001, slope))

    def required(self, q: np.ndarray) -> float:
        """The clearance (m) configuration q must keep: `margin`, or less near a `relax_near` anchor."""
        return self._required(q, self.margin, self.anchors)

    @staticmethod
    def _required(q: np.ndarray, margin: float, anchors: list[tuple[np.ndarray, float, float]]) -> float:
        req = margin
        for qa, ca, slope in anchors:
            req = min(req, ca + slope * float(np.abs(q - qa).max()))
        return req

    def invalid_at_all(self, margins: tuple[float, ...], near: np.ndarray) -> Callable[[np.ndarray], bool]:
        """A test `doomed(q)`, True only where configuration q is invalid at every one of `margins`, each with
        `relax_near(near)` (as a planner that tries those margins in turn sets them): a path through such a q is
        rejected at all of them, so its simulation can stop there. The checker's own margin and anchors are left
        as they were; the obstacles must stay as they are while the test is used."""
        margin, anchors = self.margin, self.anchors
        per_margin = []
        for m in margins:  # relax_near decides per margin whether near is an anchor
            self.margin, self.anchors = m, []
            self.relax_near(near)
            per_margin.append((m, self.anchors))
        self.margin, self.anchors = margin, anchors

        def doomed(q: np.ndarray) -> bool:
            hit, clear = self.probe(q)
            return hit or all(clear < self._required(q, m, a) for m, a in per_margin)

        return doomed

    def probe(self, q: np.ndarray) -> tuple[bool, float]:
        """(touches the world or itself, smallest obstacle clearance up to the obstacle margin) at q."""
        m, d = self.model, self.data
        d.qpos[self.qpos_idx] = q
        d.qpos[self.finger_qpos: self.finger_qpos + 2] = self.finger_open
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        clear = self.obstacle_margin
        if d.ncon == 0:
            return False, clear
        arm, obs = self.is_arm, self.is_obstacle
        hit = False
        for (g1, g2), dist in zip(d.contact.geom[: d.ncon].tolist(), d.contact.dist[: d.ncon].tolist()):
            if obs[g1] or obs[g2]:
                clear = min(clear, dist)
            elif arm[g1] or arm[g2]:  # arm-arm, arm-base, or arm-table within the table margin
                hit = True
        return hit, clear

    def clearance(self, q: np.ndarray) -> float:
        """Smallest obstacle clearance (m) of configuration q, capped at the obstacle margin."""
        return self.probe(q)[1]

    def valid(self, q: np.ndarray) -> bool:
        self.checks += 1
        hit, clear = self.probe(q)
        return not hit and clear >= self.required(q)

    def path_valid(self, path: np.ndarray, step: float = 0.01, coarse: int = 8) -> bool:
        """Whether every configuration of the joint path, densified to `step` rad per joint, is valid. Every
        `coarse`-th configuration is checked first: an invalid stretch is usually found there, for a fraction of
        the checks (the answer is the same)."""
        dense = densify(path, step)
        first = np.zeros(len(dense), dtype=bool)
        first[::coarse] = True
        return all(self.valid(q) for q in dense[first]) and all(self.valid(q) for q in dense[~first])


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


# --- episode helpers ---------------------------------------------------------------------------------------
def episode_seed(*arrays: np.ndarray) -> int:
    """A planner seed fixed by the episode's content (start, goal, obstacles): same episode, same plan."""
    return zlib.crc32(b"".join(np.ascontiguousarray(a, dtype=np.float64).tobytes() for a in arrays))


def goal_configs(ik: IKSolver, start: np.ndarray, goal_q: np.ndarray, goal: np.ndarray, shift: float,
                 rng: np.random.Generator, n_ik: int) -> list[np.ndarray]:
    """Configurations with the TCP within `shift` of `goal`: goal_q with joint 6 at its start angle, goal_q, then
    IK solutions from seeds between start and goal_q (perturbed), for targets shifted randomly up to `shift`."""
    keep6 = goal_q.copy()
    keep6[5] = start[5]
    out = [keep6, goal_q.copy()]
    for n in range(n_ik):
        seed = start + rng.uniform(0.2, 1.0) * (goal_q - start) + rng.normal(0.0, 0.4, 6)
        u = rng.normal(0.0, 1.0, 3)
        target = goal + (0.0 if n == 0 else shift * rng.uniform(0.5, 1.0)) * u / np.linalg.norm(u)
        q, _ok = ik.solve(target, None, seed, iters=60)
        if np.linalg.norm(ik.fk(q)[0] - goal) <= shift + 1e-3:
            q[5] = start[5]
            out.append(q)
    return out


DETOUR_STOPS = ((0.5,), (0.3, 0.7), (0.0, 0.5), (0.5, 1.0), (0.0, 1.0))


def detour_points(p_start: np.ndarray, p_goal: np.ndarray, offsets: tuple[float, ...], n_dirs: int,
                  stops: tuple[tuple[float, ...], ...] = DETOUR_STOPS, min_z: float = 0.06, up_first: bool = False):
    """Via TCP points beside the straight line from p_start to p_goal, as (vias (k, 3), fractions (k,)), in order
    of the polyline's length (the shortest detour first); `up_first`: in order of the direction's angle from "up"
    first (over the obstacles before beside them, beside before under), then of length.

    A via sits `offset` m from the line in one of `n_dirs` directions around it ("up" first), at the fractions
    `stops` along it (0: beside the start, for leaving an obstacle the start is close to), no lower than min_z.
    Plain geometry of the start and the goal: a policy sees both."""
    line = p_goal - p_start
    u = line / max(np.linalg.norm(line), 1e-9)
    up = np.array([0.0, 0.0, 1.0]) - u[2] * u
    if np.linalg.norm(up) < 1e-6:  # vertical line: "up" is world x instead
        up = np.array([1.0, 0.0, 0.0]) - u[0] * u
    up /= np.linalg.norm(up)
    side = np.cross(u, up)
    candidates = []  # (TCP length, order, via TCP points, fractions)
    for d in offsets:
        for k in range(n_dirs):
            th = 2 * np.pi * k / n_dirs
            off = d * (np.cos(th) * up + np.sin(th) * side)
            for fr in stops:
                pts = [p_start + f * line + off for f in fr]
                for pt in pts:
                    pt[2] = max(pt[2], min_z)
                poly = [p_start, *pts, p_goal]
                length = sum(float(np.linalg.norm(b - a)) for a, b in zip(poly[:-1], poly[1:]))
                tier = min(k, n_dirs - k) if up_first else 0  # steps of 360/n_dirs degrees away from "up"
                candidates.append((tier, length, len(candidates), np.array(pts), np.array(fr)))
    candidates.sort(key=lambda c: c[:3])
    for _tier, _length, _n, pts, fr in candidates:
        yield pts, fr


class Pursuit:
    """Pure pursuit along a polyline `poly` (k, 3): `point(x)` is (the point `lookahead` m along it beyond the point
    of it nearest to x, or its end; the index of the segment that point lies on). A function of x and the path
    alone: no progress index that a follower would have to remember. Plain float arithmetic: called once per
    simulated control step (a few segments, where numpy's per-call overhead would dominate)."""

    def __init__(self, poly: np.ndarray, lookahead: float):
        self.poly = np.asarray(poly, dtype=float)
        self.lookahead = float(lookahead)
        self._segs, arc = [], 0.0  # (start, direction, squared length, length, arc length at the start)
        for a, b in zip(self.poly[:-1].tolist(), self.poly[1:].tolist()):
            d = (b[0] - a[0], b[1] - a[1], b[2] - a[2])
            n2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            self._segs.append((a, d, max(n2, 1e-18), math.sqrt(n2), arc))
            arc += math.sqrt(n2)
        self.length = arc

    def point(self, x: np.ndarray) -> tuple[np.ndarray, int]:
        x0, x1, x2 = (float(v) for v in x)
        best, s = math.inf, 0.0
        for a, d, n2, n, arc in self._segs:
            e0, e1, e2 = x0 - a[0], x1 - a[1], x2 - a[2]
            t = min(max((e0 * d[0] + e1 * d[1] + e2 * d[2]) / n2, 0.0), 1.0)
            r0, r1, r2 = e0 - t * d[0], e1 - t * d[1], e2 - t * d[2]
            dist2 = r0 * r0 + r1 * r1 + r2 * r2
            if dist2 < best:
                best, s = dist2, arc + t * n
        s += self.lookahead
        last = len(self._segs) - 1
        if s >= self.length:
            return self.poly[-1].copy(), last
        for j, (a, d, _n2, n, arc) in enumerate(self._segs):
            if s < arc + n or j == last:
                f = (s - arc) / max(n, 1e-18)
                return np.array([a[0] + f * d[0], a[1] + f * d[1], a[2] + f * d[2]]), j
        raise AssertionError("unreachable")


def detour_paths(ik: IKSolver, start: np.ndarray, goal: np.ndarray, offsets: tuple[float, ...], n_dirs: int,
                 stops: tuple[tuple[float, ...], ...] = DETOUR_STOPS, min_z: float = 0.06):
    """Joint paths start -> via(s) -> goal through the `detour_points` of the start and goal TCP positions, in
    their order (IK runs only for those yielded). Each via comes from position-only IK seeded on the joint-space
    line: everything here is a smooth function of the episode's start and goal (the caller checks the paths
    against the obstacles), unlike a sampling planner's paths: demonstrations a policy can imitate."""
    for pts, fr in detour_points(ik.fk(start)[0], ik.fk(goal)[0], offsets, n_dirs, stops, min_z):
        vias = []
        for pt, f in zip(pts, fr):
            q, _ok = ik.solve(pt, None, start + f * (goal - start), iters=40, tol_pos=1e-3)
            if np.linalg.norm(ik.fk(q)[0] - pt) > 0.02:
                break
            q[5] = start[5] + f * (goal[5] - start[5])  # joint 6 spins the tool about its axis only
            vias.append(q)
        else:
            yield np.array([start, *vias, goal])


def push_clear(checker: ValidityChecker, ik: IKSolver, q: np.ndarray, goal: np.ndarray, shift: float,
               rng: np.random.Generator, iters: int = 30, step: float = 0.15) -> np.ndarray:
    """Random local search for more obstacle clearance with the TCP kept within `shift` of `goal`: perturb,
    re-solve the position by IK, keep improvements."""
    best, best_c = q, checker.clearance(q) if not checker.probe(q)[0] else -np.inf
    for _ in range(iters):
        cand, _ok = ik.solve(goal, None, best + rng.normal(0.0, step, 6), iters=30)
        if np.linalg.norm(ik.fk(cand)[0] - goal) > shift:
            continue
        hit, c = checker.probe(cand)
        if not hit and c > best_c:
            best, best_c = cand, c
            if c >= checker.margin:
                break
    return best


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

    if not (checker.valid(start) and checker.valid(goal)):
        return None  # (RRTConnect would wait for a valid goal sample until the termination condition)
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LOG_NONE)  # the re-seed warns that earlier RNGs keep their seeds: ours are all new
    try:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
        space = ob.RealVectorStateSpace(6)
        bounds = ob.RealVectorBounds(6)
        for j in range(6):
            bounds.setLow(j, float(checker.joint_low[j]))
            bounds.setHigh(j, float(checker.joint_high[j]))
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
        polls = [0]  # a second, deterministic bound, in case the planner spins without checking states

        def done() -> bool:
            polls[0] += 1
            return checker.checks > budget or polls[0] > 20 * max_checks

        ss.solve(ob.PlannerTerminationCondition(done))
        if not ss.haveExactSolutionPath():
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
                 s_spacing: float = 0.005, time_res: float = 0.02, hold_steps: int = 3):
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
        # the obstacles' segment parameter on a time grid, and the range of s-grid indices each control step's
        # window covers, widened by the most s moves between two time samples (plus one cell)
        K = horizon + hold_steps + 2
        times = np.arange(-window[0], K * dt + window[1] + time_res, time_res)
        s_idx = self.obs.s(np.maximum(times, 0.0)) * (self.n_s - 1)  # (T, n)
        pad = np.ceil(np.abs(np.diff(s_idx, axis=0)).max(axis=0)).astype(int) + 1  # (n,)
        self.lo = np.zeros((K, n_obs), dtype=int)
        self.hi = np.zeros_like(self.lo)
        for k in range(K):
            sel = (times >= k * dt - window[0] - 1e-9) & (times <= k * dt + window[1] + 1e-9)
            self.lo[k] = np.maximum(np.floor(s_idx[sel].min(axis=0)).astype(int) - pad, 0)
            self.hi[k] = np.minimum(np.ceil(s_idx[sel].max(axis=0)).astype(int) + pad, self.n_s - 1)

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
            # the sweep in each geom's frame: the map is affine, so transform its ends and interpolate
            Rg, Cg = R[ii, gg], C[ii, gg]  # (n, 3, 3), (n, 3)
            La = np.einsum("nji,nj->ni", Rg, a - Cg)
            Lb = np.einsum("nji,nj->ni", Rg, b - Cg)
            L = La[:, None, :] + self.s_grid[None, :, None] * (Lb - La)[:, None, :]  # (n, S, 3)
            d = self.geom.local_distance(L, gg[:, None])  # (n, S)
            hit = (d - r < margin[ii][:, None]).astype(int)
            blocked = np.zeros((M, self.n_s), dtype=int)
            np.add.at(blocked, ii, hit)
            cs = np.concatenate([np.zeros((M, 1), dtype=int), np.cumsum(blocked > 0, axis=1)], axis=1)  # (M, S+1)
            hits = cs[:, self.hi[:, o] + 1] - cs[:, self.lo[:, o]]  # (M, K)
            ok &= (hits == 0).T
        return ok

    def plan(self, path: np.ndarray, margin: np.ndarray, clear_ends: tuple[bool, bool] = (True, False)
             ) -> np.ndarray | None:
        """Per-control-step command targets (k_arrive + 1, 6), starting with path[0], or None within the horizon.

        `path` (M, 6) is the densified geometric path from the current configuration; `margin` (M,) the clearance
        each of its configurations must keep. `clear_ends`: whether path[0] / path[-1] are known to be clear of the
        obstacles at all times (the task samples its start and goal configurations so), which the conservative
        time windows cannot show for a configuration an obstacle grazes: they are then accepted at every step.
        """
        if (len(path) - 1) / self.sub > self.horizon:
            return None  # too long to traverse within the horizon even at full speed
        ok = self.clear_table(path, margin)
        ok[:, 0] |= clear_ends[0]
        ok[:, -1] |= clear_ends[1]
        idx = self.search(ok)
        return None if idx is None else path[idx]

    def search(self, ok: np.ndarray) -> np.ndarray | None:
        """Breadth-first over control steps: the path indices (k_arrive + 1,) of the earliest arrival, or None.

        Sets of path indices are Python ints used as bit sets (bit i = index i), so a step of the search is a few
        shifts and ands whatever the path length."""
        M = ok.shape[1]
        full = (1 << M) - 1
        rows = [int.from_bytes(np.packbits(r, bitorder="little").tobytes(), "little") for r in ok]
        goal_bit = 1 << (M - 1)
        reach = 1  # index 0 at step 0
        history = [reach]
        for k in range(self.horizon):
            V = rows[k + 1]
            new = reach & V  # wait
            f = b = reach
            for _d in range(self.sub):
                f = (f << 1) & V & full  # forward one index per shift, every index passed over accepted
                b = (b >> 1) & V
                new |= f | b
            if not new:
                return None
            history.append(new)
            reach = new
            if reach & goal_bit and all(rows[j] & goal_bit for j in range(k + 2, k + 2 + self.hold_steps)):
                return self._backtrack(history, rows, M - 1)
        return None

    def _backtrack(self, history: list[int], rows: list[int], last: int) -> np.ndarray:
        """Indices (len(history),) of a feasible sequence ending at `last` (latest steps first: the biggest
        forward move into each state, then waiting, then backing up)."""
        out = [last]
        for k in range(len(history) - 1, 0, -1):
            j, V, prev = out[-1], rows[k], history[k - 1]
            for d in [*range(self.sub, 0, -1), 0, *range(-1, -self.sub - 1, -1)]:
                i = j - d  # came from i, passing over the indices between i and j (all accepted at step k)
                if i < 0 or not (prev >> i) & 1:
                    continue
                lo, hi = (i + 1, j) if d > 0 else (j, i - 1) if d < 0 else (j, j)  # indices entered this step
                span = ((1 << (hi - lo + 1)) - 1) << lo
                if V & span == span:
                    out.append(i)
                    break
            else:  # unreachable: every index in history[k] has a predecessor by construction
                raise RuntimeError("space-time backtracking lost the path")
        return np.array(out[::-1])
