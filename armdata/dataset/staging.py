"""Finished episodes of a build, saved one by one so that an interrupted build resumes where it stopped.

Layout: `<root>.partial/<simulation key>/ep-<attempt:06d>/` holding `arrays.pkl` (every per-frame array of the
Episode and its LeRobot-style stats, computed here in parallel rather than in the writer; a pickle, because
parsing ten .npy headers costs more than writing the whole episode to the dataset), one `<camera>.mp4` per camera (encoded by the worker that simulated the episode, with LeRobot's default
encoder settings) and `meta.json` (seed, task, success, length, the expert's plan, per-camera image stats). An
attempt whose kind of plan the recipe's `plans` leaves out has a `meta.json` only (`skipped`).

An episode directory is written under a temporary name and renamed into place, so it is either complete or
absent: a `kill -9` at any moment loses at most the episodes in flight. The simulation key hashes everything that
determines the episodes (env config, seed, cameras, and the simulator's source), so a staging directory is never
reused for a different recipe or simulator.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import armdata
from armdata.constants import (
    ACTION,
    COMMAND_BINS,
    DONE,
    JOINT_TARGET,
    RAW_SENSORS,
    REWARD,
    REWARD_TERMS,
    SIM_MOCAP_POS,
    SIM_QPOS,
    SIM_QVEL,
    SUCCESS,
)
from armdata.dataset.stats import frame_stats

# the staged array behind each frame feature of the dataset
SOURCES = {RAW_SENSORS: "sensors", SIM_QPOS: "qpos", SIM_QVEL: "qvel", SIM_MOCAP_POS: "mocap_pos",
           ACTION: "action_target", COMMAND_BINS: "action", JOINT_TARGET: "joint_target", REWARD: "reward",
           REWARD_TERMS: "reward_terms", DONE: "done", SUCCESS: "success_flags"}
ARRAY_FIELDS = ("sensors", "qpos", "qvel", "mocap_pos", "action", "joint_target", "action_target", "reward",
                "reward_terms", "done", "success_flags")
# Files whose content determines the episodes; a change invalidates staged episodes.
_SIM_SOURCES = ("sim", "envs", "experts", "rollout.py", "sensors.py", "actions.py", "config.py", "constants.py")


def simulator_fingerprint() -> str:
    h = hashlib.sha256()
    base = Path(armdata.__file__).parent
    for name in _SIM_SOURCES:
        p = base / name
        files = sorted(p.rglob("*")) if p.is_dir() else [p]
        for f in files:
            if f.is_file() and f.suffix in (".py", ".xml", ".json", ".yaml"):
                h.update(str(f.relative_to(base)).encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def simulation_key(env: dict, seed: int, cameras: tuple[str, ...], image_size: tuple[int, int],
                   behaviour: dict | None = None) -> str:
    d = {"env": env, "seed": seed, "cameras": list(cameras), "image_size": list(image_size),
         "simulator": simulator_fingerprint(), **({"behaviour": behaviour} if behaviour else {})}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class StagedEpisode:
    attempt: int  # index of the expert attempt (episode_seed(seed, attempt))
    seed: int
    task: str
    success: bool
    reason: str  # why the expert failed ("" if it succeeded)
    length: int
    sensor_names: list[str]
    videos: dict[str, Path]  # camera -> mp4 of this episode alone
    image_shapes: dict[str, tuple[int, int]]  # camera -> (height, width)
    image_stats: dict[str, dict]  # camera -> LeRobot image stats (lists, in [0, 1], shape (3, 1, 1))
    directory: Path
    plan: str = ""  # how the expert planned it at reset ("" for an expert with one kind of plan)
    skipped: bool = False  # stopped after planning: a kind of plan the recipe's `plans` leaves out (no frames)

    def load(self) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]]]:
        """(arrays, stats): every array, and `frame_stats` of each and of timestamp and frame_index."""
        d = pickle.loads((self.directory / "arrays.pkl").read_bytes())  # our own file, from `save`
        return d["arrays"], d["stats"]

    def arrays(self) -> dict[str, np.ndarray]:
        return self.load()[0]


class EpisodeStore:
    def __init__(self, directory: Path):
        self.directory = Path(directory)

    def _dir(self, attempt: int) -> Path:
        return self.directory / f"ep-{attempt:06d}"

    def finished(self) -> dict[int, StagedEpisode]:
        """Every complete staged episode, by attempt index."""
        out = {}
        if self.directory.is_dir():
            for d in sorted(self.directory.glob("ep-*")):
                if (d / "meta.json").is_file():
                    ep = self._load(d)
                    out[ep.attempt] = ep
        return out

    def get(self, attempt: int) -> StagedEpisode:
        return self._load(self._dir(attempt))

    def _load(self, d: Path) -> StagedEpisode:
        m = json.loads((d / "meta.json").read_text())
        return StagedEpisode(attempt=m["attempt"], seed=m["seed"], task=m["task"], success=m["success"],
                             reason=m["reason"], length=m["length"], sensor_names=m["sensor_names"],
                             videos={c: d / f"{c}.mp4" for c in m["cameras"]}, image_stats=m["image_stats"],
                             image_shapes={c: tuple(hw) for c, hw in m["image_shapes"].items()},
                             directory=d, plan=m.get("plan", ""), skipped=m.get("skipped", False))

    def save(self, attempt: int, episode, fps: int, video: dict | None = None) -> StagedEpisode:
        """Write `episode` (an armdata.rollout.Episode) atomically; `video`: encoder settings for its cameras."""
        with self._writing(attempt) as tmp:
            arrays = {k: np.asarray(getattr(episode, k)) for k in ARRAY_FIELDS}
            T = len(arrays["action"])
            stats = {k: frame_stats(v) for k, v in arrays.items()}  # here, in parallel, not in the writer
            stats["timestamp"] = frame_stats((np.arange(T) / fps).astype(np.float32))
            stats["frame_index"] = frame_stats(np.arange(T))
            with open(tmp / "arrays.pkl", "wb") as f:
                pickle.dump({"arrays": arrays, "stats": stats}, f, protocol=5)
            image_stats = {}
            if episode.images:
                from armdata.dataset.video import encode_video, image_stats as stats_of  # noqa: I001 - PyAV

                if video is None:
                    raise ValueError("an episode with camera images needs the video encoder settings")
            for cam, frames in episode.images.items():
                encode_video(frames, tmp / f"{cam}.mp4", fps, video)
                image_stats[cam] = {k: np.asarray(v).tolist() for k, v in stats_of(frames).items()}
            meta = {"attempt": attempt, "seed": int(episode.seed), "task": episode.task,
                    "success": bool(episode.success), "reason": "" if episode.success else str(episode.reason or "time limit"),
                    "length": int(len(episode.action)),
                    "sensor_names": list(episode.sensor_names), "cameras": list(episode.images),
                    "image_shapes": {c: list(v.shape[1:3]) for c, v in episode.images.items()},
                    "image_stats": image_stats, "plan": episode.plan}
            (tmp / "meta.json").write_text(json.dumps(meta))
        return self._load(self._dir(attempt))

    def skip(self, attempt: int, skipped) -> StagedEpisode:
        """Record an attempt stopped after planning (an armdata.rollout.SkippedAttempt), so that a resumed build
        does not plan it again; it has no frames and is never kept."""
        with self._writing(attempt) as tmp:
            meta = {"attempt": attempt, "seed": int(skipped.seed), "task": "", "success": False,
                    "reason": f"plan {skipped.plan!r} not asked for", "length": 0, "sensor_names": [],
                    "cameras": [], "image_shapes": {}, "image_stats": {}, "plan": skipped.plan, "skipped": True}
            (tmp / "meta.json").write_text(json.dumps(meta))
        return self._load(self._dir(attempt))

    @contextlib.contextmanager
    def _writing(self, attempt: int):
        """A temporary directory for attempt `attempt`, renamed into place (atomic) once the block completes and
        removed if it raises."""
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-ep-{attempt:06d}-", dir=self.directory))
        try:
            yield tmp
            final = self._dir(attempt)
            try:
                os.rename(tmp, final)
            except OSError:
                if not (final / "meta.json").is_file():  # a stale incomplete copy cannot exist; re-raise
                    raise
                shutil.rmtree(tmp)  # another process staged the same (identical) episode first
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise

    def remove(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)
