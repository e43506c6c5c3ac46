"""The four tasks as Gymnasium environments (ids in `armdata.constants.GYM_IDS`).

    env = armdata.envs.make_env(EnvConfig(task=task_config("grasp")))
    env = gymnasium.make("armdata/Grasp-v0", config=...)   # after `import armdata.envs`
"""

from __future__ import annotations

import gymnasium as gym

from armdata.config import EnvConfig
from armdata.constants import GYM_IDS, TASKS
from armdata.envs.base import ArmEnv
from armdata.envs.delayed_reach import DelayedReachEnv
from armdata.envs.dynamic_obstacles import DynamicObstaclesEnv
from armdata.envs.grasp import GraspEnv
from armdata.envs.path_planning import PathPlanningEnv
from armdata.errors import check_choice

ENV_CLASSES: dict[str, type[ArmEnv]] = {
    "grasp": GraspEnv,
    "path_planning": PathPlanningEnv,
    "dynamic_obstacles": DynamicObstaclesEnv,
    "delayed_reach": DelayedReachEnv,
}

for _name in TASKS:
    if GYM_IDS[_name] not in gym.registry:
        gym.register(GYM_IDS[_name], entry_point=f"{ENV_CLASSES[_name].__module__}:{ENV_CLASSES[_name].__name__}")


def make_env(config: EnvConfig, render_mode: str | None = None, camera: str = "front") -> ArmEnv:
    """The environment for `config.task` (no Gymnasium wrappers: time limits are the env's own truncation)."""
    check_choice("task", config.task.name, TASKS)
    return ENV_CLASSES[config.task.name](config, render_mode=render_mode, camera=camera)


__all__ = ["ArmEnv", "ENV_CLASSES", "make_env"]
