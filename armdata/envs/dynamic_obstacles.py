"""DynamicObstacles: reach a goal while 2-3 spheres sweep back and forth through the workspace.

Each obstacle moves along a straight segment at constant speed, reversing at the ends (a triangle wave), with a
random speed, direction and phase. The segments cross the line between the start and the goal, so the arm has to
time its motion. Trajectories are analytic (`obstacle_positions(t)`), which is what lets the expert plan in
space-time. Any contact with an obstacle fails the episode.
"""

from __future__ import annotations

import mujoco
import numpy as np

from armdata.config import DynamicObstaclesConfig
from armdata.envs.base import ArmEnv, Channel, _channels
from armdata.envs.path_planning import ObstacleTask, sample_tcp_config
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import PARK, SceneSpec


class DynamicObstaclesTask(ObstacleTask):
    cfg: DynamicObstaclesConfig
    description = "dynamic_obstacles: reach the green goal while avoiding the moving obstacles"
    moving_obstacles = True

    def scene(self) -> SceneSpec:
        return SceneSpec(n_obstacles=self.cfg.n_obstacles[1], obstacle_radius=self.cfg.obstacle_radius, n_targets=1)

    def obstacle_channels(self) -> list[Channel]:
        out = []
        for k in range(self.cfg.n_obstacles[1]):
            out += _channels(f"obstacle{k}", ("x", "y", "z", "vx", "vy", "vz"), 0.5, False)
        return out

    def initialize_episode(self, physics: ArmPhysics, rng: np.random.Generator) -> None:
        c = self.cfg
        m = physics.model
        scratch = mujoco.MjData(m)
        n = int(rng.integers(c.n_obstacles[0], c.n_obstacles[1] + 1))
        self.n_active = n
        for _ in range(500):
            start = sample_tcp_config(physics, rng, scratch, obstacles=False)
            goal_q = sample_tcp_config(physics, rng, scratch, obstacles=False)
            p_start, p_goal = self._tcp(physics, scratch, start), self._tcp(physics, scratch, goal_q)
            if np.linalg.norm(p_goal - p_start) < 0.25:
                continue
            a, b, speed, phase = [], [], [], []
            for _k in range(n):
                mid = p_start + rng.uniform(0.3, 0.7) * (p_goal - p_start) + rng.normal(0, 0.05, 3)
                direction = rng.normal(0, 1, 3)
                direction[2] *= 0.3  # sweeps are mostly horizontal
                direction /= np.linalg.norm(direction)
                half = rng.uniform(0.2, 0.35)
                a.append(mid - half * direction)
                b.append(mid + half * direction)
                speed.append(rng.uniform(*c.speed))
                phase.append(rng.uniform(0, 1))
            self.seg_a, self.seg_b = np.array(a), np.array(b)
            self.seg_a[:, 2] = np.maximum(self.seg_a[:, 2], 0.08)
            self.seg_b[:, 2] = np.maximum(self.seg_b[:, 2], 0.08)
            self.speed, self.phase = np.array(speed), np.array(phase)
            self.seg_len = np.linalg.norm(self.seg_b - self.seg_a, axis=1)
            # start and goal configurations must stay clear of the obstacles at all times
            if self._always_clear(physics, scratch, start) and self._always_clear(physics, scratch, goal_q):
                break
        else:
            raise RuntimeError("could not place moving obstacles leaving start and goal free")
        self.goal, self.goal_q, self.start_q = p_goal, goal_q, start
        physics.data.qpos[physics.qpos_idx] = start
        self.set_goal_marker(physics)
        self.before_substep(physics, 0.0)

    @staticmethod
    def _tcp(physics, data, q):
        data.qpos[physics.qpos_idx] = q
        mujoco.mj_kinematics(physics.model, data)
        return data.site_xpos[physics.tcp].copy()

    def _always_clear(self, physics, data, q, spacing: float = 0.01) -> bool:
        """Whether configuration q clears every obstacle at all times. Each period an obstacle visits its whole
        segment, so q must clear the segment: sampled every `spacing`, by more than spacing / 2 at each sample (a
        distance changes no faster than the point moves, so no graze between samples is missed)."""
        m = physics.model
        data.qpos[physics.qpos_idx] = q
        data.qpos[physics.finger_qpos: physics.finger_qpos + 2] = physics.finger_open
        data.mocap_pos[physics.obstacle_mocap] = PARK
        mujoco.mj_kinematics(m, data)
        arm = np.flatnonzero(physics.is_arm_geom)
        centres, reach = data.geom_xpos[arm], m.geom_rbound[arm]
        for k in range(self.n_active):
            mid, geom = physics.obstacle_mocap[k], int(physics.obstacle_geoms[k])
            a, ab = self.seg_a[k], self.seg_b[k] - self.seg_a[k]
            # only geoms whose bounding sphere comes near the segment can touch the obstacle on it
            u = np.clip((centres - a) @ ab / (ab @ ab), 0.0, 1.0)
            gap = np.linalg.norm(centres - a - u[:, None] * ab, axis=1) - reach - m.geom_size[geom, 0]
            near = [int(g) for g in arm[gap <= spacing]]
            if not near:
                continue
            for u in np.linspace(0.0, 1.0, int(np.ceil(self.seg_len[k] / spacing)) + 1):
                data.mocap_pos[mid] = a + u * ab
                mujoco.mj_kinematics(m, data)
                for g in near:
                    if mujoco.mj_geomDistance(m, data, g, geom, spacing, None) <= spacing / 2:
                        return False
        return True

    def obstacle_positions(self, t: float) -> np.ndarray:
        """(n_active, 3) obstacle centres at time t (s)."""
        period = 2 * self.seg_len / self.speed
        u = np.mod(t / period + self.phase, 1.0)
        tri = 1.0 - np.abs(2.0 * u - 1.0)  # 0 -> 1 -> 0 over a period
        return self.seg_a + tri[:, None] * (self.seg_b - self.seg_a)

    def obstacle_velocities(self, t: float) -> np.ndarray:
        period = 2 * self.seg_len / self.speed
        u = np.mod(t / period + self.phase, 1.0)
        sign = np.where(u < 0.5, 1.0, -1.0)
        return sign[:, None] * (self.seg_b - self.seg_a) / self.seg_len[:, None] * self.speed[:, None]

    def set_obstacles(self, physics: ArmPhysics, data: mujoco.MjData, t: float) -> None:
        pos = self.obstacle_positions(t)
        for k, mid in enumerate(physics.obstacle_mocap):
            data.mocap_pos[mid] = pos[k] if k < self.n_active else PARK

    def before_substep(self, physics: ArmPhysics, t: float) -> None:
        self.set_obstacles(physics, physics.data, t)

    def observe(self, physics: ArmPhysics, t: float) -> np.ndarray:
        obs = np.zeros((self.cfg.n_obstacles[1], 6))
        obs[: self.n_active, :3] = self.obstacle_positions(t)
        obs[: self.n_active, 3:] = self.obstacle_velocities(t)
        return np.concatenate([self.goal, obs.ravel()])


class DynamicObstaclesEnv(ArmEnv):
    task_class = DynamicObstaclesTask
    task_name = "dynamic_obstacles"
