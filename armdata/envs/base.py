"""`ArmEnv`: the Gymnasium environment shared by the four tasks.

Each control step: decode the discrete command (armdata.actions) into a change of the joint position targets,
run `sim.substeps` physics steps of the position servos, read the sensors, score the task. Tasks (one module each)
supply the scene additions, episode initialisation, task observation channels and success/failure checks, in the
style of dm_control's `initialize_episode` / `get_observation` / `get_reward`.

Observation: a flat float32 vector of sensor channels (names in `sensor_names`): the TCP's position, linear and
angular velocity and acceleration (position sensor, gyroscope, accelerometer), joint positions and velocities,
gripper opening, the controller's joint targets and gripper command, then the task's channels (obstacles, object/target status, cue). Paper 3.3.1.
Reward: paper 3.3.3, each term reported in `info["reward_terms"]` (names `REWARD_TERM_NAMES`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from armdata.actions import CommandCodec
from armdata.config import EnvConfig, TaskConfig
from armdata.constants import REWARD_TERM_NAMES
from armdata.sensors import SensorModel
from armdata.sim.physics import ArmPhysics
from armdata.sim.scene import SceneSpec

_XYZ = ("x", "y", "z")


@dataclass
class Channel:
    name: str
    scale: float  # typical magnitude, for noise and spikes
    noisy: bool  # a physical sensor (corrupted per SensorConfig) or exact task information


def _channels(prefix: str, parts, scale: float, noisy: bool) -> list[Channel]:
    return [Channel(f"{prefix}.{p}", scale, noisy) for p in parts]


ARM_CHANNELS = (
    _channels("tcp_pos", _XYZ, 0.5, True)
    + _channels("tcp_linvel", _XYZ, 0.5, True)
    + _channels("tcp_angvel", _XYZ, 1.0, True)
    + _channels("tcp_acc", _XYZ, 2.0, True)
    + _channels("joint_pos", [f"j{i + 1}" for i in range(6)], 1.0, True)
    + _channels("joint_vel", [f"j{i + 1}" for i in range(6)], 1.0, True)
    + [Channel("gripper.opening", 0.04, True)]
    # the controller's own state, exact: the servo targets the commands integrate into, and the gripper command.
    # A policy needs them because the next command depends on the target, not only on where the servos lag to.
    + _channels("joint_cmd", [f"j{i + 1}" for i in range(6)], 1.0, False)
    + [Channel("gripper.cmd", 1.0, False)]
)


@dataclass
class Evaluation:
    success: bool
    failure: bool
    distance: float  # task progress measure (m); the progress reward pays for new bests
    reason: str = ""


class Task(abc.ABC):
    """What one task adds to the arm: scene, randomisation, channels, checks. Holds the episode's privileged state."""

    description: str = ""
    moving_obstacles = False  # True: `before_substep` moves mocap bodies, so physics is stepped one step at a time
    check_contacts_every_substep = False

    def __init__(self, cfg: TaskConfig, env_cfg: EnvConfig):
        self.cfg = cfg
        self.env_cfg = env_cfg

    @abc.abstractmethod
    def scene(self) -> SceneSpec: ...

    @abc.abstractmethod
    def channels(self) -> list[Channel]: ...

    @abc.abstractmethod
    def initialize_episode(self, physics: ArmPhysics, rng: np.random.Generator) -> None:
        """Randomise the episode. Called with the arm at home; may move it (and must leave it collision-free)."""

    @abc.abstractmethod
    def observe(self, physics: ArmPhysics, t: float) -> np.ndarray: ...

    @abc.abstractmethod
    def evaluate(self, physics: ArmPhysics, t: float, contacts: dict[str, bool]) -> Evaluation: ...

    def before_substep(self, physics: ArmPhysics, t: float) -> None:  # noqa: B027 - optional hook
        pass

    def before_render(self, physics: ArmPhysics, t: float) -> None:  # noqa: B027 - optional hook
        pass

    def outcome(self, physics: ArmPhysics, t: float) -> dict:
        """Task-specific facts about the episode so far, reported as `info["task"]` every step (and kept by the
        evaluation loop from the last step), e.g. which target a reach is heading for. {} = none."""
        return {}


class ArmEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    task_class: type[Task]
    task_name: str

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None,
                 camera: str = "front"):
        from armdata.config import task_config

        config = config or EnvConfig(task=task_config(self.task_name))
        if config.task.name != self.task_name:
            raise ValueError(f"{type(self).__name__} runs task {self.task_name!r}, got config for "
                             f"{config.task.name!r}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode={render_mode!r} is invalid: choose None or 'rgb_array'")
        self.config = config
        self.render_mode = render_mode
        self.camera = camera
        self.metadata = {**self.metadata, "render_fps": int(config.sim.control_hz)}
        self.task = self.task_class(config.task, config)
        spec = self.task.scene()
        spec = SceneSpec(**{**spec.__dict__, "obstacle_margin": config.sim.obstacle_margin})
        self.physics = ArmPhysics(config.sim.arm, config.sim.physics_dt, spec)
        self.codec = CommandCodec(config.actions, n_joints=6)
        chans = ARM_CHANNELS + self.task.channels()
        self.sensor_names = [c.name for c in chans]
        self.sensors = SensorModel(config.sensors, self.sensor_names, np.array([c.scale for c in chans]),
                                   np.array([c.noisy for c in chans]))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (len(chans),), np.float32)
        self.action_space = gym.spaces.MultiDiscrete(self.codec.nvec)
        self.dt = 1.0 / config.sim.control_hz
        self.max_steps = config.max_steps
        self._sensordata = {n: self.physics.model.sensor(n).adr[0] for n in
                            ("tcp_pos", "tcp_linvel", "tcp_angvel", "tcp_linacc")}
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.command = np.zeros(6)  # integrated joint position targets (rad)
        self.gripper_closed = False
        self.step_count = 0
        self._best_distance = np.inf

    # --- Gymnasium API ------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        p = self.physics
        p.reset_home()
        self.task.initialize_episode(p, self.np_random)
        mujoco.mj_forward(p.model, p.data)
        self.command = p.q
        self.gripper_closed = False
        p.data.ctrl[:6] = self.command
        p.data.ctrl[6] = p.finger_open
        self.sensors.reset(int(self.np_random.integers(2**63)))
        self.step_count = 0
        self._best_distance = self.task.evaluate(p, 0.0, p.contacts()).distance
        return self._observe(), {"is_success": False, "joint_target": self.joint_target}

    def step(self, action):
        p, cfg = self.physics, self.config
        delta, grip = self.codec.decode(np.asarray(action))
        target = self.command + delta
        clipped = np.clip(target, p.joint_low, p.joint_high)
        unexpected = bool(np.any(clipped != target))
        self.command = clipped
        self.gripper_closed = grip
        p.data.ctrl[:6] = self.command
        p.data.ctrl[6] = 0.0 if grip else p.finger_open

        t0 = self.step_count * self.dt
        contacts = {"obstacle": False, "world": False, "self": False, "object": False}
        n = cfg.sim.substeps
        if self.task.moving_obstacles or self.task.check_contacts_every_substep:
            for k in range(n):
                self.task.before_substep(p, t0 + k * cfg.sim.physics_dt)
                mujoco.mj_step(p.model, p.data)
                for key, v in p.contacts().items():
                    contacts[key] |= v
        else:
            mujoco.mj_step(p.model, p.data, nstep=n)
            contacts = p.contacts()
        self.step_count += 1
        t = self.step_count * self.dt

        ev = self.task.evaluate(p, t, contacts)
        r = cfg.rewards
        terms = np.zeros(len(REWARD_TERM_NAMES), dtype=np.float32)
        if ev.success:
            terms[0] = r.success
        if ev.distance < self._best_distance - r.progress_step:
            steps = np.floor((self._best_distance - ev.distance) / r.progress_step)
            terms[1] = r.progress * steps
            self._best_distance -= steps * r.progress_step
        if ev.failure:
            terms[2] = r.failure
        if unexpected or contacts["world"] or contacts["self"] or contacts["obstacle"]:
            terms[3] = r.collision
        if t > cfg.task.time_threshold_s:
            terms[4] = r.time_penalty
        terminated = ev.success or ev.failure
        truncated = (not terminated) and self.step_count >= self.max_steps
        info = {"is_success": ev.success, "failure": ev.failure, "reason": ev.reason,
                "reward_terms": dict(zip(REWARD_TERM_NAMES, terms.tolist())), "reward_terms_vec": terms,
                "contacts": contacts, "unexpected_action": unexpected, "distance": ev.distance,
                "joint_target": self.joint_target, "task": self.task.outcome(self.physics, t)}
        return self._observe(), float(terms.sum()), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return self.render_camera(self.camera, self.config.render_width, self.config.render_height)

    def close(self):
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # --- helpers ------------------------------------------------------------------------------------------------
    @property
    def time(self) -> float:
        return self.step_count * self.dt

    @property
    def joint_target(self) -> np.ndarray:
        """(7,) float32: the servo targets (rad) and the gripper command (0 open, 1 closed)."""
        return np.concatenate([self.command, [float(self.gripper_closed)]]).astype(np.float32)

    def render_camera(self, camera: str, width: int, height: int) -> np.ndarray:
        key = (width, height)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.physics.model, height=height, width=width)
        r = self._renderers[key]
        self.task.before_render(self.physics, self.time)
        r.update_scene(self.physics.data, camera=camera)
        r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        return r.render().copy()

    def clean_observation(self) -> np.ndarray:
        p = self.physics
        sd = p.data.sensordata
        a = self._sensordata
        parts = [sd[a["tcp_pos"]: a["tcp_pos"] + 3], sd[a["tcp_linvel"]: a["tcp_linvel"] + 3],
                 sd[a["tcp_angvel"]: a["tcp_angvel"] + 3], sd[a["tcp_linacc"]: a["tcp_linacc"] + 3],
                 p.data.qpos[p.qpos_idx], p.data.qvel[p.dof_idx],
                 [2.0 * p.data.qpos[p.finger_qpos]], self.command, [float(self.gripper_closed)],
                 self.task.observe(p, self.time)]
        return np.concatenate(parts)

    def _observe(self) -> np.ndarray:
        # SensorModel returns a fresh array: observations never alias simulator buffers
        return self.sensors(self.clean_observation())
