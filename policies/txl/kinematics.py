"""The arm's geometry as the policy computes it from its own state: D-H forward kinematics (paper Table 2) of
the joint targets, and the collision capsules around the simulated arm's geoms.

  ArmKinematics  normalised state -> the D-H frame origins and TCP in metres (policy.kinematics), and the goal's
                 offset from the TCP through the Jacobian transpose (policy.kin_goal)
  ArmCapsules    joint angles -> the arm's clearance to a set of spheres (the shield's check)
  segment_offsets, register_metric, position_jacobian   helpers
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from policies.txl.configuration_txl import TXLConfig


def segment_offsets(points: Tensor, p: Tensor, q: Tensor) -> tuple[Tensor, Tensor]:
    """points (..., N, 3) and segments p -> q (..., S, 3) -> the offset from each segment's nearest point to each
    point (..., N, S, 3), and where along the segment that nearest point lies, t in [0, 1] (..., N, S)."""
    seg = q - p
    rel = points.unsqueeze(-2) - p.unsqueeze(-3)  # (..., N, S, 3)
    t = ((rel * seg.unsqueeze(-3)).sum(-1) / (seg * seg).sum(-1).clamp_min(1e-9).unsqueeze(-2)).clamp(0, 1)
    return rel - t.unsqueeze(-1) * seg.unsqueeze(-3), t


def register_metric(module: nn.Module, name: str, index: Tensor, state_range: list[list[float]]) -> None:
    """Buffers `name` (state indices), `name_low` and `name_span`: their values in physical units are
    `low + state * span` (formula 5 inverted; torch.addcmul(low, states[..., index], span))."""
    rng = torch.tensor(state_range, dtype=torch.float32)[index]  # (*index.shape, 2)
    module.register_buffer(name, index, persistent=False)
    module.register_buffer(f"{name}_low", rng[..., 0], persistent=False)
    module.register_buffer(f"{name}_span", rng[..., 1] - rng[..., 0], persistent=False)


def position_jacobian(points: Tensor, axes: Tensor, x: Tensor) -> Tensor:
    """Arm points (..., 8, 3), joint axes (..., 6, 3), a point x (..., 3) carried by all six joints -> the columns
    dx/dq_i (..., 6, 3) = z_{i-1} x (x - o_{i-1}): joint i turns about z_{i-1} through o_{i-1} = points[i-1]."""
    return torch.linalg.cross(axes, x.unsqueeze(-2) - points[..., :6, :], dim=-1)


KIN_GOAL_SOFT = 0.05  # m: the goal offset's saturation (policy.kin_goal); half its gain at 5 cm


class ArmKinematics(nn.Module):
    """Normalised state (..., D) -> the arm points of the joint targets (..., 8, 3), in metres: the base, the D-H
    frame origins {1..6} (paper Table 2, T_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i); armdata.sim.dh) and the
    TCP, TCP_OFFSET along the flange's z. The joint targets, not the measured angles: those would show the servo
    lag, and with it the last command."""

    n_points = 7  # moving points: frames {1..6} and the TCP
    n_segments = 7  # base -> {1} -> ... -> {6} -> TCP
    n_goal = 10  # goal features: saturated offset (3), distance (1), Jacobian-transpose step (6)

    @classmethod
    def goal_width(cls, config: TXLConfig) -> int:
        """How many goal features `goal_features` returns for this config (0 without kin_goal)."""
        return cls.n_goal if config.kin_goal else 0

    def __init__(self, config: TXLConfig):
        super().__init__()
        from armdata.sim.dh import TABLES
        from armdata.sim.scene import TCP_OFFSET

        table = TABLES[config.kin_arm]
        register_metric(self, "joint", torch.tensor(config.kin_joint_index), config.state_range)  # (6,)
        # T_i = base + cos(theta_i) Kc + sin(theta_i) Ks: rows 0-1 of Rz(theta) Tz(d) Tx(a) Rx(alpha) are linear in
        # (cos, sin), rows 2-3 constant; three (6, 4, 4) constants make each step one multiply-add
        d, a = torch.tensor(table.d), torch.tensor(table.a)
        ca, sa = torch.tensor(table.alpha).cos(), torch.tensor(table.alpha).sin()
        base, kc, ks = torch.zeros(6, 4, 4), torch.zeros(6, 4, 4), torch.zeros(6, 4, 4)
        kc[:, 0, 0], kc[:, 0, 3], kc[:, 1, 1], kc[:, 1, 2] = 1, a, ca, -sa
        ks[:, 0, 1], ks[:, 0, 2], ks[:, 1, 0], ks[:, 1, 3] = -ca, sa, 1, a
        base[:, 2, 1], base[:, 2, 2], base[:, 2, 3], base[:, 3, 3] = sa, ca, d, 1
        for name, t in (("base", base), ("kc", kc), ("ks", ks)):
            self.register_buffer(name, t.float(), persistent=False)
        self.tcp_offset = TCP_OFFSET
        if config.kin_goal:
            register_metric(self, "goal", torch.tensor(config.kin_goal_index), config.state_range)  # (3,)

    def forward(self, states: Tensor) -> Tensor:
        return self.frames(states)[0]

    def joint_angles(self, states: Tensor) -> Tensor:
        """Normalised states (..., D) -> the joint targets (..., 6) in rad."""
        return torch.addcmul(self.joint_low, states[..., self.joint], self.joint_span)

    def frames(self, states: Tensor) -> tuple[Tensor, Tensor]:
        """-> the points (..., 8, 3) and the joint axes z_0..z_5 (..., 6, 3): joint i turns about z_{i-1}."""
        T = self.transforms(self.joint_angles(states))  # T_1..T_6, (..., 4, 4) each
        z0 = torch.zeros_like(T[0][..., :3, 3])
        z0[..., 2] = 1.0  # the base frame is the world's: joint 1 turns about world z
        origins = [torch.zeros_like(z0), *(t[..., :3, 3] for t in T)]
        origins.append(self.flange_tcp(T[5]))
        axes = [z0, *(t[..., :3, 2] for t in T[:5])]
        return torch.stack(origins, dim=-2), torch.stack(axes, dim=-2)  # (..., 8, 3), (..., 6, 3)

    def transforms(self, q: Tensor) -> list[Tensor]:
        """Joint angles (..., 6) rad -> the D-H frames T_1..T_6 in the world, (..., 4, 4) each: T_i = A_1 ... A_i
        with A_i = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)."""
        q = q[..., None, None]
        A = torch.addcmul(torch.addcmul(self.base, q.cos(), self.kc), q.sin(), self.ks)  # (..., 6, 4, 4)
        T = [A[..., 0, :, :]]
        for i in range(1, 6):
            T.append(T[-1] @ A[..., i, :, :])
        return T

    def tcp(self, q: Tensor) -> Tensor:
        """Joint angles (..., 6) rad -> the TCP (..., 3) m."""
        return self.flange_tcp(self.transforms(q)[-1])

    def flange_tcp(self, t6: Tensor) -> Tensor:
        """The flange's frame T_6 (..., 4, 4) -> the TCP (..., 3), TCP_OFFSET along its z axis."""
        return t6[..., :3, 3] + self.tcp_offset * t6[..., :3, 2]

    def goal_features(self, states: Tensor, points: Tensor, axes: Tensor) -> Tensor:
        """-> (..., 10): g = e / (|e| + KIN_GOAL_SOFT) for the TCP's offset e to the goal (a unit vector far off,
        linear with gain 1 / KIN_GOAL_SOFT near it), |e| in m, and J^T g with J the TCP's position Jacobian
        (column i = z_{i-1} x (tcp - o_{i-1})): the joint-space step of resolved-rate control towards the goal."""
        tcp = points[..., -1, :]  # (..., 3)
        e = torch.addcmul(self.goal_low, states[..., self.goal], self.goal_span) - tcp  # (..., 3)
        dist = e.norm(dim=-1, keepdim=True)  # (..., 1)
        g = e / (dist + KIN_GOAL_SOFT)
        J = position_jacobian(points, axes, tcp)  # (..., 6, 3) columns
        return torch.cat([g, dist, (J * g[..., None, :]).sum(-1)], dim=-1)


class ArmCapsules(nn.Module):
    """Joint angles (..., 6) rad -> the smallest distance (m) between the arm and a set of spheres, through the
    capsules that contain every arm geom of the simulated scene (`armdata.sim.scene.collision_capsules`, gripper
    open). The capsules are conservative: within a few mm of MuJoCo's distance and almost never above it.
    It is the collision check of the shield (`acting.CollisionShield`)."""

    def __init__(self, kin: ArmKinematics, arm: str):
        super().__init__()
        from armdata.sim.scene import collision_capsules

        caps = collision_capsules(arm)
        self.kin = [kin]  # (a list: not a submodule, so its buffers are not registered twice)
        self.register_buffer("frame", torch.tensor([c[0] for c in caps]), persistent=False)  # (G,)
        self.register_buffer("p", torch.tensor([c[1] for c in caps], dtype=torch.float32), persistent=False)
        self.register_buffer("q", torch.tensor([c[2] for c in caps], dtype=torch.float32), persistent=False)
        self.register_buffer("radius", torch.tensor([c[3] for c in caps], dtype=torch.float32), persistent=False)

    def ends(self, q: Tensor, transforms: list[Tensor] | None = None) -> tuple[Tensor, Tensor]:
        """q (..., 6) rad (and its `ArmKinematics.transforms`, if already made) -> the capsules' ends in the world
        (..., G, 3) twice."""
        base = torch.eye(4, dtype=q.dtype, device=q.device).expand(*q.shape[:-1], 4, 4)  # {0}
        T = self.kin[0].transforms(q) if transforms is None else transforms
        frames = torch.stack([base, *T], dim=-3)  # (..., 7, 4, 4): {0}..{6}
        F = frames[..., self.frame, :, :]  # (..., G, 4, 4): D-H frame {i} for body i + 1, {6} for the gripper
        # body i + 1 is {i} turned by its own joint about z: turn the local ends first (the flange has no joint)
        c = F.new_ones(*q.shape[:-1], 7)
        s_ = F.new_zeros(*q.shape[:-1], 7)
        c[..., :6], s_[..., :6] = q.cos(), q.sin()
        c, s_ = c[..., self.frame], s_[..., self.frame]  # (..., G)

        def world(v: Tensor) -> Tensor:  # local ends (G, 3) -> (..., G, 3)
            turned = torch.stack([c * v[:, 0] - s_ * v[:, 1], s_ * v[:, 0] + c * v[:, 1],
                                  v[:, 2].expand_as(c)], dim=-1)
            return (F[..., :3, :3] @ turned.unsqueeze(-1)).squeeze(-1) + F[..., :3, 3]

        return world(self.p), world(self.q)

    def forward(self, q: Tensor, centres: Tensor, radii: Tensor, transforms: list[Tensor] | None = None) -> Tensor:
        """q (..., 6) rad, sphere centres (..., N, 3) m and radii (..., N) m (0 = an empty slot) -> (...,) m."""
        return self.clearances(q, centres, radii, transforms).flatten(-2).amin(-1)

    def clearances(self, q: Tensor, centres: Tensor, radii: Tensor, transforms: list[Tensor] | None = None
                   ) -> Tensor:
        """-> (..., N, G) m: each sphere's distance to each capsule's surface; an empty slot reads 1 m."""
        off, _ = segment_offsets(centres, *self.ends(q, transforms))  # (..., N, G, 3)
        dist = off.norm(dim=-1) - self.radius - radii.unsqueeze(-1)
        return torch.where((radii > 0).unsqueeze(-1), dist, torch.ones_like(dist))
