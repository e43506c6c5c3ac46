"""Grasp: pick up a cube placed at a random pose on the table and lift it at least `lift_height`."""

from __future__ import annotations

import numpy as np

from armdata.config import GraspConfig
from armdata.envs.base import ArmEnv, Channel, Evaluation, Task, _channels
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec

_FELL = -0.05  # m: an object below this height has left the table


class GraspTask(Task):
    cfg: GraspConfig
    description = "grasp: pick up the cube and lift it 10 cm"

    def scene(self) -> SceneSpec:
        return SceneSpec(object_size=self.cfg.object_size)

    def channels(self) -> list[Channel]:
        # yaw enters as (cos 4psi, sin 4psi): a cube looks the same every 90 degrees
        return (_channels("object_pos", ("x", "y", "z"), 0.5, False)
                + [Channel("object_yaw.cos4", 1.0, False), Channel("object_yaw.sin4", 1.0, False)])

    def initialize_episode(self, physics: ArmPhysics, rng: np.random.Generator) -> None:
        c = self.cfg
        x, y = rng.uniform(*c.object_x), rng.uniform(*c.object_y)
        self.object_yaw = rng.uniform(-np.pi, np.pi)
        self.rest_z = c.object_size / 2
        a = physics.object_qpos
        physics.data.qpos[a: a + 3] = (x, y, self.rest_z)
        physics.data.qpos[a + 3: a + 7] = (np.cos(self.object_yaw / 2), 0, 0, np.sin(self.object_yaw / 2))
        physics.data.qvel[:] = 0

    def object_pose(self, physics: ArmPhysics) -> tuple[np.ndarray, float]:
        d = physics.data
        pos = d.xpos[physics.object_body].copy()
        R = d.xmat[physics.object_body].reshape(3, 3)
        return pos, float(np.arctan2(R[1, 0], R[0, 0]))

    def observe(self, physics: ArmPhysics, t: float) -> np.ndarray:
        pos, yaw = self.object_pose(physics)
        return np.concatenate([pos, [np.cos(4 * yaw), np.sin(4 * yaw)]])

    def evaluate(self, physics: ArmPhysics, t: float, contacts: dict[str, bool]) -> Evaluation:
        pos, _ = self.object_pose(physics)
        tcp = physics.data.site_xpos[physics.tcp]
        lift = pos[2] - self.rest_z
        success = lift >= self.cfg.lift_height and np.linalg.norm(tcp - pos) < 0.05
        failure = pos[2] < _FELL or np.hypot(pos[0], pos[1]) > 1.05
        distance = float(np.linalg.norm(tcp - pos) + max(0.0, self.cfg.lift_height - lift))
        return Evaluation(bool(success), bool(failure), distance, "object fell off the table" if failure else "")


class GraspEnv(ArmEnv):
    task_class = GraspTask
    task_name = "grasp"
