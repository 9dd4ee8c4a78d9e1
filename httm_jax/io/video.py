"""Frames of a video file, sampled at a fixed rate, decoded with PyAV ([video] extra).

`read_video_frames(path, fps=2, max_frames=None)` keeps the first decoded frame at or after each sample time
0, 1/fps, 2/fps, ... (seconds from the first frame) and returns them as RGB PIL images with their times.
"""

from __future__ import annotations

import os
import pathlib
from typing import NamedTuple

VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".avi", ".mkv", ".webm", ".mpg", ".mpeg")


class VideoFrames(NamedTuple):
    images: list          # PIL RGB images
    times_s: list[float]  # seconds from the first frame of the stream
    names: list[str]      # "<stem>_00000", ... (the times are in times_s)
    size_wh: tuple[int, int]


def is_video(path: str | os.PathLike) -> bool:
    return pathlib.Path(path).suffix.lower() in VIDEO_EXTENSIONS


def read_video_frames(path: str | os.PathLike, fps: float = 2.0, max_frames: int | None = None) -> VideoFrames:
    """Decode `path` and sample it at `fps` frames per second (at most max_frames frames)."""
    from httm_jax.io import require

    av = require("av", "video", "video input")
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"video not found: {p}")
    if not fps > 0:
        raise ValueError(f"--fps {fps} must be > 0")
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"--max-frames {max_frames} must be >= 1")
    images, times = [], []
    try:
        container = av.open(str(p))
    except Exception as e:  # noqa: BLE001 (PyAV raises its own error types per container problem)
        raise ValueError(f"cannot open video {p}: {e}") from None
    with container:
        if not container.streams.video:
            raise ValueError(f"{p} has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        start, next_t = None, 0.0
        for frame in container.decode(stream):
            if frame.pts is None or frame.time_base is None:
                continue
            t = float(frame.pts * frame.time_base)
            start = t if start is None else start
            rel = t - start
            if rel + 1e-6 < next_t:
                continue
            images.append(frame.to_image())
            times.append(round(rel, 6))
            next_t += 1.0 / fps
            while next_t <= rel + 1e-6:          # a long gap in the stream: skip the missed sample times
                next_t += 1.0 / fps
            if max_frames is not None and len(images) >= max_frames:
                break
    if not images:
        raise ValueError(f"no frames could be decoded from {p}")
    names = [f"{p.stem}_{k:05d}" for k in range(len(times))]
    return VideoFrames(images, times, names, images[0].size)
