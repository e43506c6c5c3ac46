"""The dataset layout (format `DATASET_FORMAT`): which feature holds what, LeRobot's conventions.

A stock LeRobot policy takes every `observation.*` feature as an input and `action` as its target, and normalises
them with the dataset's stats (MEAN_STD or MIN_MAX, in the input's dtype). So:

  observation.state              float32  the robot's own channels (`ROBOT_CHANNEL_GROUPS`), cleaned, in [0, 1]
  observation.environment_state  float32  the task's channels (object, obstacles, goal, targets, cue, go), likewise
  sensors.raw                    float32  the raw readings, NaN where one was dropped (outside `observation.`)
  action                         float32  the joint targets (rad) the recorded command reaches, gripper 0/1
  command.bins                   int64    the paper's discrete command (3.2.3) the Transformer-XL learns
  command.joint_target           float32  the servo targets after the executed command (differs from `action`
                                          only where the executed command was not the label: DART, DAgger)

`observation.state` + `observation.environment_state`, joined, are the cleaned state vector in channel order (the
envs list the robot's channels first): what a Transformer-XL reads. Channels constant in a dataset are exactly 0
after cleaning (min-max with span 0, live too), so MIN_MAX makes them -1; a joint target the expert never moves is
one exact float32 value, normalised to 0 (MEAN_STD) or -1 (MIN_MAX). In meta/stats.json the std of the two state
features is floored at `STATE_STD_FLOOR` (the per-episode stats keep the data's own): their values lie in [0, 1],
so every MEAN_STD z-score, in the dataset and live, is within +-1 / STATE_STD_FLOOR = 20, and a constant channel
is (0 - 0) / 0.05 = 0 rather than a division by eps (docs/datasets.md).

Datasets of format armdata/1 (everything in `observation.state`, raw sensors in `observation.sensors`, int64
`action`) are refused by the loaders with `OldLayoutError`; `armdata migrate ROOT` rewrites them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from armdata.constants import ARMDATA_META, DATASET_FORMAT, OBS_ENV_STATE, OBS_STATE, ROBOT_CHANNEL_GROUPS
from armdata.errors import ConfigError

# format armdata/1's keys, for `armdata migrate`
OLD_FORMAT = "armdata/1"
OLD_SENSORS = "observation.sensors"
OLD_ACTION = "action"  # int64 bins


# The smallest std meta/stats.json gives a cleaned state channel: values in [0, 1] stay within 20 stds of any mean
STATE_STD_FLOOR = 0.05


def floor_state_std(stats: dict) -> dict:
    """Aggregated stats (feature -> stat -> array) with the std of observation.state and
    observation.environment_state raised to at least STATE_STD_FLOOR (in place; returned)."""
    for key in (OBS_STATE, OBS_ENV_STATE):
        if key in stats:
            stats[key]["std"] = np.maximum(np.asarray(stats[key]["std"], dtype=np.float64), STATE_STD_FLOOR)
    return stats


class OldLayoutError(ConfigError):
    """A dataset written before the LeRobot layout: it must be migrated (`armdata migrate`)."""


def is_robot_channel(name: str) -> bool:
    return name.split(".", 1)[0] in ROBOT_CHANNEL_GROUPS


def split_names(names: list[str]) -> tuple[list[str], list[str]]:
    """(robot channels, task channels) of the cleaned state's channel `names`; ValueError unless every robot
    channel comes before every task channel (then the two joined are `names` again)."""
    robot = [is_robot_channel(n) for n in names]
    n_robot = sum(robot)
    if robot != [True] * n_robot + [False] * (len(names) - n_robot):
        first_task = names[robot.index(False)]
        late = [n for n, r in zip(names, robot) if r and names.index(n) > names.index(first_task)]
        raise ValueError(f"state channels {late} (the robot's) come after the task channel {first_task!r}: "
                         "the envs must list the robot's channels first")
    return list(names[:n_robot]), list(names[n_robot:])


def split_state(state: np.ndarray, n_robot: int) -> tuple[np.ndarray, np.ndarray]:
    """(observation.state, observation.environment_state) columns of a cleaned (T, D) state."""
    return np.ascontiguousarray(state[:, :n_robot]), np.ascontiguousarray(state[:, n_robot:])


def dataset_format(meta: dict | None) -> str:
    """The layout format a meta/armdata.json records (armdata/1 before the record existed)."""
    return str((meta or {}).get("format") or OLD_FORMAT)


def old_layout_message(root: str | Path, fmt: str) -> str:
    return (f"dataset {str(root)!r} has the layout of format {fmt!r} (every channel in observation.state, raw "
            f"sensors under observation.sensors, int64 action bins), not {DATASET_FORMAT!r}: run `armdata migrate "
            f"{root}` to rewrite it (in place, atomically; docs/datasets.md)")


def check_format(root: str | Path, meta: dict | None = None) -> dict:
    """meta/armdata.json of the dataset at `root` (read if not given); OldLayoutError naming `armdata migrate` for
    a dataset of an older layout, ConfigError for one of a newer one."""
    if meta is None:
        import json

        meta = json.loads((Path(root) / ARMDATA_META).read_text())
    fmt = dataset_format(meta)
    if fmt == OLD_FORMAT:
        raise OldLayoutError(old_layout_message(root, fmt))
    if fmt != DATASET_FORMAT:
        raise ConfigError(f"dataset {str(root)!r} has format {fmt!r}: this armdata reads {DATASET_FORMAT!r} (and "
                          f"migrates {OLD_FORMAT!r}); allowed: a dataset written by this version")
    return meta
