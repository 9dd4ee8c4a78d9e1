"""COLMAP sparse model (binary) of a reconstruction at the original image resolution: sparse/0/{cameras,images,
points3D}.bin + images/.

Written with the documented binary layout (colmap/src/colmap/scene/reconstruction_io.cc, "Binary File
Format" of the COLMAP docs), so no dependency is needed to write it; pycolmap reads it back in the tests and
runs the bundle adjustment (io.sfm).

  cameras.bin   u64 n; n x [i32 camera_id, i32 model_id, u64 width, u64 height, f64 params[...]]
  images.bin    u64 n; n x [i32 image_id, f64 qw qx qy qz, f64 tx ty tz, i32 camera_id, name\\0,
                            u64 n2d, n2d x [f64 x, f64 y, i64 point3D_id]]
  points3D.bin  u64 n; n x [u64 point3D_id, f64 xyz[3], u8 rgb[3], f64 error, u64 track_len,
                            track_len x [i32 image_id, i32 point2D_idx]]

Conventions: cameras describe the original images (the preprocessing mapped back, utils.preprocess.
intrinsics_to_original), PINHOLE (fx, fy, cx, cy) or SIMPLE_PINHOLE (f, cx, cy: f the mean of fx and fy), one
per frame or one shared by all (then all frames must have one size; the parameters are the frames' mean).
COLMAP puts the origin at the top-left corner of the top-left pixel, this project at its centre, so cx, cy
and every 2D observation are shifted by +0.5. Poses are world-to-camera (x_cam = R x_world + t), the same as
predictions.npz's extrinsics, with R as a unit quaternion (w, x, y, z). Without bundle adjustment each 3D point
is one confident pixel of one frame, observed in that frame only (track length 1), at that pixel's place in
the original image; its error is its reprojection error through the written camera (0 for PINHOLE).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
import struct
from typing import Any, Callable, Optional, Sequence

import numpy as np

CAMERA_MODELS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1}      # COLMAP camera model ids
PINHOLE = CAMERA_MODELS["PINHOLE"]
_COPYABLE = (".jpg", ".jpeg", ".png")                     # formats every splatting loader reads as they are


def rotation_to_quaternion_wxyz(rot: np.ndarray) -> np.ndarray:
    """[S, 3, 3] rotation matrices -> [S, 4] unit quaternions in COLMAP's order (w, x, y, z), w >= 0
    (utils.rotation.mat_to_quat in float64 on the host, reordered)."""
    from httm_jax.utils.rotation import mat_to_quat

    xyzw = mat_to_quat(np.asarray(rot, np.float64), xp=np)
    return xyzw[..., [3, 0, 1, 2]]


def quaternion_wxyz_to_rotation(q: np.ndarray) -> np.ndarray:
    """[..., 4] quaternions (w, x, y, z) -> [..., 3, 3] rotation matrices (normalised first)."""
    q = np.asarray(q, np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


# ---------------------------------------------------------------- the model

@dataclasses.dataclass
class SparseModel:
    """A COLMAP sparse model in arrays (frames S, cameras C, points N, observations M).

    Pixel coordinates follow COLMAP (origin at the top-left corner of the top-left pixel) at the original
    image resolution. camera_params [C, P] (P = 4 PINHOLE fx fy cx cy, 3 SIMPLE_PINHOLE f cx cy),
    camera_size_wh [C, 2], image_camera [S] (index into the cameras), extrinsics [S, 3, 4] world-to-camera,
    image_names [S] (file names in images/), points [N, 3], colors [N, 3] uint8, obs_point [M] / obs_image [M]
    (indices), obs_xy [M, 2] (the observed pixel).
    """
    camera_model: str
    camera_params: np.ndarray
    camera_size_wh: np.ndarray
    image_camera: np.ndarray
    extrinsics: np.ndarray
    image_names: list
    points: np.ndarray
    colors: np.ndarray
    obs_point: np.ndarray
    obs_image: np.ndarray
    obs_xy: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    def image_intrinsics(self) -> np.ndarray:
        """[S, 3, 3] calibration matrices of the images (COLMAP's pixel convention)."""
        p = np.asarray(self.camera_params, np.float64)[np.asarray(self.image_camera)]
        k = np.zeros((p.shape[0], 3, 3))
        fx, fy = (p[:, 0], p[:, 1]) if self.camera_model == "PINHOLE" else (p[:, 0], p[:, 0])
        k[:, 0, 0], k[:, 1, 1], k[:, 0, 2], k[:, 1, 2], k[:, 2, 2] = fx, fy, p[:, -2], p[:, -1], 1.0
        return k

    def project_observations(self) -> tuple[np.ndarray, np.ndarray]:
        """-> (xy [M, 2] each observation's point projected into its image, depth [M] in that camera)."""
        ext = np.asarray(self.extrinsics, np.float64)[self.obs_image]
        cam = np.einsum("mij,mj->mi", ext[:, :, :3], np.asarray(self.points, np.float64)[self.obs_point])
        cam += ext[:, :, 3]
        k = self.image_intrinsics()[self.obs_image]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.stack([k[:, 0, 0] * cam[:, 0] / z + k[:, 0, 2], k[:, 1, 1] * cam[:, 1] / z + k[:, 1, 2]], -1)
        return xy, z

    def observation_errors(self) -> np.ndarray:
        """[M] reprojection error in pixels (inf behind the camera)."""
        xy, z = self.project_observations()
        err = np.linalg.norm(xy - self.obs_xy, axis=-1)
        return np.where(z > 0, err, np.inf)

    def point_errors(self) -> np.ndarray:
        """[N] mean reprojection error of each point over its observations (COLMAP's Point3D.error)."""
        err = self.observation_errors()
        tot = np.bincount(self.obs_point, weights=err, minlength=self.num_points)
        cnt = np.bincount(self.obs_point, minlength=self.num_points)
        with np.errstate(divide="ignore", invalid="ignore"):
            return tot / cnt

    def mean_error(self) -> float:
        """Mean reprojection error over all observations (pixels; nan without observations)."""
        err = self.observation_errors()
        return float(err.mean()) if err.size else float("nan")

    def select(self, keep_obs: np.ndarray, min_track_length: int = 1) -> "SparseModel":
        """The model with only the observations keep_obs [M] bool, then only points with at least
        min_track_length observations left (indices renumbered)."""
        keep_obs = np.asarray(keep_obs, bool)
        counts = np.bincount(self.obs_point[keep_obs], minlength=self.num_points)
        keep_pt = counts >= min_track_length
        keep_obs = keep_obs & keep_pt[self.obs_point]
        new_id = np.cumsum(keep_pt) - 1
        return dataclasses.replace(self, points=self.points[keep_pt], colors=self.colors[keep_pt],
                                   obs_point=new_id[self.obs_point[keep_obs]], obs_image=self.obs_image[keep_obs],
                                   obs_xy=self.obs_xy[keep_obs])


def camera_params(intrinsics: np.ndarray, size_wh: np.ndarray, camera_model: str = "PINHOLE",
                  shared: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[S, 3, 3] intrinsics (pixel centres at integers) of images of size [S, 2] -> COLMAP cameras
    (params [C, P], size_wh [C, 2], image_camera [S]); C = 1 when shared, else S."""
    if camera_model not in CAMERA_MODELS:
        raise ValueError(f"camera model {camera_model!r} is unknown: choose {' or '.join(CAMERA_MODELS)}")
    k = np.asarray(intrinsics, np.float64)
    size = np.asarray(size_wh, np.int64).reshape(-1, 2)
    cx, cy = k[:, 0, 2] + 0.5, k[:, 1, 2] + 0.5
    if camera_model == "PINHOLE":
        params = np.stack([k[:, 0, 0], k[:, 1, 1], cx, cy], -1)
    else:
        params = np.stack([(k[:, 0, 0] + k[:, 1, 1]) / 2, cx, cy], -1)
    s = k.shape[0]
    if not shared:
        return params, size, np.arange(s)
    check_one_size(size)
    return params.mean(0, keepdims=True), size[:1], np.zeros(s, np.int64)


def check_one_size(size_wh: np.ndarray, names: Optional[Sequence[str]] = None) -> None:
    """ValueError unless the [S, 2] image sizes are all one (what --shared-camera needs), naming a frame of
    each size when `names` are given."""
    size = np.asarray(size_wh, np.int64).reshape(-1, 2)
    sizes = sorted({tuple(int(v) for v in x) for x in size})
    if len(sizes) > 1:
        first = {}
        for i, x in enumerate(size):
            first.setdefault(tuple(int(v) for v in x), i)
        shown = ", ".join(f"{w}x{h}" + (f" ({names[first[(w, h)]]})" if names is not None else "")
                          for w, h in sizes[:4])
        raise ValueError(f"--shared-camera needs frames of one size; these have {len(sizes)} sizes "
                         f"({shown}{', ...' if len(sizes) > 4 else ''}): drop --shared-camera (one camera per "
                         "frame)")


def pixel_model(extrinsics: np.ndarray, intrinsics: np.ndarray, transforms: np.ndarray, world_points: np.ndarray,
                images: np.ndarray, mask: np.ndarray, image_names: Sequence[str], camera_model: str = "PINHOLE",
                shared: bool = False, max_points: int | None = 2_000_000, seed: int = 0) -> SparseModel:
    """The feed-forward model: each kept pixel of each frame is a point observed once, where that pixel lies
    in its original image.

    Args:
      extrinsics [S, 3, 4], intrinsics [S, 3, 3] (processed frames), transforms [S, 6]
      (utils.preprocess.preprocess_transform), world_points [S, H, W, 3], images [S, H, W, 3] uint8 (colours),
      mask [S, H, W] bool (non-finite points are dropped too), image_names [S]; max_points subsamples.
    """
    from httm_jax.utils.preprocess import intrinsics_to_original, to_original

    t = np.asarray(transforms, np.int64)
    params, size, image_camera = camera_params(intrinsics_to_original(intrinsics, t), t[:, :2], camera_model,
                                               shared)
    pts_map = np.asarray(world_points)
    keep = np.asarray(mask, bool) & np.all(np.isfinite(pts_map), axis=-1)
    f, v, u = np.nonzero(keep)
    if max_points is not None and f.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(f.size, max_points, replace=False))
        f, v, u = f[idx], v[idx], u[idx]
    xy = to_original(np.stack([u, v], -1), t[f]) + 0.5
    return SparseModel(camera_model, params, size, image_camera, np.asarray(extrinsics, np.float64),
                       list(image_names), pts_map[f, v, u].astype(np.float64), np.asarray(images)[f, v, u],
                       np.arange(f.size), f.astype(np.int64), xy)


# ---------------------------------------------------------------- writing

def write_sparse_model(folder: str | os.PathLike, model: SparseModel) -> None:
    """folder/{cameras,images,points3D}.bin of `model` (ids: camera c -> c + 1, image i -> i + 1, point k ->
    k + 1; within each image, observations in model order)."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    model_id = CAMERA_MODELS[model.camera_model]
    params = np.asarray(model.camera_params, np.float64)
    with open(folder / "cameras.bin", "wb") as fh:
        fh.write(struct.pack("<Q", params.shape[0]))
        for c in range(params.shape[0]):
            w, h = (int(x) for x in model.camera_size_wh[c])
            fh.write(struct.pack(f"<iiQQ{params.shape[1]}d", c + 1, model_id, w, h, *params[c]))

    s, n, m = len(model.image_names), model.num_points, model.obs_point.size
    obs_img = np.asarray(model.obs_image, np.int64)
    order = np.argsort(obs_img, kind="stable")
    counts = np.bincount(obs_img, minlength=s)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    point2d_idx = np.empty(m, np.int64)
    point2d_idx[order] = np.arange(m) - np.repeat(starts, counts)
    ext = np.asarray(model.extrinsics, np.float64)
    quats = rotation_to_quaternion_wxyz(ext[:, :, :3])
    obs_dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
    with open(folder / "images.bin", "wb") as fh:
        fh.write(struct.pack("<Q", s))
        for i in range(s):
            fh.write(struct.pack("<i4d3di", i + 1, *quats[i], *ext[i, :, 3], int(model.image_camera[i]) + 1))
            fh.write(str(model.image_names[i]).encode("utf-8") + b"\0")
            sel = order[starts[i]: starts[i] + counts[i]]
            obs = np.empty(sel.size, obs_dtype)
            obs["x"], obs["y"], obs["id"] = model.obs_xy[sel, 0], model.obs_xy[sel, 1], model.obs_point[sel] + 1
            fh.write(struct.pack("<Q", sel.size))
            fh.write(obs.tobytes())

    # points3D: a fixed header per point, then its track; tracks are written in point order
    by_point = np.argsort(model.obs_point, kind="stable")
    track_len = np.bincount(model.obs_point, minlength=n)
    errors = model.point_errors()
    head_dtype = np.dtype([("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"),
                           ("track_len", "<u8")])
    el_dtype = np.dtype([("image_id", "<i4"), ("point2d", "<i4")])
    heads = np.empty(n, head_dtype)
    heads["id"], heads["xyz"], heads["rgb"] = np.arange(1, n + 1), model.points, model.colors
    heads["error"] = np.where(np.isfinite(errors), errors, -1.0)
    heads["track_len"] = track_len
    els = np.empty(m, el_dtype)
    els["image_id"], els["point2d"] = obs_img[by_point] + 1, point2d_idx[by_point]
    with open(folder / "points3D.bin", "wb") as fh:
        fh.write(struct.pack("<Q", n))
        if n and np.all(track_len == 1):        # one record dtype for all: one write
            rec = np.empty(n, np.dtype(head_dtype.descr + el_dtype.descr))
            for k in head_dtype.names:
                rec[k] = heads[k]
            rec["image_id"], rec["point2d"] = els["image_id"], els["point2d"]
            fh.write(rec.tobytes())
        else:
            ends = np.cumsum(track_len)
            for k in range(n):
                fh.write(heads[k].tobytes())
                fh.write(els[ends[k] - track_len[k]: ends[k]].tobytes())


def image_names(frame_names: Sequence[str], suffixes: Optional[Sequence[str]] = None) -> list[str]:
    """Unique names for images/: the input's stem (+ its suffix, default .png), prefixed with the frame index
    where stems repeat."""
    stems = [pathlib.Path(str(n)).stem or f"frame_{i:05d}" for i, n in enumerate(frame_names)]
    suffixes = list(suffixes) if suffixes is not None else [".png"] * len(stems)
    if len(set(stems)) == len(stems):
        return [f"{s}{x}" for s, x in zip(stems, suffixes)]
    return [f"{i:05d}_{s}{x}" for i, (s, x) in enumerate(zip(stems, suffixes))]


def _copyable(path: pathlib.Path) -> bool:
    """Whether the file can go to images/ byte for byte: a JPEG/PNG whose stored pixels are the ones the model
    saw (8-bit RGB or greyscale, no alpha, no EXIF rotation a loader might apply)."""
    from PIL import Image

    if path.suffix.lower() not in _COPYABLE:
        return False
    try:
        with Image.open(path) as im:
            return im.mode in ("RGB", "L") and im.getexif().get(0x0112, 1) == 1
    except OSError:
        return False


def original_images_plan(frame_names: Sequence[str], transforms: np.ndarray, sources: Optional[Sequence] = None,
                         originals: Optional[Sequence] = None) -> tuple[list[str], list[tuple[str, Any]]]:
    """How images/ gets each frame at its original size -> (names, [(how, what)]): ("copy", path) for a
    JPEG/PNG input, ("decode", path) for other files (written as PNG), ("array", image) for decoded frames
    (a video), ("processed", None) when the frame was not resized. Raises ValueError when the original pixels
    are unavailable."""
    t = np.asarray(transforms, np.int64)
    plan: list[tuple[str, Any]] = []
    for i in range(t.shape[0]):
        src = None if sources is None else sources[i]
        if src is not None and pathlib.Path(src).is_file():
            p = pathlib.Path(src)
            plan.append(("copy", p) if _copyable(p) else ("decode", p))
        elif originals is not None and originals[i] is not None:
            plan.append(("array", originals[i]))
        elif tuple(t[i, :2]) == tuple(t[i, 2:4]) and tuple(t[i, 4:]) == (0, 0):
            plan.append(("processed", None))
        else:
            missing = f" ({src} not found)" if src is not None else ""
            raise ValueError(f"frame {i} ({frame_names[i]}): its original {t[i, 0]}x{t[i, 1]} image is needed for "
                             f"the export at the original resolution{missing}: run reconstruct on the image files "
                             "(or keep them where they were)")
    suffixes = [pathlib.Path(what).suffix.lower() if how == "copy" else ".png" for how, what in plan]
    return image_names(frame_names, suffixes), plan


def write_images(folder: str | os.PathLike, names: Sequence[str], plan: Sequence[tuple[str, Any]],
                 processed: np.ndarray, on_step: Optional[Callable[[str, int, int], None]] = None) -> None:
    """folder/NAME for each frame, at its original size (see original_images_plan); processed [S, H, W, 3]
    uint8 serves the frames that were not resized."""
    from PIL import Image

    from httm_jax.utils.preprocess import _open_rgb

    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for i, (name, (how, what)) in enumerate(zip(names, plan)):
        dst = folder / name
        if how == "copy":
            shutil.copyfile(what, dst)
        elif how == "decode":
            im = _open_rgb(what)
            arr = np.asarray(im) if isinstance(im, Image.Image) else np.round(
                np.repeat(im.array[..., None], 3, -1) * 255).astype(np.uint8)
            Image.fromarray(arr).save(dst)
        elif how == "array":
            (what if isinstance(what, Image.Image) else Image.fromarray(np.asarray(what, np.uint8))).convert(
                "RGB").save(dst)
        else:
            Image.fromarray(np.asarray(processed[i])).save(dst)
        if on_step is not None:
            on_step("images", i + 1, len(names))


# ---------------------------------------------------------------- pycolmap

def to_pycolmap(model: SparseModel):
    """SparseModel -> pycolmap.Reconstruction (trivial rig and frame per camera / image; ids as written)."""
    from httm_jax.io import require

    pycolmap = require("pycolmap", "colmap", "bundle adjustment (--ba)")
    rec = pycolmap.Reconstruction()
    for c, params in enumerate(np.asarray(model.camera_params, np.float64)):
        w, h = (int(x) for x in model.camera_size_wh[c])
        cam = pycolmap.Camera(camera_id=c + 1, model=model.camera_model, width=w, height=h, params=params)
        rec.add_camera_with_trivial_rig(cam)
    order = np.argsort(model.obs_image, kind="stable")
    counts = np.bincount(model.obs_image, minlength=len(model.image_names))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    point2d_idx = np.empty(model.obs_point.size, np.int64)
    point2d_idx[order] = np.arange(model.obs_point.size) - np.repeat(starts, counts)
    for i, name in enumerate(model.image_names):
        sel = order[starts[i]: starts[i] + counts[i]]
        img = pycolmap.Image(name=str(name), keypoints=np.asarray(model.obs_xy[sel], np.float64),
                             camera_id=int(model.image_camera[i]) + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.asarray(model.extrinsics[i], np.float64)))
    by_point = np.argsort(model.obs_point, kind="stable")
    ends = np.cumsum(np.bincount(model.obs_point, minlength=model.num_points))
    for k in range(model.num_points):
        obs = by_point[(ends[k - 1] if k else 0): ends[k]]
        track = pycolmap.Track([pycolmap.TrackElement(int(model.obs_image[o]) + 1, int(point2d_idx[o]))
                                for o in obs])
        rec.add_point3D(np.asarray(model.points[k], np.float64), track, np.asarray(model.colors[k], np.uint8))
    return rec


def from_pycolmap(rec, like: SparseModel) -> SparseModel:
    """pycolmap.Reconstruction written by to_pycolmap (after refinement) -> SparseModel in like's order."""
    s = len(like.image_names)
    params = np.stack([np.asarray(rec.cameras[c + 1].params, np.float64) for c in range(len(like.camera_params))])
    ext = np.stack([np.asarray(rec.images[i + 1].cam_from_world().matrix(), np.float64) for i in range(s)])
    pts, cols, op, oi, oxy = [], [], [], [], []
    for k, (pid, p) in enumerate(sorted(rec.points3D.items())):
        pts.append(np.asarray(p.xyz, np.float64))
        cols.append(np.asarray(p.color, np.uint8))
        for el in p.track.elements:
            op.append(k)
            oi.append(el.image_id - 1)
            oxy.append(np.asarray(rec.images[el.image_id].points2D[el.point2D_idx].xy, np.float64))
    return dataclasses.replace(
        like, camera_params=params, extrinsics=ext, points=np.asarray(pts, np.float64).reshape(-1, 3),
        colors=np.asarray(cols, np.uint8).reshape(-1, 3), obs_point=np.asarray(op, np.int64),
        obs_image=np.asarray(oi, np.int64), obs_xy=np.asarray(oxy, np.float64).reshape(-1, 2))


# ---------------------------------------------------------------- the export

def scene_writer(*, colmap: bool, nerfstudio: bool, transforms: np.ndarray, frame_names: Sequence[str],
                 sources: Optional[Sequence] = None, originals: Optional[Sequence] = None,
                 camera_model: str = "PINHOLE", shared: bool = False, max_points: int | None = 2_000_000,
                 sparse: Optional[SparseModel] = None, on_step: Optional[Callable[[str, int, int], None]] = None):
    """An io.export.write_reconstruction extra writer: images/ at the original size, plus sparse/0/ (colmap)
    and transforms.json + sparse_pc.ply (nerfstudio), of `sparse` or else of the confident depth pixels
    (points.ply's mask). Everything that can be checked without writing is checked here, before any work."""
    t = np.asarray(transforms, np.int64)
    names, plan = original_images_plan(frame_names, t, sources, originals)
    camera_params(np.broadcast_to(np.eye(3), (t.shape[0], 3, 3)), t[:, :2], camera_model, shared)
    if sparse is not None:
        if len(sparse.image_names) != t.shape[0]:
            raise ValueError(f"the sparse model has {len(sparse.image_names)} images for {t.shape[0]} frames")
        if not (np.all(np.isfinite(sparse.points)) and np.all(np.isfinite(sparse.extrinsics))):
            raise ValueError("the sparse model holds non-finite points or poses; nothing was written")
        sparse = dataclasses.replace(sparse, image_names=names)

    def write(folder, arrays, points, colors, mask):
        from httm_jax import safety
        from httm_jax.io.export import write_ply
        from httm_jax.io.nerfstudio import transforms_dict

        from httm_jax.io.export import shown, unusable_camera_reasons, unusable_cameras

        folder = pathlib.Path(folder)
        # a camera that cannot place a point (non-finite / non-positive focal length or pose) is left out of
        # the COLMAP model and transforms.json (their formats hold no inf / nan), its image with it
        keep = np.nonzero(~unusable_cameras(arrays["extrinsics"], arrays["intrinsics"]))[0]
        left_out = unusable_camera_reasons(arrays["extrinsics"], arrays["intrinsics"], list(frame_names))
        if sparse is None and keep.size == 0:
            raise ValueError(f"every predicted camera is unusable ({shown(left_out)}): there is no COLMAP / "
                             "nerfstudio export of them; nothing was written (run without --colmap / --nerfstudio)")
        kept_names = [names[i] for i in keep]
        model = sparse if sparse is not None else pixel_model(
            arrays["extrinsics"][keep], arrays["intrinsics"][keep], t[keep],
            arrays["world_points_from_depth"][keep], arrays["images"][keep], np.asarray(mask)[keep], kept_names,
            camera_model, shared, max_points)
        if sparse is None:
            write_images(folder / "images", kept_names, [plan[i] for i in keep], arrays["images"][keep], on_step)
        else:
            write_images(folder / "images", names, plan, arrays["images"], on_step)
        files = ["images/"]
        notes = []
        what = (f"{len(left_out)} frame(s) with unusable cameras ({shown(left_out)}) are left out of "
                if sparse is None and left_out else None)
        if colmap:
            write_sparse_model(folder / "sparse" / "0", model)
            files.append("sparse/0/")
            if on_step is not None:
                on_step("COLMAP model", 1, 1)
            if what:
                notes.append(what + "the COLMAP model (sparse/0: cameras.bin, images.bin) and images/")
        if nerfstudio:
            write_ply(folder / "sparse_pc.ply", model.points, model.colors)
            (folder / "transforms.json").write_text(safety.dumps_strict(transforms_dict(model), indent=1))
            files += ["transforms.json", "sparse_pc.ply"]
            if on_step is not None:
                on_step("transforms.json", 1, 1)
            if what:
                notes.append(what + "transforms.json and images/")
        return files, notes

    return write
