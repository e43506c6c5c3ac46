"""PathPlanning: move the TCP from a random start to a random goal through static obstacles, without collision."""

from __future__ import annotations

import mujoco
import numpy as np

from armdata.config import PathPlanningConfig
from armdata.envs.base import ArmEnv, Channel, Evaluation, Task, _channels
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import PARK, SceneSpec

# Workspace where starts, goals and obstacles are drawn (m): in front of the arm, above the table.
WORK_X, WORK_Y, WORK_Z = (0.30, 0.75), (-0.45, 0.45), (0.10, 0.45)


def sample_tcp_config(physics: ArmPhysics, rng: np.random.Generator, data: mujoco.MjData, obstacles: bool,
                      max_tries: int = 2000) -> np.ndarray:
    """A random collision-free arm configuration whose TCP lies in the workspace box, gripper roughly down."""
    lo, hi = physics.joint_low, physics.joint_high
    home = physics.home_q
    for _ in range(max_tries):
        q = np.clip(home + rng.normal(0.0, [0.9, 0.5, 0.6, 0.8, 0.6, 1.5]), lo, hi)
        if physics.config_collides(q, data, obstacles=obstacles):
            continue
        p = data.site_xpos[physics.tcp]
        if WORK_X[0] <= p[0] <= WORK_X[1] and WORK_Y[0] <= p[1] <= WORK_Y[1] and WORK_Z[0] <= p[2] <= WORK_Z[1]:
            return q
    raise RuntimeError("could not sample a collision-free configuration in the workspace")


class ObstacleTask(Task):
    """Shared by PathPlanning and DynamicObstacles: a goal marker, obstacle spheres, collision = failure."""

    def channels(self) -> list[Channel]:
        return _channels("goal_pos", ("x", "y", "z"), 0.5, False) + self.obstacle_channels()

    def obstacle_channels(self) -> list[Channel]:
        raise NotImplementedError

    def set_goal_marker(self, physics: ArmPhysics) -> None:
        physics.data.mocap_pos[physics.target_mocap[0]] = self.goal

    def evaluate(self, physics: ArmPhysics, t: float, contacts: dict[str, bool]) -> Evaluation:
        dist = float(np.linalg.norm(physics.data.site_xpos[physics.tcp] - self.goal))
        if contacts["obstacle"]:
            return Evaluation(False, True, dist, "collision with an obstacle")
        return Evaluation(dist <= self.cfg.goal_tolerance, False, dist)


class PathPlanningTask(ObstacleTask):
    cfg: PathPlanningConfig
    description = "path_planning: move the gripper to the green goal without touching the obstacles"
    check_contacts_every_substep = True

    def scene(self) -> SceneSpec:
        return SceneSpec(n_obstacles=self.cfg.n_obstacles[1], obstacle_radius=1.0, n_targets=1)

    def channels(self) -> list[Channel]:
        # where the TCP started (exact, fixed for the episode): the detours a planner draws beside the start-goal
        # line are then a function of the current observation alone, for a policy with or without memory
        return super().channels() + _channels("start_pos", ("x", "y", "z"), 0.5, False)

    def obstacle_channels(self) -> list[Channel]:
        out = []
        for k in range(self.cfg.n_obstacles[1]):
            out += _channels(f"obstacle{k}", ("x", "y", "z", "r"), 0.5, False)
        return out

    def initialize_episode(self, physics: ArmPhysics, rng: np.random.Generator) -> None:
        c = self.cfg
        m, d = physics.model, physics.data
        scratch = mujoco.MjData(m)
        n = int(rng.integers(c.n_obstacles[0], c.n_obstacles[1] + 1))
        for _ in range(200):
            start = sample_tcp_config(physics, rng, scratch, obstacles=False)
            goal_q = sample_tcp_config(physics, rng, scratch, obstacles=False)
            scratch.qpos[physics.qpos_idx] = start
            mujoco.mj_kinematics(m, scratch)
            p_start = scratch.site_xpos[physics.tcp].copy()
            scratch.qpos[physics.qpos_idx] = goal_q
            mujoco.mj_kinematics(m, scratch)
            p_goal = scratch.site_xpos[physics.tcp].copy()
            if np.linalg.norm(p_goal - p_start) < 0.25:
                continue
            # obstacles near the straight line between start and goal, so that the direct path is blocked
            centres, radii = [], []
            for _k in range(n):
                s = rng.uniform(0.25, 0.75)
                ctr = p_start + s * (p_goal - p_start) + rng.normal(0, 0.08, 3)
                ctr[2] = max(ctr[2], 0.08)
                centres.append(ctr)
                radii.append(rng.uniform(*c.obstacle_radius))
            # slots in the order the obstacles come along the way: the observation's obstacle k means the same
            # thing in every episode (a policy need not learn to be invariant to their order)
            order = np.argsort([float(np.dot(c_ - p_start, p_goal - p_start)) for c_ in centres], kind="stable")
            centres, radii = [centres[k] for k in order], [radii[k] for k in order]
            self._place(physics, centres, radii)
            scratch.mocap_pos[:] = d.mocap_pos  # the collision checks below must see the obstacles just placed
            if not (physics.config_collides(start, scratch) or physics.config_collides(goal_q, scratch)
                    or self._tcp_clear(p_goal, centres, radii) is False
                    or not self._arm_clear(physics, scratch, start, len(centres))
                    or not self._arm_clear(physics, scratch, goal_q, len(centres))
                    or not self._shoulder_clear(physics, scratch, start[0], goal_q[0], len(centres))):
                break
        else:
            raise RuntimeError("could not place obstacles leaving start and goal free")
        self.goal = p_goal
        self.start_pos = p_start
        self.goal_q = goal_q
        self.start_q = start
        self.obstacles = np.array(centres), np.array(radii)
        d.qpos[physics.qpos_idx] = start
        self.set_goal_marker(physics)

    @staticmethod
    def _tcp_clear(p, centres, radii, margin=0.05) -> bool:
        return all(np.linalg.norm(p - c) > r + margin for c, r in zip(centres, radii))

    @staticmethod
    def _arm_clear(physics: ArmPhysics, data: mujoco.MjData, q: np.ndarray, n: int, margin: float = 0.005) -> bool:
        """Whether configuration q keeps `margin` from the first n obstacles (placed in `data`): a start that
        grazes an obstacle is touched as soon as the servos move."""
        data.qpos[physics.qpos_idx] = q
        data.qpos[physics.finger_qpos: physics.finger_qpos + 2] = physics.finger_open
        mujoco.mj_kinematics(physics.model, data)
        return all(mujoco.mj_geomDistance(physics.model, data, int(g), int(o), margin, None) >= margin
                   for g in np.flatnonzero(physics.is_arm_geom) for o in physics.obstacle_geoms[:n])

    @staticmethod
    def _shoulder_clear(physics: ArmPhysics, data: mujoco.MjData, j1_start: float, j1_goal: float, n: int,
                        margin: float = 0.02) -> bool:
        """Whether the first n obstacles (placed in `data`) clear, by `margin`, what turns with joint 1 alone:
        link 1 and the joint-2 motor (a cylinder about joint 2's axis), at every joint-1 angle between start and
        goal. Joint 1 cannot wrap around and these geoms cannot dodge, so an obstacle there makes the goal
        unreachable."""
        m = physics.model
        link1 = m.body("link1").id
        fixed = [g for g in range(m.ngeom) if m.geom_bodyid[g] == link1] + [m.geom("motor2").id]
        q = physics.home_q.copy()
        for j1 in np.linspace(j1_start, j1_goal, int(np.ceil(abs(j1_goal - j1_start) / 0.02)) + 1):
            q[0] = j1
            data.qpos[physics.qpos_idx] = q
            mujoco.mj_kinematics(m, data)
            for g in fixed:
                for o in physics.obstacle_geoms[:n]:
                    if mujoco.mj_geomDistance(m, data, g, int(o), margin, None) < margin:
                        return False
        return True

    def _place(self, physics: ArmPhysics, centres, radii) -> None:
        m, d = physics.model, physics.data
        for k in range(len(physics.obstacle_mocap)):
            if k < len(centres):
                d.mocap_pos[physics.obstacle_mocap[k]] = centres[k]
                m.geom_size[physics.obstacle_geoms[k], 0] = radii[k] + self.env_cfg.sim.obstacle_margin
                m.geom_rbound[physics.obstacle_geoms[k]] = radii[k] + self.env_cfg.sim.obstacle_margin
            else:
                d.mocap_pos[physics.obstacle_mocap[k]] = PARK

    def observe(self, physics: ArmPhysics, t: float) -> np.ndarray:
        centres, radii = self.obstacles
        obs = np.zeros((self.cfg.n_obstacles[1], 4))
        obs[: len(radii), :3] = centres
        obs[: len(radii), 3] = radii
        return np.concatenate([self.goal, obs.ravel(), self.start_pos])


class PathPlanningEnv(ArmEnv):
    task_class = PathPlanningTask
    task_name = "path_planning"
