"""Input encoders: features joined to the state vector before the Transformer-XL's input projection.

  ImageEncoder  a camera frame -> image_dim features (policy.cameras)
  SetEncoder    the state's sets (e.g. obstacle slots) -> pooled features, the same whatever slot an element is in
                (policy.set_inputs); with the arm's points (kinematics.ArmKinematics) each element is also
                encoded with its offset from, and clearance to, every link segment
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from policies.txl.configuration_txl import TXLConfig
from policies.txl.kinematics import ArmKinematics, register_metric, segment_offsets


class ImageEncoder(nn.Module):
    """A camera frame -> `dim` features: three strided convolutions (no batch norm: a decision must not depend on
    the batch), a 4 x 4 average pool that keeps where things are, one linear map. Small on purpose: it runs once per
    decision on one CPU thread."""

    def __init__(self, dim: int, width: int = 32):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(3, width // 2, 5, stride=2, padding=2), nn.ReLU(),  # (w/2, h/2, w/2)
            nn.Conv2d(width // 2, width, 3, stride=2, padding=1), nn.ReLU(),  # (w, h/4, w/4)
            nn.Conv2d(width, width, 3, stride=2, padding=1), nn.ReLU(),  # (w, h/8, w/8)
            nn.AdaptiveAvgPool2d(4),  # (w, 4, 4)
        )
        self.out = nn.Linear(width * 16, dim)

    def forward(self, frames: Tensor) -> Tensor:
        """frames (F, 3, h, w), uint8 or float in [0, 1] -> (F, dim)."""
        x = frames.float() / 255.0 if frames.dtype == torch.uint8 else frames.float()
        return self.out(self.conv((x - 0.5) * 4.0).flatten(1))  # centred, roughly unit scale


class SetEncoder(nn.Module):
    """The elements of the state's sets (config.set_index rows, e.g. one obstacle's x, y, z, r) -> 2 * set_dim
    pooled features, the same whatever slot an element is in (DeepSets, Zaheer et al. 2017): each element with the
    context (the state outside the sets) passes one shared two-layer MLP, then mean and max over elements.

    With the arm's points (ArmKinematics), each element also gets, per link segment, the offset (m) from the
    segment's nearest point to the element's centre and the clearance (distance - radius): what collision
    avoidance depends on, which the MLP would otherwise have to compute from joint angles through six rotations.
    """

    def __init__(self, config: TXLConfig):
        super().__init__()
        self.register_buffer("index", torch.tensor(config.set_index), persistent=False)  # (N, E)
        self.register_buffer("context", torch.tensor(config.set_context_index), persistent=False)  # (Dc,)
        n, E = config.set_dim, len(config.set_index[0])
        self.geometry = config.kinematics
        if self.geometry:
            f = config.set_fields
            centre = self.index[:, [f.index("x"), f.index("y"), f.index("z")]]  # (N, 3)
            radius = self.index[:, f.index("r")] if "r" in f else torch.empty(0, dtype=torch.long)  # empty: points
            register_metric(self, "centre", centre, config.state_range)
            register_metric(self, "radius", radius, config.state_range)
            moving = {"vx", "vy", "vz"} <= set(f)
            velocity = (self.index[:, [f.index(a) for a in ("vx", "vy", "vz")]] if moving
                        else torch.empty(0, dtype=torch.long))  # empty: elements that stand still
            register_metric(self, "velocity", velocity, config.state_range)
            E += 4 * ArmKinematics.n_segments
        self.elem = nn.Linear(E, n)
        self.ctx = nn.Linear(len(config.set_context_index), n, bias=False)  # once per step, not per element
        self.out = nn.Linear(n, n)

    def forward(self, states: Tensor, points: Tensor | None = None) -> Tensor:
        """states (..., D) [, the arm's points (..., 8, 3) m, with kinematics] -> (..., 2 * set_dim)."""
        elems = states[..., self.index]  # (..., N, E)
        if self.geometry:
            with torch.no_grad():
                off, clear, _ = self.nearest(states, points)  # (..., N, S, 3), (..., N, S)
            elems = torch.cat([elems, self.packed(off, clear)], dim=-1)  # (..., N, E + 4S)
        h = F.relu(self.elem(elems) + self.ctx(states[..., self.context]).unsqueeze(-2))  # (..., N, n)
        h = F.relu(self.out(h))
        return torch.cat([h.mean(-2), h.amax(-2)], dim=-1)

    def clearances(self, states: Tensor, points: Tensor) -> Tensor:
        """(..., N, 4S): per element and link segment (consecutive arm points), offset (3) and clearance (1)."""
        return self.packed(*self.nearest(states, points)[:2])

    @staticmethod
    def packed(off: Tensor, clear: Tensor) -> Tensor:
        """(..., N, S, 3) offsets and (..., N, S) clearances -> (..., N, 4S), segment by segment."""
        return torch.cat([off, clear.unsqueeze(-1)], dim=-1).flatten(-2)

    def spheres(self, states: Tensor) -> tuple[Tensor, Tensor | None]:
        """-> each element's centre (..., N, 3) m and radius (..., N) m (None for elements without one)."""
        centre = torch.addcmul(self.centre_low, states[..., self.centre], self.centre_span)
        if not self.radius.numel():
            return centre, None
        return centre, torch.addcmul(self.radius_low, states[..., self.radius], self.radius_span)

    def velocities(self, states: Tensor) -> Tensor | None:
        """-> each element's velocity (..., N, 3) m/s (None for a set without vx, vy, vz)."""
        if not self.velocity.numel():
            return None
        return torch.addcmul(self.velocity_low, states[..., self.velocity], self.velocity_span)

    def nearest(self, states: Tensor, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """-> per element and link segment, the offset (..., N, S, 3) m from the segment's nearest point to the
        element's centre, the clearance (..., N, S): distance - radius, and that nearest point (..., N, S, 3)."""
        centre, r = self.spheres(states)  # (..., N, 3), (..., N)
        p, q = points[..., :-1, :], points[..., 1:, :]  # segment ends (..., S, 3)
        off, t = segment_offsets(centre, p, q)  # (..., N, S, 3): nearest point of each segment -> centre
        dist = off.norm(dim=-1)  # (..., N, S)
        if r is not None:
            # an empty slot (radius 0, centre at the origin) reads as nothing near: no offset, 1 m clear. A set
            # without radii (DynamicObstacles) reads its all-zero empty slots as points at the origin
            # (docs/experiments/memory.md, "Empty obstacle slots in the set encoder")
            present = (r > 0).unsqueeze(-1)
            off = off * present.unsqueeze(-1)
            dist = torch.where(present, dist - r.unsqueeze(-1), torch.ones_like(dist))
        return off, dist, p.unsqueeze(-3) + t.unsqueeze(-1) * (q - p).unsqueeze(-3)
