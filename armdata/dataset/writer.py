"""Write a LeRobot v3.0 dataset directly with pyarrow, from staged episodes and fitted cleaning stats.

LeRobot's `add_frame -> save_episode` path costs ~1 ms per frame, mostly per-episode overhead (a
`datasets.Dataset` per episode, info.json and stats.json rewritten every episode), which would dominate a build.
This writer produces the same files in one pass, using LeRobot's own pieces wherever they fit: path templates
and chunking (`DEFAULT_DATA_PATH`, `update_chunk_file_indices`), the arrow schema (`get_hf_features_from_features`),
the aggregation of per-episode stats (`aggregate_stats`; per-episode stats are computed vectorised, see
`frame_stats`), `DatasetInfo`,
`write_info`/`write_stats`/`write_tasks`, the video info block (`get_video_info`), the concatenation of episode
videos (`concatenate_video_files`) and the dataset card (`create_lerobot_dataset_card`).

Layout (see meta/info.json): data/chunk-XXX/file-YYY.parquet with one row group per episode, a new file once
`data_files_size_in_mb` is reached; videos/<key>/chunk-XXX/file-YYY.mp4 likewise with `video_files_size_in_mb`;
meta/episodes/chunk-000/file-000.parquet (one row per episode, in order; a single file is plenty below ~10^5
episodes); meta/tasks.parquet; meta/stats.json; meta/armdata.json (our provenance and cleaning stats); README.md.
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from armdata.cleaning import CleaningStats
from armdata.constants import (
    ACTION,
    ARMDATA_META,
    COMMAND_BINS,
    DONE,
    JOINT_TARGET,
    OBS_ENV_STATE,
    OBS_IMAGES,
    OBS_STATE,
    RAW_SENSORS,
    REWARD,
    REWARD_TERM_NAMES,
    REWARD_TERMS,
    SIM_MOCAP_POS,
    SIM_QPOS,
    SIM_QVEL,
    SUCCESS,
)
from armdata.dataset.layout import floor_state_std, split_names, split_state
from armdata.dataset.staging import SOURCES, StagedEpisode
from armdata.dataset.stats import frame_stats

logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec fallback notice

from lerobot.configs.video import rgb_encoder_defaults  # noqa: E402
from lerobot.datasets.compute_stats import aggregate_stats  # noqa: E402
from lerobot.datasets.dataset_metadata import CODEBASE_VERSION  # noqa: E402
from lerobot.datasets.feature_utils import get_hf_features_from_features  # noqa: E402
from lerobot.datasets.io_utils import write_info, write_stats, write_tasks  # noqa: E402
from lerobot.datasets.utils import (  # noqa: E402
    DEFAULT_CHUNK_SIZE,
    DEFAULT_DATA_FILE_SIZE_IN_MB,
    DEFAULT_DATA_PATH,
    DEFAULT_EPISODES_PATH,
    DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    DEFAULT_VIDEO_PATH,
    DatasetInfo,
    create_lerobot_dataset_card,
    update_chunk_file_indices,
)
from lerobot.datasets.video_utils import (  # noqa: E402
    concatenate_video_files,
    get_video_duration_in_s,
    get_video_info,
)
from lerobot.utils.constants import DEFAULT_FEATURES  # noqa: E402

_MB = 1024**2


def joint_names(n_action: int) -> list[str]:
    return [f"j{i + 1}" for i in range(n_action - 1)] + ["gripper"]  # j1..j6, as the MuJoCo joints and sensor channels


def video_key(camera: str) -> str:
    return f"{OBS_IMAGES}.{camera}"


def state_features(state_names: list[str]) -> dict[str, dict]:
    """observation.state (the robot's channels) and observation.environment_state (the task's) of the cleaned
    state's channel names, each only if it has a channel."""
    robot, task = split_names(list(state_names))
    out = {}
    for key, names in ((OBS_STATE, robot), (OBS_ENV_STATE, task)):
        if names:
            out[key] = {"dtype": "float32", "shape": (len(names),), "names": list(names)}
    return out


def state_columns(state: np.ndarray, features: dict) -> dict[str, np.ndarray]:
    """The cleaned (T, D) state as its on-disk columns (those of `features`)."""
    n_robot = features[OBS_STATE]["shape"][0] if OBS_STATE in features else 0
    robot, task = split_state(np.asarray(state, dtype=np.float32), n_robot)
    # a one-channel feature is a scalar column (LeRobot's convention for shape (1,))
    return {k: v.reshape(len(v)) if features[k]["shape"] == (1,) else v
            for k, v in ((OBS_STATE, robot), (OBS_ENV_STATE, task)) if k in features}


def dataset_features(sensor_names: list[str], state_names: list[str], arrays: dict[str, np.ndarray],
                     cameras: dict[str, tuple[int, int]]) -> dict[str, dict]:
    """LeRobot feature spec (dtype, shape, names) of our frames; `arrays` is one staged episode's arrays."""
    n_act = arrays["action"].shape[1]

    def vec(dtype, width, names=None):
        return {"dtype": dtype, "shape": (width,), "names": names}

    f = {
        **state_features(state_names),
        RAW_SENSORS: vec("float32", len(sensor_names), list(sensor_names)),
        SIM_QPOS: vec("float64", arrays["qpos"].shape[1]),
        SIM_QVEL: vec("float64", arrays["qvel"].shape[1]),
        SIM_MOCAP_POS: vec("float64", arrays["mocap_pos"].shape[1]),
        ACTION: vec("float32", n_act, joint_names(n_act)),
        COMMAND_BINS: vec("int64", n_act, joint_names(n_act)),
        JOINT_TARGET: vec("float32", n_act, joint_names(n_act)),
        REWARD: vec("float32", 1),
        REWARD_TERMS: vec("float32", len(REWARD_TERM_NAMES), list(REWARD_TERM_NAMES)),
        DONE: vec("bool", 1),
        SUCCESS: vec("bool", 1),
    }
    if f[SIM_MOCAP_POS]["shape"] == (0,):  # a scene without mocap bodies: no zero-width column
        del f[SIM_MOCAP_POS]
    for cam, (h, w) in cameras.items():
        f[video_key(cam)] = {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    return {**f, **{k: dict(v) for k, v in DEFAULT_FEATURES.items()}}


def episode_columns(arrays: dict[str, np.ndarray], state: np.ndarray, features: dict, *, episode_index: int,
                    start: int, task_index: int, fps: int) -> dict[str, np.ndarray]:
    """Every non-video column of one episode, as numpy arrays in the on-disk dtypes."""
    T = len(state)
    cols = state_columns(state, features)
    for key, src in SOURCES.items():
        if key in features:
            a = np.asarray(arrays[src]).astype(features[key]["dtype"], copy=False)
            cols[key] = a.reshape(T) if features[key]["shape"] == (1,) else a.reshape(T, -1)
    cols["timestamp"] = (np.arange(T) / fps).astype(np.float32)
    cols["frame_index"] = np.arange(T, dtype=np.int64)
    cols["episode_index"] = np.full(T, episode_index, dtype=np.int64)
    cols["index"] = np.arange(start, start + T, dtype=np.int64)
    cols["task_index"] = np.full(T, task_index, dtype=np.int64)
    return cols


def _arrow(col: np.ndarray, typ: pa.DataType) -> pa.Array:
    if col.ndim == 1:
        return pa.array(col, type=typ)
    flat = pa.array(np.ascontiguousarray(col).reshape(-1), type=typ.value_type)
    return pa.FixedSizeListArray.from_arrays(flat, type=typ)


def write_dataset(out: Path, episodes: Sequence[StagedEpisode], cleaning: CleaningStats, *, fps: int, repo_id: str,
                  robot_type: str, armdata_meta: dict, card: str,
                  data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
                  video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB) -> DatasetInfo:
    """Write the whole dataset under `out` (which must not exist yet)."""
    if not episodes:
        raise ValueError("write_dataset needs at least one episode")
    out = Path(out)
    out.mkdir(parents=True)
    sensor_names = episodes[0].sensor_names
    cameras = episodes[0].image_shapes  # camera -> (height, width)
    first = episodes[0].load()
    features = dataset_features(sensor_names, cleaning.names_out, first[0], cameras)
    hf = get_hf_features_from_features(features)
    schema = hf.arrow_schema
    numeric = {k: v for k, v in features.items() if v["dtype"] not in ("video", "image", "string")}

    tasks: dict[str, int] = {}
    rows, video_cols, stats_cols, ep_stats_list, all_sensors = [], [{} for _ in episodes], [], [], []
    chunk, file, file_bytes, writer = 0, 0, 0, None
    start = 0
    try:
        for i, ep in enumerate(episodes):
            arrays, raw_stats = first if i == 0 else ep.load()
            if ep.sensor_names != sensor_names:
                raise ValueError(f"episode {i} has sensor channels {ep.sensor_names}, episode 0 has {sensor_names}")
            task_index = tasks.setdefault(ep.task, len(tasks))
            state = cleaning.transform(arrays["sensors"])
            cols = episode_columns(arrays, state, features, episode_index=i, start=start, task_index=task_index,
                                   fps=fps)
            table = pa.Table.from_arrays([_arrow(cols[f.name], f.type) for f in schema], schema=schema)

            if writer is not None and file_bytes + table.nbytes > data_files_size_in_mb * _MB:
                writer.close()
                writer, file_bytes = None, 0
                chunk, file = update_chunk_file_indices(chunk, file, DEFAULT_CHUNK_SIZE)
            if writer is None:
                path = out / DEFAULT_DATA_PATH.format(chunk_index=chunk, file_index=file)
                path.parent.mkdir(parents=True, exist_ok=True)
                # dictionary-encode only the per-episode constants (as LeRobot's snappy, without its cost on floats)
                writer = pq.ParquetWriter(path, schema=schema, compression="snappy",
                                          use_dictionary=["episode_index", "task_index"])
            writer.write_table(table)  # one row group per episode, as LeRobot writes it
            file_bytes += table.nbytes

            # raw features' stats come from the worker that staged the episode; these depend on the dataset
            ep_stats = {k: frame_stats(cols[k]) for k in (OBS_STATE, OBS_ENV_STATE, "episode_index", "index",
                                                          "task_index") if k in features}
            ep_stats.update({k: raw_stats[src] for k, src in SOURCES.items() if k in features})
            ep_stats.update({k: raw_stats[k] for k in ("timestamp", "frame_index")})
            ep_stats = {k: ep_stats[k] for k in numeric}  # feature order
            for cam in cameras:
                ep_stats[video_key(cam)] = {k: np.asarray(v) for k, v in ep.image_stats[cam].items()}
            ep_stats_list.append(ep_stats)
            all_sensors.append(cols[RAW_SENSORS])

            rows.append({"episode_index": i, "tasks": [ep.task], "length": ep.length,
                         "data/chunk_index": chunk, "data/file_index": file,
                         "dataset_from_index": start, "dataset_to_index": start + ep.length})
            stats_cols.append({f"stats/{k}/{s}": np.asarray(v).tolist()
                               for k, st in ep_stats.items() for s, v in st.items()})
            start += ep.length
    finally:
        if writer is not None:
            writer.close()

    # videos: concatenate the episodes' files (stream copy), a new file once video_files_size_in_mb is reached
    for cam in cameras:
        key = video_key(cam)
        groups: list[list[int]] = [[]]
        size = 0.0
        for i, ep in enumerate(episodes):
            s = ep.videos[cam].stat().st_size
            if groups[-1] and size + s > video_files_size_in_mb * _MB:
                groups.append([])
                size = 0.0
            groups[-1].append(i)
            size += s
        chunk, file = 0, 0
        for g, members in enumerate(groups):
            if g > 0:
                chunk, file = update_chunk_file_indices(chunk, file, DEFAULT_CHUNK_SIZE)
            path = out / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            srcs = [episodes[i].videos[cam] for i in members]
            if len(srcs) == 1:
                shutil.copyfile(srcs[0], path)
            else:
                concatenate_video_files(srcs, path)
            t = 0.0
            for i in members:
                d = get_video_duration_in_s(episodes[i].videos[cam])
                video_cols[i].update({f"videos/{key}/chunk_index": chunk, f"videos/{key}/file_index": file,
                                      f"videos/{key}/from_timestamp": t, f"videos/{key}/to_timestamp": t + d})
                t += d

    # meta/episodes, tasks, info, stats
    ep_path = out / DEFAULT_EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    # LeRobot's column order (index columns, videos/, stats/, meta/), then ours: seed, attempt, expert_success and,
    # for an expert with several kinds of plan, expert_plan
    planned = any(getattr(ep, "plan", "") for ep in episodes)
    table = [{**r, **v, **st, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "seed": ep.seed,
              "attempt": ep.attempt, "expert_success": ep.success, **({"expert_plan": ep.plan} if planned else {})}
             for r, v, st, ep in zip(rows, video_cols, stats_cols, episodes, strict=True)]
    pq.write_table(pa.Table.from_pylist(table), ep_path)

    write_tasks(pd.DataFrame({"task_index": list(tasks.values())}, index=pd.Index(list(tasks), name="task")), out)

    info = DatasetInfo(
        codebase_version=CODEBASE_VERSION, fps=fps, features=features, total_episodes=len(episodes),
        total_frames=start, total_tasks=len(tasks), chunks_size=DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb=data_files_size_in_mb, video_files_size_in_mb=video_files_size_in_mb,
        data_path=DEFAULT_DATA_PATH, video_path=DEFAULT_VIDEO_PATH if cameras else None, robot_type=robot_type,
        splits={"train": f"0:{len(episodes)}"})
    for cam in cameras:
        key = video_key(cam)
        first_video = out / DEFAULT_VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        info.features[key]["info"] = get_video_info(first_video, video_encoder=rgb_encoder_defaults())
    write_info(info, out)

    stats = floor_state_std(aggregate_stats(ep_stats_list))  # MEAN_STD z of the cleaned state within +-20
    stats[RAW_SENSORS] = frame_stats(np.concatenate(all_sensors))  # NaN-aware over all frames, not per episode
    write_stats({k: stats[k] for k in features if k in stats}, out)  # aggregate_stats' order is a set's

    (out / ARMDATA_META).write_text(json.dumps(armdata_meta, indent=1, allow_nan=False))
    create_lerobot_dataset_card(tags=["armdata", "simulation", str(armdata_meta.get("task", ""))],
                                dataset_info=info, dataset_description=card, license="apache-2.0",
                                paper="Collaborative Operation of Artificial Intelligence and Mechanical Arm "
                                      "Based on Transformer-XL (reproduced with armdata)").save(out / "README.md")
    return info
