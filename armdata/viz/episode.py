"""`EpisodeData`: one episode's arrays, whatever produced them (a dataset on disk, an expert or a policy rollout).

The viewer's logger takes only this, so `armdata view` (datasets) and a future `armdata eval --rerun` (rollouts,
with the policy's per-joint command probabilities or Q-values) share every line of the logging code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from armdata.constants import REWARD_TERM_NAMES


@dataclass
class EncodedVideo:
    """A camera's frames as encoded samples, one per frame (from a dataset's mp4, without re-encoding)."""

    codec: str  # "av1" | "h264" | "h265" (rerun's VideoStream codecs)
    samples: list[bytes]  # one per frame; the first is a keyframe
    width: int
    height: int


@dataclass
class EpisodeData:
    """Everything the viewer shows for one episode of T frames (frame t: observation before action t).

    `images` holds decoded frames (rollouts), `videos` encoded ones (datasets); a camera is in one of them.
    `command_probs` / `q_values`: the policy's output per action dimension, either one (T, n_dims, K) array or a
    sequence of (T, K_d) arrays (so the gripper's 2 classes can sit beside K joint bins).
    """

    fps: float
    qpos: np.ndarray  # (T, nq) float64 simulator joint positions
    sensor_names: list[str]
    sensors: np.ndarray  # (T, D_raw) raw readings, NaN = dropped
    action: np.ndarray  # (T, n_joints + 1) int: command bin per joint, then gripper 0/1
    joint_target: np.ndarray  # (T, n_joints + 1) continuous joint targets (rad), gripper 0/1
    reward: np.ndarray  # (T,)
    reward_terms: np.ndarray  # (T, len(REWARD_TERM_NAMES))
    done: np.ndarray  # (T,) bool
    success: np.ndarray  # (T,) bool
    mocap_pos: np.ndarray | None = None  # (T, nmocap * 3) float64; None for a scene without mocap bodies
    state_names: list[str] = field(default_factory=list)
    state: np.ndarray | None = None  # (T, D_state) cleaned, normalised sensors (observation.state)
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> (T, H, W, 3) uint8
    videos: dict[str, EncodedVideo] = field(default_factory=dict)  # camera -> encoded frames
    command_probs: np.ndarray | Sequence[np.ndarray] | None = None
    q_values: np.ndarray | Sequence[np.ndarray] | None = None
    reward_term_names: tuple[str, ...] = REWARD_TERM_NAMES
    description: str = ""  # e.g. "episode 3 (seed 123): grasp: pick up the cube ..."
    reason: str = ""  # why the episode failed, if known

    def __post_init__(self):
        T = self.length
        problems = []

        def want(name, arr, shape):
            if arr is None:
                return
            a = np.asarray(arr)
            if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
                problems.append(f"{name} has shape {a.shape}, expected {tuple('*' if s is None else s for s in shape)}")

        action = np.asarray(self.action)
        if action.ndim != 2 or not np.issubdtype(action.dtype, np.integer):
            raise ValueError(f"invalid episode data: action must be a (T, n_joints + 1) integer array, got "
                             f"{action.dtype} {action.shape}")
        want("qpos", self.qpos, (T, None))
        want("sensors", self.sensors, (T, len(self.sensor_names)))
        want("joint_target", self.joint_target, (T, action.shape[1]))
        want("reward", self.reward, (T,))
        want("reward_terms", self.reward_terms, (T, len(self.reward_term_names)))
        want("done", self.done, (T,))
        want("success", self.success, (T,))
        want("mocap_pos", self.mocap_pos, (T, None))
        if self.state is not None:
            want("state", self.state, (T, len(self.state_names)))
        for cam, img in self.images.items():
            want(f"images[{cam!r}]", img, (T, None, None, 3))
        for cam, vid in self.videos.items():
            if len(vid.samples) != T:
                problems.append(f"videos[{cam!r}] has {len(vid.samples)} samples, expected {T}")
        both = set(self.images) & set(self.videos)
        if both:
            problems.append(f"cameras {sorted(both)} are in both images and videos")
        for name in ("command_probs", "q_values"):
            for d, a in enumerate(self.policy_output(name)):
                want(f"{name}[dim {d}]", a, (T, None))
        if not self.fps > 0:
            problems.append(f"fps={self.fps!r} must be > 0")
        if problems:
            raise ValueError("invalid episode data: " + "; ".join(problems))

    @property
    def length(self) -> int:
        return len(self.action)

    @property
    def cameras(self) -> list[str]:
        return [*self.videos, *self.images]

    def policy_output(self, name: str) -> list[np.ndarray]:
        """`command_probs` or `q_values` as a list of (T, K_d) arrays, one per action dimension ([] if absent)."""
        v = getattr(self, name)
        if v is None:
            return []
        if isinstance(v, np.ndarray):
            if v.ndim != 3:
                raise ValueError(f"{name} must be (T, n_dims, K) or a list of (T, K_d) arrays, got shape {v.shape}")
            return [v[:, d, :] for d in range(v.shape[1])]
        return [np.asarray(a) for a in v]

    @classmethod
    def from_rollout(cls, episode, fps: float, *, state: np.ndarray | None = None,
                     state_names: Sequence[str] = (), command_probs=None, q_values=None,
                     description: str = "") -> EpisodeData:
        """From an `armdata.rollout.Episode` (an expert or a policy rollout), plus what a policy adds."""
        return cls(fps=fps, qpos=episode.qpos, sensor_names=list(episode.sensor_names), sensors=episode.sensors,
                   action=episode.action, joint_target=episode.joint_target, reward=episode.reward,
                   reward_terms=episode.reward_terms, done=episode.done, success=episode.success_flags,
                   mocap_pos=episode.mocap_pos if episode.mocap_pos.size else None,
                   state_names=list(state_names), state=state, images=dict(episode.images),
                   command_probs=command_probs, q_values=q_values,
                   description=description or f"seed {episode.seed}: {episode.task}", reason=episode.reason)
