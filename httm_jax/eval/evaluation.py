"""`httm-vggt eval PRED GT`: score a reconstruction against ground truth the user has locally.

PRED is a folder written by `httm-vggt reconstruct` (or its predictions.npz). GT is one of:

1. A folder of depth maps and camera poses (7-Scenes / NRGBD style), one of these layouts:

     GT/                                   generic layout
       intrinsics.txt                      3x3 K of the depth maps in pixels (or intrinsics/<frame>.txt per
                                           frame, or focal.txt holding one focal length: K = [[f,0,w/2],[0,f,h/2],[0,0,1]])
       depth/<frame>.png                   16-bit depth, value / --depth-scale = metres (default 1000: mm);
                                           0 and 65535 are invalid. Or depth/<frame>.npy: float metres, <= 0 invalid.
       pose/<frame>.txt                    4x4 camera-to-world matrix (or one poses.txt holding the 4x4
                                           matrices of all frames stacked, in frame order)

     GT/                                   a 7-Scenes sequence folder, plus intrinsics.txt
       frame-000000.depth.proj.png         depth registered to the colour camera (SimpleRecon's preprocessing
                                           writes it; read before .depth.png, the raw depth-sensor map)
       frame-000000.pose.txt
       intrinsics.txt                      for depth.proj.png: 525 0 320 / 0 525 240 / 0 0 1 (the colour camera)

     For the paper's 7-Scenes / NRGBD tables use `httm-vggt eval-dataset`, which reads the datasets as
     downloaded and runs the model itself.

   Poses use OpenCV camera axes (x right, y down, z forward) unless --pose-convention opengl is given
   (NRGBD's poses.txt is OpenGL: x right, y up, z backward).

2. An .npz file with `extrinsics` [S, 3, 4] or [S, 4, 4] (camera-from-world, OpenCV), optional `frames` [S]
   (names), and either `world_points` [S, H, W, 3] on the prediction's pixel grid (+ optional `mask`
   [S, H, W]), or `depth` [S, h, w] in metres (<= 0 invalid) with `intrinsics` [S, 3, 3].

Frames are matched by name: the input file name of each predicted frame and the GT frame name agree up to
the first dot (frame-000020.color.png <-> frame-000020.depth.png), else by the last number in the name
(img12.png <-> depth12.png), else, when the counts are equal, in sorted order. The GT depth is sampled at
each predicted pixel (nearest neighbour, following the crop/pad preprocessing recorded in predictions.npz),
giving per-pixel correspondences. Two protocols, each labelled in the result ("protocol"):

- sim3 (default): a Sim(3) Umeyama fit on the correspondences aligns the prediction, then Chamfer accuracy and
  completeness are measured (see httm_jax.utils.metrics).
- fastvggt: the HTTM paper's table metric (httm_jax.eval.protocol): the GT moved into its first frame's
  camera, median-z shift and median scale, the central 224 x 224 pixels of each frame, ICP (threshold 0.1)
  and nearest-neighbour accuracy, completeness and normal consistency, means and medians. It needs the
  `eval` extra (open3d, scipy); --align and --max-points do not apply (the protocol caps each cloud at
  999,999 points, drawn with `seed`).

Pose errors (RRA, RTA, AUC@30) need no alignment.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import warnings
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from httm_jax.utils.metrics import pose_metrics, reconstruction_metrics
from httm_jax.utils.predictions import ArrayInputError, check_field, open_npz, read_field, read_predictions, reason
from httm_jax.utils.preprocess import source_pixel_coords

_DEPTH_EXT = (".png", ".npy")
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
PROTOCOLS = ("sim3", "fastvggt")


@dataclasses.dataclass
class Prediction:
    """A reconstruction read from predictions.npz (no batch axis)."""
    frames: list[str]
    extrinsics: np.ndarray            # [S, 3, 4] camera-from-world
    points_depth: np.ndarray          # [S, H, W, 3] depth unprojected with the predicted cameras
    points_map: np.ndarray            # [S, H, W, 3] point head
    depth_conf: np.ndarray            # [S, H, W]
    points_conf: np.ndarray           # [S, H, W]
    original_size_wh: Optional[np.ndarray]   # [S, 2]
    mode: Optional[str]


@dataclasses.dataclass
class GroundTruth:
    """Ground truth: names, camera-from-world extrinsics [S, 3, 4], and either native depth maps with
    intrinsics or point maps already on the prediction grid."""
    frames: list[str]
    extrinsics: np.ndarray
    depth: Optional[list[np.ndarray]] = None         # S arrays [h, w] metres, <= 0 invalid
    intrinsics: Optional[np.ndarray] = None          # [S, 3, 3]
    world_points: Optional[np.ndarray] = None        # [S, H, W, 3] on the prediction grid
    mask: Optional[np.ndarray] = None                # [S, H, W]


# ---------------------------------------------------------------- validation

def check_intrinsics(src: Any, k: np.ndarray, s: int) -> np.ndarray:
    """[S, 3, 3] finite intrinsics with positive focal lengths (else ArrayInputError naming the frames)."""
    k = check_field(src, "intrinsics", k, "[S, 3, 3] pixel intrinsics K", ndim=(3,), lead=s, tail=(3, 3),
                    finite=True).astype(np.float64)
    bad = np.nonzero(~((k[:, 0, 0] > 0) & (k[:, 1, 1] > 0)))[0]
    if bad.size:
        raise ArrayInputError(f"{src}: `intrinsics` of frame(s) {bad[:5].tolist()} have a focal length <= 0 "
                             f"(fx {k[bad[0], 0, 0]:g}, fy {k[bad[0], 1, 1]:g}); expected positive fx, fy in pixels")
    return k


def check_extrinsics(src: Any, e: np.ndarray) -> np.ndarray:
    """[S, 3, 4] / [S, 4, 4] finite camera-from-world extrinsics -> [S, 3, 4] float64."""
    e = check_field(src, "extrinsics", e, "[S, 3, 4] or [S, 4, 4] camera-from-world matrices (one frame: "
                    "extrinsics[None])", ndim=(3,), tail=(None, 4), finite=True)
    if e.shape[1] not in (3, 4) or e.shape[0] == 0:
        raise ArrayInputError(f"{src}: `extrinsics` has shape {list(e.shape)}; expected [S, 3, 4] or [S, 4, 4] with "
                             "S >= 1")
    e = e[:, :3, :].astype(np.float64)
    bad = singular_poses(e)
    if bad:
        raise ArrayInputError(f"{src}: `extrinsics` of frame(s) {bad[:5]} are {_singular_kind(e[bad[0]])}: expected "
                             "camera-from-world [R|t] with a rotation R (leave frames without a pose out)")
    return e


def singular_poses(poses: np.ndarray) -> list[int]:
    """Indices of the [S, 3|4, 4] poses whose 3x3 rotation block is not invertible (all zeros, ...)."""
    return [int(i) for i in np.nonzero(~(np.abs(np.linalg.det(np.asarray(poses)[:, :3, :3])) > 1e-6))[0]]


def _singular_kind(pose: np.ndarray) -> str:
    return "all zeros" if not np.any(pose) else "not invertible (a singular rotation block)"


def check_frames(src: Any, f: Optional[np.ndarray], s: int) -> list[str]:
    """[S] frame names (None: 000000, 000001, ...)."""
    if f is None:
        return [f"{i:06d}" for i in range(s)]
    f = check_field(src, "frames", f, f"[S] = [{s}] frame names", ndim=(1,), lead=s, kind="str")
    return [str(x) for x in f]


def non_finite_metrics(res: Mapping[str, Any]) -> list[str]:
    """Names of the float metrics in `res` that are NaN / Inf (never to be reported as numbers)."""
    return [k for k, v in res.items() if isinstance(v, float) and not np.isfinite(v)]


# ---------------------------------------------------------------- loading

def load_prediction(path: str | os.PathLike) -> Prediction:
    """Read a reconstruct output folder or its predictions.npz (utils.predictions.read_predictions: every
    field validated, shape and dtype) -> Prediction. Depth points: world_points_from_depth, else depth
    unprojected with intrinsics and extrinsics, else the point head's world_points."""
    z = read_predictions(path, required=("extrinsics", "world_points"))
    wp, ext = z["world_points"], z["extrinsics"]
    s, h, w = wp.shape[:3]
    if "world_points_from_depth" in z:
        pdepth = z["world_points_from_depth"]
    elif "depth" in z and "intrinsics" in z:
        pdepth = _unproject(z["depth"][..., 0], z["intrinsics"], ext)
    else:
        pdepth = wp
    conf = {name: z[name] if name in z else np.ones((s, h, w), np.float32)
            for name in ("depth_conf", "world_points_conf")}
    return Prediction(frames=check_frames(path, z.get("frames"), s), extrinsics=ext, points_depth=pdepth,
                      points_map=wp, depth_conf=conf["depth_conf"], points_conf=conf["world_points_conf"],
                      original_size_wh=z.get("original_size_wh"),
                      mode=str(z["mode"]) if "mode" in z else None)


def _read_matrix(path: pathlib.Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise ValueError(f"cannot parse the matrix in {path}: {e}") from None
    if m.size != shape[0] * shape[1]:
        raise ValueError(f"{path} holds {m.size} numbers; expected a {shape[0]}x{shape[1]} matrix")
    return m.reshape(shape)


def _read_depth(path: pathlib.Path, depth_scale: float) -> np.ndarray:
    if path.suffix == ".npy":
        try:
            d = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise ArrayInputError(f"depth map {path} is not a readable .npy array ({reason(e)})") from None
        if d.ndim == 3 and d.shape[-1] == 1:
            d = d[..., 0]
        d = check_field(path, "depth", d, "[h, w] float metres", ndim=(2,)).astype(np.float64)
        return np.where(np.isfinite(d) & (d > 0), d, 0.0)
    from httm_jax.eval.datasets import read_depth_png

    return read_depth_png(path, depth_scale, np.float64)


def _frame_key(name: str) -> str:
    return pathlib.Path(name).name.split(".")[0]


def _frame_number(name: str) -> Optional[int]:
    nums = re.findall(r"\d+", _frame_key(name))
    return int(nums[-1]) if nums else None


def _natural(names: Sequence[str]) -> list[str]:
    return sorted(names, key=lambda n: (_frame_number(n) is None, _frame_number(n) or 0, n))


def load_ground_truth(path: str | os.PathLike, depth_scale: float = 1000.0,
                      pose_convention: str = "opencv") -> GroundTruth:
    """Read ground truth in one of the layouts of the module docstring."""
    if pose_convention not in ("opencv", "opengl"):
        raise ValueError(f"pose convention {pose_convention!r} is unknown: choose opencv or opengl")
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise ValueError(f"--depth-scale {depth_scale} must be a positive number (16-bit depth value per metre; "
                         "1000: millimetres)")
    p = pathlib.Path(path)
    if p.is_file() and p.suffix == ".npz":
        return _load_gt_npz(p)
    if not p.is_dir():
        raise ValueError(f"ground truth {path} is neither a folder nor an .npz file")

    if (p / "depth").is_dir():
        depth_files = {f.stem.split(".")[0]: f for f in (p / "depth").iterdir() if f.suffix in _DEPTH_EXT}
        layout = "generic"
    else:
        depth_files = {}
        for suffix in (".depth.proj.png", *(".depth" + e for e in _DEPTH_EXT)):   # registered depth first
            for f in sorted(p.iterdir()):
                if f.name.endswith(suffix):
                    depth_files.setdefault(f.name.split(".")[0], f)
        layout = "7scenes"
    if not depth_files:
        raise ValueError(f"no depth maps in {p}: expected depth/<frame>.png|.npy or <frame>.depth.proj.png "
                         "(see `httm-vggt eval --help` for the layout)")
    names = _natural(list(depth_files))

    # Poses (camera-to-world).
    c2w = []
    stacked = p / "poses.txt"
    if layout == "generic" and not (p / "pose").is_dir() and stacked.is_file():
        try:
            raw = np.loadtxt(stacked, dtype=np.float64).reshape(-1)
        except ValueError as e:
            raise ValueError(f"cannot parse the poses in {stacked}: {e}") from None
        if raw.size != 16 * len(names):
            raise ValueError(f"{stacked} holds {raw.size} numbers ({raw.size / 16:g} 4x4 poses) but there are "
                             f"{len(names)} depth maps: expected {len(names)} stacked 4x4 camera-to-world matrices")
        allm = raw.reshape(-1, 4, 4)
        c2w = list(allm)
    else:
        for n in names:
            cand = [p / "pose" / f"{n}.txt", p / f"{n}.pose.txt"]
            f = next((c for c in cand if c.is_file()), None)
            if f is None:
                raise ValueError(f"no pose for frame {n}: expected {cand[0]} or {cand[1]}")
            c2w.append(_read_matrix(f, (4, 4)))
    c2w = np.stack(c2w)
    if not np.all(np.isfinite(c2w)):
        bad = [names[i] for i in np.where(~np.all(np.isfinite(c2w), axis=(1, 2)))[0]]
        raise ValueError(f"ground-truth poses of frames {bad[:10]} are not finite (invalid frames): leave them out")
    bad = singular_poses(c2w)
    if bad:
        raise ValueError(f"ground-truth poses of frames {[names[i] for i in bad[:10]]} are "
                         f"{_singular_kind(c2w[bad[0]])}: expected 4x4 camera-to-world matrices (leave frames without "
                         "a pose out)")
    if pose_convention == "opengl":
        c2w = c2w @ _GL_TO_CV
    ext = np.linalg.inv(c2w)[:, :3, :]

    depth = [_read_depth(depth_files[n], depth_scale) for n in names]

    # Intrinsics.
    if (p / "intrinsics").is_dir():
        intr = np.stack([_read_matrix(p / "intrinsics" / f"{n}.txt", (3, 3)) for n in names])
    elif (p / "intrinsics.txt").is_file():
        intr = np.broadcast_to(_read_matrix(p / "intrinsics.txt", (3, 3)), (len(names), 3, 3)).copy()
    elif (p / "focal.txt").is_file():
        f = float(np.loadtxt(p / "focal.txt").reshape(-1)[0])
        intr = np.stack([np.array([[f, 0, d.shape[1] / 2], [0, f, d.shape[0] / 2], [0, 0, 1.0]]) for d in depth])
    else:
        raise ValueError(f"no intrinsics in {p}: write intrinsics.txt (3x3 K of the depth maps in pixels; "
                         "for 7-Scenes' depth.proj.png: 525 0 320 / 0 525 240 / 0 0 1)")
    return GroundTruth(frames=names, extrinsics=ext, depth=depth, intrinsics=check_intrinsics(p, intr, len(names)))


def _load_gt_npz(p: pathlib.Path) -> GroundTruth:
    """An .npz ground truth, every field validated up front (shape, dtype, finiteness; see the docstring)."""
    with open_npz(p, "ground truth") as d:
        if "extrinsics" not in d:
            raise ValueError(f"{p} lacks `extrinsics` [S, 3, 4] (camera-from-world)")
        get = lambda k: read_field(d, p, k) if k in d else None  # noqa: E731
        ext = check_extrinsics(p, get("extrinsics"))
        s = ext.shape[0]
        frames = check_frames(p, get("frames"), s)
        if "world_points" in d:
            wp = check_field(p, "world_points", get("world_points"), f"[S, H, W, 3] with S = {s} (the extrinsics' "
                             "frames)", ndim=(4,), lead=s, tail=(3,)).astype(np.float64)
            grid = list(wp.shape[:3])
            mask = (check_field(p, "mask", get("mask"), f"[S, H, W] = {grid} (the world_points' grid)", ndim=(3,),
                                lead=s, tail=tuple(grid[1:]), kind="bool").astype(bool)
                    if "mask" in d else np.ones(wp.shape[:-1], bool))
            return GroundTruth(frames=frames, extrinsics=ext, world_points=wp, mask=mask)
        if "depth" in d and "intrinsics" in d:
            dep = check_field(p, "depth", get("depth"), f"[S, h, w] (or [S, h, w, 1]) metres with S = {s}",
                              ndim=(3, 4), lead=s).astype(np.float64)
            if dep.ndim == 4:
                dep = check_field(p, "depth", dep, f"[S, h, w, 1] with S = {s}", ndim=(4,), tail=(1,))[..., 0]
            intr = check_intrinsics(p, get("intrinsics"), s)
            dep = np.where(np.isfinite(dep) & (dep > 0), dep, 0.0)
            return GroundTruth(frames=frames, extrinsics=ext, depth=list(dep), intrinsics=intr)
        raise ValueError(f"{p} needs `world_points` (+ `mask`) or `depth` + `intrinsics` beside `extrinsics`")


# ---------------------------------------------------------------- matching and sampling

def match_frames(pred_names: Sequence[str], gt_names: Sequence[str]) -> list[int]:
    """For each predicted frame, the index of its GT frame (see the module docstring for the rules)."""
    keys = {_frame_key(n): i for i, n in enumerate(gt_names)}
    if all(_frame_key(n) in keys for n in pred_names):
        return [keys[_frame_key(n)] for n in pred_names]
    nums = {}
    for i, n in enumerate(gt_names):
        nums.setdefault(_frame_number(n), i)
    if None not in nums and all(_frame_number(n) in nums for n in pred_names) and \
            len({_frame_number(n) for n in pred_names}) == len(pred_names):
        return [nums[_frame_number(n)] for n in pred_names]
    if len(pred_names) == len(gt_names):
        warnings.warn("frame names of the prediction and the ground truth do not match; pairing them in order",
                      stacklevel=2)
        return list(range(len(gt_names)))
    missing = [n for n in pred_names if _frame_key(n) not in keys][:5]
    raise ValueError(f"cannot pair the {len(pred_names)} predicted frames with the {len(gt_names)} ground-truth "
                     f"frames: no ground truth for {missing} (names must agree up to the first dot or by "
                     "frame number)")


def _unproject(depth: np.ndarray, intrinsics: np.ndarray, extrinsics: np.ndarray) -> np.ndarray:
    """numpy float64 [..., h, w] depth -> [..., h, w, 3] world points (camera-from-world extrinsics)."""
    depth = np.asarray(depth, np.float64)
    k = np.asarray(intrinsics, np.float64)
    e = np.asarray(extrinsics, np.float64)
    h, w = depth.shape[-2:]
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    fx, fy = k[..., 0, 0, None, None], k[..., 1, 1, None, None]
    cx, cy = k[..., 0, 2, None, None], k[..., 1, 2, None, None]
    cam = np.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], -1)
    rot, t = e[..., :3, :3], e[..., :3, 3]
    return np.einsum("...ji,...hwj->...hwi", rot, cam - t[..., None, None, :])


def gt_on_prediction_grid(gt: GroundTruth, pred: Prediction, index: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """GT world points [S, H, W, 3] and validity [S, H, W] at each predicted pixel."""
    s, h, w = pred.points_map.shape[:3]
    if gt.world_points is not None:
        wp, mask = gt.world_points[list(index)], gt.mask[list(index)]
        if wp.shape[:3] != (s, h, w):
            raise ValueError(f"ground-truth world_points have shape {wp.shape[:3]} but the prediction grid is "
                             f"{(s, h, w)}; give depth + intrinsics instead to have them resampled")
        return wp, mask & np.all(np.isfinite(wp), -1)
    if pred.original_size_wh is None or pred.mode is None:
        raise ValueError("predictions.npz lacks original_size_wh / mode (written by `httm-vggt reconstruct`): "
                         "cannot map the ground-truth depth onto the predicted pixels")
    pts = np.zeros((s, h, w, 3))
    valid = np.zeros((s, h, w), bool)
    for i, g in enumerate(index):
        dep = gt.depth[g]
        dh, dw = dep.shape
        x, y, inside = source_pixel_coords(pred.original_size_wh[i], pred.mode, (h, w))
        w0, h0 = pred.original_size_wh[i]
        xs = np.clip(np.round((x + 0.5) * dw / w0 - 0.5).astype(int), 0, dw - 1)
        ys = np.clip(np.round((y + 0.5) * dh / h0 - 0.5).astype(int), 0, dh - 1)
        world = _unproject(dep, gt.intrinsics[g], gt.extrinsics[g])
        pts[i] = world[ys, xs]
        valid[i] = inside & (dep[ys, xs] > 0)
    return pts, valid


# ---------------------------------------------------------------- evaluation

def too_few_points_reason(g_valid: np.ndarray, confident: np.ndarray, p_pts: np.ndarray, g_pts: np.ndarray,
                          conf_threshold: float, depth_scale: float, from_depth: bool) -> str:
    """Why fewer than 3 corresponding points are left: which filter removed them (masks [S, H, W],
    point maps [S, H, W, 3]), with the counts."""
    total = g_valid.size
    n_gt = int(np.count_nonzero(g_valid))
    head = f"only {int(np.count_nonzero(g_valid & confident & np.all(np.isfinite(p_pts), -1)))} valid points to " \
           f"evaluate of {total:,} predicted pixels: "
    if n_gt == 0:
        cause = ("no ground-truth depth is valid at the predicted pixels (every sampled depth is 0, 65535 or <= 0 "
                 f"after --depth-scale {depth_scale:g}; check the depth maps and --depth-scale)" if from_depth else
                 "the ground-truth mask / world_points leave no valid pixel (mask all False or points all NaN)")
        return head + cause
    n_conf = int(np.count_nonzero(g_valid & confident))
    if n_conf < 3:
        return head + (f"{n_gt:,} pixels have valid ground truth, but --conf-threshold {conf_threshold:g} leaves "
                       f"{n_conf} of them (lower it)")
    n_pred = int(np.count_nonzero(g_valid & confident & np.all(np.isfinite(p_pts), -1)))
    if n_pred < 3:
        return head + (f"{n_conf:,} pixels have valid ground truth and confidence, but the predicted points of "
                       f"{n_conf - n_pred:,} of them are NaN/Inf (non-finite model outputs or cameras)")
    return head + "the ground-truth points there are NaN/Inf (check the intrinsics and poses)"


def evaluate(pred_path: str | os.PathLike, gt_path: str | os.PathLike, *, align: str = "sim3",
             points: str = "depth", conf_threshold: float = 0.0, max_points: Optional[int] = 200_000,
             depth_scale: float = 1000.0, pose_convention: str = "opencv", seed: int = 0,
             protocol: str = "sim3") -> dict[str, Any]:
    """Reconstruction metrics under `protocol` and pose metrics of a reconstruction. See the module docstring.

    protocol: "sim3" (Chamfer after alignment) or "fastvggt" (the paper's table metric; align and max_points
      are not used).
    points: "depth" (depth unprojected with the predicted cameras) or "pointmap" (the point head).
    conf_threshold: percentile of the prediction's confidence below which pixels are ignored (0: none).
    """
    from httm_jax.utils.metrics import confidence_mask

    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol={protocol!r} is unknown: choose one of {', '.join(PROTOCOLS)}")

    pred = load_prediction(pred_path)
    gt = load_ground_truth(gt_path, depth_scale=depth_scale, pose_convention=pose_convention)
    index = match_frames(pred.frames, gt.frames)
    if points not in ("depth", "pointmap"):
        raise ValueError(f"points={points!r} is unknown: choose depth or pointmap")
    p_pts, p_conf = (pred.points_depth, pred.depth_conf) if points == "depth" else (pred.points_map, pred.points_conf)
    g_pts, g_valid = gt_on_prediction_grid(gt, pred, index)
    confident = confidence_mask(p_conf, conf_threshold)
    mask = g_valid & confident
    usable = mask & np.all(np.isfinite(p_pts), -1) & np.all(np.isfinite(g_pts), -1)
    if np.count_nonzero(usable) < 3:
        raise ValueError(too_few_points_reason(g_valid, confident, p_pts, g_pts, conf_threshold, depth_scale,
                                               gt.depth is not None))
    dropped = [pred.frames[i] for i in range(usable.shape[0]) if mask[i].any() and not usable[i].any()]
    if dropped:
        why = (" (depth + cameras: their predicted cameras are unusable, a non-finite or non-positive focal length "
               "or pose; --points pointmap scores the point head)" if points == "depth" else "")
        shown = ", ".join(dropped[:5]) + (f" and {len(dropped) - 5} more" if len(dropped) > 5 else "")
        warnings.warn(f"{len(dropped)} of {len(index)} frames are left out of the reconstruction metrics: no finite "
                      f"predicted point at their valid pixels ({shown}){why}", stacklevel=2)
    if protocol == "fastvggt":
        from httm_jax.eval.protocol import protocol_metrics

        first = gt.extrinsics[index[0]]                       # GT camera-from-world of the reference frame
        g_cam = np.asarray(g_pts, np.float64) @ first[:3, :3].T + first[:3, 3]
        rec = protocol_metrics(np.asarray(p_pts, np.float64), g_cam, mask, seed=seed)
        rec["num_points"] = float(rec["num_points_pred"])
    else:
        rec = reconstruction_metrics(p_pts, g_pts, mask, align=align, max_points=max_points, seed=seed)
    out: dict[str, Any] = {"protocol": protocol, "num_frames": len(index), **rec}
    if len(index) >= 2:
        out.update(pose_metrics(pred.extrinsics, gt.extrinsics[list(index)]))
    return out
