"""The environment's configuration: one dataclass tree, shared by recipes, commands and saved configs.

Parsed by draccus (as LeRobot does): a recipe's `env:` block and `--env.<field>=value` on the command line are two
spellings of the same `EnvConfig`. The task is a draccus choice: `task: {type: grasp, ...}` /
`--env.task.type=grasp`. Every value is checked in `__post_init__`, so a bad recipe fails before any simulation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import draccus

from armdata.actions import ActionConfig
from armdata.constants import TASKS
from armdata.errors import check, check_choice


@dataclass
class SimConfig:
    arm: str = "spherical_wrist"  # "spherical_wrist" (alpha4 = 90 deg, default) | "paper" (Table 2 exactly)
    physics_dt: float = 0.002  # s; implicitfast integrator
    control_hz: float = 10.0  # control rate = dataset fps
    obstacle_margin: float = 0.0  # m added to obstacle radii in the collision model (0 = as drawn)

    def __post_init__(self):
        check_choice("sim.arm", self.arm, ("spherical_wrist", "paper"))
        check(0.0002 <= self.physics_dt <= 0.01, "sim.physics_dt", self.physics_dt, "0.0002 <= physics_dt <= 0.01 s")
        check(1 <= self.control_hz <= 100, "sim.control_hz", self.control_hz, "1 <= control_hz <= 100 Hz")
        substeps = 1.0 / (self.control_hz * self.physics_dt)
        check(abs(substeps - round(substeps)) < 1e-6, "sim.control_hz", self.control_hz,
              f"a rate whose period is a whole number of physics steps ({self.physics_dt} s)")
        check(float(self.control_hz).is_integer(), "sim.control_hz", self.control_hz,
              "an integer rate (it becomes the dataset's fps)")

    @property
    def substeps(self) -> int:
        return round(1.0 / (self.control_hz * self.physics_dt))


@dataclass
class SensorConfig:
    """Simulated sensor imperfections (paper 3.1.1). All zero = clean readings (the default, for online RL)."""

    noise_std: float = 0.0  # Gaussian noise, as a fraction of each channel's typical scale
    dropout_prob: float = 0.0  # probability that a reading is dropped (NaN), per channel and frame
    dropout_burst: int = 1  # mean length of a run of dropped readings (frames)
    spike_prob: float = 0.0  # probability of a spike, per channel and frame
    spike_scale: float = 8.0  # spike amplitude, in channel scales
    dead_channels: list[str] = field(default_factory=list)  # channel-name prefixes that read mostly NaN

    def __post_init__(self):
        check(0 <= self.noise_std <= 1, "sensors.noise_std", self.noise_std, "0 <= noise_std <= 1")
        check(0 <= self.dropout_prob < 1, "sensors.dropout_prob", self.dropout_prob, "0 <= dropout_prob < 1")
        check(isinstance(self.dropout_burst, int) and self.dropout_burst >= 1, "sensors.dropout_burst",
              self.dropout_burst, "an integer >= 1")
        check(0 <= self.spike_prob < 1, "sensors.spike_prob", self.spike_prob, "0 <= spike_prob < 1")
        check(self.spike_scale > 0, "sensors.spike_scale", self.spike_scale, "> 0")

    @property
    def clean(self) -> bool:
        return (self.noise_std == 0 and self.dropout_prob == 0 and self.spike_prob == 0
                and not self.dead_channels)


@dataclass
class RewardConfig:
    """Paper 3.3.3."""

    success: float = 10.0
    progress: float = 1.0  # paid each time the task distance improves on its best by `progress_step`
    progress_step: float = 0.02  # m
    failure: float = -5.0
    collision: float = -2.0  # collision or unexpected action (a command past a joint limit)
    time_penalty: float = -1.0  # per step past the task's time threshold


@dataclass
class TaskConfig(draccus.ChoiceRegistry):
    """Base of the four tasks; `type` picks one (see `TASKS`)."""

    max_seconds: float = 15.0  # episode time limit (truncation)
    time_threshold_s: float = 10.0  # after this, each step costs `rewards.time_penalty`
    # fields derived from others when 0 (name -> the fields it follows); see `rederived_env_block`
    DERIVED: ClassVar[dict[str, tuple[str, ...]]] = {}

    @property
    def name(self) -> str:
        return self.get_choice_name(type(self))

    def __post_init__(self):
        check(self.max_seconds > 0, "task.max_seconds", self.max_seconds, "> 0")
        check(self.time_threshold_s > 0, "task.time_threshold_s", self.time_threshold_s, "> 0")


@TaskConfig.register_subclass("grasp")
@dataclass
class GraspConfig(TaskConfig):
    max_seconds: float = 12.0
    time_threshold_s: float = 9.0
    lift_height: float = 0.10  # m the object must rise above its resting height
    object_size: float = 0.04  # m, edge of the cube
    object_x: tuple[float, float] = (0.40, 0.70)  # m, sampling range of the object's position on the table
    object_y: tuple[float, float] = (-0.30, 0.30)

    def __post_init__(self):
        super().__post_init__()
        check(0.01 <= self.lift_height <= 0.3, "task.lift_height", self.lift_height, "0.01 <= lift_height <= 0.3 m")
        check(0.02 <= self.object_size <= 0.06, "task.object_size", self.object_size,
              "0.02 <= object_size <= 0.06 m (the gripper opens 8 cm)")
        _check_range("task.object_x", self.object_x, 0.2, 0.9)
        _check_range("task.object_y", self.object_y, -0.6, 0.6)


@TaskConfig.register_subclass("path_planning")
@dataclass
class PathPlanningConfig(TaskConfig):
    max_seconds: float = 15.0
    time_threshold_s: float = 10.0
    n_obstacles: tuple[int, int] = (3, 5)  # inclusive range of static obstacles per episode
    obstacle_radius: tuple[float, float] = (0.05, 0.09)  # m
    goal_tolerance: float = 0.03  # m between TCP and goal

    def __post_init__(self):
        super().__post_init__()
        _check_int_range("task.n_obstacles", self.n_obstacles, 0, 8)
        _check_range("task.obstacle_radius", self.obstacle_radius, 0.02, 0.15)
        check(0.005 <= self.goal_tolerance <= 0.1, "task.goal_tolerance", self.goal_tolerance, "0.005..0.1 m")


@TaskConfig.register_subclass("dynamic_obstacles")
@dataclass
class DynamicObstaclesConfig(TaskConfig):
    max_seconds: float = 15.0
    time_threshold_s: float = 10.0
    n_obstacles: tuple[int, int] = (2, 3)
    obstacle_radius: float = 0.06  # m
    speed: tuple[float, float] = (0.10, 0.30)  # m/s
    goal_tolerance: float = 0.03

    def __post_init__(self):
        super().__post_init__()
        _check_int_range("task.n_obstacles", self.n_obstacles, 1, 3)
        check(0.02 <= self.obstacle_radius <= 0.12, "task.obstacle_radius", self.obstacle_radius, "0.02..0.12 m")
        _check_range("task.speed", self.speed, 0.0, 1.0)
        check(0.005 <= self.goal_tolerance <= 0.1, "task.goal_tolerance", self.goal_tolerance, "0.005..0.1 m")


@TaskConfig.register_subclass("delayed_reach")
@dataclass
class DelayedReachConfig(TaskConfig):
    """Paper 4.4: a target is cued for `cue_seconds`, the arm waits `delay_s` at home, then reaches it."""

    delay_s: float = 30.0  # s of simulated time between the end of the cue and the go signal
    n_targets: int = 4
    cue_seconds: float = 1.0
    reach_seconds: float = 8.0  # time allowed for the reach after the delay
    home_radius: float = 0.05  # m: leaving this ball around the home TCP position during the delay fails
    goal_tolerance: float = 0.04
    max_seconds: float = 0.0  # derived: cue + delay + reach (0 = derive)
    time_threshold_s: float = 0.0  # derived: cue + delay + 0.75 reach (0 = derive)
    DERIVED: ClassVar[dict[str, tuple[str, ...]]] = {
        "max_seconds": ("delay_s", "cue_seconds", "reach_seconds"),
        "time_threshold_s": ("delay_s", "cue_seconds", "reach_seconds")}

    def __post_init__(self):
        check(isinstance(self.delay_s, int | float) and self.delay_s >= 0, "task.delay_s", self.delay_s,
              ">= 0 s (30, 60 and 90 are the paper's settings)")
        check(isinstance(self.n_targets, int) and 4 <= self.n_targets <= 8, "task.n_targets", self.n_targets,
              "an integer in 4..8")
        check(0.1 <= self.cue_seconds <= 5, "task.cue_seconds", self.cue_seconds, "0.1..5 s")
        check(2 <= self.reach_seconds <= 30, "task.reach_seconds", self.reach_seconds, "2..30 s")
        check(0.01 <= self.home_radius <= 0.2, "task.home_radius", self.home_radius, "0.01..0.2 m")
        if self.max_seconds == 0:
            self.max_seconds = self.cue_seconds + self.delay_s + self.reach_seconds
        if self.time_threshold_s == 0:
            self.time_threshold_s = self.cue_seconds + self.delay_s + 0.75 * self.reach_seconds
        super().__post_init__()


@dataclass
class EnvConfig:
    task: TaskConfig = field(default_factory=GraspConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    actions: ActionConfig = field(default_factory=ActionConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    rewards: RewardConfig = field(default_factory=RewardConfig)
    render_width: int = 128
    render_height: int = 128

    def __post_init__(self):
        check(isinstance(self.task, TaskConfig), "env.task", self.task, f"a task config with type in {TASKS}")
        for f_ in ("render_width", "render_height"):
            v = getattr(self, f_)
            check(isinstance(v, int) and 16 <= v <= 1024, f"env.{f_}", v, "an integer in 16..1024")

    @property
    def max_steps(self) -> int:
        return math.ceil(self.task.max_seconds * self.sim.control_hz)


def rederived_env_block(block: dict, overrides: list[str]) -> dict:
    """A recipe's `env` block (as saved, derived fields filled in) made ready for `--env.task.<field>=value`-style
    overrides (`--task.<field>` and `--env.task.<field>` both count): a derived field (`TaskConfig.DERIVED`, e.g.
    DelayedReach's max_seconds) whose inputs an override changes, and which no override sets itself, goes back to 0
    so that it is derived again: a policy trained at a 0 s delay and evaluated with --env.task.delay_s=90 gets the
    90 s episode's time limit, not the 9 s one saved with its data."""
    task = dict((block or {}).get("task") or {})
    kind = task.get("type")
    if kind not in TASKS:
        return block
    names = {o.split("=", 1)[0].rsplit(".", 1)[-1] for o in overrides
             if o.split("=", 1)[0].lstrip("-").removeprefix("env.").startswith("task.")}
    derived = TaskConfig.get_choice_class(kind).DERIVED
    changed = {f for f, inputs in derived.items() if f not in names and names & set(inputs)}
    if not changed:
        return block
    return {**block, "task": {**task, **{f: 0.0 for f in changed}}}


def task_config(name: str, **kwargs) -> TaskConfig:
    """The default config of task `name`, with `kwargs` overriding fields."""
    check_choice("task", name, TASKS)
    return TaskConfig.get_choice_class(name)(**kwargs)


def _check_range(name, r, lo, hi):
    check(len(r) == 2 and lo <= r[0] <= r[1] <= hi, name, r, f"[low, high] with {lo} <= low <= high <= {hi}")


def _check_int_range(name, r, lo, hi):
    check(len(r) == 2 and all(isinstance(x, int) for x in r) and lo <= r[0] <= r[1] <= hi, name, r,
          f"[low, high] integers with {lo} <= low <= high <= {hi}")
