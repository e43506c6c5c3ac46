"""Finished episodes of a build, saved one by one so that an interrupted build resumes where it stopped.

Layout: `<root>.partial/<simulation key>/ep-<attempt:06d>/` holding `arrays.npz` (every per-frame array of the
Episode), one `<camera>.mp4` per camera (encoded by the worker that simulated the episode, with LeRobot's default
encoder settings) and `meta.json` (seed, task, success, length, per-camera image stats).

An episode directory is written under a temporary name and renamed into place, so it is either complete or
absent: a `kill -9` at any moment loses at most the episodes in flight. The simulation key hashes everything that
determines the episodes (env config, seed, cameras, and the simulator's source), so a staging directory is never
reused for a different recipe or simulator.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import armdata

ARRAY_FIELDS = ("sensors", "qpos", "qvel", "mocap_pos", "action", "joint_target", "reward", "reward_terms", "done",
                "success_flags")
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


def simulation_key(env: dict, seed: int, cameras: tuple[str, ...], image_size: tuple[int, int]) -> str:
    d = {"env": env, "seed": seed, "cameras": list(cameras), "image_size": list(image_size),
         "simulator": simulator_fingerprint()}
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class StagedEpisode:
    attempt: int  # index of the expert attempt (episode_seed(seed, attempt))
    seed: int
    task: str
    success: bool
    length: int
    sensor_names: list[str]
    videos: dict[str, Path]  # camera -> mp4 of this episode alone
    image_stats: dict[str, dict]  # camera -> LeRobot image stats (lists, in [0, 1], shape (3, 1, 1))
    directory: Path

    def arrays(self) -> dict[str, np.ndarray]:
        with np.load(self.directory / "arrays.npz") as z:
            return {k: z[k] for k in ARRAY_FIELDS}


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
                             length=m["length"], sensor_names=m["sensor_names"],
                             videos={c: d / f"{c}.mp4" for c in m["cameras"]}, image_stats=m["image_stats"],
                             directory=d)

    def save(self, attempt: int, episode, fps: int) -> StagedEpisode:
        """Write `episode` (an armdata.rollout.Episode) atomically; returns what was staged."""
        self.directory.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-ep-{attempt:06d}-", dir=self.directory))
        try:
            np.savez(tmp / "arrays.npz", **{k: np.asarray(getattr(episode, k)) for k in ARRAY_FIELDS})
            image_stats = {}
            if episode.images:
                from armdata.dataset import video  # PyAV + lerobot: only for episodes with cameras
            for cam, frames in episode.images.items():
                video.encode_video(frames, tmp / f"{cam}.mp4", fps)
                image_stats[cam] = {k: np.asarray(v).tolist() for k, v in video.image_stats(frames).items()}
            meta = {"attempt": attempt, "seed": int(episode.seed), "task": episode.task,
                    "success": bool(episode.success), "length": int(len(episode.action)),
                    "sensor_names": list(episode.sensor_names), "cameras": list(episode.images),
                    "image_stats": image_stats}
            (tmp / "meta.json").write_text(json.dumps(meta))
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
        return self._load(self._dir(attempt))

    def remove(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)
