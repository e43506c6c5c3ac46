"""LeRobot-style feature stats without LeRobot (numpy only: the build's workers compute them, see `staging`)."""

from __future__ import annotations

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}  # LeRobot's DEFAULT_QUANTILES


def frame_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature stats (min, max, mean, std, count, q01..q99) of (N,) or (N, D) data, vectorised.

    Same keys and shapes as `lerobot.datasets.compute_stats.get_feature_stats`, with exact quantiles (numpy's
    linear method) instead of its 5000-bin histograms: LeRobot's version costs ~2 ms per channel and episode,
    which would make stats the slowest part of a build. NaN readings (dropped sensor values) are ignored; a
    channel with no reading at all gets 0.
    """
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)
    valid = ~np.isnan(x)
    n = valid.sum(axis=0)
    if valid.all():
        mean, std = x.mean(axis=0), x.std(axis=0)
    else:
        x0 = np.where(valid, x, 0.0)
        safe = np.maximum(n, 1)
        mean = x0.sum(axis=0) / safe
        std = np.sqrt(np.where(valid, (x0 - mean) ** 2, 0.0).sum(axis=0) / safe)
    srt = np.sort(x, axis=0)  # NaN last
    stats = {"min": srt[0], "max": srt[np.maximum(n - 1, 0), np.arange(x.shape[1])], "mean": mean, "std": std,
             "count": np.array([len(x)])}
    cols = np.arange(x.shape[1])
    for key, q in QUANTILES.items():
        pos = q * np.maximum(n - 1, 0)
        lo, hi = np.floor(pos).astype(np.int64), np.ceil(pos).astype(np.int64)
        stats[key] = srt[lo, cols] + (pos - lo) * (srt[hi, cols] - srt[lo, cols])
    return {k: v if k == "count" else np.where(n > 0, v, 0.0) for k, v in stats.items()}
