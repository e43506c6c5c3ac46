"""Read episodes of an armdata dataset (LeRobot v3 layout) straight from its files, for the viewer.

    meta/info.json                   fps, features (names of the sensor channels), data/video path templates
    meta/episodes/chunk-*/file-*.parquet   per episode: length, data file, video file and time window
    meta/armdata.json                the recipe (its `env` rebuilds the scene), per-episode seeds
    data/chunk-*/file-*.parquet      one row per frame (a row group per episode)
    videos/<key>/chunk-*/file-*.mp4  episodes' videos back to back

Frames are read with pyarrow (only the columns the viewer shows, only the episode's row group), without LeRobot's
`LeRobotDataset` (which decodes every video frame through torch). AV1 video, what LeRobot's default encoder
writes, is passed to rerun as the mp4's own samples (no decoding, no re-encoding); other codecs are decoded with
PyAV and shown as images.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from armdata.config import EnvConfig
from armdata.constants import (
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
    SUCCESS,
)
from armdata.errors import ConfigError
from armdata.viz.episode import EncodedVideo, EpisodeData

_COLUMNS = (SIM_QPOS, SIM_MOCAP_POS, RAW_SENSORS, OBS_STATE, OBS_ENV_STATE, COMMAND_BINS, JOINT_TARGET, REWARD, REWARD_TERMS, DONE,
            SUCCESS)
_PASS_THROUGH = {"av1": "av1", "libdav1d": "av1", "libaom-av1": "av1"}  # PyAV decoder name -> VideoStream codec


def _numpy(col: pa.ChunkedArray, T: int) -> np.ndarray:
    """A (fixed-size list or scalar) arrow column -> (T, D) or (T,) numpy array."""
    arr = col.combine_chunks()
    if pa.types.is_fixed_size_list(arr.type):
        return np.asarray(arr.flatten().to_numpy(zero_copy_only=False)).reshape(T, arr.type.list_size)
    return np.asarray(arr.to_numpy(zero_copy_only=False)).reshape(T)


class ArmDataset:
    """An armdata dataset on disk; `episode(i)` loads one episode as `EpisodeData`."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            what = "does not exist" if not self.root.exists() else f"has no {info_path.relative_to(self.root)}"
            raise ConfigError(f"dataset {str(root)!r} is invalid: the path {what}; allowed: the root directory "
                              "of a dataset written by `armdata build` (it holds meta/info.json)")
        meta_path = self.root / ARMDATA_META
        if not meta_path.is_file():
            raise ConfigError(f"dataset {str(root)!r} is invalid: no {ARMDATA_META} (not built by `armdata build`); "
                              "the viewer needs its recipe to rebuild the scene")
        self.info = json.loads(info_path.read_text())
        from armdata.dataset.layout import check_format

        self.meta = check_format(self.root, json.loads(meta_path.read_text()))
        self.fps = float(self.info["fps"])
        features = self.info["features"]
        self.features = features
        self.sensor_names = list(features[RAW_SENSORS]["names"])
        self._state_keys = [k for k in (OBS_STATE, OBS_ENV_STATE) if k in features]
        self.state_names = [n for k in self._state_keys for n in (features[k].get("names") or [])]
        self.video_keys = [k for k, v in features.items() if v.get("dtype") == "video"]
        ep_files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise ConfigError(f"dataset {str(root)!r} is invalid: no meta/episodes/chunk-*/file-*.parquet")
        table = pa.concat_tables([pq.read_table(f, columns=self._episode_columns(f)) for f in ep_files])
        self.episodes = sorted(table.to_pylist(), key=lambda r: r["episode_index"])
        self._env_cfg: EnvConfig | None = None

    def _episode_columns(self, path: Path) -> list[str]:
        names = pq.read_schema(path).names
        return [n for n in names if not n.startswith("stats/")]

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def name(self) -> str:
        return self.meta.get("recipe", {}).get("name") or self.root.name

    @property
    def env_config(self) -> EnvConfig:
        """The env config the episodes ran with (the recipe's `env` in meta/armdata.json)."""
        if self._env_cfg is None:
            import draccus

            self._env_cfg = draccus.decode(EnvConfig, self.meta["recipe"]["env"])
        return self._env_cfg

    @property
    def cameras(self) -> list[str]:
        return [k.removeprefix(OBS_IMAGES + ".") for k in self.video_keys]

    def check_index(self, index: int) -> None:
        if not 0 <= index < len(self):
            raise ConfigError(f"episode={index} is invalid: the dataset {str(self.root)!r} has {len(self)} episodes; "
                              f"allowed 0..{len(self) - 1}")

    def episode(self, index: int) -> EpisodeData:
        self.check_index(index)
        row = self.episodes[index]
        T = int(row["length"])
        path = self.root / self.info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                        file_index=row["data/file_index"])
        available = set(pq.read_schema(path).names)
        cols = [c for c in _COLUMNS if c in available]
        table = pq.read_table(path, columns=cols + ["episode_index", "frame_index"],
                              filters=[("episode_index", "=", index)])
        if table.num_rows != T:
            raise ConfigError(f"dataset {str(self.root)!r} is invalid: episode {index} has {table.num_rows} rows "
                              f"in {path.name}, meta/episodes says {T}")
        order = np.argsort(table["frame_index"].to_numpy())
        a = {c: _numpy(table[c], T)[order] for c in cols}
        videos, images = {}, {}
        for key in self.video_keys:
            cam = key.removeprefix(OBS_IMAGES + ".")
            clip = self._video(key, row, T)
            (videos if isinstance(clip, EncodedVideo) else images)[cam] = clip
        seed = next((e.get("seed") for e in self.meta.get("episodes", []) if e.get("episode_index") == index), None)
        # the cleaned state vector (what a Transformer-XL reads): observation.state + observation.environment_state
        state = (np.concatenate([a[k] for k in self._state_keys], axis=1)
                 if self._state_keys and all(k in a for k in self._state_keys) else None)
        task = (row.get("tasks") or [""])[0]
        return EpisodeData(
            fps=self.fps, qpos=a[SIM_QPOS], mocap_pos=a.get(SIM_MOCAP_POS), sensor_names=self.sensor_names,
            sensors=a[RAW_SENSORS], state_names=self.state_names if state is not None else [], state=state,
            action=a[COMMAND_BINS].astype(np.int64), joint_target=a[JOINT_TARGET],
            reward=a[REWARD].reshape(T), reward_terms=a[REWARD_TERMS], done=a[DONE].reshape(T).astype(bool),
            success=a[SUCCESS].reshape(T).astype(bool), videos=videos, images=images,
            reward_term_names=tuple(self.features.get(REWARD_TERMS, {}).get("names") or REWARD_TERM_NAMES),
            description=f"episode {index}" + (f" (seed {seed})" if seed is not None else "") + f": {task}")

    def _video(self, key: str, row: dict, T: int) -> EncodedVideo | np.ndarray:
        """The episode's frames of one camera: its AV1 samples, or decoded (T, H, W, 3) frames for other codecs."""
        import av

        path = self.root / self.info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                         file_index=row[f"videos/{key}/file_index"])
        t0 = float(row[f"videos/{key}/from_timestamp"])
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            codec = _PASS_THROUGH.get(stream.codec_context.name)
            tb = stream.time_base
            samples: dict[int, bytes] = {}
            keyframe0 = False
            for packet in container.demux(stream):
                if packet.pts is None or packet.size == 0:
                    continue
                i = round((float(packet.pts * tb) - t0) * self.fps)
                if 0 <= i < T:
                    samples[i] = bytes(packet)
                    keyframe0 |= i == 0 and packet.is_keyframe
            width, height = stream.width, stream.height
        if codec is not None and keyframe0 and sorted(samples) == list(range(T)):
            return EncodedVideo(codec=codec, samples=[samples[i] for i in range(T)], width=width, height=height)
        return self._decode(path, t0, T)

    def _decode(self, path: Path, t0: float, T: int) -> np.ndarray:
        import av

        frames: dict[int, np.ndarray] = {}
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            container.seek(int(max(0.0, t0 - 1.0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                if frame.pts is None:
                    continue
                i = round((float(frame.pts * stream.time_base) - t0) * self.fps)
                if i >= T:
                    break
                if i >= 0:
                    frames[i] = frame.to_ndarray(format="rgb24")
        if sorted(frames) != list(range(T)):
            raise ConfigError(f"dataset {str(self.root)!r} is invalid: {path.name} holds {len(frames)} of the "
                              f"episode's {T} frames from t={t0:.3f} s")
        return np.stack([frames[i] for i in range(T)])
