"""DelayedReach (paper 4.4, memory after a delay).

One of N targets on the table is cued (a one-hot in the observation, and the target lit in renders) for the first
`cue_seconds`. Then, for `delay_s` of simulated time, the arm must stay at home: leaving a `home_radius` ball
around the home TCP position fails the episode, so the cue cannot be parked in the arm's own pose. Then the `go`
channel turns on and the arm must reach the cued target within `reach_seconds`; touching another target fails.
After the cue window nothing in the observation reveals which target was cued: all targets look alike and the cue
channels are zero.
"""

from __future__ import annotations

import numpy as np

from armdata.config import DelayedReachConfig
from armdata.envs.base import ArmEnv, Channel, Evaluation, Task, _channels
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec

_DIM = np.array([0.2, 0.8, 0.3, 0.35])
_LIT = np.array([1.0, 0.9, 0.1, 1.0])


class DelayedReachTask(Task):
    cfg: DelayedReachConfig
    description = "delayed_reach: remember the cued target, wait at home, then reach it"

    def scene(self) -> SceneSpec:
        return SceneSpec(n_targets=self.cfg.n_targets)

    def channels(self) -> list[Channel]:
        out = []
        for k in range(self.cfg.n_targets):
            out += _channels(f"target{k}", ("x", "y", "z"), 0.5, False)
        out += [Channel(f"cue.{k}", 1.0, False) for k in range(self.cfg.n_targets)]
        return out + [Channel("go", 1.0, False)]

    @property
    def go_time(self) -> float:
        return self.cfg.cue_seconds + self.cfg.delay_s

    def initialize_episode(self, physics: ArmPhysics, rng: np.random.Generator) -> None:
        n = self.cfg.n_targets
        angles = np.linspace(-0.9, 0.9, n) + rng.uniform(-0.08, 0.08, n)
        radius = rng.uniform(0.45, 0.65, n)
        self.targets = np.stack([radius * np.cos(angles), radius * np.sin(angles),
                                 rng.uniform(0.06, 0.15, n)], axis=1)
        self.cued = int(rng.integers(n))
        for k, mid in enumerate(physics.target_mocap):
            physics.data.mocap_pos[mid] = self.targets[k]
        self.home_tcp = physics.data.site_xpos[physics.tcp].copy()
        self._home_dists = np.linalg.norm(self.targets - self.home_tcp, axis=1)

    def cue_visible(self, t: float) -> bool:
        return t < self.cfg.cue_seconds

    def observe(self, physics: ArmPhysics, t: float) -> np.ndarray:
        cue = np.zeros(self.cfg.n_targets)
        if self.cue_visible(t):
            cue[self.cued] = 1.0
        return np.concatenate([self.targets.ravel(), cue, [float(t >= self.go_time)]])

    def before_render(self, physics: ArmPhysics, t: float) -> None:
        for k, g in enumerate(physics.target_geoms):
            physics.model.geom_rgba[g] = _LIT if (k == self.cued and self.cue_visible(t)) else _DIM

    def heading(self, physics: ArmPhysics) -> int | None:
        """The target the reach is heading for: the one whose distance from the TCP has shrunk the most, as a share
        of its distance from home; None while the TCP is within `home_radius` of home (no choice made yet)."""
        tcp = physics.data.site_xpos[physics.tcp]
        if np.linalg.norm(tcp - self.home_tcp) <= self.cfg.home_radius:
            return None
        return int(np.argmin(np.linalg.norm(self.targets - tcp, axis=1) / self._home_dists))

    def outcome(self, physics: ArmPhysics, t: float) -> dict:
        return {"cued": self.cued, "heading": self.heading(physics)}

    def evaluate(self, physics: ArmPhysics, t: float, contacts: dict[str, bool]) -> Evaluation:
        tcp = physics.data.site_xpos[physics.tcp]
        dists = np.linalg.norm(self.targets - tcp, axis=1)
        if t < self.go_time:
            away = float(np.linalg.norm(tcp - self.home_tcp))
            if away > self.cfg.home_radius:
                return Evaluation(False, True, float(dists[self.cued]), "left home during the delay")
            return Evaluation(False, False, float(dists[self.cued]))
        near = dists <= self.cfg.goal_tolerance
        if np.any(near & (np.arange(len(dists)) != self.cued)):
            return Evaluation(False, True, float(dists[self.cued]), "reached a target that was not cued")
        return Evaluation(bool(near[self.cued]), False, float(dists[self.cued]))


class DelayedReachEnv(ArmEnv):
    task_class = DelayedReachTask
    task_name = "delayed_reach"
