"""Discrete joint commands (paper 3.2.3: control as multi-class classification), both directions.

An action is an int64 vector of length n_joints + 1:
  * action[j] for j < n_joints is a bin index in [0, K): the change of joint j's position target this control
    step is `deltas[action[j]]` radians. K is odd and bin K // 2 is exactly zero ("hold").
  * action[n_joints] is the gripper command: 0 = open, 1 = close.

The deltas are symmetric. With spacing "geometric" they grow geometrically from `min_delta` to `max_delta`,
which gives fine control near the target and speed far from it; "linear" spaces them evenly.

Encoding a continuous target change picks the nearest bin. Experts track their planned trajectory through
`encode_tracking`, which quantises the *remaining* error against the integrated command target, so the
quantisation error never accumulates along an episode.

This one mapping is used by the environments (decode), the experts (encode) and the policies (class counts
and bin values live in the saved processor files).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from armdata.errors import check, check_choice


@dataclass
class ActionConfig:
    bins: int = 11  # K: command classes per joint; odd, so that the middle bin is "hold"
    max_delta: float = 0.06  # rad per control step of the largest bin
    min_delta: float = 0.003  # rad per control step of the smallest non-zero bin (geometric spacing)
    spacing: str = "geometric"  # "geometric" | "linear"

    def __post_init__(self):
        check(isinstance(self.bins, int) and self.bins >= 3 and self.bins % 2 == 1,
              "actions.bins", self.bins, "an odd integer >= 3 (the middle bin is the zero change)")
        check(0 < self.max_delta <= 0.5, "actions.max_delta", self.max_delta, "0 < max_delta <= 0.5 rad/step")
        check(0 < self.min_delta <= self.max_delta, "actions.min_delta", self.min_delta,
              f"0 < min_delta <= max_delta ({self.max_delta})")
        check_choice("actions.spacing", self.spacing, ("geometric", "linear"))


class CommandCodec:
    """Continuous joint-target changes <-> discrete command bins."""

    def __init__(self, cfg: ActionConfig, n_joints: int = 6):
        self.cfg = cfg
        self.n_joints = n_joints
        half = cfg.bins // 2
        if cfg.spacing == "geometric" and half > 1:
            pos = np.geomspace(cfg.min_delta, cfg.max_delta, half)
        else:
            pos = np.linspace(cfg.max_delta / half, cfg.max_delta, half)
        self.deltas = np.concatenate([-pos[::-1], [0.0], pos])  # (K,) ascending, deltas[K//2] == 0
        self.zero_bin = half
        # midpoints between neighbouring bins, for nearest-bin lookup with searchsorted
        self._edges = 0.5 * (self.deltas[1:] + self.deltas[:-1])

    @property
    def nvec(self) -> np.ndarray:
        """Class count per action dimension, as for gymnasium.spaces.MultiDiscrete."""
        return np.array([self.cfg.bins] * self.n_joints + [2], dtype=np.int64)

    def hold(self, gripper_closed: bool = False) -> np.ndarray:
        a = np.full(self.n_joints + 1, self.zero_bin, dtype=np.int64)
        a[-1] = int(gripper_closed)
        return a

    def encode(self, delta: np.ndarray, gripper_closed: bool) -> np.ndarray:
        """Nearest bin per joint for a continuous target change `delta` (n_joints,) in rad."""
        delta = np.asarray(delta, dtype=np.float64)
        a = np.empty(self.n_joints + 1, dtype=np.int64)
        a[:-1] = np.searchsorted(self._edges, delta)
        a[-1] = int(gripper_closed)
        return a

    def decode(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """(delta (n_joints,) rad, gripper_closed) of a discrete action; raises on out-of-range bins."""
        action = np.asarray(action)
        if action.shape != (self.n_joints + 1,):
            raise ValueError(f"action must have shape ({self.n_joints + 1},), got {action.shape}")
        j = action[:-1]
        if np.any(j < 0) or np.any(j >= self.cfg.bins) or action[-1] not in (0, 1):
            raise ValueError(f"action {action.tolist()} out of range: joint bins in [0, {self.cfg.bins}), "
                             "gripper in {0, 1}")
        return self.deltas[j], bool(action[-1])

    def encode_tracking(self, desired: np.ndarray, commanded: np.ndarray, gripper_closed: bool) -> np.ndarray:
        """Bins that move the integrated command target `commanded` towards `desired` (both (n_joints,))."""
        return self.encode(np.asarray(desired) - np.asarray(commanded), gripper_closed)

    def to_dict(self) -> dict:
        return {"bins": self.cfg.bins, "max_delta": self.cfg.max_delta, "min_delta": self.cfg.min_delta,
                "spacing": self.cfg.spacing, "n_joints": self.n_joints, "deltas": self.deltas.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> CommandCodec:
        codec = cls(ActionConfig(bins=d["bins"], max_delta=d["max_delta"], min_delta=d["min_delta"],
                                 spacing=d["spacing"]), n_joints=d["n_joints"])
        if "deltas" in d and not np.allclose(codec.deltas, d["deltas"]):
            raise ValueError("saved command deltas do not match the ones derived from the saved config")
        return codec
