"""`armdata migrate ROOT`: rewrite a dataset of format armdata/1 in the LeRobot layout (armdata.dataset.layout).

    armdata migrate out/data/grasp1000

Format armdata/1 kept every cleaned channel in `observation.state`, the raw readings in `observation.sensors` and
the discrete command as an int64 `action`. The migrated dataset is what `armdata build` writes today for the same
episodes, column for column and stat for stat:

- `observation.state` is split into the robot's channels (`observation.state`) and the task's
  (`observation.environment_state`); joined they are the old vector, value for value (a Transformer-XL trained on
  the old dataset reads the same state from the new one).
- `observation.sensors` becomes `sensors.raw` and the int64 `action` becomes `command.bins`, unchanged.
- `action` is new: the joint targets (rad) each recorded command reaches, computed as the env integrates commands
  from the episode's first `sim.qpos` (the scene is rebuilt from the recipe for its joint limits). Where the
  recorded command was also the executed one (every plain expert build) this is bit for bit the build's; where it
  was not (DART noise, DAgger drivers) each step starts from the recorded servo target (`command.joint_target`,
  float32) instead of the env's float64 one, a difference below 1e-6 rad; the migration says which it was.
- meta/episodes' per-episode stats, meta/stats.json, info.json, meta/armdata.json (format, features, a `migrated`
  record) and the dataset card follow; videos and the tasks table are hard-linked (copied across file systems).

The new dataset is written into a temporary sibling of ROOT, validated, and swapped in by two renames, so ROOT
always holds a complete dataset (the old one or the new one); a failure leaves the old one untouched. A dataset
already in the current layout is left as it is.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from armdata.constants import (
    ACTION,
    ARMDATA_META,
    COMMAND_BINS,
    DATASET_FORMAT,
    OBS_ENV_STATE,
    OBS_STATE,
    RAW_SENSORS,
    SIM_QPOS,
)
from armdata.dataset.layout import (
    OLD_ACTION,
    OLD_FORMAT,
    OLD_SENSORS,
    dataset_format,
    floor_state_std,
    split_names,
)
from armdata.errors import ConfigError

USAGE = """usage: armdata migrate ROOT

Rewrite the dataset at ROOT, written before the LeRobot layout (format armdata/1), in the current layout
(observation.state = the robot's channels, observation.environment_state = the task's, sensors.raw = raw readings,
action = float joint targets, command.bins = the discrete command; docs/datasets.md). In place and atomically: the
new dataset is written beside ROOT, validated, then renamed onto it. A dataset already in the current layout is
left as it is."""


class MigrateError(RuntimeError):
    """The migrated dataset could not be written (it failed validation); ROOT is unchanged."""


def _fixed(col) -> np.ndarray:
    import pyarrow as pa

    col = col.combine_chunks()
    width = col.type.list_size if pa.types.is_fixed_size_list(col.type) else len(col[0])
    return col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), width)


def label_targets(qpos0: np.ndarray, bins: np.ndarray, recorded: np.ndarray, codec, low: np.ndarray,
                  high: np.ndarray) -> tuple[np.ndarray, bool]:
    """(T, 7) float32 joint targets each command of `bins` (T, 7) reaches, and whether every step started from the
    env's exact target. The env integrates `command = clip(command + deltas[bin], low, high)` in float64 from the
    joints' position at reset (`qpos0`); a step whose result differs from the `recorded` servo target (T, 7)
    float32 executed another command, and the next step starts from the recorded target."""
    T, n = len(bins), codec.n_joints
    out = np.empty((T, n + 1), np.float32)
    command, exact = np.asarray(qpos0, np.float64).copy(), True
    for t in range(T):
        delta, grip = codec.decode(bins[t])
        target = np.clip(command + delta, low, high)
        out[t, :n], out[t, n] = target, float(grip)
        if np.array_equal(out[t, :n], recorded[t, :n]):
            command = target
        else:
            command, exact = recorded[t, :n].astype(np.float64), False
    return out, exact


def migrate(root: str | Path, *, progress: bool = True) -> Path:
    """Rewrite the armdata/1 dataset at `root` in the current layout (see the module doc); returns `root`."""
    root = Path(root)
    if not (root / ARMDATA_META).is_file() or not (root / "meta" / "info.json").is_file():
        what = "does not exist" if not root.exists() else f"has no {ARMDATA_META} or meta/info.json"
        raise ConfigError(f"ROOT {str(root)!r} is invalid: it {what}; allowed the root of a dataset written by "
                          "`armdata build`")
    meta = json.loads((root / ARMDATA_META).read_text())
    fmt = dataset_format(meta)
    if fmt == DATASET_FORMAT:
        print(f"{root}: already in the current layout ({DATASET_FORMAT}); nothing to do", file=sys.stderr)
        return root
    if fmt != OLD_FORMAT:
        raise ConfigError(f"ROOT {str(root)!r} is invalid: its format is {fmt!r}; allowed {OLD_FORMAT!r} (this "
                          f"armdata writes {DATASET_FORMAT!r})")
    info = json.loads((root / "meta" / "info.json").read_text())
    feats = info["features"]
    missing = [k for k in (OBS_STATE, OLD_SENSORS, OLD_ACTION, SIM_QPOS) if k not in feats]
    if missing or feats[OLD_ACTION].get("dtype") != "int64":
        raise ConfigError(f"ROOT {str(root)!r} is invalid: it is not an {OLD_FORMAT} dataset (missing {missing}, "
                          f"action is {feats.get(OLD_ACTION, {}).get('dtype')}); allowed a dataset of that layout")
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix=f".{root.name}.migrating-", dir=root.parent) as work:
        out = Path(work) / "dataset"
        exact = _write_migrated(root, out, meta, info)
        from armdata.dataset.validate import validate_dataset

        problems = validate_dataset(out)
        if problems:
            raise MigrateError("the migrated dataset failed validation (the old one is untouched):\n  "
                               + "\n  ".join(problems))
        old = Path(work) / "old"
        os.rename(root, old)  # ROOT is absent only between these two renames
        try:
            os.rename(out, root)
        except BaseException:
            os.rename(old, root)
            raise
    if progress:
        how = ("bit for bit as a build computes them" if exact else
               "from the recorded servo targets where the executed command was not the recorded one")
        print(f"migrated {root} from {OLD_FORMAT} to {DATASET_FORMAT} in {time.monotonic() - t0:.1f} s; the joint "
              f"targets of `action` {how}", file=sys.stderr)
    return root


def _write_migrated(root: Path, out: Path, meta: dict, info: dict) -> bool:
    """The migrated copy of `root` at `out`; whether every `action` target is the env's exact one."""
    import draccus
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.feature_utils import get_hf_features_from_features
    from lerobot.datasets.io_utils import load_info, write_info, write_stats

    from armdata.actions import CommandCodec
    from armdata.config import EnvConfig
    from armdata.dataset.merge import _link_or_copy, write_card
    from armdata.dataset.stats import frame_stats
    from armdata.envs import make_env

    feats = info["features"]
    names_out = list(feats[OBS_STATE]["names"])
    robot, task = split_names(names_out)
    codec = CommandCodec.from_dict(meta["actions"])
    env = make_env(draccus.decode(EnvConfig, meta["recipe"]["env"]))
    try:
        p = env.unwrapped.physics
        qpos_idx, low, high = np.asarray(p.qpos_idx), p.joint_low.copy(), p.joint_high.copy()
    finally:
        env.close()

    # the features, in the order `armdata build` writes them
    rename = {OLD_SENSORS: RAW_SENSORS, OLD_ACTION: COMMAND_BINS}
    new: dict[str, dict] = {}
    for key, names in ((OBS_STATE, robot), (OBS_ENV_STATE, task)):
        if names:
            new[key] = {"dtype": "float32", "shape": [len(names)], "names": list(names)}
    for k, ft in feats.items():
        if k == OBS_STATE:
            continue
        if k == OLD_ACTION:
            new[ACTION] = {**ft, "dtype": "float32"}
        new[rename.get(k, k)] = ft
    features = {k: {**v, "shape": tuple(v["shape"])} for k, v in new.items()}
    schema = get_hf_features_from_features({k: v for k, v in features.items() if v["dtype"] != "video"}).arrow_schema

    for f in [*(root / "videos").rglob("*"), root / "meta" / "tasks.parquet", root / "meta" / "recipe.yaml"]:
        if f.is_file():
            _link_or_copy(f, out / f.relative_to(root))

    # data files: one row group per episode, as the writer writes them
    exact, ep_cols = True, {}
    for f in sorted((root / "data").glob("*/*.parquet")):
        t = pq.read_table(f)
        ep = t.column("episode_index").to_numpy()
        state, bins = _fixed(t.column(OBS_STATE)), _fixed(t.column(OLD_ACTION))
        qpos, recorded = _fixed(t.column(SIM_QPOS)), _fixed(t.column("command.joint_target"))
        cols = {k: t.column(k) for k in t.column_names}
        targets = np.empty_like(recorded, dtype=np.float32)
        bounds = np.r_[0, np.flatnonzero(np.diff(ep)) + 1, len(ep)]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            targets[a:b], ok = label_targets(qpos[a, qpos_idx], bins[a:b], recorded[a:b], codec, low, high)
            exact &= ok
        values = {OBS_STATE: state[:, :len(robot)], OBS_ENV_STATE: state[:, len(robot):], ACTION: targets}
        arrays = []
        for field in schema:
            old_key = {RAW_SENSORS: OLD_SENSORS, COMMAND_BINS: OLD_ACTION}.get(field.name, field.name)
            if field.name in values:
                flat = pa.array(np.ascontiguousarray(values[field.name], np.float32).reshape(-1),
                                type=field.type.value_type)
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, type=field.type))
            else:
                arrays.append(cols[old_key].cast(field.type))
        table = pa.Table.from_arrays(arrays, schema=schema)
        dst = out / f.relative_to(root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        with pq.ParquetWriter(dst, schema=schema, compression="snappy",
                              use_dictionary=["episode_index", "task_index"]) as w:
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                w.write_table(table.slice(a, b - a))
                i = int(ep[a])
                ep_cols[i] = {k: frame_stats(v[a:b]) for k, v in values.items() if k in features}

    # meta/episodes: the writer's column order, per-episode stats in the features' order
    stats_keys = ([k for k, v in features.items() if v["dtype"] not in ("video", "image", "string")]
                  + [k for k, v in features.items() if v["dtype"] == "video"])  # the writer's order
    ep_stats_list = []
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        rows = pq.read_table(f).to_pylist()
        new_rows = []
        for r in rows:
            i = int(r["episode_index"])
            st: dict[str, dict] = {}
            for k in stats_keys:
                old_key = {RAW_SENSORS: OLD_SENSORS, COMMAND_BINS: OLD_ACTION}.get(k, k)
                if k in ep_cols[i]:
                    st[k] = {s: np.asarray(v) for s, v in ep_cols[i][k].items()}
                else:
                    st[k] = {c.split("/")[-1]: np.asarray(v) for c, v in r.items() if c.startswith(f"stats/{old_key}/")}
            ep_stats_list.append(st)
            head = {c: v for c, v in r.items() if not c.startswith(("stats/", "meta/episodes/"))
                    and c not in ("seed", "attempt", "expert_success", "expert_plan")}
            tail = {c: r[c] for c in ("meta/episodes/chunk_index", "meta/episodes/file_index", "seed", "attempt",
                                      "expert_success", "expert_plan") if c in r}
            new_rows.append({**head, **{f"stats/{k}/{s}": np.asarray(v).tolist() for k, d in st.items()
                                        for s, v in d.items()}, **tail})
        dst = out / f.relative_to(root)
        dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(new_rows), dst)

    # info.json, stats.json (aggregated from the per-episode stats, sensors.raw over all frames, as the writer)
    lr_info = load_info(root)
    lr_info.features = features
    (out / "meta").mkdir(parents=True, exist_ok=True)
    write_info(lr_info, out)
    stats = floor_state_std(aggregate_stats(ep_stats_list))
    sensors = np.concatenate([_fixed(pq.read_table(f, columns=[RAW_SENSORS]).column(RAW_SENSORS))
                              for f in sorted((out / "data").glob("*/*.parquet"))])
    stats[RAW_SENSORS] = frame_stats(sensors)
    write_stats({k: stats[k] for k in features if k in stats}, out)

    # meta/armdata.json and the card
    from armdata.cleaning import CleaningReport, CleaningStats
    from armdata.dataset.build import provenance
    from armdata.dataset.recipe import parse_recipe

    meta = {**meta, "format": DATASET_FORMAT,
            "features": {**dict(zip((OBS_STATE, OBS_ENV_STATE), (robot, task))),
                         RAW_SENSORS: list(feats[OLD_SENSORS]["names"])},
            "migrated": {"from": OLD_FORMAT, "action_targets": "exact" if exact else "from recorded servo targets",
                         **provenance()}}
    (out / ARMDATA_META).write_text(json.dumps(meta, indent=1, allow_nan=False))
    recipe_file = root / "meta" / "recipe.yaml"
    if recipe_file.is_file():
        recipe = parse_recipe(recipe_file, [f"--root={root}"])
        write_card(out, recipe, meta, CleaningReport.from_dict(meta["cleaning"]["report"]),
                   CleaningStats.from_dict(meta["cleaning"]["stats"]), lr_info)
    elif (root / "README.md").is_file():
        shutil.copyfile(root / "README.md", out / "README.md")
    return exact


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or len(argv) != 1 or argv[0].startswith("-"):
        print(USAGE)
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    try:
        migrate(argv[0])
    except ConfigError as e:
        print(f"armdata migrate: error: {e}", file=sys.stderr)
        return 2
    except MigrateError as e:
        print(f"armdata migrate: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"\narmdata migrate: interrupted; {argv[0]} is unchanged", file=sys.stderr)
        return 130
    return 0
