"""`ArmdataLeRobotEnv`: one armdata task (armdata.envs) as the Gymnasium env lerobot-eval steps.

Observation (a dict; lerobot's `preprocess_observation` names the policy's keys):

  sensors           (D_raw,) float32   raw readings, NaN = dropped      -> observation.sensors (a Transformer-XL
                                                                           folder cleans them itself)
  agent_pos         (D_robot,) float32 the robot's channels, cleaned     -> observation.state
  environment_state (D_task,) float32  the task's channels, cleaned      -> observation.environment_state
  pixels/<camera>   (h, w, 3) uint8    each camera the policy sees       -> observation.images.<camera>
  episode_step      (1,) float32       the step within the episode       -> observation.episode_step

The two cleaned parts exist when the env has cleaning statistics (those of the policy's training dataset): the
dataset's `observation.state` / `observation.environment_state` exactly, causally (`armdata.cleaning.OnlineCleaner`).

Action (one row of lerobot-eval's (n_envs, 7) array): integer bins (a discrete policy: the paper's command,
`command.bins`) go to the env as they are; floats are joint targets in rad and the gripper (a stock continuous
policy trained on `action`), quantised to the command that moves the env's integrated target towards them, as the
scripted experts track their plans (`CommandCodec.encode_tracking`), the gripper closed above 0.5.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from armdata.cleaning import CleaningStats, OnlineCleaner
from armdata.config import EnvConfig
from armdata.envs import make_env


class ArmdataLeRobotEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: EnvConfig, cleaning: dict | None = None, n_robot: int = 0,
                 cameras: dict[str, tuple[int, int]] | None = None, render_mode: str | None = "rgb_array"):
        """`cleaning`: CleaningStats.to_dict() for the cleaned parts (None: raw sensors only); `n_robot`: how many
        of its kept channels are the robot's; `cameras`: camera -> (height, width) of the frames to send."""
        self.env = make_env(config, render_mode=render_mode)
        self.render_mode = render_mode
        self.config = config
        self.codec = self.env.codec
        self.task = config.task.name  # lerobot reads `task_description`, then `task`
        self.task_description = self.env.task.description
        self._max_episode_steps = config.max_steps  # lerobot-eval's rollout length
        self.metadata = {**self.metadata, "render_fps": int(config.sim.control_hz)}
        self.cameras = dict(cameras or {})
        self.cleaner = OnlineCleaner(CleaningStats.from_dict(cleaning)) if cleaning else None
        self.n_robot = int(n_robot)
        n_raw = len(self.env.sensor_names)
        spaces = {"sensors": gym.spaces.Box(-np.inf, np.inf, (n_raw,), np.float32),
                  "episode_step": gym.spaces.Box(0, np.inf, (1,), np.float32)}
        if self.cleaner is not None:
            n_kept = len(self.cleaner.stats.names_out)
            if self.n_robot:
                spaces["agent_pos"] = gym.spaces.Box(0.0, 1.0, (self.n_robot,), np.float32)
            if n_kept > self.n_robot:
                spaces["environment_state"] = gym.spaces.Box(0.0, 1.0, (n_kept - self.n_robot,), np.float32)
        if self.cameras:
            spaces["pixels"] = gym.spaces.Dict({c: gym.spaces.Box(0, 255, (h, w, 3), np.uint8)
                                                for c, (h, w) in self.cameras.items()})
        self.observation_space = gym.spaces.Dict(spaces)
        n_act = len(self.codec.nvec)
        self.action_space = gym.spaces.Box(-np.inf, np.inf, (n_act,), np.float32)  # bins or joint targets
        self._step = 0

    def _observation(self, raw: np.ndarray) -> dict:
        obs = {"sensors": np.asarray(raw, np.float32), "episode_step": np.array([self._step], np.float32)}
        if self.cleaner is not None:
            state = self.cleaner(raw)
            if "agent_pos" in self.observation_space.spaces:
                obs["agent_pos"] = state[:self.n_robot]
            if "environment_state" in self.observation_space.spaces:
                obs["environment_state"] = state[self.n_robot:]
        if self.cameras:
            obs["pixels"] = {c: self.env.render_camera(c, w, h) for c, (h, w) in self.cameras.items()}
        return obs

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        raw, info = self.env.reset(seed=seed)
        if self.cleaner is not None:
            self.cleaner.reset()
        self._step = 0
        return self._observation(raw), info

    def command(self, action) -> np.ndarray:
        """The discrete command (A,) int64 for one action: bins as they are, joint targets quantised."""
        a = np.asarray(action)
        n = len(self.codec.nvec)
        if a.shape != (n,):
            raise ValueError(f"action of shape {a.shape} is invalid for task {self.task!r}: allowed ({n},), the "
                             f"{n - 1} joints' bins or targets (rad) and the gripper")
        if np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.bool_):
            return a.astype(np.int64)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {a.tolist()} is invalid: joint targets must be finite")
        return self.codec.encode_tracking(a[:-1].astype(np.float64), self.env.command, bool(a[-1] > 0.5))

    def step(self, action):
        raw, reward, terminated, truncated, info = self.env.step(self.command(action))
        self._step += 1
        info = {k: v for k, v in info.items() if k in ("is_success", "failure", "reason", "distance",
                                                       "joint_target", "unexpected_action")}
        return self._observation(raw), reward, terminated, truncated, info

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()
