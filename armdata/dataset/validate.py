"""`armdata validate DATASET`: check every invariant of a LeRobot v3.0 dataset on disk, print every problem.

LeRobot 0.6.1 has no on-disk validator, and several broken invariants load silently with wrong data (an `index`
that restarts per episode, timestamps != frame_index / fps, a too-small `total_frames`, a tasks table without
its pandas index). Checks, each reported with its tag:

  [files]       required files present and readable (parquet footers included)
  [info]        meta/info.json: version, fps, features (default ones included), totals, paths, splits
  [schema]      data columns match the features (names, dtypes, shapes), no null values (NaN stays NaN)
  [index]       the global `index` is 0..N-1, contiguous and in order
  [episodes]    episode_index blocks, frame_index per episode, lengths / from / to / file pointers against
                meta/episodes, done on the last frame only
  [timestamps]  timestamp == frame_index / fps
  [tasks]       meta/tasks.parquet indexed by the task string (pandas index "task"), task_index 0..n-1,
                every frame's task_index and every episode's tasks known
  [stats]       meta/stats.json has every feature and stat, with the right shapes, consistent with the data
  [videos]      every video file exists, has the feature's resolution, and holds exactly `length` frames per
                episode in [from_timestamp, to_timestamp)
  [format]      meta/armdata.json's format is this armdata's layout (an older one: run `armdata migrate`)
  [layout]      LeRobot's conventions: observation.state holds the robot's channels and
                observation.environment_state the task's (both float32, joined = the cleaning's kept channels in
                order), nothing else under `observation.` but camera videos, the raw readings in sensors.raw;
                action float32 and finite, its gripper equal to command.bins'; the cleaned state's std in
                stats.json floored at 0.05 (MEAN_STD z within +-20); a channel of observation.* or action that
                MEAN_STD / MIN_MAX would divide by a zero spread is exactly constant
  [state]       the cleaned state finite and in [0, 1], and equal to the stored cleaning transform applied to
                sensors.raw
  [actions]     command.bins inside the stored command codec's range
  [provenance]  meta/armdata.json: recipe and its hash, per-episode seeds/success, git commit, versions,
                cleaning stats, command codec; README.md dataset card

Exit status 1 if any problem is found (all are printed), 0 otherwise.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from armdata.constants import (
    ACTION,
    ARMDATA_META,
    COMMAND_BINS,
    DATASET_FORMAT,
    DONE,
    OBS_ENV_STATE,
    OBS_IMAGES,
    OBS_STATE,
    RAW_SENSORS,
)
from armdata.dataset.layout import STATE_STD_FLOOR, dataset_format, is_robot_channel, old_layout_message

_DEFAULT = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
            "task_index": "int64"}
_STAT_KEYS = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
_INFO_KEYS = ("codebase_version", "fps", "features", "total_episodes", "total_frames", "total_tasks", "chunks_size",
              "data_files_size_in_mb", "video_files_size_in_mb", "data_path", "video_path", "splits")
_TOL_S = 1e-4  # LeRobot's default tolerance_s


@dataclass
class Problems:
    items: list[str]

    def add(self, tag: str, msg: str) -> None:
        self.items.append(f"[{tag}] {msg}")


def _arrow_dtype(ft: dict) -> str | None:
    return {"float32": "float", "float64": "double", "int64": "int64", "bool": "bool", "string": "string"}.get(
        ft["dtype"], ft["dtype"])


def _read_json(path: Path, p: Problems, tag: str):
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        p.add(tag, f"{path.name} is missing ({path})")
    except (OSError, ValueError) as e:
        p.add(tag, f"{path} is not readable JSON: {e}")
    return None


def _read_parquet(path: Path, p: Problems, tag: str = "files") -> pa.Table | None:
    try:
        return pq.read_table(path)
    except Exception as e:  # noqa: BLE001 - any unreadable file is a problem to report, not a crash
        p.add(tag, f"{path} cannot be read: {e}")
        return None


def validate_dataset(root: str | Path) -> list[str]:
    """Every problem found in the dataset at `root` (empty list = valid)."""
    root = Path(root)
    p = Problems([])
    if not root.is_dir():
        p.add("files", f"{root} is not a directory")
        return p.items

    info = _read_json(root / "meta" / "info.json", p, "files")
    if not isinstance(info, dict):
        return p.items
    meta = _read_json(root / ARMDATA_META, p, "provenance")
    if isinstance(meta, dict) and dataset_format(meta) != DATASET_FORMAT:
        p.add("format", old_layout_message(root, dataset_format(meta)))
        return p.items  # every check below is of this format's layout
    features = _check_info(info, p)
    fps = info.get("fps") if isinstance(info.get("fps"), int | float) and info.get("fps", 0) > 0 else None

    data = _load_data(root, info, features, p)
    episodes = _load_episodes(root, p)
    _check_tasks(root, info, data, episodes, p)
    if data is not None:
        _check_frames(data, info, fps, p)
    if data is not None and episodes is not None:
        _check_episodes(root, data, episodes, info, p)
    stats = _read_json(root / "meta" / "stats.json", p, "files")
    if data is not None and isinstance(stats, dict):
        _check_stats(stats, data, features, p)
    if episodes is not None:
        _check_videos(root, info, features, episodes, fps, p)
    _check_provenance(root, meta, info, features, episodes, data, p)
    if data is not None and isinstance(stats, dict):
        _check_layout(features, data, stats, p)
    return p.items


# --- info ------------------------------------------------------------------------------------------------------
def _check_info(info: dict, p: Problems) -> dict:
    for k in _INFO_KEYS:
        if k not in info:
            p.add("info", f"meta/info.json has no {k!r}")
    if info.get("codebase_version") != "v3.0":
        p.add("info", f"codebase_version is {info.get('codebase_version')!r}, expected 'v3.0'")
    fps = info.get("fps")
    if not (isinstance(fps, int) and fps > 0):
        p.add("info", f"fps is {fps!r}, expected a positive integer")
    features = info.get("features") if isinstance(info.get("features"), dict) else {}
    for k, dtype in _DEFAULT.items():
        ft = features.get(k)
        if ft is None:
            p.add("info", f"feature {k!r} (a LeRobot default feature) is missing")
        elif ft.get("dtype") != dtype or list(ft.get("shape", [])) != [1]:
            p.add("info", f"feature {k!r} is {ft.get('dtype')} {ft.get('shape')}, expected {dtype} [1]")
    for k, ft in features.items():
        if not isinstance(ft, dict) or "dtype" not in ft or "shape" not in ft:
            p.add("info", f"feature {k!r} has no dtype/shape")
        elif "/" in k:
            p.add("info", f"feature name {k!r} contains '/'")
        elif ft["dtype"] == "video" and (list(ft.get("names") or [])[2:3] not in (["channels"], ["channel"])):
            p.add("info", f"video feature {k!r} names {ft.get('names')}, expected ['height', 'width', 'channels']")
    has_video = any(ft.get("dtype") == "video" for ft in features.values() if isinstance(ft, dict))
    if has_video and not info.get("video_path"):
        p.add("info", "there are video features but video_path is null")
    for k in ("chunks_size", "data_files_size_in_mb", "video_files_size_in_mb"):
        if k in info and not (isinstance(info[k], int | float) and info[k] > 0):
            p.add("info", f"{k} is {info[k]!r}, expected > 0")
    n = info.get("total_episodes")
    if isinstance(n, int) and info.get("splits") != {"train": f"0:{n}"}:
        p.add("info", f"splits is {info.get('splits')!r}, expected {{'train': '0:{n}'}}")
    return features


# --- data --------------------------------------------------------------------------------------------------------
def _load_data(root: Path, info: dict, features: dict, p: Problems) -> dict[str, np.ndarray] | None:
    files = sorted((root / "data").glob("*/*.parquet"))
    if not files:
        p.add("files", "no data parquet files under data/")
        return None
    tables = []
    for f in files:
        t = _read_parquet(f, p)
        if t is None:
            return None
        tables.append((f, t))
    expected = {k for k, ft in features.items() if ft.get("dtype") not in ("video", "image")}
    cols: dict[str, list] = {}
    file_of_row: list[np.ndarray] = []
    for f, t in tables:
        names = set(t.column_names)
        if names != expected:
            missing, extra = sorted(expected - names), sorted(names - expected)
            p.add("schema", f"{f.relative_to(root)}: columns differ from the features"
                  + (f"; missing {missing}" if missing else "") + (f"; not in features {extra}" if extra else ""))
        for k in sorted(names & expected):
            ft, field = features[k], t.schema.field(k)
            shape = list(ft["shape"])
            typ = field.type
            if shape == [1]:
                ok = str(typ) == _arrow_dtype(ft)
            else:
                ok = (pa.types.is_fixed_size_list(typ) and typ.list_size == int(np.prod(shape))
                      and str(typ.value_type) == _arrow_dtype(ft)) or pa.types.is_list(typ)
            if not ok:
                p.add("schema", f"{f.relative_to(root)}: column {k!r} is {typ}, feature says {ft['dtype']} {shape}")
            nulls = _null_count(t.column(k))
            if nulls:  # e.g. NaN readings turned into nulls by a pandas round trip (LeRobot returns None)
                p.add("schema", f"{f.relative_to(root)}: column {k!r} holds {nulls} null values (missing readings "
                      "must be NaN)")
        chunk, file = _chunk_file(f)
        file_of_row.append(np.full(t.num_rows, chunk * 10_000 + file))
        for k in names & expected:
            cols.setdefault(k, []).append(t.column(k))
    data = {}
    for k, parts in cols.items():
        if len(parts) != len(tables):
            continue
        arr = pa.chunked_array([c for part in parts for c in part.chunks])
        data[k] = _to_numpy(arr)
    data["__file__"] = np.concatenate(file_of_row)
    return data


def _null_count(col: pa.ChunkedArray) -> int:
    n = col.null_count
    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
        n += sum(c.flatten().null_count for c in col.chunks)
    return int(n)


def _chunk_file(path: Path) -> tuple[int, int]:
    try:
        return int(path.parent.name.split("-")[1]), int(path.stem.split("-")[1])
    except (IndexError, ValueError):
        return -1, -1


def _to_numpy(arr: pa.ChunkedArray) -> np.ndarray:
    typ = arr.type
    if pa.types.is_fixed_size_list(typ) or pa.types.is_list(typ):
        flat = arr.combine_chunks()
        values = flat.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(len(flat), -1)
    return arr.to_numpy()


def _check_frames(data: dict, info: dict, fps, p: Problems) -> None:
    n = len(data["__file__"])
    if info.get("total_frames") != n:
        p.add("info", f"total_frames is {info.get('total_frames')}, the data has {n} frames")
    if "index" in data:
        idx = data["index"]
        if not np.array_equal(idx, np.arange(n)):
            bad = int(np.flatnonzero(idx != np.arange(n))[0])
            p.add("index", f"the global index is not 0..{n - 1} in order (first mismatch at row {bad}: "
                  f"{int(idx[bad])}); LeRobot would load it and return wrong windows")
    if "episode_index" in data:
        ep = data["episode_index"]
        if len(ep) and (ep[0] != 0 or np.any(np.diff(ep) < 0) or np.any(np.diff(ep) > 1)):
            p.add("episodes", "episode_index is not contiguous blocks 0, 1, 2, ... in order")
        n_eps = len(np.unique(ep))
        if info.get("total_episodes") != n_eps:
            p.add("info", f"total_episodes is {info.get('total_episodes')}, the data has {n_eps} episodes")
        if "frame_index" in data:
            starts = np.r_[0, np.flatnonzero(np.diff(ep)) + 1]
            expected_fi = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
            if not np.array_equal(data["frame_index"], expected_fi):
                p.add("episodes", "frame_index does not run 0..length-1 within every episode")
            if "timestamp" in data and fps:
                err = np.abs(data["timestamp"].astype(np.float64) - expected_fi / fps)
                if err.max(initial=0) > _TOL_S:
                    bad = int(np.argmax(err))
                    p.add("timestamps", f"timestamp != frame_index / fps at {int((err > _TOL_S).sum())} frames (e.g. "
                          f"row {bad}: {float(data['timestamp'][bad]):.4f} s, expected {expected_fi[bad] / fps:.4f} s)")
        if DONE in data:
            last = np.r_[np.diff(ep) != 0, True]
            done = data[DONE].astype(bool).reshape(-1)
            if not np.array_equal(done, last):
                p.add("episodes", f"{DONE} is not true exactly on the last frame of each episode")


def _load_episodes(root: Path, p: Problems) -> dict[str, np.ndarray] | None:
    files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        p.add("files", "no meta/episodes parquet files")
        return None
    tables = [_read_parquet(f, p) for f in files]
    if any(t is None for t in tables):
        return None
    t = pa.concat_tables(tables, promote_options="default")
    required = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
                "data/file_index", "tasks")
    missing = [k for k in required if k not in t.column_names]
    if missing:
        p.add("episodes", f"meta/episodes lacks columns {missing} (LeRobot raises KeyError on load)")
        return None
    return {k: t.column(k).to_pylist() if k == "tasks" or k.startswith("stats/") else t.column(k).to_numpy()
            for k in t.column_names}


def _check_episodes(root: Path, data: dict, eps: dict, info: dict, p: Problems) -> None:
    n_eps = len(eps["episode_index"])
    if info.get("total_episodes") != n_eps:
        p.add("info", f"total_episodes is {info.get('total_episodes')}, meta/episodes has {n_eps} rows")
    if not np.array_equal(eps["episode_index"], np.arange(n_eps)):
        p.add("episodes", "meta/episodes rows are not episodes 0..n-1 in order")
    lengths = eps["length"]
    frm, to = eps["dataset_from_index"], eps["dataset_to_index"]
    if np.any(to - frm != lengths):
        bad = np.flatnonzero(to - frm != lengths).tolist()
        p.add("episodes", f"dataset_to_index - dataset_from_index != length for episodes {bad[:10]}")
    expected_from = np.r_[0, np.cumsum(lengths)[:-1]]
    if not np.array_equal(frm, expected_from):
        bad = np.flatnonzero(frm != expected_from).tolist()
        p.add("episodes", f"dataset_from_index is not the sum of the previous lengths for episodes {bad[:10]}")
    if "episode_index" in data:
        counts = np.bincount(data["episode_index"].clip(0), minlength=n_eps)
        if len(counts) != n_eps or not np.array_equal(counts, lengths):
            bad = [i for i in range(min(len(counts), n_eps)) if counts[i] != lengths[i]]
            p.add("episodes", f"episode lengths in meta/episodes differ from the data for episodes "
                  f"{bad[:10] or list(range(n_eps, len(counts)))[:10]}")
    if int(lengths.sum()) != len(data["__file__"]):
        p.add("episodes", f"meta/episodes lengths sum to {int(lengths.sum())}, the data has {len(data['__file__'])}")
    # the data file pointer of each episode holds its rows
    files = data["__file__"]
    for i in range(n_eps):
        a, b = int(frm[i]), int(to[i])
        if 0 <= a < b <= len(files):
            want = int(eps["data/chunk_index"][i]) * 10_000 + int(eps["data/file_index"][i])
            if np.any(files[a:b] != want):
                p.add("episodes", f"episode {i}: data/chunk_index, data/file_index do not point at the file "
                      "holding its rows")
                break


# --- tasks -------------------------------------------------------------------------------------------------------
def _check_tasks(root: Path, info: dict, data, eps, p: Problems) -> None:
    path = root / "meta" / "tasks.parquet"
    if not path.is_file():
        p.add("files", "meta/tasks.parquet is missing")
        return
    try:
        pf = pq.ParquetFile(path)
        t = pf.read()
    except Exception as e:  # noqa: BLE001
        p.add("files", f"{path} cannot be read: {e}")
        return
    pandas_meta = json.loads((t.schema.metadata or {}).get(b"pandas", b"{}") or b"{}")
    if pandas_meta.get("index_columns") != ["task"] or "task" not in t.column_names:
        p.add("tasks", "meta/tasks.parquet is not indexed by the task string (pandas index 'task'); LeRobot would "
              "return task = an integer instead of the string")
        return
    if "task_index" not in t.column_names:
        p.add("tasks", "meta/tasks.parquet has no task_index column")
        return
    names, idx = t.column("task").to_pylist(), t.column("task_index").to_numpy()
    if sorted(idx.tolist()) != list(range(len(idx))):
        p.add("tasks", f"task_index values {idx.tolist()} are not 0..{len(idx) - 1}")
    if len(set(names)) != len(names):
        p.add("tasks", "task strings are not unique")
    if info.get("total_tasks") != len(names):
        p.add("info", f"total_tasks is {info.get('total_tasks')}, meta/tasks.parquet has {len(names)}")
    table = dict(zip(idx.tolist(), names))
    if data is not None and "task_index" in data:
        unknown = sorted(set(np.unique(data["task_index"]).tolist()) - set(table))
        if unknown:
            p.add("tasks", f"frames use task_index {unknown} that meta/tasks.parquet does not define")
        elif eps is not None and "episode_index" in data:
            for i, ep_tasks in enumerate(eps["tasks"]):
                rows = data["task_index"][data["episode_index"] == i]
                used = sorted({table[int(x)] for x in np.unique(rows)})
                if sorted(ep_tasks or []) != used:
                    p.add("tasks", f"episode {i}: meta/episodes tasks {ep_tasks} differ from its frames' {used}")
                    break


# --- stats -------------------------------------------------------------------------------------------------------
def _check_stats(stats: dict, data: dict, features: dict, p: Problems) -> None:
    n = len(data["__file__"])
    for k, ft in features.items():
        if ft.get("dtype") in ("string", "language"):
            continue
        st = stats.get(k)
        if not isinstance(st, dict):
            p.add("stats", f"meta/stats.json has no stats for {k!r}")
            continue
        missing = [s for s in _STAT_KEYS if s not in st]
        if missing:
            p.add("stats", f"{k!r} lacks stats {missing}")
            continue
        shape = [3, 1, 1] if ft["dtype"] in ("video", "image") else list(ft["shape"])
        for s in _STAT_KEYS:
            v = np.asarray(st[s], dtype=np.float64)
            want = [1] if s == "count" else shape
            if list(v.shape) != want:
                p.add("stats", f"{k!r} {s} has shape {list(v.shape)}, expected {want}")
                break
            if not np.all(np.isfinite(v)):
                p.add("stats", f"{k!r} {s} is not finite")
                break
        else:
            if ft["dtype"] in ("video", "image") or k not in data:
                continue
            x = data[k].astype(np.float64).reshape(n, -1)
            if int(np.asarray(st["count"])[0]) != n:
                p.add("stats", f"{k!r} count is {st['count']}, the data has {n} frames")
            if k == RAW_SENSORS:  # NaN = dropped reading: stats ignore them
                x = np.where(np.isnan(x).all(axis=0), 0.0, x)
                mn, mx, mean = np.nanmin(x, axis=0), np.nanmax(x, axis=0), np.nanmean(x, axis=0)
            else:
                mn, mx, mean = x.min(axis=0), x.max(axis=0), x.mean(axis=0)
            for s, ref in (("min", mn), ("max", mx), ("mean", mean)):
                got = np.asarray(st[s], dtype=np.float64).reshape(-1)
                if not np.allclose(got, ref, rtol=1e-4, atol=1e-5):
                    j = int(np.argmax(np.abs(got - ref)))
                    p.add("stats", f"{k!r} {s} in meta/stats.json differs from the data (channel {j}: "
                          f"{got[j]:.6g} vs {ref[j]:.6g})")
                    break


# --- videos ------------------------------------------------------------------------------------------------------
def _check_videos(root: Path, info: dict, features: dict, eps: dict, fps, p: Problems) -> None:
    video_keys = [k for k, ft in features.items() if ft.get("dtype") == "video"]
    if not video_keys:
        return
    import av

    template = info.get("video_path") or ""
    lengths = eps["length"]
    for key in video_keys:
        cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        if any(c not in eps for c in cols):
            p.add("videos", f"meta/episodes lacks {[c for c in cols if c not in eps]} for {key!r}")
            continue
        ch, fi, frm, to = (eps[c] for c in cols)
        h, w = features[key]["shape"][:2]
        by_file: dict[tuple[int, int], list[int]] = {}
        for i in range(len(lengths)):
            by_file.setdefault((int(ch[i]), int(fi[i])), []).append(i)
            if fps and abs((to[i] - frm[i]) - lengths[i] / fps) > _TOL_S:
                p.add("videos", f"{key}: episode {i} spans {to[i] - frm[i]:.4f} s of video, its {lengths[i]} frames "
                      f"last {lengths[i] / fps:.4f} s")
        for (c, f), members in sorted(by_file.items()):
            path = root / template.format(video_key=key, chunk_index=c, file_index=f)
            if not path.is_file():
                p.add("videos", f"{key}: {path.relative_to(root)} is missing (episodes {members[:5]})")
                continue
            try:
                with av.open(str(path)) as container:
                    stream = container.streams.video[0]
                    if (stream.height, stream.width) != (h, w):
                        p.add("videos", f"{key}: {path.relative_to(root)} is {stream.width}x{stream.height}, "
                              f"the feature says {w}x{h}")
                    tb = float(stream.time_base)
                    pts = np.array(sorted(pk.pts for pk in container.demux(stream) if pk.pts is not None),
                                   dtype=np.float64) * tb
            except Exception as e:  # noqa: BLE001
                p.add("videos", f"{key}: {path.relative_to(root)} cannot be read: {e}")
                continue
            for i in members:
                n_in = int(((pts >= frm[i] - _TOL_S) & (pts < to[i] - _TOL_S)).sum())
                if n_in != lengths[i]:
                    p.add("videos", f"{key}: episode {i} has {n_in} video frames in [{frm[i]:.3f}, {to[i]:.3f}) s "
                          f"of {path.relative_to(root)}, expected its length {lengths[i]}")
            total = sum(int(lengths[i]) for i in members)
            if len(pts) != total:
                p.add("videos", f"{key}: {path.relative_to(root)} holds {len(pts)} frames, its episodes have {total}")


# --- provenance, cleaned state, actions -------------------------------------------------------------------------
def _check_provenance(root: Path, meta, info: dict, features: dict, eps, data, p: Problems) -> None:
    from armdata.actions import CommandCodec
    from armdata.cleaning import CleaningStats
    from armdata.dataset.recipe import recipe_hash

    if not (root / "README.md").is_file():
        p.add("provenance", "README.md (dataset card) is missing")
    if not isinstance(meta, dict):
        return
    for k in ("recipe", "recipe_hash", "episodes", "git_commit", "versions", "cleaning", "actions"):
        if k not in meta:
            p.add("provenance", f"{ARMDATA_META} has no {k!r}")
    if isinstance(meta.get("recipe"), dict) and "recipe_hash" in meta:
        if recipe_hash(meta["recipe"]) != meta["recipe_hash"]:
            p.add("provenance", f"recipe_hash {meta['recipe_hash']} does not match the stored recipe "
                  f"({recipe_hash(meta['recipe'])})")
    ep_meta = meta.get("episodes")
    if isinstance(ep_meta, list):
        if len(ep_meta) != info.get("total_episodes"):
            p.add("provenance", f"{ARMDATA_META} lists {len(ep_meta)} episodes, info.json says "
                  f"{info.get('total_episodes')}")
        if any(not isinstance(e, dict) or "seed" not in e or "success" not in e for e in ep_meta):
            p.add("provenance", f"{ARMDATA_META} episodes lack seed/success")
        elif eps is not None and "seed" in eps and len(ep_meta) == len(eps["seed"]):
            if [e["seed"] for e in ep_meta] != [int(s) for s in eps["seed"]]:
                p.add("provenance", f"per-episode seeds in {ARMDATA_META} differ from meta/episodes")
    versions = meta.get("versions")
    if isinstance(versions, dict) and not {"lerobot", "armdata"} <= set(versions):
        p.add("provenance", "versions lack lerobot/armdata")

    stats = None
    try:
        stats = CleaningStats.from_dict(meta["cleaning"]["stats"])
    except (KeyError, TypeError, ValueError) as e:
        if "cleaning" in meta:
            p.add("provenance", f"cleaning stats cannot be read: {e!r}")
    if "actions" in meta:
        try:
            codec = CommandCodec.from_dict(meta["actions"])
        except (KeyError, TypeError, ValueError) as e:
            p.add("provenance", f"command codec cannot be read: {e!r}")
        else:
            if data is not None and COMMAND_BINS in data:
                a = data[COMMAND_BINS]
                if a.shape[1] != len(codec.nvec) or np.any(a < 0) or np.any(a >= codec.nvec[None, :]):
                    p.add("actions", f"{COMMAND_BINS} values outside the command codec's bins {codec.nvec.tolist()}")

    parts = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in features]
    if not parts:
        p.add("state", f"neither {OBS_STATE!r} nor {OBS_ENV_STATE!r} is a feature")
        return
    if data is None or any(k not in data for k in parts):
        return
    s = np.concatenate([data[k].reshape(len(data[k]), -1) for k in parts], axis=1)
    names = [n for k in parts for n in (features[k].get("names") or [])]
    what = " + ".join(parts)
    if not np.all(np.isfinite(s)):
        p.add("state", f"{what} has {int((~np.isfinite(s)).sum())} NaN/inf values")
    elif s.min(initial=0) < 0 or s.max(initial=0) > 1:
        p.add("state", f"{what} leaves [0, 1] (min {s.min():.4g}, max {s.max():.4g})")
    if stats is None:
        return
    if names != stats.names_out:
        p.add("state", f"{what} names differ from the cleaning stats' kept channels")
    sensor_ft = features.get(RAW_SENSORS)
    if sensor_ft is not None and list(sensor_ft.get("names") or []) != stats.names_in:
        p.add("state", f"{RAW_SENSORS} names differ from the cleaning stats' input channels")
    if RAW_SENSORS in data and "episode_index" in data and data[RAW_SENSORS].shape[1] == len(stats.names_in) \
            and s.shape[1] == len(stats.names_out):
        ep = data["episode_index"]
        bounds = np.r_[0, np.flatnonzero(np.diff(ep)) + 1, len(ep)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            again = stats.transform(data[RAW_SENSORS][a:b])
            if not np.array_equal(np.nan_to_num(again, nan=-1), np.nan_to_num(s[a:b], nan=-1)):
                p.add("state", f"{what} of episode {int(ep[a])} is not the stored cleaning transform of its "
                      f"{RAW_SENSORS}")
                break


def _check_layout(features: dict, data: dict, stats: dict, p: Problems) -> None:
    """LeRobot's conventions, so that a stock policy's inputs (observation.*) and target (action) normalise."""
    for key in (OBS_STATE, OBS_ENV_STATE):
        ft = features.get(key)
        if ft is None:
            continue
        if ft.get("dtype") != "float32" or len(ft.get("shape") or []) != 1:
            p.add("layout", f"{key!r} is {ft.get('dtype')} {ft.get('shape')}, expected float32 of one dimension")
        robot = [n for n in (ft.get("names") or []) if is_robot_channel(n) != (key == OBS_STATE)]
        if robot:
            p.add("layout", f"{key!r} holds {robot[:5]}, which belong in "
                  f"{OBS_ENV_STATE if key == OBS_STATE else OBS_STATE!r}")
    stray = [k for k, ft in features.items() if k.startswith("observation.") and k not in (OBS_STATE, OBS_ENV_STATE)
             and not (k.startswith(OBS_IMAGES + ".") and ft.get("dtype") in ("video", "image"))]
    if stray:
        p.add("layout", f"features {stray} lie under 'observation.': stock LeRobot policies would take them as "
              f"inputs (the raw readings belong in {RAW_SENSORS!r})")
    if RAW_SENSORS not in features:
        p.add("layout", f"feature {RAW_SENSORS!r} (the raw readings) is missing")
    act, bins = features.get(ACTION), features.get(COMMAND_BINS)
    if act is None or act.get("dtype") != "float32":
        p.add("layout", f"feature {ACTION!r} is {None if act is None else act.get('dtype')}, expected float32 (the "
              "joint targets: LeRobot's normaliser casts its stats to the action's dtype)")
    if bins is None or bins.get("dtype") != "int64":
        p.add("layout", f"feature {COMMAND_BINS!r} is {None if bins is None else bins.get('dtype')}, expected int64 "
              "(the discrete command)")
    if ACTION in data:
        a = data[ACTION]
        if not np.all(np.isfinite(a)):
            p.add("layout", f"{ACTION} has {int((~np.isfinite(a)).sum())} NaN/inf values")
        if COMMAND_BINS in data and data[COMMAND_BINS].shape == a.shape \
                and not np.array_equal(a[:, -1], data[COMMAND_BINS][:, -1].astype(np.float32)):
            p.add("layout", f"the gripper of {ACTION} (last entry) differs from {COMMAND_BINS}' at "
                  f"{int((a[:, -1] != data[COMMAND_BINS][:, -1]).sum())} frames")
    # the cleaned state's std floored, so that MEAN_STD keeps its values (in [0, 1]) within +-20
    for key in (OBS_STATE, OBS_ENV_STATE):
        if key in data and isinstance(stats.get(key), dict):
            x = data[key].reshape(len(data[key]), -1).astype(np.float64)
            want = np.maximum(x.std(axis=0), STATE_STD_FLOOR)
            got = np.asarray(stats[key].get("std", []), np.float64).reshape(-1)
            if got.shape != want.shape or not np.allclose(got, want, rtol=1e-4, atol=1e-6):
                p.add("layout", f"{key} std in meta/stats.json is not the data's floored at {STATE_STD_FLOOR} (which "
                      "keeps MEAN_STD z-scores of the cleaned state within +-20)")
    # a zero spread in stats.json (std for MEAN_STD, max - min for MIN_MAX) is only harmless for a constant channel
    for key in (OBS_STATE, OBS_ENV_STATE, ACTION):
        if key not in data or not isinstance(stats.get(key), dict):
            continue
        x = data[key].reshape(len(data[key]), -1)
        st = stats[key]
        flat = (np.asarray(st.get("std", []), np.float64) == 0) | (np.asarray(st.get("max", []), np.float64)
                                                                   == np.asarray(st.get("min", []), np.float64))
        if flat.shape != (x.shape[1],):
            continue
        moving = [j for j in np.flatnonzero(flat) if np.any(x[:, j] != x[0, j])]
        if moving:
            p.add("layout", f"{key} channels {moving[:5]} have a zero spread in meta/stats.json but vary in the data")


def main(argv: list[str]) -> int:
    from armdata.dataset.recipe import parse_config
    from armdata.errors import ConfigError

    @dataclass
    class ValidateArgs:
        dataset: str = ""  # dataset root directory

    if not argv or argv[0] in ("-h", "--help"):
        print("usage: armdata validate DATASET\n\n" + __doc__.split("\n\n", 2)[1])
        return 0 if argv else 2
    try:
        args = parse_config(ValidateArgs, None, [f"--dataset={argv[0]}", *argv[1:]], source="the command line")
    except ConfigError as e:
        print(f"armdata validate: error: {e}", file=sys.stderr)
        return 2
    problems = validate_dataset(args.dataset)
    for prob in problems:
        print(prob)
    if problems:
        print(f"{args.dataset}: {len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.dataset}: valid")
    return 0
