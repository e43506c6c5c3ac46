"""`armdata merge SHARD_DIR... --output=DIR`: join the shards of a sharded build into the whole dataset.

    armdata build recipes/grasp.yaml --episodes=1000 --shard=0/4 --root=shards/0   # on 4 machines, 0/4 .. 3/4
    armdata merge shards/0 shards/1 shards/2 shards/3 --output=datasets/grasp

The shards (`armdata build RECIPE --shard=I/N`, armdata.dataset.build.Shard) must be all N of one split of one
recipe (same recipe hash, same simulator sources); each is refused otherwise, with the value that is wrong. The
merged dataset is what a single build of the recipe writes, column for column and stat for stat:

1. The cleaning stage (armdata.cleaning) is fitted again on the raw sensors (`sensors.raw`, stored exactly as
   staged) of every episode of every shard, in episode order, as a single build fits it: the shards' own fits saw
   only their episodes. `observation.state` and `observation.environment_state` are the transform of the raw
   sensors by that fit.
2. Each shard is copied (videos hard-linked) into a scratch directory with its cleaned state columns, their
   per-episode state stats and its info.json rewritten for the joint fit (a shard may even have dropped other
   channels than the joint fit does, which `aggregate_datasets` would refuse as different features), and the
   copies are joined by LeRobot's `aggregate_datasets` (data rows, videos, meta/episodes, tasks).
3. What `aggregate_datasets` gets wrong or leaves out is redone as `armdata build`'s writer does it: the data files
   get back their fixed-size list columns (it writes variable-size lists), the per-episode stats of the
   bookkeeping columns (episode_index, index, task_index) are recomputed from the merged columns, meta/stats.json
   is aggregated from the per-episode stats (not from the shards' aggregates; `sensors.raw` over all frames,
   NaN-aware), info.json's video info is read from the merged videos, and meta/armdata.json (joint cleaning stats,
   every episode's seed, attempt totals, the shards' provenance), meta/recipe.yaml and README.md are written.
4. The result is validated (`armdata validate`) in a temporary sibling of DIR and renamed to DIR: DIR never holds a
   partial dataset, and a failed merge leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from armdata.constants import ARMDATA_META, OBS_ENV_STATE, OBS_STATE, RAW_SENSORS
from armdata.dataset.layout import check_format, floor_state_std, split_names
from armdata.errors import ConfigError

USAGE = """usage: armdata merge SHARD_DIR... --output=DIR

Join the N shards of a sharded build (`armdata build RECIPE --shard=I/N`, I counted from 0) into one LeRobot v3
dataset at DIR, equal to what `armdata build RECIPE` writes on one machine: the same data columns and stats, the
cleaning stage fitted on all episodes (if the expert failed on a shard's own seeds, that shard replaced them from
later seeds: merge says so and records it; docs/datasets.md). Give every shard 0/N .. N-1/N once, in any order;
shards of different recipes, a missing or repeated shard, or a DIR holding something else are refused. The merged
dataset is validated, then renamed into place (nothing half-written on failure). Rerunning the same merge is a
no-op.

  --output=DIR   the merged dataset's directory (new or empty)"""


class MergeError(RuntimeError):
    """The shards are fine but the merged dataset could not be written (it failed validation)."""


@dataclass
class ShardDir:
    root: Path
    meta: dict
    index: int
    count: int

    @property
    def label(self) -> str:
        return f"{self.index}/{self.count}"


# --- checks ----------------------------------------------------------------------------------------------------
def _flat(d, prefix: str = "") -> dict:
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}."))
    return {k.rstrip("."): v for k, v in out.items()}


def _recipe_difference(a: dict, b: dict) -> str:
    from armdata.dataset.recipe import _NOT_HASHED

    fa, fb = _flat({k: v for k, v in a.items() if k not in _NOT_HASHED}), \
        _flat({k: v for k, v in b.items() if k not in _NOT_HASHED})
    diff = [f"{k}: {fa.get(k)!r} vs {fb.get(k)!r}" for k in sorted(set(fa) | set(fb)) if fa.get(k) != fb.get(k)]
    return "; ".join(diff[:5]) + (f"; and {len(diff) - 5} more" if len(diff) > 5 else "")


def read_shards(dirs: list[str | Path]) -> list[ShardDir]:
    """The shards at `dirs`, checked to be all N shards of one recipe, sorted by index; ConfigError naming the
    directory and value that is wrong."""
    if not dirs:
        raise ConfigError("no SHARD_DIR given: allowed the N directories built by `armdata build RECIPE "
                          "--shard=I/N` (I = 0..N-1)")
    shards: list[ShardDir] = []
    for d in dirs:
        root = Path(d)
        if not root.is_dir():
            raise ConfigError(f"SHARD_DIR {str(root)!r} is invalid: " + ("it is a file" if root.exists() else
                              "it does not exist") + "; allowed a directory built by `armdata build --shard=I/N`")
        try:
            meta = json.loads((root / ARMDATA_META).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"SHARD_DIR {str(root)!r} is invalid: it is not an armdata dataset ({ARMDATA_META} "
                              f"cannot be read: {e})") from None
        sh = meta.get("shard") if isinstance(meta, dict) else None
        if not isinstance(sh, dict) or not isinstance(sh.get("index"), int) or not isinstance(sh.get("count"), int):
            what = "a merged dataset" if isinstance(meta, dict) and "merged" in meta else "a whole dataset"
            raise ConfigError(f"SHARD_DIR {str(root)!r} is invalid: it is {what}, not a shard (built without "
                              "--shard); allowed the shards of `armdata build RECIPE --shard=I/N`")
        check_format(root, meta)  # an older layout: armdata migrate it first
        for k in ("recipe", "recipe_hash", "simulation_key", "episodes", "cleaning"):
            if k not in meta:
                raise ConfigError(f"SHARD_DIR {str(root)!r} is invalid: its {ARMDATA_META} has no {k!r}")
        shards.append(ShardDir(root, meta, sh["index"], sh["count"]))

    first = shards[0]
    for s in shards[1:]:
        if s.meta["recipe_hash"] != first.meta["recipe_hash"]:
            raise ConfigError(
                f"shards of different recipes: {str(first.root)!r} (shard {first.label}) has recipe hash "
                f"{first.meta['recipe_hash']}, {str(s.root)!r} (shard {s.label}) has {s.meta['recipe_hash']} ("
                f"{_recipe_difference(first.meta['recipe'], s.meta['recipe']) or 'their DAgger policies differ'}); "
                "allowed: the shards of one recipe")
        if s.meta["simulation_key"] != first.meta["simulation_key"]:
            raise ConfigError(
                f"shards simulated differently: {str(first.root)!r} has simulation key "
                f"{first.meta['simulation_key']}, {str(s.root)!r} has {s.meta['simulation_key']} (the same recipe, "
                "but another version of armdata's simulator); allowed: shards built by the same armdata sources")
        if s.count != first.count:
            raise ConfigError(f"shards of different splits: {str(first.root)!r} is shard {first.label}, "
                              f"{str(s.root)!r} is shard {s.label}; allowed: the N shards of one --shard=I/N split")
    by_index: dict[int, ShardDir] = {}
    for s in shards:
        if s.index in by_index:
            raise ConfigError(f"shard {s.label} is given twice: {str(by_index[s.index].root)!r} and {str(s.root)!r}")
        by_index[s.index] = s
    n = first.count
    missing = [i for i in range(n) if i not in by_index]
    if missing:
        given = ", ".join(f"{s.label} ({str(s.root)!r})" for s in sorted(shards, key=lambda s: s.index))
        names = ", ".join(f"{i}/{n}" for i in missing)
        raise ConfigError(f"shard{'s' if len(missing) > 1 else ''} {names} {'are' if len(missing) > 1 else 'is'} "
                          f"missing (given: {given}); build it with `armdata build RECIPE "
                          f"--shard={missing[0]}/{n}` and pass all {n}")
    return [by_index[i] for i in range(n)]


def output_state(output: Path, shards: list[ShardDir]) -> str:
    """'new' or 'up_to_date' (this merge was done); ConfigError if `output` holds something else."""
    for s in shards:
        r = s.root.resolve()
        o = output.resolve()
        if o == r or r in o.parents or o in r.parents:
            raise ConfigError(f"--output={str(output)!r} is invalid: it overlaps shard {s.label} at {str(s.root)!r}; "
                              "allowed a new or empty directory outside the shards")
    if not output.exists():
        return "new"
    if not output.is_dir():
        raise ConfigError(f"--output={str(output)!r} is invalid: it is a file; allowed a new or empty directory")
    if not any(output.iterdir()):
        return "new"
    meta = None
    with contextlib.suppress(OSError, ValueError):
        meta = json.loads((output / ARMDATA_META).read_text())
    want = shards[0].meta["recipe_hash"]
    if isinstance(meta, dict) and meta.get("recipe_hash") == want and "shard" not in meta \
            and (meta.get("merged") or {}).get("shards") == len(shards):
        return "up_to_date"
    is_dataset = (output / "meta" / "info.json").is_file()
    what = ("a dataset of the shards' recipe that is not their merge (" + (
                f"shard {meta['shard'].get('index')}/{meta['shard'].get('count')}" if "shard" in meta
                else f"a merge of {meta['merged'].get('shards')} shards" if "merged" in meta
                else "a single build") + ")"
            if isinstance(meta, dict) and meta.get("recipe_hash") == want else
            f"another dataset (recipe hash {meta.get('recipe_hash')}, the shards' is {want})"
            if isinstance(meta, dict) and meta.get("recipe_hash") else
            "a dataset armdata did not write" if is_dataset else "files that are not a dataset")
    raise ConfigError(f"--output={str(output)!r} is invalid: it already holds {what}; allowed a new or empty "
                      "directory (remove it, or choose another --output)")


# --- reading the shards ----------------------------------------------------------------------------------------
def _data_files(root: Path) -> list[Path]:
    return sorted((root / "data").glob("*/*.parquet"))


def _episodes_files(root: Path) -> list[Path]:
    return sorted((root / "meta" / "episodes").glob("*/*.parquet"))


def _episode_sensors(root: Path) -> list[np.ndarray]:
    """Each episode's raw sensors (T, D) float32, NaN = dropped, in episode order."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    sensors, ep_index = [], []
    for f in _data_files(root):
        t = pq.read_table(f, columns=[RAW_SENSORS, "episode_index"])
        col = t.column(RAW_SENSORS).combine_chunks()
        width = col.type.list_size if pa.types.is_fixed_size_list(col.type) else len(col[0])
        sensors.append(col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), width))
        ep_index.append(t.column("episode_index").to_numpy())
    x, ep = np.concatenate(sensors), np.concatenate(ep_index)
    bounds = np.r_[0, np.flatnonzero(np.diff(ep)) + 1, len(ep)]
    return [x[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _state_features(names: list[str]) -> dict[str, dict]:
    """observation.state / observation.environment_state of the joint fit's kept channels (as the writer's)."""
    robot, task = split_names(list(names))
    return {k: {"dtype": "float32", "shape": [len(n)], "names": list(n)}
            for k, n in ((OBS_STATE, robot), (OBS_ENV_STATE, task)) if n}


def _fixed_list(col: np.ndarray, typ):
    import pyarrow as pa

    flat = pa.array(np.ascontiguousarray(col).reshape(-1), type=typ.value_type)
    return pa.FixedSizeListArray.from_arrays(flat, type=typ)


def _stats_lists(st: dict) -> dict:
    return {s: np.asarray(v).tolist() for s, v in st.items()}


def prepare_shard(shard: ShardDir, dst: Path, cleaning, sensors: list[np.ndarray]) -> None:
    """A copy of `shard` at `dst` for aggregate_datasets, with observation.state (data, per-episode stats, feature,
    stats.json) that of the joint `cleaning` fit; videos and tasks are hard links."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from armdata.dataset.stats import frame_stats

    src = shard.root
    for p in [*(src / "videos").rglob("*"), src / "meta" / "tasks.parquet"]:
        if p.is_file():
            _link_or_copy(p, dst / p.relative_to(src))
    states = [cleaning.transform(x) for x in sensors]
    feats = _state_features(cleaning.names_out)
    n_robot = len(feats[OBS_STATE]["names"]) if OBS_STATE in feats else 0
    parts = [np.concatenate(states) if states else np.zeros((0, len(cleaning.names_out)), np.float32)]
    # data: the cleaned state columns replaced, every other column as it is
    i = 0
    for f in _data_files(src):
        t = pq.read_table(f)
        ep = t.column("episode_index").to_numpy()
        n_eps = len(np.unique(ep))
        state = np.concatenate(states[i:i + n_eps]) if n_eps else np.zeros((0, len(cleaning.names_out)), np.float32)
        i += n_eps
        cols = dict(zip((OBS_STATE, OBS_ENV_STATE), (state[:, :n_robot], state[:, n_robot:])))
        for key in (OBS_STATE, OBS_ENV_STATE):
            if key in t.column_names:
                t = t.remove_column(t.schema.get_field_index(key))
            if key in feats:
                typ = pa.list_(pa.float32(), len(feats[key]["names"]))
                t = t.append_column(pa.field(key, typ), _fixed_list(np.ascontiguousarray(cols[key]), typ))
        out = dst / f.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t, out)
    # per-episode stats of the new state columns
    stat_cols = {}
    for st in states:
        for key, x in zip((OBS_STATE, OBS_ENV_STATE), (st[:, :n_robot], st[:, n_robot:])):
            if key in feats:
                for s, v in _stats_lists(frame_stats(x)).items():
                    stat_cols.setdefault(f"stats/{key}/{s}", []).append(v)
    j = 0
    for f in _episodes_files(src):
        t = pq.read_table(f)
        rows = t.num_rows
        for key in (OBS_STATE, OBS_ENV_STATE):  # a shard's own fit may have had other state columns
            for name in [c for c in t.column_names if c.startswith(f"stats/{key}/")]:
                if name not in stat_cols:
                    t = t.remove_column(t.schema.get_field_index(name))
        for name, values in stat_cols.items():
            arr = pa.array(values[j:j + rows])
            if name in t.column_names:
                t = t.set_column(t.schema.get_field_index(name), pa.field(name, arr.type), arr)
            else:
                t = t.append_column(pa.field(name, arr.type), arr)
        j += rows
        out = dst / f.relative_to(src)
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t, out)
    info = json.loads((src / "meta" / "info.json").read_text())
    info["features"] = {k: v for k, v in info["features"].items() if k not in (OBS_STATE, OBS_ENV_STATE)}
    info["features"] = {**feats, **info["features"]}
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    stats = json.loads((src / "meta" / "stats.json").read_text())
    stats = {k: v for k, v in stats.items() if k not in (OBS_STATE, OBS_ENV_STATE)}
    allx = parts[0]
    for key, x in zip((OBS_STATE, OBS_ENV_STATE), (allx[:, :n_robot], allx[:, n_robot:])):
        if key in feats:
            stats[key] = _stats_lists(frame_stats(x))
    (dst / "meta" / "stats.json").write_text(json.dumps(stats, indent=4))


# --- after aggregate_datasets ------------------------------------------------------------------------------------
def _restore_data_schema(out: Path, features: dict) -> None:
    """aggregate_datasets writes the data through pandas: vector columns come back as variable-size lists. Rewrite
    each file with the features' arrow schema (fixed-size lists), one row group per episode, as the build's writer
    does."""
    import pyarrow.parquet as pq
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    schema = get_hf_features_from_features(features).arrow_schema
    for f in _data_files(out):
        t = pq.read_table(f)
        t = _nan_for_null(t.select(schema.names).cast(schema))
        ep = t.column("episode_index").to_numpy()
        bounds = np.r_[0, np.flatnonzero(np.diff(ep)) + 1, len(ep)]
        tmp = f.with_name(f.name + ".tmp")
        with pq.ParquetWriter(tmp, schema=schema, compression="snappy",
                              use_dictionary=["episode_index", "task_index"]) as w:
            for a, b in zip(bounds[:-1], bounds[1:], strict=True):
                w.write_table(t.slice(a, b - a))
        os.replace(tmp, f)


def _nan_for_null(t):
    """pandas -> arrow (`Table.from_pandas`, inside aggregate_datasets) turns NaN into null: a dropped sensor reading
    would come back as None instead of NaN. Put NaN back in every float column."""
    import pyarrow as pa
    import pyarrow.compute as pc

    for i, field in enumerate(t.schema):
        typ = field.type
        inner = typ.value_type if pa.types.is_fixed_size_list(typ) else typ
        if not pa.types.is_floating(inner):
            continue
        col = t.column(i).combine_chunks()
        if pa.types.is_fixed_size_list(typ):
            if col.flatten().null_count == 0:
                continue
            filled = pc.fill_null(col.flatten(), pa.scalar(float("nan"), inner))
            col = pa.FixedSizeListArray.from_arrays(filled, type=typ)
        elif col.null_count:
            col = pc.fill_null(col, pa.scalar(float("nan"), inner))
        else:
            continue
        t = t.set_column(i, field, col)
    return t


def video_durations(shards: list[ShardDir], features: dict) -> dict[str, list[float]]:
    """Each episode's video duration per video key, in the merged order: the rational the writer summed
    (`get_video_duration_in_s` of the episode's own file), recovered from a shard's to - from timestamps."""
    import pyarrow.parquet as pq

    keys = [k for k, v in features.items() if v["dtype"] == "video"]
    out: dict[str, list[float]] = {k: [] for k in keys}
    for s in shards:
        for f in _episodes_files(s.root):
            t = pq.read_table(f)
            for k in keys:
                frm, to = t.column(f"videos/{k}/from_timestamp").to_pylist(), t.column(f"videos/{k}/to_timestamp")
                out[k] += [float(Fraction(b - a).limit_denominator(10**6)) for a, b in zip(frm, to.to_pylist(),
                                                                                        strict=True)]
    return out


def _finish_episodes_and_stats(out: Path, features: dict, durations: dict[str, list[float]]) -> None:
    """meta/episodes' per-episode stats of episode_index/index/task_index from the merged columns, and
    meta/stats.json aggregated from the per-episode stats (observation.sensors over all frames), as the build's
    writer computes them; the episodes table is rewritten with plain integer file pointers, and each video file's
    episode timestamps summed as the writer sums them (aggregate_datasets adds a shard's offset to its sums, which
    can differ in the last bit)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import write_stats

    from armdata.dataset.stats import frame_stats

    cols: dict[str, list] = {k: [] for k in ("episode_index", "index", "task_index")}
    sensors = []
    for f in _data_files(out):
        t = pq.read_table(f, columns=[*cols, RAW_SENSORS])
        for k in cols:
            cols[k].append(t.column(k).to_numpy())
        s = t.column(RAW_SENSORS).combine_chunks()
        sensors.append(s.flatten().to_numpy(zero_copy_only=False).reshape(len(s), s.type.list_size))
    data = {k: np.concatenate(v) for k, v in cols.items()}
    numeric = [k for k, v in features.items() if v["dtype"] not in ("video", "image", "string")]
    videos = [k for k, v in features.items() if v["dtype"] == "video"]
    int_cols = ("episode_index", "data/chunk_index", "data/file_index", "dataset_from_index", "dataset_to_index",
                "length", "meta/episodes/chunk_index", "meta/episodes/file_index",
                *(f"videos/{k}/{c}" for k in videos for c in ("chunk_index", "file_index")))
    ep_stats_list = []
    clock: dict[tuple, float] = {}  # (video key, chunk, file) -> end of the last episode so far
    for f in _episodes_files(out):
        rows = pq.read_table(f).to_pylist()
        for r in rows:
            for c in int_cols:
                if c in r and r[c] is not None:
                    r[c] = int(r[c])
            for k in videos:
                c = (k, r[f"videos/{k}/chunk_index"], r[f"videos/{k}/file_index"])
                t, d = clock.get(c, 0.0), durations[k][r["episode_index"]]
                if abs(r[f"videos/{k}/from_timestamp"] - t) < 1e-6 and abs(r[f"videos/{k}/to_timestamp"] - t - d) < 1e-6:
                    r[f"videos/{k}/from_timestamp"], r[f"videos/{k}/to_timestamp"] = t, t + d
                clock[c] = r[f"videos/{k}/to_timestamp"]
            a, b = r["dataset_from_index"], r["dataset_to_index"]
            for k in cols:
                for s, v in _stats_lists(frame_stats(data[k][a:b])).items():
                    r[f"stats/{k}/{s}"] = v
            ep_stats = {k: {s.split("/")[-1]: np.asarray(v) for s, v in r.items() if s.startswith(f"stats/{k}/")}
                        for k in (*numeric, *videos)}
            ep_stats_list.append(ep_stats)
        pq.write_table(pa.Table.from_pylist(rows), f)
    stats = floor_state_std(aggregate_stats(ep_stats_list))
    stats[RAW_SENSORS] = frame_stats(np.concatenate(sensors))
    write_stats({k: stats[k] for k in features if k in stats}, out)


def _finish_info(out: Path, features: dict) -> dict:
    """info.json with the shards' features (the joint state channels) and the video info read from the merged
    videos, as the writer does (aggregate_datasets merges the shards' encoder info and adds a backend key)."""
    from lerobot.configs.video import rgb_encoder_defaults
    from lerobot.datasets.io_utils import load_info, write_info
    from lerobot.datasets.utils import DEFAULT_VIDEO_PATH
    from lerobot.datasets.video_utils import get_video_info

    info = load_info(out)
    info.features = {k: dict(v) for k, v in features.items()}
    for k, ft in info.features.items():
        ft["shape"] = tuple(ft["shape"])
        if ft["dtype"] == "video":
            first = out / DEFAULT_VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=0)
            ft["info"] = get_video_info(first, video_encoder=rgb_encoder_defaults())
    write_info(info, out)
    return info


def merged_meta(shards: list[ShardDir], output: Path, cleaning, report, same: bool) -> dict:
    """meta/armdata.json of the merged dataset: the single build's record (joint cleaning stats, every episode,
    attempt totals) with this merge's provenance and each shard's under `merged`."""
    from armdata.dataset.build import provenance

    first = shards[0].meta
    episodes, i = [], 0
    for s in shards:
        for e in s.meta["episodes"]:
            episodes.append({**e, "episode_index": i})
            i += 1
    att = [s.meta.get("attempts", {}) for s in shards]
    reasons, skipped = Counter(), Counter()
    for a in att:
        reasons.update(a.get("failure_reasons", {}))
        skipped.update(a.get("skipped_plans", {}))
    recipe = {**first["recipe"], "root": str(output)}
    meta = {
        "format": first.get("format", "armdata/1"),
        "task": first.get("task"),
        "recipe": recipe,
        "recipe_hash": first["recipe_hash"],
        "simulation_key": first["simulation_key"],
        **provenance(),
        "episodes": episodes,
        "attempts": {"total": sum(a.get("total", 0) for a in att),
                     "succeeded": sum(a.get("succeeded", 0) for a in att),
                     "failure_reasons": dict(reasons), **({"skipped_plans": dict(skipped)} if skipped else {})},
        "features": dict(zip((OBS_STATE, OBS_ENV_STATE), split_names(cleaning.names_out)),
                         **{RAW_SENSORS: cleaning.names_in}),
        "cleaning": {"config": first["cleaning"]["config"], "stats": cleaning.to_dict(), "report": report.to_dict()},
        "actions": first.get("actions"),
        "merged": {"shards": len(shards), "same_as_single_build": same,
                   "from": [{"shard": s.label, "root": str(s.root), "episodes": len(s.meta["episodes"]),
                             **{k: s.meta.get(k) for k in ("git_commit", "git_dirty", "versions")}}
                            for s in shards]},
    }
    return meta


def same_as_single_build(shards: list[ShardDir]) -> tuple[bool, list[int]]:
    """Whether every shard holds exactly its block of the single build's attempts (then the merged dataset is the
    single build's episode for episode); else the attempts of the blocks that were replaced."""
    same, replaced = True, []
    for s in shards:
        lo, hi = s.meta["shard"].get("block") or (0, 0)
        got = [e.get("attempt") for e in s.meta["episodes"]]
        same &= got == list(range(lo, hi))
        replaced += sorted(set(range(lo, hi)) - set(got))
    return same, sorted(replaced)


# --- the merge -------------------------------------------------------------------------------------------------
def _lock(output: Path):
    from armdata.dataset.build import exclusive_lock

    path = output.parent / f".{output.name}.merge-lock"
    return exclusive_lock(path, f"--output={str(output)!r} is invalid: another merge is writing it (lock {path}); "
                          "allowed: wait for it, or choose another --output", remove=True)


def _progress(total: int, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, unit="shard", desc=desc, disable=not enabled, dynamic_ncols=True, file=sys.stderr)


def merge(shard_dirs: list[str | Path], output: str | Path, *, progress: bool = True) -> Path:
    """Merge the shards at `shard_dirs` into `output` (see the module doc); returns `output`. ConfigError for bad
    input (nothing is written), MergeError if the merged dataset does not validate (nothing is left)."""
    output = Path(output)
    shards = read_shards(shard_dirs)
    state = output_state(output, shards)
    if state == "up_to_date":
        print(f"{output}: up to date (the merge of these {len(shards)} shards, recipe hash "
              f"{shards[0].meta['recipe_hash']})", file=sys.stderr)
        return output
    _warn_versions(shards)

    import logging

    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    import draccus
    from lerobot.datasets import aggregate_datasets

    from armdata.cleaning import fit_cleaning
    from armdata.dataset.recipe import parse_recipe
    from armdata.dataset.validate import validate_dataset

    t0 = time.monotonic()
    first = shards[0]
    recipe = parse_recipe(first.root / "meta" / "recipe.yaml", [f"--root={output}"])
    cfg = recipe.cleaning  # the build's (meta/recipe.yaml is the recipe it ran)
    info0 = json.loads((first.root / "meta" / "info.json").read_text())
    with _lock(output):
        for stale in output.parent.glob(f".{output.name}.merging-*"):  # left by a killed merge (we hold the lock)
            shutil.rmtree(stale, ignore_errors=True)
        work = Path(tempfile.mkdtemp(prefix=f".{output.name}.merging-", dir=output.parent))
        try:
            # 1. the joint cleaning fit, on every episode's raw sensors in the merged order
            bar = _progress(len(shards), progress, "reading shards")
            per_shard = []
            for s in shards:
                per_shard.append(_episode_sensors(s.root))
                bar.update(1)
            bar.close()
            sensor_names = info0["features"][RAW_SENSORS]["names"]
            cleaning, report = fit_cleaning(cfg, [x for xs in per_shard for x in xs], sensor_names)
            # 2. shard copies with the joint state, joined by aggregate_datasets
            bar = _progress(len(shards), progress, "preparing shards")
            copies = []
            for k, (s, xs) in enumerate(zip(shards, per_shard, strict=True)):
                dst = work / "inputs" / f"shard-{k}"
                prepare_shard(s, dst, cleaning, xs)
                copies.append(dst)
                bar.update(1)
            bar.close()
            out = work / "dataset"
            quiet = contextlib.nullcontext() if progress else contextlib.redirect_stderr(io.StringIO())
            with quiet:
                aggregate_datasets([recipe.dataset_repo_id] * len(copies), recipe.dataset_repo_id, roots=copies,
                                   aggr_root=out, data_files_size_in_mb=info0.get("data_files_size_in_mb"),
                                   video_files_size_in_mb=info0.get("video_files_size_in_mb"),
                                   chunk_size=info0.get("chunks_size"))
            shutil.rmtree(work / "inputs")
            # 3. what aggregate_datasets does not do as the build does
            features = {k: {**v, "shape": tuple(v["shape"])} for k, v in info0["features"].items()
                        if k not in (OBS_STATE, OBS_ENV_STATE)}
            features = {**{k: {**v, "shape": tuple(v["shape"])} for k, v in _state_features(cleaning.names_out).items()},
                        **features}
            _restore_data_schema(out, features)
            _finish_episodes_and_stats(out, features, video_durations(shards, features))
            info = _finish_info(out, features)
            same, replaced = same_as_single_build(shards)
            meta = merged_meta(shards, output, cleaning, report, same)
            (out / ARMDATA_META).write_text(json.dumps(meta, indent=1, allow_nan=False))
            buf = io.StringIO()
            draccus.dump(recipe, buf)
            (out / "meta" / "recipe.yaml").write_text(buf.getvalue())
            write_card(out, recipe, meta, report, cleaning, info)
            # 4. validate, then into place
            problems = validate_dataset(out)
            if problems:
                raise MergeError("the merged dataset failed validation:\n  " + "\n  ".join(problems))
            if output.exists():
                output.rmdir()  # an empty directory (output_state)
            os.rename(out, output)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    if progress:
        frames = sum(e["length"] for e in meta["episodes"])
        print(f"merged {len(shards)} shards into {output}: {len(meta['episodes'])} episodes, {frames} frames in "
              f"{time.monotonic() - t0:.1f} s; {len(cleaning.names_out)}/{len(cleaning.names_in)} sensor channels "
              "kept by the joint cleaning fit", file=sys.stderr)
    if not same:
        print(f"note: {output} is not episode for episode what one machine builds: the expert's attempts "
              f"{replaced[:10]}{' ...' if len(replaced) > 10 else ''} of the shards' blocks were not kept and each "
              "shard replaced them from its own later seeds (a single build takes the next attempts in order); "
              "same recipe, same number of episodes, cleaning fitted on all of them (docs/datasets.md)",
              file=sys.stderr)
    return output


def _warn_versions(shards: list[ShardDir]) -> None:
    keys = ("mujoco", "numpy")
    seen = {k: {(s.meta.get("versions") or {}).get(k) for s in shards} for k in keys}
    differ = {k: sorted(map(str, v)) for k, v in seen.items() if len(v) > 1}
    if differ:
        print(f"armdata merge: warning: the shards were simulated with different package versions "
              f"({'; '.join(f'{k}: {v}' for k, v in differ.items())}); their episodes may not be those one machine "
              "would simulate", file=sys.stderr)


def write_card(out: Path, recipe, meta: dict, report, cleaning, info) -> None:
    """README.md (the dataset card) of a dataset written from existing episodes (a merge, a migration), as the
    build writes it."""
    from types import SimpleNamespace

    from lerobot.datasets.utils import create_lerobot_dataset_card

    from armdata.dataset.build import dataset_card

    eps = [SimpleNamespace(length=e["length"], success=e["success"], plan=e.get("plan", ""), task=None)
           for e in meta["episodes"]]
    import pyarrow.parquet as pq

    tasks = pq.read_table(out / "meta" / "tasks.parquet").column("task").to_pylist()
    eps[0].task = tasks[0]
    card = dataset_card(recipe, eps, meta["attempts"]["total"], meta["attempts"]["succeeded"], report,
                        cleaning.names_out)
    create_lerobot_dataset_card(tags=["armdata", "simulation", str(meta.get("task", ""))], dataset_info=info,
                                dataset_description=card, license="apache-2.0",
                                paper="Collaborative Operation of Artificial Intelligence and Mechanical Arm "
                                      "Based on Transformer-XL (reproduced with armdata)").save(out / "README.md")


# --- command line ----------------------------------------------------------------------------------------------
def _parse_args(argv: list[str]) -> tuple[list[str], str]:
    dirs, output, i = [], None, 0
    while i < len(argv):
        a = argv[i]
        if a == "--output" or a.startswith("--output="):
            if a == "--output":
                if i + 1 >= len(argv):
                    raise ConfigError("--output needs a value: allowed a directory, e.g. --output=datasets/grasp")
                value, i = argv[i + 1], i + 1
            else:
                value = a.split("=", 1)[1]
            if output is not None:
                raise ConfigError(f"--output={value!r} is invalid: --output is given twice (first {output!r})")
            if not value.strip():
                raise ConfigError("--output='' is invalid: allowed a directory path")
            output = value
        elif a.startswith("-"):
            raise ConfigError(f"unknown option {a.split('=', 1)[0]!r}; valid options: --output=DIR (and SHARD_DIR "
                              "arguments)")
        else:
            dirs.append(a)
        i += 1
    if output is None:
        raise ConfigError("--output is missing: allowed a directory for the merged dataset, e.g. "
                          "--output=datasets/grasp")
    return dirs, output


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help") or "--help" in argv or "-h" in argv:
        print(USAGE)
        return 0 if argv else 2
    try:
        dirs, output = _parse_args(argv)
        merge(dirs, output)
    except ConfigError as e:
        print(f"armdata merge: error: {e}", file=sys.stderr)
        return 2
    except MergeError as e:
        print(f"armdata merge: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("\narmdata merge: interrupted; nothing was written", file=sys.stderr)
        return 130
    return 0
