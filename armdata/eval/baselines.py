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

Registered today: `expert`. The issue's `pid`, `fuzzy` and `qlearning` baselines plug in here when they exist.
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
