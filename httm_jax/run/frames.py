"""Frames in: image files, folders of them, a video sampled at `fps`, or an [S, H, W, 3] array -> `Frames`
(the model's batch, the original sizes and the preprocessing of each frame, so that results can be mapped
back to the original resolution)."""

from __future__ import annotations

import dataclasses
import pathlib
import warnings
from typing import Callable, Optional, Sequence, Union

import numpy as np

from httm_jax.io.video import is_video, read_video_frames
from httm_jax.utils.preprocess import (IMAGE_EXTENSIONS, check_readable_file, identity_transform, list_images,
                                       load_and_preprocess_images, preprocess_image, preprocess_transform)

PathLike = Union[str, pathlib.Path]


def sample_frames_dir() -> pathlib.Path:
    """Folder of the sample frames bundled with the package (kitchen, Mip-NeRF 360; see assets/README.md)."""
    from importlib.resources import files

    return pathlib.Path(str(files("httm_jax") / "assets" / "sample_frames"))


@dataclasses.dataclass(frozen=True)
class Frames:
    """Preprocessed input frames.

    images [S, H, W, 3] float32 in [0, 1]; names [S] (file names, or "<video stem>_00000", ...);
    original_size_wh [S, 2] int; times_s [S] seconds into the video (None for image files);
    source: the video path (None for image files); bundled: the package's sample frames were used;
    transforms [S, 6] the preprocessing of each frame (utils.preprocess.preprocess_transform; None: derived
    from original_size_wh); paths [S] the image files (None for a video or an array); originals [S] the
    decoded video frames at their original size (PIL images; None for image files).
    """
    images: np.ndarray
    names: list
    original_size_wh: np.ndarray
    times_s: Optional[list] = None
    source: Optional[str] = None
    bundled: bool = False
    transforms: Optional[np.ndarray] = None
    paths: Optional[list] = None
    originals: Optional[list] = None


def collect_image_paths(inputs: Sequence[PathLike]) -> tuple[list[pathlib.Path], bool]:
    """Inputs (folders and/or image files; none: the bundled samples) -> (image paths, bundled)."""
    if not inputs:
        paths = list_images(sample_frames_dir())
        if not paths:
            raise ValueError(f"the bundled sample frames are missing from {sample_frames_dir()} (broken install?)")
        return paths, True
    paths: list[pathlib.Path] = []
    for item in inputs:
        p = pathlib.Path(item)
        if p.is_dir():
            found = list_images(p)
            if not found:
                raise ValueError(f"no image files in {p}{_folder_hint(p)}; expected {', '.join(IMAGE_EXTENSIONS)}")
            paths.extend(found)
        elif p.exists() or p.is_symlink():
            paths.append(check_readable_file(p))
        else:
            raise ValueError(f"input not found: {p}")
    return paths, False


def _folder_hint(p: pathlib.Path) -> str:
    """What a folder without images holds: files, only subfolders, or nothing."""
    files = sorted(f.name for f in p.iterdir() if f.is_file())
    dirs = sorted(f.name for f in p.iterdir() if f.is_dir())
    if files:
        return f" (it holds {', '.join(files[:5])}{', ...' if len(files) > 5 else ''})"
    if dirs:
        return (f" (it holds only folders: {', '.join(dirs[:5])}{', ...' if len(dirs) > 5 else ''}; pass one of "
                "them, frames are not searched recursively)")
    return " (it is empty)"


@dataclasses.dataclass(frozen=True)
class Inputs:
    """What `load_frames` reads, checked by `collect_inputs`: image files in name order (bundled: the
    package's sample frames), or one video (paths: [it]) sampled at fps (None: 2), at most max_frames."""
    paths: list
    bundled: bool = False
    video: Optional[str] = None
    fps: Optional[float] = None
    max_frames: Optional[int] = None


def collect_inputs(inputs: Union[Sequence[PathLike], PathLike] = (), fps: Optional[float] = None,
                   max_frames: Optional[int] = None) -> Inputs:
    """Image files / folders or one video file -> Inputs; every bad input (missing, unreadable, a folder
    without images, a video among other inputs, fps / max_frames for images) refused before any frame is read."""
    inputs = [inputs] if isinstance(inputs, (str, pathlib.Path)) else list(inputs)
    videos = [p for p in inputs if is_video(p)]
    if videos:
        if len(inputs) != 1:
            raise ValueError(f"a video input must be the only input; got {len(inputs)} inputs including "
                             f"{videos[0]}")
        check_readable_file(videos[0], "video")
        return Inputs([pathlib.Path(videos[0])], video=str(videos[0]), fps=fps, max_frames=max_frames)
    if fps is not None or max_frames is not None:
        raise ValueError("--fps and --max-frames apply to a video input only (pass an .mp4/.mov/... file)")
    paths, bundled = collect_image_paths(inputs)
    return Inputs(paths, bundled)


def load_frames(inputs: Union[Sequence[PathLike], PathLike, Inputs] = (), mode: str = "crop",
                fps: Optional[float] = None, max_frames: Optional[int] = None,
                warn: Optional[Callable[[str], None]] = None) -> Frames:
    """Image files / folders (read in name order) or one video file, or their `collect_inputs` -> Frames.

    A video is sampled at `fps` (default 2) frames per second, keeping at most `max_frames`; fps and
    max_frames are refused for image inputs (nothing is dropped silently), and belong to collect_inputs when
    `inputs` is its result. `warn` receives preprocessing warnings (mixed sizes); default: they are re-issued
    as Python warnings.
    """
    if isinstance(inputs, Inputs):
        if fps is not None or max_frames is not None:
            raise ValueError("fps / max_frames of collected inputs are collect_inputs' arguments")
        src = inputs
    else:
        src = collect_inputs(inputs, fps, max_frames)
    if src.video is not None:
        vid = read_video_frames(src.video, fps=2.0 if src.fps is None else src.fps, max_frames=src.max_frames)
        images = np.stack([preprocess_image(im, mode) for im in vid.images])
        sizes = np.asarray([vid.size_wh] * len(vid.names), np.int64)
        return Frames(images, list(vid.names), sizes, list(vid.times_s), src.video,
                      transforms=_transforms(sizes, mode, images.shape[1:3]), originals=list(vid.images))
    paths = src.paths
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        images = load_and_preprocess_images(paths, mode=mode)
    for w in caught:
        (warn or (lambda m: warnings.warn(m, stacklevel=2)))(str(w.message))
    from PIL import Image

    sizes = []
    for p in paths:
        with Image.open(p) as im:
            sizes.append(im.size)
    sizes = np.asarray(sizes, np.int64)
    return Frames(images, [p.name for p in paths], sizes, bundled=src.bundled,
                  transforms=_transforms(sizes, mode, images.shape[1:3]), paths=[str(p) for p in paths])


def _transforms(sizes_wh: np.ndarray, mode: str, out_hw) -> np.ndarray:
    """[S, 2] original sizes -> [S, 6] preprocessing transforms (utils.preprocess.preprocess_transform)."""
    return np.stack([preprocess_transform(wh, mode, out_hw) for wh in np.asarray(sizes_wh).reshape(-1, 2)])


def frames_from_array(images: np.ndarray, names: Optional[Sequence[str]] = None) -> Frames:
    """An [S, H, W, 3] array (uint8, or float in [0, 1]; H, W multiples of 14) -> Frames, as is."""
    x = np.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images must be [S, H, W, 3], got shape {x.shape}")
    x = x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)
    s, h, w = x.shape[:3]
    names = list(names) if names is not None else [f"frame_{i:05d}" for i in range(s)]
    if len(names) != s:
        raise ValueError(f"{len(names)} names for {s} frames")
    return Frames(x, names, np.asarray([[w, h]] * s, np.int64),
                  transforms=np.stack([identity_transform((w, h))] * s))
