"""LeRobot plugin: armdata's four MuJoCo arm tasks as `--env.type=armdata` (lerobot-eval, lerobot-train's eval).

LeRobot imports this package by its distribution name (`lerobot_env_armdata`) in every command that registers
third-party plugins. Importing it registers `ArmdataEnv` with lerobot's env registry and the Gymnasium ids
`gym_armdata/<task>` (one per task in armdata.constants.TASKS) that `ArmdataEnv.create_envs` makes.
"""

import gymnasium as gym

from armdata.constants import TASKS
from lerobot_env_armdata.configuration_armdata import GYM_PACKAGE, ArmdataEnv
from lerobot_env_armdata.env import ArmdataLeRobotEnv

for _task in TASKS:
    if f"{GYM_PACKAGE}/{_task}" not in gym.registry:
        gym.register(f"{GYM_PACKAGE}/{_task}", entry_point="lerobot_env_armdata.env:ArmdataLeRobotEnv")

__all__ = ["ArmdataEnv", "ArmdataLeRobotEnv"]
