"""Camera frames -> mp4 with LeRobot's default encoder settings (AV1 via PyAV), image stats.

This module runs in the build's worker processes and does not import lerobot (that costs ~4 s and ~800 MB of
torch per process). The encoder settings come from LeRobot in the parent (`encoder_settings`) and travel to the
workers as a plain dict. LeRobot's `encode_video_frames` reads PNG files from a directory; our frames are already
in memory, so they are fed to PyAV directly with the same codec options, one frame per 1/fps tick as LeRobot's
streaming encoder does. The parent joins the episodes' files with LeRobot's `concatenate_video_files` (stream
copy, no re-encoding).
"""

from __future__ import annotations

import logging
import os
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from armdata.dataset.stats import QUANTILES

os.environ.setdefault("SVT_LOG", "1")  # libsvtav1 prints a banner per encoder at its default level



def encoder_settings() -> dict:
    """LeRobot's default RGB encoder (`rgb_encoder_defaults`), with one thread: a build runs a worker per core."""
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec fallback notice
    from lerobot.configs.video import rgb_encoder_defaults

    enc = rgb_encoder_defaults()
    return {"vcodec": enc.vcodec, "pix_fmt": enc.pix_fmt, "options": enc.get_codec_options(1, as_strings=True)}


def encode_video(frames: np.ndarray, path: Path, fps: int, settings: dict) -> None:
    """(T, H, W, 3) uint8 -> mp4 at `path`, with `settings` from `encoder_settings()`."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    logging.getLogger("libav").setLevel(av.logging.WARNING)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(settings["vcodec"], fps, options=dict(settings["options"]))
        stream.pix_fmt = settings["pix_fmt"]
        stream.height, stream.width = frames.shape[1:3]
        stream.time_base = Fraction(1, fps)
        for i, img in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, fps)
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def sample_indices(n: int) -> list[int]:
    """The frames LeRobot's image stats look at (`compute_stats.sample_indices` / `estimate_num_samples`)."""
    num = max(min(100, n), min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, num)).astype(int).tolist()


def _downsample(img: np.ndarray) -> np.ndarray:
    """LeRobot's `auto_downsample_height_width` on a (C, H, W) image: every k-th pixel above 300 px."""
    _, h, w = img.shape
    if max(h, w) < 300:
        return img
    k = int(w / 150) if w > h else int(h / 150)
    return img[:, ::k, ::k]


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats in [0, 1], shape (3, 1, 1), of the frames LeRobot's `compute_episode_stats` samples.

    Same keys, sampling and `count` as LeRobot; the values
    come from exact 256-bin histograms of the uint8 pixels instead of its 5000-bin float histograms (~0.1 s per
    96 px episode, more than encoding the video).
    """
    idx = sample_indices(len(frames))
    imgs = np.stack([_downsample(frames[i].transpose(2, 0, 1)) for i in idx])  # (S, 3, h, w)
    values = np.arange(256, dtype=np.float64)
    out: dict[str, list] = {k: [] for k in ("min", "max", "mean", "std", *QUANTILES)}
    for c in range(imgs.shape[1]):
        counts = np.bincount(imgs[:, c].ravel(), minlength=256).astype(np.float64)
        n = counts.sum()
        cdf = np.cumsum(counts)
        mean = (counts * values).sum() / n
        out["min"].append(float(np.flatnonzero(counts)[0]))
        out["max"].append(float(np.flatnonzero(counts)[-1]))
        out["mean"].append(mean)
        out["std"].append(np.sqrt((counts * (values - mean) ** 2).sum() / n))
        for key, q in QUANTILES.items():  # numpy's linear quantile of the sorted pixel values
            pos = q * (n - 1)
            lo, hi = np.searchsorted(cdf, np.floor(pos), side="right"), np.searchsorted(cdf, np.ceil(pos), side="right")
            out[key].append(values[lo] + (pos - np.floor(pos)) * (values[hi] - values[lo]))
    stats = {k: np.array(v).reshape(-1, 1, 1) / 255.0 for k, v in out.items()}
    stats["count"] = np.array([len(idx)])
    return stats
