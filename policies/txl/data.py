"""Whole-episode loading of armdata datasets and Transformer-XL segment batches for pretraining.

Datasets are read once, column by column, straight from their parquet files (`<root>/data/**/*.parquet`, with
pyarrow): LeRobot's per-item `delta_timestamps` path is pure Python per item (~375 frames/s here), far too slow
for long contexts. The batcher then walks several episodes in parallel lanes, segment after segment in time order,
so the model's memory can be carried from one segment to the next (true Transformer-XL training, not independent
random windows).

Camera frames (policies with `policy.cameras`) are decoded once per video file with PyAV and kept per episode as
uint8 (T, N, 3, h, w): 27 KiB per 96 px frame and camera, so 10^5 frames take ~2.7 GB of memory.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from armdata.actions import CommandCodec
from armdata.cleaning import CleaningStats
from armdata.constants import ARMDATA_META, COMMAND_BINS, OBS_ENV_STATE, OBS_IMAGES, OBS_STATE, RAW_SENSORS
from armdata.dataset.layout import OldLayoutError, check_format


class DatasetError(ValueError):
    """A dataset given to pretraining is missing, malformed or inconsistent with the others."""


@dataclass
class DatasetMeta:
    """What pretraining needs from a dataset's meta/info.json and meta/armdata.json."""

    root: Path
    fps: int
    state_names: list[str]
    n_actions: int
    codec: CommandCodec
    cleaning: CleaningStats | None
    armdata: dict  # the whole meta/armdata.json (recipe, provenance, ...)
    info: dict  # the whole meta/info.json
    image_shapes: dict[str, tuple[int, int, int]]  # camera -> (3, h, w) of its video

    @property
    def cameras(self) -> list[str]:
        return list(self.image_shapes)

    @property
    def nvec(self) -> list[int]:
        return [int(k) for k in self.codec.nvec]

    @property
    def task(self) -> str | None:
        env = (self.armdata.get("recipe") or {}).get("env") or {}
        return (env.get("task") or {}).get("type") or self.armdata.get("task")


def read_armdata_meta(root: Path) -> DatasetMeta:
    root = Path(root)
    info_path, meta_path = root / "meta" / "info.json", root / ARMDATA_META
    missing = [str(p) for p in (info_path, meta_path) if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"{root} is not an armdata dataset: missing {', '.join(missing)} "
                                "(build one with `armdata build recipes/<task>.yaml`)")
    info = json.loads(info_path.read_text())
    try:  # a dataset of an older layout: `armdata migrate` it
        meta = check_format(root, json.loads(meta_path.read_text()))
    except OldLayoutError as e:
        raise DatasetError(str(e)) from None
    feats = info.get("features", {})
    problems = []
    parts = state_keys(feats)  # the policy's state: observation.state + observation.environment_state, joined
    if not parts or any(feats[k].get("dtype") != "float32" for k in parts):
        problems.append(f"features {OBS_STATE!r} / {OBS_ENV_STATE!r} (float32) are missing from meta/info.json")
    if COMMAND_BINS not in feats or feats[COMMAND_BINS].get("dtype") != "int64":
        problems.append(f"feature {COMMAND_BINS!r} (int64 command bins) is missing from meta/info.json")
    if "actions" not in meta:
        problems.append(f"{ARMDATA_META} has no 'actions' (the command codec)")
    if problems:
        raise DatasetError(f"dataset {root}: " + "; ".join(problems))
    codec = CommandCodec.from_dict(meta["actions"])
    n_actions = int(feats[COMMAND_BINS]["shape"][0])
    if n_actions != len(codec.nvec):
        raise DatasetError(f"dataset {root}: {COMMAND_BINS} has {n_actions} entries but the command codec has "
                           f"{len(codec.nvec)} heads ({codec.nvec.tolist()})")
    state_names = [n for k in parts for n in (feats[k].get("names") or [f"{k}.{i}" for i in range(feats[k]["shape"][0])])]
    cleaning = meta.get("cleaning") or None
    if cleaning is not None and "stats" in cleaning:  # {"config", "stats", "report"} as `armdata build` writes it
        cleaning = cleaning["stats"]
    cleaning = CleaningStats.from_dict(cleaning) if cleaning else None
    image_shapes = {}
    for key, ft in feats.items():
        if key.startswith(OBS_IMAGES + ".") and ft.get("dtype") in ("video", "image"):
            dims = dict(zip(ft.get("names") or ["height", "width", "channels"], ft["shape"]))
            image_shapes[key.removeprefix(OBS_IMAGES + ".")] = (int(dims["channels"]), int(dims["height"]),
                                                                 int(dims["width"]))
    return DatasetMeta(root=root, fps=int(info["fps"]), state_names=list(state_names), n_actions=n_actions,
                       codec=codec, cleaning=cleaning, armdata=meta, info=info, image_shapes=image_shapes)


def state_keys(features: dict) -> list[str]:
    """The dataset features whose columns, joined in this order, are the cleaned state a policy reads."""
    return [k for k in (OBS_STATE, OBS_ENV_STATE) if k in features]


@dataclass
class Episode:
    states: np.ndarray  # (T, D) float32, cleaned and normalised
    actions: np.ndarray  # (T, A) int64
    dataset: int  # index of its dataset in the list given to pretraining
    index: int  # episode_index within its dataset
    images: np.ndarray | None = None  # (T, N, 3, h, w) uint8: the policy's cameras, in policy.cameras order

    def __len__(self) -> int:
        return len(self.states)


def _fixed_list(col, dtype) -> np.ndarray:
    col = col.combine_chunks()
    width = col.type.list_size
    return np.asarray(col.values.to_numpy(zero_copy_only=False), dtype=dtype).reshape(-1, width)


def load_episodes(meta: DatasetMeta, dataset_id: int = 0, reference: CleaningStats | None = None,
                  cameras: list[str] | tuple[str, ...] = ()) -> list[Episode]:
    """Every episode of a dataset, in episode order. With `reference` cleaning statistics that differ from the
    dataset's own, the state is recomputed from the raw sensors with the reference transform. `cameras`: also
    decode those cameras' frames into `Episode.images`."""
    check_cameras(meta, cameras)
    files = sorted((meta.root / "data").glob("**/*.parquet"))
    if not files:
        raise DatasetError(f"dataset {meta.root}: no parquet files under data/")
    reclean = reference is not None and meta.cleaning is not None and reference.to_dict() != meta.cleaning.to_dict()
    parts = state_keys(meta.info.get("features", {}))
    cols = ["episode_index", "frame_index", COMMAND_BINS] + ([RAW_SENSORS] if reclean else parts)
    try:
        table = pq.read_table(files, columns=cols) if len(files) > 1 else pq.read_table(files[0], columns=cols)
    except Exception as e:  # pyarrow raises several types; the message names the column or file
        raise DatasetError(f"dataset {meta.root}: cannot read columns {cols} from data/: {e}") from e
    ep = table.column("episode_index").to_numpy()
    fr = table.column("frame_index").to_numpy()
    actions = _fixed_list(table.column(COMMAND_BINS), np.int64)
    if reclean:
        x = _fixed_list(table.column(RAW_SENSORS), np.float64)
    else:
        x = np.concatenate([_fixed_list(table.column(k), np.float32) for k in parts], axis=1)
    order = np.lexsort((fr, ep))
    ep, fr, actions, x = ep[order], fr[order], actions[order], x[order]
    bounds = np.flatnonzero(np.diff(ep)) + 1
    episodes = []
    for s, e in zip(np.r_[0, bounds], np.r_[bounds, len(ep)]):
        if not np.array_equal(fr[s:e], np.arange(e - s)):
            raise DatasetError(f"dataset {meta.root}: episode {ep[s]} has frame_index gaps or duplicates")
        states = reference.transform(x[s:e]) if reclean else x[s:e]
        episodes.append(Episode(np.ascontiguousarray(states, dtype=np.float32), np.ascontiguousarray(actions[s:e]),
                                dataset_id, int(ep[s])))
    nvec = meta.codec.nvec
    for e in episodes:
        if (e.actions < 0).any() or (e.actions >= nvec).any():
            raise DatasetError(f"dataset {meta.root}: episode {e.index} has command bins outside "
                               f"[0, {nvec.tolist()})")
        if not np.isfinite(e.states).all():
            raise DatasetError(f"dataset {meta.root}: episode {e.index} has non-finite {' + '.join(parts)} values")
    if cameras:
        per_cam = [episode_frames(meta, c, {e.index: len(e) for e in episodes}) for c in cameras]
        for e in episodes:
            e.images = np.ascontiguousarray(np.stack([f[e.index] for f in per_cam], axis=1).transpose(0, 1, 4, 2, 3))
    return episodes


def check_cameras(meta: DatasetMeta, cameras: list[str] | tuple[str, ...]) -> None:
    """DatasetError unless the dataset has every camera a policy is to see (`policy.cameras`)."""
    if any(c not in meta.image_shapes for c in cameras):
        raise DatasetError(f"policy.cameras={list(cameras)!r} is invalid: allowed cameras of the dataset {meta.root} "
                           f"({meta.cameras or 'it has none: build it with --camera.enabled=true'})")


def episode_frames(meta: DatasetMeta, camera: str, lengths: dict[int, int]) -> dict[int, np.ndarray]:
    """episode_index -> (T, h, w, 3) uint8 frames of one camera. Each video file (episodes back to back) is decoded
    once, in order; an episode's frames are those at from_timestamp + i / fps."""
    import av

    key = f"{OBS_IMAGES}.{camera}"
    cols = ["episode_index", f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"]
    files = sorted((meta.root / "meta" / "episodes").glob("**/*.parquet"))
    try:
        rows = pq.read_table(files, columns=cols).to_pylist() if files else []
    except Exception as e:  # pyarrow raises several types; the message names the column
        raise DatasetError(f"dataset {meta.root}: cannot read {cols} from meta/episodes: {e}") from e
    by_file: dict[tuple[int, int], list[tuple[int, float]]] = {}
    for r in rows:
        if r["episode_index"] in lengths:
            by_file.setdefault((r[cols[1]], r[cols[2]]), []).append((r["episode_index"], r[cols[3]]))
    out: dict[int, np.ndarray] = {}
    fps = meta.fps
    for (chunk, file), eps in sorted(by_file.items()):
        path = meta.root / meta.info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file)
        frames: dict[int, np.ndarray] = {}  # frame number in the file (round(t * fps)) -> image
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for f in container.decode(stream):
                if f.pts is not None:
                    frames[round(float(f.pts * stream.time_base) * fps)] = f.to_ndarray(format="rgb24")
        for ep, t0 in eps:
            first, T = round(t0 * fps), lengths[ep]
            clip = [frames.get(first + i) for i in range(T)]
            if any(c is None for c in clip):
                raise DatasetError(f"dataset {meta.root}: {path.name} lacks frames of episode {ep} "
                                   f"({sum(c is not None for c in clip)} of {T} from t={t0:.3f} s)")
            out[ep] = np.stack(clip)
    missing = sorted(set(lengths) - set(out))
    if missing:
        raise DatasetError(f"dataset {meta.root}: meta/episodes has no {key} video for episodes {missing[:8]}")
    return out


def load_datasets(roots: list[str | Path], cameras: list[str] | tuple[str, ...] = ()
                  ) -> tuple[DatasetMeta, list[list[Episode]]]:
    """Load several datasets for one policy. The first is the reference: its cleaning statistics and command
    codec go into the policy folder. The others must have the same state channels and codec; if their cleaning
    statistics differ, their states are recomputed from the raw sensors with the reference transform, so that
    every training state is what the policy's preprocessor will produce live. `cameras`: every dataset must have
    them, at one frame size; their frames are loaded too."""
    if not roots:
        raise DatasetError("no dataset given: pass --dataset=PATH (several: --dataset=A --dataset=B)")
    metas = [read_armdata_meta(Path(r)) for r in roots]
    ref = metas[0]
    for m in metas[1:]:
        if m.codec.to_dict() != ref.codec.to_dict():
            raise DatasetError(f"datasets {ref.root} and {m.root} use different command codecs "
                               f"({ref.codec.to_dict()} vs {m.codec.to_dict()}): one policy has one command set")
        if m.state_names != ref.state_names:
            raise DatasetError(f"datasets {ref.root} and {m.root} have different {OBS_STATE} channels "
                               f"({ref.state_names} vs {m.state_names})")
        if ref.cleaning is not None and m.cleaning is not None and m.cleaning.names_in != ref.cleaning.names_in:
            raise DatasetError(f"datasets {ref.root} and {m.root} have different raw sensor channels")
    for m in metas:  # every dataset before any is loaded
        check_cameras(m, cameras)
    shapes = {(str(m.root), c): m.image_shapes.get(c) for m in metas for c in cameras}
    if len({s for s in shapes.values() if s is not None}) > 1:
        raise DatasetError(f"camera frames differ in size across datasets {roots}: {shapes} (one policy takes one "
                           "frame size)")
    return ref, [load_episodes(m, i, ref.cleaning, cameras) for i, m in enumerate(metas)]


def split_episodes(per_dataset: list[list[Episode]], val_fraction: float,
                   seed: int) -> tuple[list[Episode], list[Episode]]:
    """Train/validation split by episode (never inside one), per dataset, seeded. At least one validation episode
    per dataset when val_fraction > 0 and the dataset has two or more episodes."""
    train, val = [], []
    for i, eps in enumerate(per_dataset):
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1, i)))
        perm = rng.permutation(len(eps))
        n_val = int(round(val_fraction * len(eps)))
        if val_fraction > 0 and len(eps) >= 2:
            n_val = min(max(n_val, 1), len(eps) - 1)
        val_ids = set(perm[:n_val].tolist())
        for j, e in enumerate(eps):
            (val if j in val_ids else train).append(e)
    return train, val


@dataclass
class SegmentBatch:
    states: np.ndarray  # (B, S, D) float32, zero where padded
    actions: np.ndarray  # (B, S, A) int64
    valid: np.ndarray  # (B, S) bool: real steps (a lane's episode ends mid-segment: the rest is padding)
    reset: np.ndarray  # (B,) bool: the lane starts a new episode (or has run dry): clear its memory first
    images: np.ndarray | None = None  # (B, S, N, 3, h, w) uint8, when the episodes have camera frames
    # with ahead = n > 0: each step's next n commands in its episode (B, S, n, A) int64, past the segment's end
    # too, and which of them exist (B, S, n) bool (none after the episode's last step)
    ahead: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())


def plan_lanes(lengths: list[int], n_lanes: int, seg_len: int, order: np.ndarray) -> list[list[int]]:
    """Episodes per lane: in `order`, each to the lane with the fewest segments so far (balanced lanes end at
    about the same time, so little of the batch is padding)."""
    lanes: list[list[int]] = [[] for _ in range(min(n_lanes, len(lengths)))]
    load = np.zeros(len(lanes), dtype=np.int64)
    for i in order:
        b = int(np.argmin(load))
        lanes[b].append(int(i))
        load[b] += -(-lengths[i] // seg_len)
    return lanes


def iterate_segments(episodes: list[Episode], n_lanes: int, seg_len: int, order: np.ndarray | None = None,
                     ahead: int = 0):
    """Yield `SegmentBatch`es: each lane plays its episodes' segments in time order; an episode always starts at a
    segment boundary (with its lane's memory reset), so a segment never mixes two episodes. `ahead` > 0:
    `SegmentBatch.ahead` (the targets of an action-chunk policy's later heads)."""
    if not episodes:
        return
    order = np.arange(len(episodes)) if order is None else order
    lanes = plan_lanes([len(e) for e in episodes], n_lanes, seg_len, order)
    B, D, A = len(lanes), episodes[0].states.shape[1], episodes[0].actions.shape[1]
    cursor = [0] * B  # position in the lane's current episode
    current = [0] * B  # index into the lane's list
    while True:
        states = np.zeros((B, seg_len, D), dtype=np.float32)
        actions = np.zeros((B, seg_len, A), dtype=np.int64)
        valid = np.zeros((B, seg_len), dtype=bool)
        reset = np.zeros(B, dtype=bool)
        im0 = episodes[0].images
        images = None if im0 is None else np.zeros((B, seg_len, *im0.shape[1:]), dtype=np.uint8)
        later = np.zeros((B, seg_len, ahead, A), dtype=np.int64) if ahead else None
        later_ok = np.zeros((B, seg_len, ahead), dtype=bool) if ahead else None
        live = False
        for b in range(B):
            if current[b] < len(lanes[b]) and cursor[b] >= len(episodes[lanes[b][current[b]]]):
                current[b] += 1
                cursor[b] = 0
            if current[b] >= len(lanes[b]):
                reset[b] = True  # dry lane: all padding, empty memory
                continue
            e = episodes[lanes[b][current[b]]]
            t = cursor[b]
            reset[b] = t == 0
            n = min(seg_len, len(e) - t)
            states[b, :n] = e.states[t:t + n]
            actions[b, :n] = e.actions[t:t + n]
            if images is not None:
                images[b, :n] = e.images[t:t + n]
            if later is not None:
                idx = np.arange(t, t + n)[:, None] + np.arange(1, ahead + 1)  # (n, ahead) steps of the episode
                later[b, :n] = e.actions[np.minimum(idx, len(e) - 1)]
                later_ok[b, :n] = idx < len(e)
            valid[b, :n] = True
            cursor[b] = t + n
            live = True
        if not live:
            return
        yield SegmentBatch(states, actions, valid, reset, images, None if later is None else (later, later_ok))
