"""Baselines `armdata eval NAME` knows by name: controllers that need no policy folder.

    BASELINES["expert"].factory(env) -> Controller       # what `armdata eval expert --task grasp` drives with
    register_baseline(Baseline("pid", PIDController, sees="...", seeds="..."))   # how a new one plugs in

Each entry's `factory` is called once per worker process with that process's environment (a module-level class or
function, so that it pickles by reference into `evaluate(..., workers=N)`'s spawned workers); `sees` says what the
controller reads, `seeds` how the seeds it is evaluated on stay apart from any it was tuned or trained on.

Evaluation seeds for a baseline start at `HELD_OUT_SEED` (1,000,000) and skip every seed recorded by the
policy folders under `pretrained/` and the datasets under `datasets/` (`armdata.eval.seeds.known_training_seeds`):
dataset seeds are 32-bit hashes (`armdata.rollout.episode_seed`), so a few do fall in that range. A baseline that
is tuned or trained (the coming PID gains, fuzzy rule base, tabular Q-table) must do so on seeds below
`HELD_OUT_SEED`, and say so in its `seeds`.

Registered: `expert`, and from armdata/baselines/ `qlearning`, `pid`, `fuzzy`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from armdata.errors import ConfigError
from armdata.eval.controller import Controller
from armdata.eval.expert import ExpertController


@dataclass(frozen=True)
class Baseline:
    """A named controller factory and what it sees."""

    name: str
    factory: Callable[..., Controller]  # env -> Controller; module-level (it pickles into worker processes)
    sees: str  # what the controller reads: the observation's channels, or privileged simulator state
    seeds: str  # how its evaluation seeds are held out from any it was tuned or trained on
    summary: str = ""  # one line for `armdata eval --help`


BASELINES: dict[str, Baseline] = {}


def register_baseline(baseline: Baseline) -> Baseline:
    """Add `baseline` to `BASELINES` (ValueError for a name already taken)."""
    if baseline.name in BASELINES:
        raise ValueError(f"baseline {baseline.name!r} is already registered (by {BASELINES[baseline.name].factory!r})")
    BASELINES[baseline.name] = baseline
    return baseline


def get_baseline(name: str) -> Baseline:
    """The baseline registered as `name`; ConfigError naming the registered ones otherwise."""
    if name not in BASELINES:
        raise ConfigError(f"baseline {name!r} is not registered: choose one of {', '.join(map(repr, BASELINES))}")
    return BASELINES[name]


register_baseline(Baseline(
    name="expert",
    factory=ExpertController,
    sees="privileged simulator state: the task's scripted expert reads the episode's scene (env.task: object pose, "
         "obstacles, goal, cued target) and plans at reset; it reads no sensor channel and no camera",
    seeds="nothing is tuned on seeds: the expert is scripted; evaluated from HELD_OUT_SEED on, skipping every seed "
          "recorded in pretrained/ and datasets/",
    summary="the task's scripted expert (privileged: reads the simulator's scene)",
))

from armdata.baselines import qlearning as _qlearning  # noqa: E402

register_baseline(Baseline(
    name="qlearning", factory=_qlearning.QLearningController, sees=_qlearning.SEES, seeds=_qlearning.SEEDS,
    summary="classic tabular Q-learning (armdata/baselines/qlearning.py; pretrained/baselines/qlearning_<task>.npz)",
))


def _pid(env) -> Controller:  # (imported here: `armdata eval --help` need not load the baselines' libraries)
    from armdata.baselines.pid import PIDController

    return PIDController(env)


def _fuzzy(env) -> Controller:
    from armdata.baselines.fuzzy import FuzzyController

    return FuzzyController(env)


_CLASSIC_SEES = (
    "the observation's raw sensor vector only, noise, spikes and dropped readings included (a NaN or a spike holds "
    "the channel's last valid value): the joint encoders (joint_pos) and the exact command targets (joint_cmd) "
    "for the arm's state, and the task's channels for its goal (grasp: object_pos, object_yaw; path_planning: "
    "goal_pos and the obstacle spheres; dynamic_obstacles: goal_pos and the obstacles' positions and velocities; "
    "delayed_reach: the targets, the cue, which it latches while it is shown during the first second - its own "
    "state, like a PID setpoint - and go); plus the robot's own kinematic model (the bare arm of env.sim.arm, "
    "for IK and clearance) and the task's public config (lift height, goal tolerance, obstacle radius). No "
    "simulator state (env.unwrapped.physics/task/data), no camera")
register_baseline(Baseline(
    name="pid",
    factory=_pid,
    sees=_CLASSIC_SEES + ". " + "Route: grasp above-cube -> descend -> close -> lift; path_planning straight or via "
         "points over/beside the observed spheres, picked with the own model; straight for the others",
    seeds="gains (kp, ki, kd, the joint low-pass, the reference lead, the via margins, the wait rule) tuned by a "
          "small grid on seeds 0..29, below HELD_OUT_SEED (docs/experiments/baselines.md); evaluated from "
          "HELD_OUT_SEED on, skipping every seed recorded in pretrained/ and datasets/",
    summary="joint-space PID (simple-pid) tracking IK targets along straight Cartesian segments through the "
            "task's waypoints",
))
register_baseline(Baseline(
    name="fuzzy",
    factory=_fuzzy,
    sees=_CLASSIC_SEES + ". Inputs: distance to the waypoint (the pid's route) and the arm's clearance from "
         "the nearest obstacle (path_planning spheres; dynamic_obstacles spheres predicted ahead from their "
         "velocities; delayed_reach the targets not cued)",
    seeds="membership-function scales (step, distance, clearance, repulsion, prediction horizon) tuned by a small "
          "grid on seeds 0..29, below HELD_OUT_SEED (docs/experiments/baselines.md); evaluated from HELD_OUT_SEED "
          "on, skipping every seed recorded in pretrained/ and datasets/",
    summary="Mamdani fuzzy controller (scikit-fuzzy): distance and obstacle clearance -> IK step and repulsion",
))
