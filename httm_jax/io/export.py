"""Writing a reconstruction to disk: predictions.npz, points.ply, cameras.json, preview.png.

`write_reconstruction(out_dir, recon, ...)` writes all four into a temporary folder beside `out_dir` and
renames it into place only when every file is complete, so a failure never leaves a half-written `out_dir`.
An existing non-empty `out_dir` is replaced only with `force=True` (and then only after the new one is
complete).

predictions.npz holds the fields of httm_jax.utils.predictions (depth, confidences, points, cameras, the
processed frames, their names and preprocessing), checked with `check_predictions` before anything is
written; `utils.predictions.read_predictions` is the one reader of it.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

CONVENTION = (
    "extrinsics: camera-from-world [R|t] in OpenCV camera axes (x right, y down, z forward), "
    "x_cam = R @ x_world + t; intrinsics: pixels of the processed image (origin at the centre of the "
    "top-left pixel), principal point at the image centre"
)


from httm_jax import safety
from httm_jax.utils.metrics import confidence_mask
from httm_jax.utils.predictions import check_predictions

OutputExistsError = safety.UnsafeOutputError      # a ValueError: existing, not-ours or unsafe --out


def check_output_dir(out_dir: str | os.PathLike, force: bool = False,
                     inputs: Sequence[str | os.PathLike] = ()) -> pathlib.Path:
    """Fail before any work when out_dir must not be written (see httm_jax.safety.check_output_target):
    a file, a non-empty folder that is not a reconstruction of ours, one of ours without force, the working
    folder or a folder holding an input, or a parent that cannot be written."""
    return safety.check_output_target(out_dir, kind="reconstruction", force=force, inputs=inputs)


@contextlib.contextmanager
def atomic_output_dir(out_dir: str | os.PathLike, force: bool = False,
                      inputs: Sequence[str | os.PathLike] = ()) -> Iterator[pathlib.Path]:
    """Yield a temporary folder (marked as a reconstruction); on success it replaces out_dir, on any
    exception or signal it is removed (httm_jax.safety.atomic_dir)."""
    with safety.atomic_dir(out_dir, kind="reconstruction", force=force, inputs=inputs) as tmp:
        yield tmp
    out = pathlib.Path(out_dir)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(out, 0o777 & ~umask)


def finite_summary(recon: Mapping[str, np.ndarray],
                   keys: Sequence[str] = ("depth", "depth_conf", "world_points", "world_points_conf",
                                          "pose_enc", "extrinsics", "intrinsics", "world_points_from_depth")
                   ) -> dict[str, float]:
    """{key: fraction of non-finite values} of the outputs present in recon (0.0: all finite); the decoded
    cameras count too (a zero field of view gives an infinite focal length)."""
    out = {}
    for k in keys:
        if k in recon:
            a = np.asarray(recon[k])
            if a.size and np.issubdtype(a.dtype, np.floating):
                out[k] = float(1.0 - np.count_nonzero(np.isfinite(a)) / a.size)
    return out


class NonFiniteOutputError(ValueError):
    """The model produced NaN / Inf outputs (non-finite weights or inputs); nothing is written."""


def check_finite_outputs(recon: Mapping[str, np.ndarray], *, allow_partial: bool = True) -> list[str]:
    """Raise NonFiniteOutputError when an output is entirely non-finite (or any is, allow_partial=False);
    return warnings naming partly non-finite outputs. A reconstruction that is not finite never passes
    silently."""
    bad = {k: f for k, f in finite_summary(recon).items() if f > 0}
    if not bad:
        return []
    desc = ", ".join(f"{k} {100 * f:.3g}%" for k, f in bad.items())
    if not allow_partial or any(f == 1.0 for f in bad.values()):
        raise NonFiniteOutputError(f"the model produced non-finite values (NaN/Inf share: {desc}): the weights "
                                   "or the input images hold NaN/Inf; nothing was written")
    return [f"the model produced some non-finite values (NaN/Inf share: {desc}); those pixels are left out of "
            "points.ply and written as null in cameras.json"]


def unusable_cameras(extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """[S] bool: frames whose camera cannot place a point (a non-finite extrinsic or intrinsic, or a focal
    length that is not positive): unprojecting their depth gives NaN, or finite points flattened onto a
    plane (fy = inf puts every point at y = 0)."""
    ext = np.asarray(extrinsics, np.float64)
    k = np.asarray(intrinsics, np.float64)
    finite = np.all(np.isfinite(ext.reshape(ext.shape[0], -1)), 1) & np.all(np.isfinite(k.reshape(k.shape[0], -1)), 1)
    with np.errstate(invalid="ignore"):
        focal = (k[:, 0, 0] > 0) & (k[:, 1, 1] > 0)
    return ~(finite & focal)


def unusable_camera_reasons(extrinsics: np.ndarray, intrinsics: np.ndarray, frame_names: Sequence[str]) -> list[str]:
    """"NAME (fy = inf)" for each frame of unusable_cameras: the value that makes its camera unusable (the
    first non-finite or non-positive focal length, else the first non-finite intrinsic or pose entry)."""
    ext = np.asarray(extrinsics, np.float64)
    k = np.asarray(intrinsics, np.float64)
    out = []
    for i in np.nonzero(unusable_cameras(ext, k))[0]:
        fx, fy = k[i, 0, 0], k[i, 1, 1]
        if not (np.isfinite(fx) and fx > 0):
            why = f"fx = {fx:.4g}"
        elif not (np.isfinite(fy) and fy > 0):
            why = f"fy = {fy:.4g}"
        elif not np.all(np.isfinite(k[i])):
            r, c = np.argwhere(~np.isfinite(k[i]))[0]
            why = f"intrinsics[{r}, {c}] = {k[i, r, c]:.4g}"
        else:
            r, c = np.argwhere(~np.isfinite(ext[i]))[0]
            why = f"extrinsics[{r}, {c}] = {ext[i, r, c]:.4g}"
        out.append(f"{frame_names[i]} ({why})")
    return out


def shown(items: Sequence[str], limit: int = 5) -> str:
    """The first `limit` items joined, and how many more."""
    items = list(items)
    return ", ".join(items[:limit]) + (f" and {len(items) - limit} more" if len(items) > limit else "")


def without_unusable_cameras(points: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray) -> np.ndarray:
    """[S, H, W, 3] depth points with the frames of unusable_cameras set to NaN (a copy)."""
    pts = np.array(points, np.float32, copy=True)
    pts[unusable_cameras(extrinsics, intrinsics)] = np.nan
    return pts


def drop_unusable_cameras(arrays: dict, frame_names: Sequence[str]) -> list[str]:
    """Set world_points_from_depth of the frames with unusable_cameras to NaN, so no export of depth
    points (points.ply, COLMAP, eval) uses them -> the warnings saying so."""
    bad = unusable_cameras(arrays["extrinsics"], arrays["intrinsics"])
    if not bad.any():
        return []
    arrays["world_points_from_depth"] = without_unusable_cameras(arrays["world_points_from_depth"],
                                                                 arrays["extrinsics"], arrays["intrinsics"])
    names = unusable_camera_reasons(arrays["extrinsics"], arrays["intrinsics"], [str(n) for n in frame_names])
    return [f"{len(names)} frame(s) have unusable cameras (non-finite or non-positive focal length / pose: "
            f"{shown(names)}): their depth points are left out (NaN in world_points_from_depth); points.ply "
            "takes their points from the point head (world_points)"]


# ---------------------------------------------------------------- point cloud

def colored_points(points: np.ndarray, images: np.ndarray, mask: np.ndarray, max_points: int | None = None,
                   seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Masked [S, H, W, 3] points with their [S, H, W, 3] colours -> ([N, 3] float32, [N, 3] uint8).

    images may be uint8 or float in [0, 1]. max_points subsamples uniformly (deterministic `seed`).
    """
    pts = np.asarray(points, np.float32)[mask]
    img = np.asarray(images)
    if img.dtype != np.uint8:
        img = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    rgb = img[mask]
    keep = np.all(np.isfinite(pts), axis=-1)
    pts, rgb = pts[keep], rgb[keep]
    if max_points is not None and pts.shape[0] > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(pts.shape[0], max_points, replace=False))
        pts, rgb = pts[idx], rgb[idx]
    return pts, rgb


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Uncompressed .npz of named arrays, written atomically (httm_jax.safety.atomic_file)."""
    with safety.atomic_file(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def write_ply(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of [N, 3] float32 vertices, optionally with [N, 3] uint8 colours."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        if colors.shape[0] != points.shape[0]:
            raise ValueError(f"{points.shape[0]} points but {colors.shape[0]} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    rec = np.empty(points.shape[0], dtype=fields)
    rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {points.shape[0]}",
              "property float x", "property float y", "property float z"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    with safety.atomic_file(path) as tmp, open(tmp, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rec.tobytes())


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray | None]:
    """Read back a PLY written by write_ply -> (points [N, 3], colors [N, 3] uint8 or None)."""
    data = pathlib.Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY files are supported")
    n = int(next(h for h in header if h.startswith("element vertex")).split()[-1])
    has_color = "property uchar red" in header
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")] + (
        [("red", "u1"), ("green", "u1"), ("blue", "u1")] if has_color else [])
    rec = np.frombuffer(data, dtype=fields, count=n, offset=end)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], -1)
    cols = np.stack([rec["red"], rec["green"], rec["blue"]], -1) if has_color else None
    return pts, cols


# ---------------------------------------------------------------- cameras

def cameras_dict(extrinsics: np.ndarray, intrinsics: np.ndarray, image_size_hw: Sequence[int],
                 frame_names: Sequence[str], pose_enc: np.ndarray | None = None,
                 frame_times: Sequence[float] | None = None) -> dict[str, Any]:
    """JSON-ready description of S cameras (see CONVENTION); frame_times: [S] seconds into the source video."""
    ext = np.asarray(extrinsics, np.float64)
    intr = np.asarray(intrinsics, np.float64)
    h, w = int(image_size_hw[0]), int(image_size_hw[1])
    frames = []
    for i, name in enumerate(frame_names):
        rot, t = ext[i, :3, :3], ext[i, :3, 3]
        fx, fy = intr[i, 0, 0], intr[i, 1, 1]
        item = {
            "index": i,
            "name": str(name),
            "extrinsics": ext[i, :3].tolist(),
            "intrinsics": intr[i].tolist(),
            "center": (-rot.T @ t).tolist(),
            "fov_deg": {"h": float(np.degrees(2 * np.arctan(h / 2 / fy))),
                        "w": float(np.degrees(2 * np.arctan(w / 2 / fx)))},
        }
        if pose_enc is not None:
            item["pose_enc"] = np.asarray(pose_enc[i], np.float64).tolist()
        if frame_times is not None:
            item["time_s"] = float(frame_times[i])
        frames.append(item)
    out = {"convention": CONVENTION, "image_size_hw": [h, w], "num_frames": len(frames), "frames": frames}
    bad = sorted({f"frames[{i}].{k}" for i, item in enumerate(frames) for k, v in item.items() if _non_finite(v)})
    if bad:       # strict JSON has no inf/nan: null there, and say where (predictions.npz keeps the values)
        out["non_finite"] = bad
        out["frames"] = [{k: _finite_or_none(v) for k, v in item.items()} for item in frames]
    return out


def _non_finite(v: Any) -> bool:
    if isinstance(v, float):
        return not np.isfinite(v)
    if isinstance(v, (list, dict)):
        return any(_non_finite(x) for x in (v.values() if isinstance(v, dict) else v))
    return False


def _finite_or_none(v: Any) -> Any:
    """JSON-ready copy of v with every inf/nan float replaced by None."""
    if isinstance(v, float):
        return v if np.isfinite(v) else None
    if isinstance(v, list):
        return [_finite_or_none(x) for x in v]
    if isinstance(v, dict):
        return {k: _finite_or_none(x) for k, x in v.items()}
    return v


# ---------------------------------------------------------------- preview

def write_preview(path: str | os.PathLike, depth: np.ndarray, extrinsics: np.ndarray,
                  images: np.ndarray | None = None, max_frames: int = 8, title: str | None = None) -> None:
    """PNG with up to max_frames depth maps (and the frames above them) and the camera trajectory.

    The trajectory is drawn from above (world x against z, OpenCV axes) with each camera's viewing direction.
    matplotlib is imported here, without pyplot, so no GUI backend is touched.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    depth = np.asarray(depth)
    if depth.ndim == 4:
        depth = depth[..., 0]
    s = depth.shape[0]
    idx = np.unique(np.linspace(0, s - 1, min(s, max_frames)).round().astype(int))
    n = len(idx)
    rows = 2 if images is None else 3
    fig = Figure(figsize=(max(2.2 * n, 6.0), 2.0 * (rows - 1) + 3.2), dpi=100)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(rows, n, height_ratios=[1.0] * (rows - 1) + [1.8])
    r = 0
    if images is not None:
        for k, i in enumerate(idx):
            ax = fig.add_subplot(gs[r, k])
            ax.imshow(np.asarray(images[i]))
            ax.set_title(f"frame {i}", fontsize=8)
            ax.axis("off")
        r += 1
    finite = depth[np.isfinite(depth)]
    lo, hi = (np.percentile(finite, [2, 98]) if finite.size else (0.0, 1.0))
    for k, i in enumerate(idx):
        ax = fig.add_subplot(gs[r, k])
        ax.imshow(depth[i], cmap="turbo", vmin=lo, vmax=hi if hi > lo else lo + 1e-6)
        ax.set_title(f"depth {i}", fontsize=8)
        ax.axis("off")
    ax = fig.add_subplot(gs[rows - 1, :])
    ext = np.asarray(extrinsics, np.float64)
    rot, t = ext[:, :3, :3], ext[:, :3, 3]
    centres = -np.einsum("sji,sj->si", rot, t)
    forward = rot[:, 2, :]                       # camera z axis in world coordinates
    span = max(float(np.ptp(centres[:, [0, 2]], axis=0).max()) if s > 1 else 0.0, 1e-3)
    ax.plot(centres[:, 0], centres[:, 2], "-", color="0.6", lw=1)
    ax.scatter(centres[:, 0], centres[:, 2], c=np.arange(s), cmap="viridis", s=18, zorder=3)
    ax.quiver(centres[:, 0], centres[:, 2], forward[:, 0], forward[:, 2], angles="xy", scale_units="xy",
              scale=1.0 / (0.15 * span), width=0.003, color="tab:red")
    ax.annotate("0", (centres[0, 0], centres[0, 2]), fontsize=8)
    tips = centres[:, [0, 2]] + 0.15 * span * forward[:, [0, 2]]
    both = np.concatenate([centres[:, [0, 2]], tips])
    lo_xy, hi_xy = both.min(0), both.max(0)
    pad = 0.1 * max(float((hi_xy - lo_xy).max()), 1e-3)
    ax.update_datalim([lo_xy - pad, hi_xy + pad])     # make room for the arrows
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_title("camera trajectory (top view; arrows: viewing direction)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    with safety.atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", metadata=safety.png_metadata("preview"))


# ---------------------------------------------------------------- everything

def write_reconstruction(out_dir: str | os.PathLike, recon: Mapping[str, np.ndarray], frame_names: Sequence[str],
                         conf_threshold: float = 50.0, max_points: int | None = 2_000_000, force: bool = False,
                         preview: bool = True, meta: Mapping[str, Any] | None = None,
                         points_source: str = "depth", frame_times: Sequence[float] | None = None,
                         extra_writers: Sequence[Callable[..., Sequence[str]]] = (),
                         inputs: Sequence[str | os.PathLike] = ()) -> dict[str, Any]:
    """Write the four outputs (and any extra ones) atomically into out_dir.

    Args:
      recon: numpy arrays with the keys listed in the module docstring (no batch axis); at least depth,
        depth_conf, world_points, world_points_conf, extrinsics, intrinsics, pose_enc, images.
      frame_names: S names (the input files).
      conf_threshold: percentile of confidence below which points are left out of points.ply.
      points_source: "depth" (depth + cameras, with depth_conf) or "pointmap" (the point head, with
        world_points_conf) for points.ply.
      meta: extra JSON-able fields stored in cameras.json under "run" (strict JSON: non-finite -> null).
      frame_times: [S] seconds into the source video (video input), stored per frame in cameras.json.
      extra_writers: callables `writer(folder, arrays, points, colors, mask) -> [file names]` (or ([file
        names], [warnings])) run inside the temporary folder after the four files (COLMAP, GLB, ...): arrays as
        stored in predictions.npz,
        points [N, 3] / colors [N, 3] the points of points.ply and mask [S, H, W] the confidence mask.
      inputs: paths that must survive (out_dir may not be or hold any of them).
    Returns:
      {"num_points": N, "files": [...], "warnings": [...]} summary.
    Raises:
      UnsafeOutputError (out_dir refused: see httm_jax.safety), NonFiniteOutputError (an output is all
      NaN/Inf), OutputWriteError (disk full, read-only, ...: one line naming the path).
    """
    required = ("depth", "depth_conf", "world_points", "world_points_conf", "extrinsics", "intrinsics",
                "pose_enc", "images")
    missing = [k for k in required if k not in recon]
    if missing:
        raise ValueError(f"reconstruction is missing {missing}")
    s, h, w = np.asarray(recon["depth"]).shape[:3]
    if len(frame_names) != s:
        raise ValueError(f"{len(frame_names)} frame names for {s} frames")
    if points_source not in ("depth", "pointmap"):
        raise ValueError(f"points_source={points_source!r} is unknown: choose depth or pointmap")
    if max_points is not None and (not isinstance(max_points, (int, np.integer)) or max_points < 1):
        raise ValueError(f"max_points={max_points!r} must be a positive integer (or None for all points)")
    check_output_dir(out_dir, force=force, inputs=inputs)
    arrays = {k: np.asarray(v) for k, v in recon.items()}
    if "world_points_from_depth" not in arrays:
        from httm_jax.utils.geometry import unproject_depth_map_to_point_map

        arrays["world_points_from_depth"] = np.asarray(unproject_depth_map_to_point_map(
            arrays["depth"], arrays["extrinsics"], arrays["intrinsics"]), np.float32)
    usable = ~unusable_cameras(arrays["extrinsics"], arrays["intrinsics"])
    # the depth points of frames with unusable cameras are NaN by design (drop_unusable_cameras), not a fault
    notes = check_finite_outputs({**arrays, "world_points_from_depth": arrays["world_points_from_depth"][usable]})
    notes += drop_unusable_cameras(arrays, frame_names)
    images = arrays["images"]
    if images.dtype != np.uint8:
        arrays["images"] = np.clip(np.round(images * 255.0), 0, 255).astype(np.uint8)
    arrays["frames"] = np.asarray([str(n) for n in frame_names])
    if frame_times is not None:
        arrays["frame_times"] = np.asarray(frame_times, np.float64)
    arrays = check_predictions(arrays, "reconstruction")     # what read_predictions will accept

    if points_source == "depth":
        # frames whose camera cannot place a depth point contribute their point-head points instead
        bad = unusable_cameras(arrays["extrinsics"], arrays["intrinsics"])[:, None, None, None]
        pts_map = np.where(bad, arrays["world_points"], arrays["world_points_from_depth"])
        conf = arrays["depth_conf"]
    else:
        pts_map, conf = arrays["world_points"], arrays["world_points_conf"]
    mask = confidence_mask(conf, conf_threshold)
    pts, rgb = colored_points(pts_map, arrays["images"], mask, max_points=max_points)

    if pts.shape[0] == 0:
        raise NonFiniteOutputError("no point passes the confidence filter (all confidences non-finite or "
                                   f"<= 1e-5 at --conf-threshold {conf_threshold}); nothing was written")
    try:
        info = _write_all(out_dir, arrays, pts, rgb, mask, (h, w), frame_names, meta, preview, force, inputs,
                          frame_times, extra_writers)
    except OSError as e:
        if isinstance(e, safety.OutputWriteError):
            raise
        raise safety.write_error(e, out_dir) from None
    info.update(num_points=int(pts.shape[0]), warnings=notes + info.pop("warnings"))
    return info


def _write_all(out_dir, arrays, pts, rgb, mask, hw, frame_names, meta, preview, force, inputs, frame_times,
               extra_writers) -> dict[str, Any]:
    with atomic_output_dir(out_dir, force=force, inputs=inputs) as tmp:
        write_npz(tmp / "predictions.npz", arrays)
        write_ply(tmp / "points.ply", pts, rgb)
        cams = cameras_dict(arrays["extrinsics"], arrays["intrinsics"], hw, frame_names, arrays["pose_enc"],
                            frame_times=frame_times)
        if meta:
            cams["run"] = dict(meta)
        safety.write_output_file(tmp / "cameras.json", safety.dumps_strict(cams, indent=1), check=False)
        files = ["predictions.npz", "points.ply", "cameras.json"]
        if preview:
            write_preview(tmp / "preview.png", arrays["depth"], arrays["extrinsics"], arrays["images"])
            files.append("preview.png")
        notes = []
        for writer in extra_writers:
            out = writer(tmp, arrays, pts, rgb, mask)
            written, said = out if isinstance(out, tuple) else (out, [])
            files.extend(written)
            notes.extend(said)
    return {"files": files, "warnings": notes}
