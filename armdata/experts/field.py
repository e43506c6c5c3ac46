"""A reactive obstacle-avoidance field for the arm: the joint step to take is a function of the arm's command and
the obstacles alone, with no plan and no progress kept between steps.

* TCP: a linear attractor to the goal (at most `step` m per control step) modulated around each obstacle sphere
  inflated by `tcp_margin` (dynamical-system modulation, Khansari-Zadeh & Billard 2012: the normal component is
  damped to zero at the inflated surface, the tangential one amplified, multiple obstacles weighted by their
  distances), its length kept. Where an obstacle is met head on, the tangential way over its top is preferred
  (`up`), so that symmetric scenes do not stall.
* Whole arm: every arm geom within `influence` m of an obstacle or the table, and every pair of arm parts (or
  arm and base) MuJoCo would collide within `self_influence` m, adds a soft row asking their nearest points to
  move apart along the normal, harder the closer they are; one damped-least-squares solve of the TCP row and
  these rows over joints 1-5 gives the joint step (joint 6 only spins the tool).

Why it exists: a memoryless policy imitates a function of what it observes, and a planner that picks one of many
candidate paths per scene is a discontinuous function of the obstacles. This field is continuous in the command and
the obstacles and answers every state the same way, wherever an imitator has taken the arm. Measured, that did not
make it easier to imitate (see `path_planning.FIELD_FIRST`); it stays as a complete, fast expert (3x the planner's
build rate) whose label is defined in every state. It is a local method: where the arm is wedged between
obstacles it stalls (about 7 % of PathPlanning scenes), so the expert simulates it first and plans when it fails.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from armdata.experts.ik import IKSolver
from armdata.sim.physics import ArmPhysics

_UP = np.array([0.0, 0.0, 1.0])


@dataclass
class FieldParams:
    step: float = 0.02  # m: the TCP moves at most this far per control step
    tcp_margin: float = 0.06  # m the TCP's obstacles are inflated by (the gripper's reach around the TCP, and room)
    influence: float = 0.05  # m: arm geoms nearer an obstacle than this are pushed away
    repulsion: float = 0.01  # m per step asked of a geom touching an obstacle (less further away)
    self_influence: float = 0.02  # m: the same for two parts of the arm (or the arm and its base)
    weight: float = 3.0  # of a touching geom's row against the TCP's
    damping: float = 0.05  # of the least-squares solve
    up: float = 1.5  # preference for the way over an obstacle met head on


def modulate(x: np.ndarray, v: np.ndarray, centres: np.ndarray, radii: np.ndarray, up: float = 1.5
             ) -> np.ndarray:
    """The velocity v (3,) at point x (3,) modulated around spheres (n, 3), (n,) (x outside them), its length
    kept. Khansari-Zadeh & Billard 2012: per sphere k, M_k = E diag(1 - w_k / G_k, 1 + w_k / G_k, same) E^T in its
    normal-tangent basis E, with G_k = |x - c_k| / r_k (1 on the surface) and w_k the weight that makes the
    nearest sphere dominate; no normal damping while moving away (no "tail" behind an obstacle)."""
    speed = float(np.linalg.norm(v))
    if len(radii) == 0 or speed < 1e-12:
        return v
    diff = x - centres  # (n, 3)
    dist = np.linalg.norm(diff, axis=1)
    gamma = np.maximum(dist / radii, 1.0 + 1e-6)  # a point inside an inflated sphere is treated as on it
    g1 = gamma - 1.0
    out = np.array(v, dtype=float)
    for k in range(len(radii)):
        others = np.arange(len(radii)) != k
        inv = float(np.prod(g1[others] / (g1[k] + g1[others]))) / gamma[k]  # w_k / G_k
        n = diff[k] / dist[k]
        vn = float(out @ n)
        lam_n, lam_t = (1.0 - inv if vn < 0 else 1.0), 1.0 + inv
        norm = float(np.linalg.norm(out))
        # both tangents share one eigenvalue: E diag(lam_n, lam_t, lam_t) E^T = lam_t I + (lam_n - lam_t) n n^T
        new = lam_t * out + (lam_n - lam_t) * vn * n
        head_on = -vn / (norm + 1e-12)  # 1: heading straight for the centre
        t_up = _UP - n[2] * n  # the tangent towards +z
        if head_on > 0 and np.linalg.norm(t_up) > 1e-6:
            new = new + up * inv * head_on * norm * t_up / np.linalg.norm(t_up)
        out = new
    s = float(np.linalg.norm(out))
    return out * (speed / s) if s > 1e-12 else out


class ObstacleField:
    """The field over one physics model (its obstacle geoms, sizes as placed), on private kinematics data."""

    def __init__(self, physics: ArmPhysics, params: FieldParams | None = None, n_joints: int = 5):
        self.p = physics
        self.params = params or FieldParams()
        self.ik = IKSolver(physics)  # the TCP's kinematics; its scratch data also holds the obstacles placed here
        self.data = self.ik.data
        self.data.qpos[physics.finger_qpos: physics.finger_qpos + 2] = physics.finger_open
        self.n_joints = n_joints
        self.arm_geoms = np.flatnonzero(physics.is_arm_geom)
        self.table = physics.model.geom("table").id
        self.self_pairs = self._self_pairs(physics.model)
        self.cols = physics.dof_idx[:n_joints]
        self._jac = np.zeros((3, physics.model.nv))
        self._fromto = np.zeros(6)
        self.set_obstacles(np.zeros((0, 3)))

    def _self_pairs(self, m: mujoco.MjModel) -> list[tuple[int, int]]:
        """Geom pairs of the arm (and the arm against the base) that can meet: bodies neither the same nor
        parent and child nor excluded by the model (what MuJoCo's collision pass checks)."""
        body = m.geom_bodyid
        excluded = {tuple(sorted(((int(s) >> 16), int(s) & 0xFFFF))) for s in m.exclude_signature}
        out = []
        geoms = [m.geom("base").id, *self.arm_geoms]
        for i, g1 in enumerate(geoms):
            for g2 in geoms[i + 1:]:
                b1, b2 = int(body[g1]), int(body[g2])
                if b1 != b2 and m.body_parentid[b1] != b2 and m.body_parentid[b2] != b1 and (
                        tuple(sorted((b1, b2))) not in excluded) and (
                        m.geom_contype[g1] & m.geom_conaffinity[g2] or m.geom_contype[g2] & m.geom_conaffinity[g1]):
                    out.append((int(g1), int(g2)))
        return out

    def set_obstacles(self, centres: np.ndarray) -> None:
        """The first len(centres) obstacle geoms are in play, at `centres` (their radii: the model's sizes)."""
        p = self.p
        self.centres = np.asarray(centres, dtype=float).reshape(-1, 3)
        self.obstacle_geoms = p.obstacle_geoms[: len(self.centres)]
        self.radii = p.model.geom_size[self.obstacle_geoms, 0].copy()
        self.data.mocap_pos[:] = p.data.mocap_pos
        self.data.mocap_pos[p.obstacle_mocap[: len(self.centres)]] = self.centres

    def _point_jacobian(self, x: np.ndarray, geom: int) -> np.ndarray:
        """(3, J) position Jacobian of world point x moving with geom's body (zero for the world and mocap bodies)."""
        mujoco.mj_jac(self.p.model, self.data, self._jac, None, x.copy(), int(self.p.model.geom_bodyid[geom]))
        return self._jac[:, self.cols].copy()

    def step(self, q: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, float]:
        """(joint step (n_joints,) from configuration q towards TCP goal `goal`, TCP distance to it)."""
        m, d, cfg = self.p.model, self.data, self.params
        tcp, J = self.ik.tcp_jacobian(q, self.n_joints)  # leaves d at q, as the distances below need
        rows = [J]  # the TCP's Jacobian (3, J)
        v = goal - tcp
        dist = float(np.linalg.norm(v))
        v = v * min(1.0, cfg.step / max(dist, 1e-12))
        rhs = [modulate(tcp, v, self.centres, self.radii + cfg.tcp_margin, cfg.up)]
        # pairs (geom pushed, geom pushed off, influence): the arm and what it must not touch (static: the
        # relative Jacobian is the arm's own), then two parts of the arm (or the arm and its base)
        pairs = [(int(g), int(o), cfg.influence) for g in self.arm_geoms for o in (*self.obstacle_geoms, self.table)]
        pairs += [(g1, g2, cfg.self_influence) for g1, g2 in self.self_pairs]
        for g1, g2, reach in pairs:
            gap = mujoco.mj_geomDistance(m, d, g1, g2, reach, self._fromto)
            if gap >= reach:
                continue
            normal = self._fromto[:3] - self._fromto[3:]  # g2 -> g1 (reversed when they overlap)
            ln = float(np.linalg.norm(normal))
            if ln < 1e-9:
                continue
            normal *= (1.0 if gap >= 0 else -1.0) / ln
            J1 = self._point_jacobian(self._fromto[:3], g1)
            w = cfg.weight * (reach - gap) / reach
            rows.append(w * (normal @ (J1 - self._point_jacobian(self._fromto[3:], g2)))[None])  # (1, J)
            rhs.append(np.array([w * cfg.repulsion * (reach - gap) / reach]))
        A, b = np.vstack(rows), np.concatenate(rhs)  # (R, J), (R,)
        dq = A.T @ np.linalg.solve(A @ A.T + cfg.damping**2 * np.eye(len(A)), b)
        return dq, dist
