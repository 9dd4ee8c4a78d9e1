"""predictions.npz, the arrays of a saved reconstruction: its fields, the one reader, the one field check.

`httm-vggt reconstruct` (io.export.write_reconstruction) writes predictions.npz into its output folder, and
everything that reads a reconstruction back (`pipeline.Reconstruction.load`, `httm-vggt view`, `httm-vggt
eval`, `httm-vggt study --gt`) reads it through `read_predictions`. The writer checks its arrays with
`check_predictions` before writing, the reader after reading, so a file that reads back is one the writer
could have written.

Fields (frames S, processed image H x W; float32 unless noted; every field is optional to the reader unless
a caller names it in `required`):
  depth [S, H, W, 1] (a [S, H, W] depth is read as [S, H, W, 1]), depth_conf [S, H, W],
  world_points [S, H, W, 3] (point head), world_points_conf [S, H, W],
  world_points_from_depth [S, H, W, 3] (depth unprojected with the predicted cameras),
  extrinsics [S, 3, 4] (camera-from-world, OpenCV axes), intrinsics [S, 3, 3] (pixels of the processed image),
  pose_enc [S, 9], images [S, H, W, 3] uint8 (the processed frames), frames [S] str (input file names),
  sources [S] str (the input image files), original_size_wh [S, 2] int (input image sizes),
  preprocess [S, 6] int (each frame's preprocessing, utils.preprocess.preprocess_transform),
  frame_times [S] float64 (seconds into the source video; video input only), mode str ("crop" | "pad").
Other fields are kept as they are (they must hold numbers or strings, not pickled objects).
"""

from __future__ import annotations

import os
import pathlib
import zipfile
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from httm_jax.utils.errors import first_line

FILE_NAME = "predictions.npz"
MODES = ("crop", "pad")

# name -> (axes: a symbol (S, H, W) or a fixed size each, dtype kind (see check_field), what it holds)
FIELDS: dict[str, tuple[tuple[Any, ...], str, str]] = {
    "depth": (("S", "H", "W", 1), "float", "depth"),
    "depth_conf": (("S", "H", "W"), "float", "depth confidence"),
    "world_points": (("S", "H", "W", 3), "float", "point-head points"),
    "world_points_conf": (("S", "H", "W"), "float", "point-head confidence"),
    "world_points_from_depth": (("S", "H", "W", 3), "float", "depth unprojected to world points"),
    "extrinsics": (("S", 3, 4), "float", "camera-from-world [R|t]"),
    "intrinsics": (("S", 3, 3), "float", "pixel intrinsics K"),
    "pose_enc": (("S", 9), "float", "pose encoding"),
    "images": (("S", "H", "W", 3), "int", "uint8 processed frames"),
    "frames": (("S",), "str", "frame names"),
    "sources": (("S",), "str", "input image files"),
    "original_size_wh": (("S", 2), "int", "input image sizes (w, h)"),
    "preprocess": (("S", 6), "int", "preprocessing transforms"),
    "frame_times": (("S",), "float", "seconds into the video"),
    "mode": ((), "str", '"crop" or "pad"'),
}

_FIX = "pass a folder written by `httm-vggt reconstruct` or its predictions.npz"


class ArrayInputError(ValueError):
    """An input .npz (a saved reconstruction, an evaluation's ground truth) or one of its fields that cannot
    be used: one line naming the file, the field, its shape / dtype and what is expected."""


# ---------------------------------------------------------------- one .npz, one field

def open_npz(p: pathlib.Path, what: str, fix: str = "write it with numpy.savez"):
    """np.load(p) of a zip of arrays (no pickles), or an ArrayInputError saying what p is instead and `fix`."""
    if not p.is_file():
        raise ArrayInputError(f"{what} {p} is not a regular file")
    try:
        d = np.load(p, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise ArrayInputError(f"{what} {p} is not a readable .npz of arrays ({reason(e)}): {fix}") from None
    if not isinstance(d, np.lib.npyio.NpzFile):
        raise ArrayInputError(f"{what} {p} holds one array, not an .npz of named arrays: {fix}")
    return d


def reason(e: BaseException) -> str:
    """Why numpy could not read a file or field, in a few words."""
    text = str(e)
    if "pickle" in text.lower() or "object" in text.lower():
        return "it holds pickled Python objects, which are not loaded"
    return first_line(e, 120) or type(e).__name__


def read_field(d, p: Any, name: str) -> np.ndarray:
    """d[name] as an array; a field of Python objects is an ArrayInputError naming it."""
    try:
        return np.asarray(d[name])
    except (ValueError, OSError, EOFError) as e:
        raise ArrayInputError(f"{p}: field `{name}` cannot be read ({reason(e)}); store numbers / strings") from None


def check_field(src: Any, name: str, a: np.ndarray, expected: str, *, ndim: Sequence[int], lead: Optional[int] = None,
                tail: Sequence[Optional[int]] = (), kind: str = "float", finite: bool = False) -> np.ndarray:
    """Validate one array field; an ArrayInputError names src, the field, its shape and `expected`.

    ndim: allowed numbers of axes; lead: the frame count S the first axis must have; tail: required sizes of
    the last axes (None: any); kind: "float" (real numbers), "int", "bool" (0/1 or bool), "str";
    finite: NaN / Inf refused (with their count).
    """
    a = np.asarray(a)
    desc = f"{src}: `{name}` has shape {list(a.shape)} ({a.dtype})"
    tail_ok = a.ndim >= len(tail) and all(t is None or a.shape[a.ndim - len(tail) + i] == t
                                          for i, t in enumerate(tail))
    if a.ndim not in ndim or not tail_ok:
        raise ArrayInputError(f"{desc}; expected {expected}")
    if lead is not None and a.shape[0] != lead:
        raise ArrayInputError(f"{desc}: {a.shape[0]} frames, but there are {lead}; expected {expected}")
    ok = {"float": a.dtype.kind in "fiub", "int": a.dtype.kind in "iu", "bool": a.dtype.kind in "biu",
          "str": a.dtype.kind in "US"}[kind]
    if not ok:
        raise ArrayInputError(f"{desc}: dtype {a.dtype} is not {kind}; expected {expected}")
    if finite and a.dtype.kind == "f":
        bad = a.size - int(np.count_nonzero(np.isfinite(a)))
        if bad:
            raise ArrayInputError(f"{desc}: {bad:,} NaN/Inf values; expected finite {expected}")
    return a


# ---------------------------------------------------------------- predictions.npz

def check_predictions(arrays: Mapping[str, Any], src: Any, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """Every field of FIELDS present in `arrays` checked against the others (one S, H, W for all) ->
    {name: array} (depth [S, H, W] made [S, H, W, 1]; other fields as given). `required`: names that must be
    present. An ArrayInputError names src, the field, its shape and what is expected."""
    missing = [k for k in required if k not in arrays]
    if missing:
        raise ArrayInputError(f"{src} lacks {', '.join(f'`{k}`' for k in missing)}: it was not written by "
                              "`httm-vggt reconstruct` (run it again to write a complete reconstruction)")
    out = {k: np.asarray(v) for k, v in arrays.items()}
    dims: dict[str, tuple[int, str]] = {}                     # symbol -> (size, the field that set it)
    for name, (axes, kind, what) in FIELDS.items():
        if name not in out:
            continue
        a = out[name]
        if name == "depth" and a.ndim == 3:
            a = a[..., None]
        sizes = [dims[x][0] if isinstance(x, str) and x in dims else (None if isinstance(x, str) else x)
                 for x in axes]
        expected = f"{what} [{', '.join(map(str, axes))}]"
        if any(isinstance(x, str) and x in dims for x in axes):
            shown = "[" + ", ".join("?" if v is None else str(v) for v in sizes) + "]"
            by = {}
            for x in axes:
                if isinstance(x, str) and x in dims:
                    by.setdefault(dims[x][1], []).append(x)
            origin = "; ".join(", ".join(xs) + f" as in `{f}`" for f, xs in by.items())
            expected += f" = {shown} ({origin})"
        out[name] = check_field(src, name, a, expected, ndim=(len(axes),), tail=sizes, kind=kind)
        for x, n in zip(axes, a.shape):
            if isinstance(x, str):
                dims.setdefault(x, (int(n), name))
    if "mode" in out and str(out["mode"]) not in MODES:
        raise ArrayInputError(f"{src}: `mode` is {str(out['mode'])!r}; expected one of {', '.join(MODES)} (the "
                              "preprocessing of `httm-vggt reconstruct --mode`)")
    return out


def predictions_file(path: str | os.PathLike) -> pathlib.Path:
    """A reconstruction folder or its predictions.npz -> the predictions.npz path (an ArrayInputError naming
    `path` and the fix when there is none)."""
    p = pathlib.Path(path)
    npz = p / FILE_NAME if p.is_dir() else p
    if not npz.is_file():
        raise ArrayInputError(f"no predictions found at {path}: {_FIX}")
    return npz


def read_predictions(path: str | os.PathLike, required: Sequence[str] = ()) -> dict[str, np.ndarray]:
    """The one reader of a saved reconstruction: a folder written by `httm-vggt reconstruct` (or its
    predictions.npz) -> {name: array}, every field of FIELDS checked (shape, dtype, one S, H, W;
    check_predictions). `required`: names that must be present. Errors (ArrayInputError, a ValueError) name
    the user's path or the file, the field and the fix."""
    npz = predictions_file(path)
    with open_npz(npz, "prediction", fix=_FIX) as d:
        arrays = {k: read_field(d, npz, k) for k in d.files}
    return check_predictions(arrays, npz, required)
