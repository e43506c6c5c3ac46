"""Camera frames -> mp4 with LeRobot's default encoder settings (AV1 via PyAV), image stats, frame counts.

LeRobot's `encode_video_frames` reads PNG files from a directory; our frames are already in memory, so they are
fed to PyAV directly with the same codec options (`rgb_encoder_defaults()`), one frame per 1/fps tick exactly as
LeRobot's streaming encoder does. Episode files are joined with LeRobot's `concatenate_video_files` (stream
copy, no re-encoding).
"""

from __future__ import annotations

import logging
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

os.environ.setdefault("SVT_LOG", "1")  # libsvtav1 prints a banner per encoder at its default level
logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)  # torchcodec fallback notice

import av  # noqa: E402
from lerobot.configs.video import rgb_encoder_defaults  # noqa: E402
from lerobot.datasets.compute_stats import (  # noqa: E402
    auto_downsample_height_width,
    get_feature_stats,
    sample_indices,
)


def encoder_config():
    return rgb_encoder_defaults()


def encode_video(frames: np.ndarray, path: Path, fps: int) -> None:
    """(T, H, W, 3) uint8 -> mp4 at `path`."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    enc = encoder_config()
    logging.getLogger("libav").setLevel(av.logging.WARNING)
    with av.open(str(path), "w") as container:
        stream = container.add_stream(enc.vcodec, fps, options=enc.get_codec_options(None, as_strings=True))
        stream.pix_fmt = enc.pix_fmt
        stream.height, stream.width = frames.shape[1:3]
        stream.time_base = Fraction(1, fps)
        for i, img in enumerate(frames):
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            vf.pts, vf.time_base = i, Fraction(1, fps)
            for packet in stream.encode(vf):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats in [0, 1] with shape (3, 1, 1), sampled as LeRobot's `compute_episode_stats` does."""
    idx = sample_indices(len(frames))
    imgs = np.stack([auto_downsample_height_width(frames[i].transpose(2, 0, 1)) for i in idx])  # (S, 3, h, w)
    stats = get_feature_stats(imgs, axis=(0, 2, 3), keepdims=True)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


def count_frames(path: Path) -> int:
    """Decoded frames in a video file."""
    with av.open(str(path)) as c:
        return sum(1 for _ in c.decode(video=0))


def video_stream_info(path: Path) -> dict:
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        return {"width": s.width, "height": s.height, "fps": float(s.average_rate or s.base_rate),
                "codec": s.codec_context.name}
