"""Image loading and preprocessing for VGGT, channels-last numpy.

`load_and_preprocess_images(paths, mode)` reproduces the reference preprocessing (PIL bicubic resize of the
8-bit image, then scaling to [0, 1]) but returns [S, H, W, 3] float32 instead of torch's [S, 3, H, W]:

- mode "crop" (default): width becomes 518, height round(h * 518 / w / 14) * 14; a height above 518 is
  centre-cropped to 518 (the top loses (h - 518) // 2 rows).
- mode "pad": the longer side becomes 518, the other is rounded to a multiple of 14, then the image is
  centre-padded with white (1.0) to 518 x 518 (top/left get diff // 2).
- Frames of different sizes after this are padded with white to the largest height and width, with a
  warning (the reference does the same).
- Images with an alpha channel are composited onto white first.
- Pixel formats are read at their real range: 8-bit modes (1, L, P, RGB, RGBA, LA, PA, CMYK, YCbCr, ...)
  as the reference does; 16-bit greyscale (I;16*, and I holding 0..65535) as value / 65535 and float
  greyscale (F holding 0..1) as is, resized in float (no 8-bit clipping). Other modes (LAB, HSV, I with
  negative or larger values, F outside [0, 1]) are refused by name.
- Images enlarged more than `UPSCALE_WARN` times get a warning; images above PIL's decompression-bomb limit
  (`PIL.Image.MAX_IMAGE_PIXELS`, 89.5 MP; twice that is a hard error in PIL) are an ImageLoadError stating
  the limit.

Arrays given to the model directly: `check_image_array(x)` -> float32 [.., H, W, 3] in [0, 1]; integer
arrays are divided by their dtype's maximum (uint8 / 255, uint16 / 65535): a documented conversion; floats
outside [0, 1] (e.g. 0..255) and NaN / Inf are a ValueError.
"""

from __future__ import annotations

import os
import pathlib
import warnings
from typing import Any, Sequence

import numpy as np

TARGET_SIZE = 518
PATCH = 14
MODES = ("crop", "pad")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".webp", ".tif", ".tiff")


UPSCALE_WARN = 4.0
_EIGHT_BIT = ("1", "L", "P", "RGB", "RGBA", "LA", "PA", "RGBX", "RGBa", "La", "CMYK", "YCbCr")
_HIGH_BIT = ("I;16", "I;16L", "I;16B", "I;16N", "I", "F")


def check_patch_multiple(name: str, value: int) -> int:
    """`value` (an image height or width, named `name` in the error) if it is a positive multiple of the
    patch size, else a ValueError saying so."""
    if value < PATCH or value % PATCH:
        raise ValueError(f"{name} {value} must be a positive multiple of {PATCH} (the patch size)")
    return value


class ImageLoadError(ValueError):
    """An input file could not be read as an image; the message names the file."""


class HighBitImage:
    """A greyscale image read at its real range: [h, w] float32 in [0, 1]; PIL-like .size (w, h)."""

    def __init__(self, x: np.ndarray, mode: str):
        self.array, self.mode = x, mode
        self.size = (x.shape[1], x.shape[0])


def _high_bit(img, p: pathlib.Path) -> HighBitImage:
    x = np.asarray(img)
    if img.mode == "F":
        x = x.astype(np.float32)
        if not np.all(np.isfinite(x)) or x.min() < 0 or x.max() > 1:
            raise ImageLoadError(f"{p}: float image (PIL mode F) with values outside [0, 1] (range {np.nanmin(x):.4g}"
                                 f"..{np.nanmax(x):.4g}) or non-finite: convert it to 8/16-bit first")
        return HighBitImage(x, "F")
    x = x.astype(np.int64)
    if x.size and (x.min() < 0 or x.max() > 65535):
        raise ImageLoadError(f"{p}: 32-bit integer image (PIL mode {img.mode}) with values {x.min()}..{x.max()} "
                             "outside 0..65535: its range is unknown; convert it to 8/16-bit first")
    return HighBitImage((x / 65535.0).astype(np.float32), img.mode)


def _open_rgb(path: str | os.PathLike):
    """Open one file with PIL and return an RGB image (alpha composited on white). Raises ImageLoadError."""
    from PIL import Image, UnidentifiedImageError

    p = pathlib.Path(path)
    if not p.exists():
        raise ImageLoadError(f"image file not found: {p}")
    if p.is_dir():
        raise ImageLoadError(f"expected an image file but got a directory: {p}")
    limit = Image.MAX_IMAGE_PIXELS
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            img = Image.open(p)
            img.load()
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise ImageLoadError(f"{p}: the image is larger than the limit of {limit:,} pixels "
                             "(PIL.Image.MAX_IMAGE_PIXELS, against decompression bombs); VGGT reads 518-pixel "
                             "frames: downscale it first (or raise PIL.Image.MAX_IMAGE_PIXELS if you trust the "
                             "file)") from None
    except UnidentifiedImageError:
        raise ImageLoadError(f"not an image (PIL cannot identify it): {p}") from None
    except OSError as e:  # truncated, permission denied, ...
        raise ImageLoadError(f"cannot read image {p}: {e}") from None
    if img.mode in _HIGH_BIT:
        return _high_bit(img, p)
    if img.mode not in _EIGHT_BIT:
        raise ImageLoadError(f"{p}: pixel format {img.mode!r} is not supported (supported: 8-bit {', '.join(_EIGHT_BIT)}"
                             f"; 16-bit / float greyscale {', '.join(_HIGH_BIT)}): convert it to RGB first")
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        img = img.convert("RGBA")
        white = Image.new("RGBA", img.size, (255, 255, 255, 255))
        img = Image.alpha_composite(white, img)
    return img.convert("RGB")


def target_size_hw(width: int, height: int, mode: str = "crop") -> tuple[int, int]:
    """Size (H, W) a (width, height) image is resized to before any crop or pad."""
    if mode == "pad" and height > width:
        new_h = TARGET_SIZE
        new_w = round(width * (new_h / height) / PATCH) * PATCH
    else:
        new_w = TARGET_SIZE
        new_h = round(height * (new_w / width) / PATCH) * PATCH
    return int(new_h), int(new_w)


def _pad_white(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """Centre-pad [H, W, 3] with 1.0 to [out_h, out_w, 3]; top/left get diff // 2."""
    dh, dw = out_h - x.shape[0], out_w - x.shape[1]
    if dh <= 0 and dw <= 0:
        return x
    top, left = dh // 2, dw // 2
    return np.pad(x, ((top, dh - top), (left, dw - left), (0, 0)), mode="constant", constant_values=1.0)


def preprocess_image(img, mode: str = "crop", name: str | None = None) -> np.ndarray:
    """One PIL RGB image (or HighBitImage) -> [H, W, 3] float32 in [0, 1] (resize, then crop or pad).

    Warns when the image is enlarged more than UPSCALE_WARN times (details are invented, not seen)."""
    from PIL import Image

    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is unknown: choose 'crop' or 'pad'")
    w, h = img.size
    new_h, new_w = target_size_hw(w, h, mode)
    if new_h < PATCH or new_w < PATCH:
        limit = TARGET_SIZE * 2 // PATCH       # the longest side over the shortest that still rounds to a patch
        raise ValueError(
            f"{name or 'an image'} ({w}x{h} pixels) is too elongated: it would be resized to {new_w}x{new_h}, "
            f"below one {PATCH}-pixel patch; crop it to at most about {limit}:1 (or leave it out)"
        )
    scale = max(new_w / w, new_h / h)
    if scale > UPSCALE_WARN:
        warnings.warn(f"{name or 'an image'} is only {w}x{h} pixels: it is enlarged {scale:.1f}x to {new_w}x{new_h}; "
                      "VGGT sees interpolated detail, expect poor geometry", stacklevel=3)
    if isinstance(img, HighBitImage):
        f = Image.fromarray(img.array).resize((new_w, new_h), Image.Resampling.BICUBIC)
        x = np.clip(np.asarray(f, dtype=np.float32), 0.0, 1.0)
        x = np.repeat(x[..., None], 3, axis=-1)
    else:
        img = img.resize((new_w, new_h), Image.Resampling.BICUBIC)
        x = np.asarray(img, dtype=np.uint8).astype(np.float32) / np.float32(255.0)
    if mode == "crop" and new_h > TARGET_SIZE:
        top = (new_h - TARGET_SIZE) // 2
        x = x[top: top + TARGET_SIZE]
    if mode == "pad":
        x = _pad_white(x, TARGET_SIZE, TARGET_SIZE)
    return np.ascontiguousarray(x)


def load_and_preprocess_images(paths: Sequence[str | os.PathLike], mode: str = "crop") -> np.ndarray:
    """Load image files and preprocess them for VGGT.

    Args:
      paths: S image file paths (frame 0 is the reference frame).
      mode: "crop" or "pad" (see the module docstring).
    Returns:
      [S, H, W, 3] float32 in [0, 1]; H, W multiples of 14 (518 x 518 in pad mode).
    Raises:
      ValueError for an empty list or an unknown mode; ImageLoadError (a ValueError) naming every file that
      cannot be read as an image.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = list(paths)
    if len(paths) == 0:
        raise ValueError("no images given: pass at least one image file")
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is unknown: choose 'crop' or 'pad'")

    frames, bad = [], []
    for p in paths:
        try:
            frames.append(preprocess_image(_open_rgb(p), mode, name=str(p)))
        except ImageLoadError as e:
            bad.append(str(e))
    if bad:
        if len(bad) == 1:
            raise ImageLoadError(bad[0])
        raise ImageLoadError(f"{len(bad)} files cannot be read as images:\n  " + "\n  ".join(bad))

    shapes = sorted({f.shape[:2] for f in frames})
    if len(shapes) > 1:
        max_h = max(s[0] for s in shapes)
        max_w = max(s[1] for s in shapes)
        warnings.warn(
            f"images have different sizes after preprocessing {shapes}; padding them with white to "
            f"{max_h}x{max_w}",
            stacklevel=2,
        )
        frames = [_pad_white(f, max_h, max_w) for f in frames]
    return np.stack(frames, axis=0)


def check_image_array(images: Any, name: str = "images") -> np.ndarray:
    """Validate images given as an array -> float32 in [0, 1] (numpy; shape unchanged, [..., H, W, 3]).

    Integer arrays (uint8, uint16, ...) are divided by their dtype's maximum: a documented conversion.
    bool arrays, floats outside [0, 1] (a 0..255 float image, say) and NaN / Inf pixels raise a ValueError
    naming the problem: one NaN pixel would otherwise turn every frame's output into NaN.
    """
    x = np.asarray(images)
    if x.dtype == np.bool_:
        raise ValueError(f"{name} are bool: pass float32 RGB in [0, 1] (or uint8 / uint16)")
    if np.issubdtype(x.dtype, np.integer):
        info = np.iinfo(x.dtype)
        if x.size and x.min() < 0:
            raise ValueError(f"{name} are {x.dtype} with negative values: pass float32 RGB in [0, 1]")
        return (x.astype(np.float64) / info.max).astype(np.float32)
    if not np.issubdtype(x.dtype, np.floating):
        raise ValueError(f"{name} have dtype {x.dtype}: pass float32 RGB in [0, 1]")
    x = x.astype(np.float32)
    bad = x.size - int(np.count_nonzero(np.isfinite(x)))
    if bad:
        raise ValueError(f"{name} hold {bad:,} NaN/Inf values: every output would be NaN; fix or drop those frames")
    if x.size and (x.min() < 0.0 or x.max() > 1.0):
        hint = " (this looks like 0..255: divide by 255)" if x.max() > 1.5 else ""
        raise ValueError(f"{name} range {x.min():.4g}..{x.max():.4g} lies outside [0, 1]{hint}: VGGT takes RGB in [0, 1]")
    return x


def check_readable_file(path: str | os.PathLike, what: str = "input") -> pathlib.Path:
    """Refuse, with its name, an input that is not a regular readable file: a FIFO or device (reading it
    would block or never end), a folder, a broken symbolic link, a file we may not read."""
    import stat

    p = pathlib.Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        kind = "a broken symbolic link" if p.is_symlink() else "missing"
        raise ValueError(f"{what} {p} is {kind}: fix or remove it") from None
    except OSError as e:
        raise ValueError(f"{what} {p} cannot be read ({e.strerror}): fix its permissions or remove it") from None
    if not stat.S_ISREG(st.st_mode):
        kind = "a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) \
            else "not a regular file (a device or socket)"
        raise ValueError(f"{what} {p} is {kind}, not a regular file: reading it would block or fail; remove it "
                         "or pass the frames as regular files")
    if not os.access(p, os.R_OK):
        raise ValueError(f"{what} {p} cannot be read (permission denied): fix its permissions or remove it")
    return p


def list_images(folder: str | os.PathLike) -> list[pathlib.Path]:
    """Image files directly inside `folder`, sorted by name (hidden files skipped).

    Files whose extension is not a known image type are ignored here; pass them explicitly to get an error.
    An entry with an image extension that cannot be read (a FIFO, a broken link, no permission) is refused
    with its name, never left out silently.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise ValueError(f"not a directory: {folder}")
    named = sorted(p for p in folder.iterdir() if not p.name.startswith(".") and p.suffix.lower() in IMAGE_EXTENSIONS
                   and not (p.is_dir() and not p.is_symlink()))
    return [check_readable_file(p, "frame") for p in named]


# ---------------------------------------------------------------- the preprocessing as a map of pixels

TRANSFORM_FIELDS = ("original_w", "original_h", "resized_w", "resized_h", "offset_x", "offset_y")


def preprocess_transform(original_size_wh: Sequence[int], mode: str, out_hw: Sequence[int]) -> np.ndarray:
    """The parameters of every preprocessing step of one frame -> [6] int64 (TRANSFORM_FIELDS).

    The steps (see the module docstring) are a resize of the (original_w, original_h) image to
    (resized_w, resized_h), then a centre crop ("crop" mode, taller than 518) or a white pad ("pad" mode), then
    the white pad of a mixed-size batch to out_hw. Crop and pads together place the resized image's top-left
    pixel at (offset_x, offset_y) of the processed frame (negative: cropped away). `preprocess_steps` spells
    them out; `to_original` / `to_processed` map pixels through them.
    """
    if mode not in MODES:
        raise ValueError(f"mode={mode!r} is unknown: choose 'crop' or 'pad'")
    w0, h0 = int(original_size_wh[0]), int(original_size_wh[1])
    out_h, out_w = int(out_hw[0]), int(out_hw[1])
    new_h, new_w = target_size_hw(w0, h0, mode)
    if mode == "crop":
        frame_h, frame_w = min(new_h, TARGET_SIZE), new_w
        off_y, off_x = -((new_h - TARGET_SIZE) // 2 if new_h > TARGET_SIZE else 0), 0
    else:
        frame_h = frame_w = TARGET_SIZE
        off_y, off_x = (TARGET_SIZE - new_h) // 2, (TARGET_SIZE - new_w) // 2
    off_y += max(out_h - frame_h, 0) // 2          # the white pad of a mixed-size batch (top/left: diff // 2)
    off_x += max(out_w - frame_w, 0) // 2
    return np.asarray([w0, h0, new_w, new_h, off_x, off_y], np.int64)


def identity_transform(size_wh: Sequence[int]) -> np.ndarray:
    """[6] transform of a frame given as it is (no resize, crop or pad)."""
    w, h = int(size_wh[0]), int(size_wh[1])
    return np.asarray([w, h, w, h, 0, 0], np.int64)


def preprocess_steps(transform: Sequence[int], out_hw: Sequence[int]) -> list[dict]:
    """A [6] transform -> its steps in order, JSON-ready: resize, then crop and/or pad (each with its box)."""
    w0, h0, rw, rh, ox, oy = (int(v) for v in transform)
    out_h, out_w = int(out_hw[0]), int(out_hw[1])
    steps: list[dict] = []
    if (rw, rh) != (w0, h0):
        steps.append({"op": "resize", "from_wh": [w0, h0], "to_wh": [rw, rh], "filter": "bicubic"})
    # crop: the part of the resized image inside the frame; pad: where that part lands in the frame
    x0, y0 = max(-ox, 0), max(-oy, 0)
    x1, y1 = min(rw, out_w - ox), min(rh, out_h - oy)
    if (x0, y0, x1, y1) != (0, 0, rw, rh):
        steps.append({"op": "crop", "box_xyxy": [x0, y0, x1, y1]})
    left, top = max(ox, 0), max(oy, 0)
    if (left, top, out_w - left - (x1 - x0), out_h - top - (y1 - y0)) != (0, 0, 0, 0):
        steps.append({"op": "pad", "left_top": [left, top], "to_wh": [out_w, out_h], "value": "white"})
    return steps


def _as_transforms(transform: Any) -> np.ndarray:
    t = np.asarray(transform, np.float64)
    if t.shape[-1] != 6:
        raise ValueError(f"a preprocessing transform has {len(TRANSFORM_FIELDS)} fields {TRANSFORM_FIELDS}, "
                         f"got shape {t.shape}")
    return t


def to_original(xy: Any, transform: Any) -> np.ndarray:
    """Pixel coordinates [..., 2] (x, y) of a processed frame -> the same points in its original image.

    Pixel centres at integers in both. transform: [6] or broadcastable [..., 6] (preprocess_transform).
    """
    t = _as_transforms(transform)
    xy = np.asarray(xy, np.float64)
    scale = t[..., 0:2] / t[..., 2:4]
    return (xy - t[..., 4:6] + 0.5) * scale - 0.5


def to_processed(xy: Any, transform: Any) -> np.ndarray:
    """The inverse of to_original: original-image pixel coordinates [..., 2] -> processed-frame ones."""
    t = _as_transforms(transform)
    xy = np.asarray(xy, np.float64)
    scale = t[..., 2:4] / t[..., 0:2]
    return (xy + 0.5) * scale - 0.5 + t[..., 4:6]


def intrinsics_to_original(intrinsics: Any, transform: Any) -> np.ndarray:
    """[S, 3, 3] intrinsics of the processed frames (pixel centres at integers) -> those of the original
    images, such that projecting with them gives to_original of projecting with the processed ones.
    transform: [S, 6]."""
    k = np.array(intrinsics, np.float64)
    t = _as_transforms(transform)
    sx, sy = t[..., 0] / t[..., 2], t[..., 1] / t[..., 3]
    out = k.copy()
    out[..., 0, :] *= sx[..., None]
    out[..., 1, :] *= sy[..., None]
    out[..., 0, 2] = (k[..., 0, 2] - t[..., 4] + 0.5) * sx - 0.5
    out[..., 1, 2] = (k[..., 1, 2] - t[..., 5] + 0.5) * sy - 0.5
    return out


def source_pixel_coords(original_size_wh: Sequence[int], mode: str, out_hw: Sequence[int]
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where each pixel of a preprocessed frame comes from in its original image.

    Args:
      original_size_wh: (width, height) of the input image.
      mode: the preprocessing mode used ("crop" or "pad").
      out_hw: (H, W) of the preprocessed batch (after any padding of mixed sizes).
    Returns:
      (x [H, W], y [H, W], valid [H, W]): continuous coordinates in the original image (pixel centres at
      integers) and False on padding.
    """
    t = preprocess_transform(original_size_wh, mode, out_hw)
    out_h, out_w = int(out_hw[0]), int(out_hw[1])
    v, u = np.meshgrid(np.arange(out_h), np.arange(out_w), indexing="ij")
    ur, vr = u - t[4], v - t[5]
    valid = (ur >= 0) & (ur < t[2]) & (vr >= 0) & (vr < t[3])
    xy = to_original(np.stack([u, v], -1), t)
    return xy[..., 0], xy[..., 1], valid
