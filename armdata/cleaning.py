"""Sensor cleaning and normalisation (paper section 3.1), fitted on a whole dataset, applied to any episode.

The paper's steps, in the order this module applies them to each kept channel:

1. Drop channels whose missing ratio p_i = N_missing / N_total exceeds `max_missing_ratio` (formula 2).
2. Mark outliers outside [Q1 - k IQR, Q3 + k IQR] (formulas 3-4, k = `iqr_k`) and, per `outliers`:
   "keep" them, "clip" them to the bounds, or "drop" them. Frames of a fixed-fps episode cannot be deleted
   (every frame has an action and a timestamp), so "drop" treats the value as missing and step 3 fills it.
   A channel whose IQR is zero (constant, or an indicator such as DelayedReach's cue that is off most of the
   time) has no outliers: the rule would mark every "on" reading and erase the signal.
3. Fill missing values (formula 1). The paper's X_t = (X_{t-1} + X_{t+1}) / 2 is the single-gap case of
   linear interpolation between the nearest valid readings on both sides; runs of gaps are interpolated
   linearly, gaps at an episode's start or end take the nearest valid reading, and a channel with no valid
   reading in an episode takes the dataset median. With `interpolate: false` the fill is causal instead (last
   valid reading, or the median at the episode start), which is exactly what `OnlineCleaner` does live.
4. Clip to [mu - k sigma, mu + k sigma] (formulas 6-8, k = `sigma_k`; mu, sigma of the filled data).
   Channels matching a prefix in `exempt` skip steps 2 and 4: exact task information (an object's position,
   a target) is not noise, and the IQR rule would clip, e.g., the height of a lifted cube.
5. Min-max normalise to [0, 1] (formula 5) with the min and max recomputed after clipping, as the paper says.
   A constant channel (max == min) maps to 0 instead of dividing by zero. Values outside the fitted range (live
   data) are clipped to [0, 1].

`fit_cleaning` computes every statistic once over all episodes; `CleaningStats` stores them (the dataset keeps
them in meta/armdata.json) and `CleaningStats.transform` / `OnlineCleaner` replay exactly the same transform,
offline on whole episodes and causally on live observations.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from armdata.errors import ConfigError, check, check_choice

OUTLIER_MODES = ("keep", "clip", "drop")
_ARRAYS = ("iqr_low", "iqr_high", "median", "clip_low", "clip_high", "min", "max")  # CleaningStats vectors
_STATS_VERSION = 1


@dataclass
class CleaningConfig:
    interpolate: bool = True  # fill gaps by linear interpolation (offline); false = causal last-value fill
    max_missing_ratio: float = 0.3  # formula 2: drop a channel whose missing ratio is above this
    outliers: str = "clip"  # formulas 3-4: "keep" | "clip" (to the IQR bounds) | "drop" (treat as missing)
    iqr_k: float = 1.5  # IQR multiplier of formulas 3-4
    sigma_k: float = 3.0  # formulas 6-8: clip to mu +- sigma_k * sigma; 0 turns this step off
    # channel-name prefixes exempt from steps 2 and 4 (still filled and normalised): exact task information such
    # as an object's or target's position, which the outlier rules would otherwise clip (a lifted cube's height)
    exempt: list[str] = field(default_factory=list)
    # channel-name prefixes left out of observation.state altogether (still recorded raw in observation.sensors):
    # e.g. the velocities, which show a memoryless imitator its last command (the "copycat" shortcut)
    drop: list[str] = field(default_factory=list)

    def __post_init__(self):
        check(isinstance(self.interpolate, bool), "cleaning.interpolate", self.interpolate, "true or false")
        check(_is_number(self.max_missing_ratio) and 0 <= self.max_missing_ratio <= 1,
              "cleaning.max_missing_ratio", self.max_missing_ratio, "a number in [0, 1]")
        check_choice("cleaning.outliers", self.outliers, OUTLIER_MODES)
        check(_is_number(self.iqr_k) and self.iqr_k > 0, "cleaning.iqr_k", self.iqr_k, "a number > 0")
        check(_is_number(self.sigma_k) and self.sigma_k >= 0, "cleaning.sigma_k", self.sigma_k,
              "a number >= 0 (0 turns the mu +- k sigma clip off)")
        check(isinstance(self.exempt, list) and all(isinstance(x, str) and x for x in self.exempt),
              "cleaning.exempt", self.exempt, "a list of channel-name prefixes, e.g. [object_pos, cue]")
        check(isinstance(self.drop, list) and all(isinstance(x, str) and x for x in self.drop),
              "cleaning.drop", self.drop, "a list of channel-name prefixes, e.g. [joint_vel, tcp_linvel]")


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x)


@dataclass
class ChannelReport:
    name: str
    missing_ratio: float  # formula 2, over all frames of all episodes
    dropped: bool  # missing_ratio > max_missing_ratio (or never valid)
    iqr_outliers: int = 0  # readings outside the IQR bounds (formulas 3-4), before handling
    sigma_clipped: int = 0  # values changed by the mu +- k sigma clip (formulas 6-8)
    exempt: bool = False  # listed in cleaning.exempt: no outlier handling, no sigma clip


@dataclass
class CleaningReport:
    """What `fit_cleaning` found: per channel missing ratio, outliers and whether it was dropped."""

    n_frames: int
    n_episodes: int
    channels: list[ChannelReport] = field(default_factory=list)

    @property
    def dropped(self) -> list[str]:
        return [c.name for c in self.channels if c.dropped]

    def to_dict(self) -> dict:
        return {"n_frames": self.n_frames, "n_episodes": self.n_episodes,
                "channels": [asdict(c) for c in self.channels]}

    @classmethod
    def from_dict(cls, d: dict) -> CleaningReport:
        return cls(n_frames=d["n_frames"], n_episodes=d["n_episodes"],
                   channels=[ChannelReport(**c) for c in d["channels"]])

    def summary(self) -> str:
        lines = [f"{self.n_episodes} episodes, {self.n_frames} frames, {len(self.channels)} sensor channels; "
                 f"{len(self.dropped)} dropped" + (f": {', '.join(self.dropped)}" if self.dropped else "")]
        lines.append(f"{'channel':<24} {'missing':>8} {'IQR outliers':>13} {'sigma-clipped':>14}  status")
        for c in self.channels:
            status = "dropped (missing ratio)" if c.dropped else "kept, exempt from outlier rules" if c.exempt else "kept"
            lines.append(f"{c.name:<24} {c.missing_ratio:>8.2%} {c.iqr_outliers:>13d} {c.sigma_clipped:>14d}  {status}")
        return "\n".join(lines)


@dataclass
class CleaningStats:
    """Everything needed to replay the fitted transform. Arrays are per kept channel (length D_out)."""

    names_in: list[str]
    names_out: list[str]
    interpolate: bool
    outliers: str
    iqr_low: np.ndarray  # formulas 3-4 (+-inf where the IQR is zero: no outliers there)
    iqr_high: np.ndarray
    median: np.ndarray  # fill value where a channel has no valid reading yet
    clip_low: np.ndarray  # mu - k sigma (-inf when sigma_k == 0)
    clip_high: np.ndarray
    min: np.ndarray  # formula 5, after clipping
    max: np.ndarray

    def __post_init__(self):
        missing = [n for n in self.names_out if n not in self.names_in]
        if missing:
            raise ValueError(f"cleaning stats: output channels {missing} are not among the inputs {self.names_in}")
        self.keep = np.array([self.names_in.index(n) for n in self.names_out], dtype=np.int64)
        for k in _ARRAYS:
            v = np.asarray(getattr(self, k), dtype=np.float64)
            if v.shape != (len(self.names_out),):
                raise ValueError(f"cleaning stats: {k} has shape {v.shape}, expected ({len(self.names_out)},)")
            setattr(self, k, v)
        span = self.max - self.min
        self._scale = np.where(span > 0, 1.0 / np.where(span > 0, span, 1.0), 0.0)

    # --- serialisation (strict JSON: an unbounded low/high bound is stored as null) ----------------------------
    def to_dict(self) -> dict:
        d = {"version": _STATS_VERSION, "names_in": list(self.names_in), "names_out": list(self.names_out),
             "interpolate": self.interpolate, "outliers": self.outliers}
        for k in _ARRAYS:
            d[k] = [float(x) if np.isfinite(x) else None for x in getattr(self, k)]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> CleaningStats:
        if d.get("version") != _STATS_VERSION:
            raise ValueError(f"cleaning stats version {d.get('version')!r} is not supported "
                             f"(this armdata reads version {_STATS_VERSION})")
        kw = {k: v for k, v in d.items() if k != "version"}
        for k in _ARRAYS:
            unbounded = -np.inf if k.endswith("_low") else np.inf
            kw[k] = [unbounded if x is None else x for x in kw[k]]
        return cls(**kw)

    # --- the transform ---------------------------------------------------------------------------------------
    def _check_width(self, raw: np.ndarray) -> None:
        if raw.shape[-1] != len(self.names_in):
            raise ValueError(f"raw sensors have {raw.shape[-1]} channels, the cleaning stats expect "
                             f"{len(self.names_in)} ({', '.join(self.names_in)})")

    def _mark_outliers(self, x: np.ndarray) -> np.ndarray:
        """Step 2 on the kept channels (float64; NaN = missing)."""
        out = x.copy()
        self._mark_outliers_into(out)
        return out

    def _mark_outliers_into(self, x: np.ndarray) -> None:
        """`_mark_outliers` in place."""
        if self.outliers == "clip":
            np.clip(x, self.iqr_low, self.iqr_high, out=x)  # NaN stays NaN
        elif self.outliers == "drop":
            with np.errstate(invalid="ignore"):
                x[(x < self.iqr_low) | (x > self.iqr_high)] = np.nan

    def _fill(self, x: np.ndarray) -> np.ndarray:
        """Step 3 on a whole episode (T, D_out)."""
        return _interpolate(x, self.median) if self.interpolate else _causal_fill(x, self.median)

    def _normalise(self, x: np.ndarray) -> np.ndarray:
        """Steps 4 and 5."""
        return self._normalise_into(x, np.empty(np.broadcast_shapes(x.shape, self.min.shape), np.float64))

    def _normalise_into(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        """`_normalise` with its float64 work in `out` (x's shape; may be x itself)."""
        np.clip(x, self.clip_low, self.clip_high, out=out)
        np.subtract(out, self.min, out=out)
        np.multiply(out, self._scale, out=out)
        np.clip(out, 0.0, 1.0, out=out)
        return out.astype(np.float32)

    def transform(self, raw: np.ndarray) -> np.ndarray:
        """(T, D_raw) raw episode -> (T, D_out) float32 in [0, 1]; uses readings on both sides of a gap."""
        raw = np.asarray(raw)
        if raw.ndim != 2:
            raise ValueError(f"transform takes a whole episode (T, D_raw), got shape {raw.shape}")
        self._check_width(raw)
        x = self._mark_outliers(raw[:, self.keep].astype(np.float64))
        return self._normalise(self._fill(x))


def _interpolate(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Linear interpolation over gaps of each column (formula 1, generalised); edges hold the nearest reading."""
    out = x.copy()
    t = np.arange(len(x))
    for j in range(x.shape[1]):
        valid = ~np.isnan(x[:, j])
        if valid.all():
            continue
        if not valid.any():
            out[:, j] = fallback[j]
        else:
            out[~valid, j] = np.interp(t[~valid], t[valid], x[valid, j])  # constant beyond both ends
    return out


def _causal_fill(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Last valid reading of each column, or `fallback` before the first one."""
    valid = ~np.isnan(x)
    if valid.all():
        return x.copy()
    last = np.where(valid, np.arange(len(x))[:, None], -1)
    np.maximum.accumulate(last, axis=0, out=last)
    filled = np.take_along_axis(x, np.maximum(last, 0), axis=0)
    return np.where(last >= 0, filled, fallback)


def fit_cleaning(cfg: CleaningConfig, episodes: list[np.ndarray],
                 names: list[str]) -> tuple[CleaningStats, CleaningReport]:
    """Fit the cleaning statistics over all frames of `episodes` (each (T_i, D_raw), NaN = missing)."""
    names = list(names)
    if not episodes:
        raise ValueError("fit_cleaning needs at least one episode")
    for i, ep in enumerate(episodes):
        if ep.ndim != 2 or ep.shape[1] != len(names):
            raise ValueError(f"episode {i} has shape {ep.shape}; expected (T, {len(names)}) for channels {names}")
    allx = np.concatenate([np.asarray(e, dtype=np.float64) for e in episodes], axis=0)  # (N, D_raw)
    n_total = len(allx)
    missing = np.isnan(allx)
    ratio = missing.sum(axis=0) / max(n_total, 1)  # formula 2
    dropped = (ratio > cfg.max_missing_ratio) | missing.all(axis=0)
    dropped |= np.array([any(n.startswith(p) for p in cfg.drop) for n in names], dtype=bool)
    keep = np.flatnonzero(~dropped)
    report = CleaningReport(n_frames=n_total, n_episodes=len(episodes), channels=[
        ChannelReport(name=n, missing_ratio=float(r), dropped=bool(d)) for n, r, d in zip(names, ratio, dropped)])
    if len(keep) == 0:
        raise ConfigError(f"cleaning.max_missing_ratio={cfg.max_missing_ratio!r} drops every sensor channel "
                          f"(missing ratios: {', '.join(f'{n}={r:.2f}' for n, r in zip(names, ratio))}): "
                          "allowed a threshold that keeps at least one channel")
    x = allx[:, keep]

    # formulas 3-4 on the valid readings
    q1, q3 = np.nanpercentile(x, [25, 75], axis=0)
    iqr = q3 - q1
    # A zero IQR (a constant channel, or an indicator such as DelayedReach's cue, off > 75 % of the time) would
    # make every other reading an "outlier" and erase the signal: the rule is not applied there.
    exempt = np.array([any(names[j].startswith(p) for p in cfg.exempt) for j in keep], dtype=bool)
    iqr_low = np.where((iqr > 0) & ~exempt, q1 - cfg.iqr_k * iqr, -np.inf)
    iqr_high = np.where((iqr > 0) & ~exempt, q3 + cfg.iqr_k * iqr, np.inf)
    with np.errstate(invalid="ignore"):
        n_out = ((x < iqr_low) | (x > iqr_high)).sum(axis=0)

    partial = CleaningStats(
        names_in=names, names_out=[names[j] for j in keep], interpolate=cfg.interpolate, outliers=cfg.outliers,
        iqr_low=iqr_low, iqr_high=iqr_high, median=np.zeros(len(keep)), clip_low=np.full(len(keep), -np.inf),
        clip_high=np.full(len(keep), np.inf), min=np.zeros(len(keep)), max=np.zeros(len(keep)))
    marked = [partial._mark_outliers(np.asarray(e, dtype=np.float64)[:, keep]) for e in episodes]
    median = np.nanmedian(np.concatenate(marked, axis=0), axis=0)
    median = np.where(np.isnan(median), np.nanmedian(x, axis=0), median)  # a channel that is all outliers
    filled = np.concatenate([_interpolate(m, median) if cfg.interpolate else _causal_fill(m, median)
                             for m in marked], axis=0)

    # formulas 6-8
    if cfg.sigma_k > 0:
        mu, sigma = filled.mean(axis=0), filled.std(axis=0)
        clip_low = np.where(exempt, -np.inf, mu - cfg.sigma_k * sigma)
        clip_high = np.where(exempt, np.inf, mu + cfg.sigma_k * sigma)
    else:
        clip_low, clip_high = np.full(len(keep), -np.inf), np.full(len(keep), np.inf)
    clipped = np.clip(filled, clip_low, clip_high)
    n_clip = (clipped != filled).sum(axis=0)

    # formula 5, on the clipped data
    stats = CleaningStats(
        names_in=names, names_out=partial.names_out, interpolate=cfg.interpolate, outliers=cfg.outliers,
        iqr_low=iqr_low, iqr_high=iqr_high, median=median, clip_low=clip_low, clip_high=clip_high,
        min=clipped.min(axis=0), max=clipped.max(axis=0))
    for j, k in enumerate(keep):
        report.channels[k].iqr_outliers = int(n_out[j])
        report.channels[k].sigma_clipped = int(n_clip[j])
        report.channels[k].exempt = bool(exempt[j])
    return stats, report


class OnlineCleaner:
    """The fitted transform applied causally, one observation at a time (for policies acting live).

    A missing reading (NaN) takes the channel's last valid reading in this episode, or the fitted median before
    the first one. Call `reset()` at each episode start.

    It runs `CleaningStats`' own steps 2, 4 and 5 on one observation, in buffers made once (it runs on every
    decision of a live policy).
    """

    def __init__(self, stats: CleaningStats):
        self.stats = stats
        n = len(stats.names_out)
        self._x = np.empty(n, dtype=np.float64)  # the kept channels of this observation
        self._y = np.empty(n, dtype=np.float64)  # their normalised values
        self._valid = np.empty(n, dtype=bool)
        self.reset()

    def reset(self) -> None:
        self._last = self.stats.median.copy()

    def __call__(self, raw: np.ndarray) -> np.ndarray:
        raw = np.asarray(raw)
        if raw.ndim != 1:
            raise ValueError(f"OnlineCleaner takes one observation (D_raw,), got shape {raw.shape}")
        s, x, y = self.stats, self._x, self._y
        s._check_width(raw)
        x[...] = raw[s.keep]  # (the float64 cast of raw[keep].astype(np.float64))
        s._mark_outliers_into(x)  # step 2
        np.isnan(x, out=self._valid)
        np.logical_not(self._valid, out=self._valid)
        np.copyto(self._last, x, where=self._valid)  # step 3, causal: the last valid reading
        return s._normalise_into(self._last, y)  # steps 4-5
