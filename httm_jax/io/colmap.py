"""COLMAP sparse model (binary) of a reconstruction: sparse/0/{cameras,images,points3D}.bin + images/.

Written with the documented binary layout (colmap/src/colmap/scene/reconstruction_io.cc, "Binary File
Format" of the COLMAP docs), so no dependency is needed to write it; pycolmap reads it back in the tests.

  cameras.bin   u64 n; n x [i32 camera_id, i32 model_id, u64 width, u64 height, f64 params[...]]
  images.bin    u64 n; n x [i32 image_id, f64 qw qx qy qz, f64 tx ty tz, i32 camera_id, name\\0,
                            u64 n2d, n2d x [f64 x, f64 y, i64 point3D_id]]
  points3D.bin  u64 n; n x [u64 point3D_id, f64 xyz[3], u8 rgb[3], f64 error, u64 track_len,
                            track_len x [i32 image_id, i32 point2D_idx]]

Conventions: one PINHOLE camera per frame (fx, fy, cx, cy) at the processed resolution; COLMAP puts the
origin at the top-left corner of the top-left pixel, this project at its centre, so cx, cy (and every 2D
observation) are shifted by +0.5. Poses are world-to-camera (x_cam = R x_world + t), the same as
predictions.npz's extrinsics, with R as a unit quaternion (w, x, y, z). Each 3D point is one confident pixel of
one frame, observed in that frame only (track length 1).
"""

from __future__ import annotations

import os
import pathlib
import struct
from typing import Sequence

import numpy as np

PINHOLE = 1        # COLMAP camera model id: fx, fy, cx, cy


def rotation_to_quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    """[S, 3, 3] rotation matrices -> [S, 4] unit quaternions (w, x, y, z), w >= 0.

    numpy (Shepperd's method, the largest of w, x, y, z first) rather than utils.rotation.mat_to_quat: a few
    matrices do not justify jax's op-by-op dispatch (seconds on a cold process); the tests check both agree.
    """
    r = np.asarray(rot, np.float64).reshape(-1, 3, 3)
    tr = np.trace(r, axis1=1, axis2=2)
    diag = np.stack([tr, r[:, 0, 0], r[:, 1, 1], r[:, 2, 2]], -1)       # the largest picks the stable formula
    q = np.empty((r.shape[0], 4))
    for i, k in enumerate(np.argmax(diag, -1)):
        m = r[i]
        if k == 0:
            t = np.sqrt(1.0 + tr[i]) * 2
            q[i] = [0.25 * t, (m[2, 1] - m[1, 2]) / t, (m[0, 2] - m[2, 0]) / t, (m[1, 0] - m[0, 1]) / t]
        elif k == 1:
            t = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q[i] = [(m[2, 1] - m[1, 2]) / t, 0.25 * t, (m[0, 1] + m[1, 0]) / t, (m[0, 2] + m[2, 0]) / t]
        elif k == 2:
            t = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q[i] = [(m[0, 2] - m[2, 0]) / t, (m[0, 1] + m[1, 0]) / t, 0.25 * t, (m[1, 2] + m[2, 1]) / t]
        else:
            t = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q[i] = [(m[1, 0] - m[0, 1]) / t, (m[0, 2] + m[2, 0]) / t, (m[1, 2] + m[2, 1]) / t, 0.25 * t]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).reshape(*np.shape(rot)[:-2], 4)


def image_names(frame_names: Sequence[str]) -> list[str]:
    """Unique PNG names for images/: the input's stem, prefixed with the frame index where stems repeat."""
    stems = [pathlib.Path(str(n)).stem or f"frame_{i:05d}" for i, n in enumerate(frame_names)]
    if len(set(stems)) == len(stems):
        return [f"{s}.png" for s in stems]
    return [f"{i:05d}_{s}.png" for i, s in enumerate(stems)]


def _pixel_observations(mask: np.ndarray, max_points: int | None, seed: int = 0
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[S, H, W] bool -> (frame [N], row [N], col [N]) of the kept pixels, uniformly subsampled to max_points."""
    f, v, u = np.nonzero(mask)
    if max_points is not None and f.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(f.size, max_points, replace=False))
        f, v, u = f[idx], v[idx], u[idx]
    return f, v, u


def write_colmap(folder: str | os.PathLike, images: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray,
                 world_points: np.ndarray, mask: np.ndarray, frame_names: Sequence[str],
                 max_points: int | None = 2_000_000) -> dict:
    """Write folder/sparse/0/*.bin and folder/images/*.png.

    Args:
      images: [S, H, W, 3] uint8 processed frames (the resolution the cameras describe).
      extrinsics: [S, 3, 4] world-to-camera; intrinsics: [S, 3, 3] (pixel centres at integers).
      world_points: [S, H, W, 3] the points of each pixel (depth unprojected with the cameras).
      mask: [S, H, W] bool, the pixels to keep (confidence filter); non-finite points are dropped too.
      frame_names: S input names (images/ gets PNGs named after them, see image_names).
    Returns:
      {"num_points": N, "image_names": [...]}.
    """
    from PIL import Image

    images = np.asarray(images)
    s, h, w = images.shape[:3]
    ext = np.asarray(extrinsics, np.float64)
    intr = np.asarray(intrinsics, np.float64)
    pts_map = np.asarray(world_points)
    keep = np.asarray(mask, bool) & np.all(np.isfinite(pts_map), axis=-1)
    f, v, u = _pixel_observations(keep, max_points)
    xyz = pts_map[f, v, u].astype(np.float64)
    rgb = images[f, v, u].astype(np.uint8)
    n = f.size
    names = image_names(frame_names)

    from httm_jax.safety import atomic_file

    root = pathlib.Path(folder)
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    (root / "images").mkdir(parents=True, exist_ok=True)
    for i, name in enumerate(names):
        Image.fromarray(images[i]).save(root / "images" / name)

    with atomic_file(sparse / "cameras.bin") as tmp, open(tmp, "wb") as fh:
        fh.write(struct.pack("<Q", s))
        for i in range(s):
            params = (intr[i, 0, 0], intr[i, 1, 1], intr[i, 0, 2] + 0.5, intr[i, 1, 2] + 0.5)
            fh.write(struct.pack("<iiQQ4d", i + 1, PINHOLE, w, h, *params))

    # Observations: point k is pixel (u, v) of frame f[k]; within image i, its point2D index is its rank among
    # that image's points (np.nonzero order is frame-major, so the ranks are contiguous).
    order = np.argsort(f, kind="stable")
    counts = np.bincount(f, minlength=s)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    point2d_idx = np.empty(n, np.int64)
    point2d_idx[order] = np.arange(n) - np.repeat(starts, counts)
    quats = rotation_to_quaternion_wxyz(ext[:, :, :3])
    obs_dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    with atomic_file(sparse / "images.bin") as tmp, open(tmp, "wb") as fh:
        fh.write(struct.pack("<Q", s))
        for i in range(s):
            fh.write(struct.pack("<i4d3di", i + 1, *quats[i], *ext[i, :, 3], i + 1))
            fh.write(names[i].encode("utf-8") + b"\0")
            sel = order[starts[i]: starts[i] + counts[i]]
            obs = np.empty(sel.size, obs_dtype)
            obs["x"], obs["y"], obs["id"] = u[sel] + 0.5, v[sel] + 0.5, sel + 1
            fh.write(struct.pack("<Q", sel.size))
            fh.write(obs.tobytes())

    pt_dtype = np.dtype([("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"),
                         ("track_len", "<u8"), ("image_id", "<i4"), ("point2d", "<i4")])
    rec = np.empty(n, pt_dtype)
    rec["id"] = np.arange(1, n + 1)
    rec["xyz"], rec["rgb"], rec["error"], rec["track_len"] = xyz, rgb, 0.0, 1
    rec["image_id"], rec["point2d"] = f + 1, point2d_idx
    with atomic_file(sparse / "points3D.bin") as tmp, open(tmp, "wb") as fh:
        fh.write(struct.pack("<Q", n))
        fh.write(rec.tobytes())
    return {"num_points": int(n), "image_names": names}


def colmap_writer(max_points: int | None = 2_000_000):
    """An export.write_reconstruction extra writer: the COLMAP model of the depth points of points.ply's mask."""

    def write(folder, arrays, points, colors, mask):
        write_colmap(folder, arrays["images"], arrays["extrinsics"], arrays["intrinsics"],
                     arrays["world_points_from_depth"], mask, [str(x) for x in arrays["frames"]],
                     max_points=max_points)
        return ["sparse/0/", "images/"]

    return write
