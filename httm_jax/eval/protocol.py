"""The 7-Scenes / NRGBD reconstruction metric of FastVGGT's evaluation (eval/eval_7andN.py and its criterion),
which the HTTM paper's tables use: accuracy, completeness and normal consistency, mean and median.

Written from a reading of mystorm16/FastVGGT; none of its code. Steps, for one scene of S frames on the
model's pixel grid [S, H, W] (H x W = 392 x 518 in the protocol):

1. Ground truth: every frame's depth unprojected with its intrinsics and camera-to-world pose, then moved
   into frame 0's camera (`points_in_first_camera`); valid: depth > 0 and finite points. The prediction is
   the model's world points (VGGT's world is frame 0's camera), from the point head or from depth + cameras.
2. Shift and scale (`normalise`): from each cloud subtract its median z over the valid pixels of all frames
   (z only); then centre = per-axis median of the shifted valid points, scale = median distance to it;
   the prediction is multiplied by gt_scale / pred_scale (pred_scale clipped to [1e-3, 1e3]). Medians are
   the lower middle value of an even count (torch.nanmedian's, which the protocol calls).
3. The central 224 x 224 pixels of every frame (rows H // 2 - 112 ..., columns W // 2 - 112 ...).
4. The valid pixels of both point maps, non-finite points dropped; a cloud of more than 999,999 points is
   subsampled to 999,999 without replacement, prediction and ground truth independently. FastVGGT draws
   these without a seed; here they are drawn with numpy's default_rng(seed), so a run is reproducible.
5. Point-to-point ICP of the prediction onto the ground truth (Open3D, max correspondence distance 0.1,
   identity start, Open3D's default convergence criteria), the prediction transformed by it.
6. Normals of both clouds by Open3D's `estimate_normals()` defaults (30 nearest neighbours; orientation
   arbitrary, so only |cos| is used).
7. Accuracy: distance of every predicted point to its nearest ground-truth point (scipy cKDTree), mean and
   median; completeness: ground truth to prediction. NC1 = |n_gt . n_pred| at the accuracy pairs, NC2 at
   the completeness pairs; NC = (NC1 + NC2) / 2 for the means and for the medians.

Only z is shifted and only the scale is fitted: the x / y offset and the rotation are left to ICP, whose
0.1 threshold (in ground-truth metres) undoes small misalignments only, as in the protocol.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

CROP = 224
ICP_THRESHOLD = 0.1
MAX_POINTS = 999_999
SCALE_CLIP = (1e-3, 1e3)
ROW_KEYS = ("acc", "acc_med", "comp", "comp_med", "nc", "nc_med")
ROW_LABELS = {"acc": "Acc", "acc_med": "Acc med", "comp": "Comp", "comp_med": "Comp med", "nc": "NC",
              "nc_med": "NC med"}


def require_libraries() -> tuple[Any, Any]:
    """(open3d, scipy.spatial.cKDTree), or ImportError naming the install line (the `eval` extra)."""
    try:
        from scipy.spatial import cKDTree
    except ImportError as e:
        raise ImportError(f"the FastVGGT protocol needs scipy ({e}): pip install 'httm-jax[eval]'") from None
    try:
        import open3d
    except ImportError as e:
        hint = " (open3d's library needs libusb: apt-get install libusb-1.0-0)" if "libusb" in str(e) else ""
        raise ImportError(f"the FastVGGT protocol needs open3d for ICP and normals: pip install 'httm-jax[eval]'"
                          f"; importing it failed: {e}{hint}") from None
    return open3d, cKDTree


# ---------------------------------------------------------------- ground truth and normalisation

def lower_median(x: np.ndarray) -> float:
    """Median of a 1-D array, the lower middle value for an even count (torch.nanmedian's); NaN if empty."""
    x = np.asarray(x, np.float64).reshape(-1)
    if x.size == 0:
        return float("nan")
    k = (x.size - 1) // 2
    return float(np.partition(x, k)[k])


def points_in_first_camera(depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
    """GT point maps in frame 0's camera.

    Args:
      depth: [S, H, W] metres, <= 0 invalid. intrinsics: [S, 3, 3] pixels (zero skew).
      cam_to_world: [S, 4, 4] camera-to-world poses, OpenCV axes.
    Returns:
      (points [S, H, W, 3] float64, valid [S, H, W] bool).
    """
    depth = np.asarray(depth, np.float64)
    k = np.asarray(intrinsics, np.float64)
    c2w = np.asarray(cam_to_world, np.float64)
    if depth.ndim != 3 or k.shape != (depth.shape[0], 3, 3) or c2w.shape != (depth.shape[0], 4, 4):
        raise ValueError(f"need depth [S, H, W], intrinsics [S, 3, 3], poses [S, 4, 4]; got {depth.shape}, "
                         f"{k.shape}, {c2w.shape}")
    s, h, w = depth.shape
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    fx, fy = k[:, 0, 0, None, None], k[:, 1, 1, None, None]
    cx, cy = k[:, 0, 2, None, None], k[:, 1, 2, None, None]
    cam = np.stack([(u - cx) * depth / fx, (v - cy) * depth / fy, depth], -1)
    first_from = np.linalg.inv(c2w[0]) @ c2w                       # [S, 4, 4] camera i -> camera 0
    pts = np.einsum("sij,shwj->shwi", first_from[:, :3, :3], cam) + first_from[:, None, None, :3, 3]
    valid = (depth > 0) & np.all(np.isfinite(pts), -1)
    return pts, valid


def normalise(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """Step 2 of the module docstring: [S, H, W, 3] x 2, valid [S, H, W] -> (pred', gt', factors)."""
    pred = np.array(pred, np.float64)
    gt = np.array(gt, np.float64)
    valid = np.asarray(valid, bool)
    if pred.shape != gt.shape or pred.shape[-1] != 3 or valid.shape != pred.shape[:-1]:
        raise ValueError(f"prediction {pred.shape}, ground truth {gt.shape} and validity {valid.shape} must be "
                         "[S, H, W, 3], [S, H, W, 3] and [S, H, W] on the same pixel grid")
    info = {}
    for name, p in (("gt", gt), ("pred", pred)):
        z = lower_median(p[..., 2][valid & np.isfinite(p[..., 2])])
        p[..., 2] -= z
        info[f"{name}_shift_z"] = z
    scales = {}
    for name, p in (("gt", gt), ("pred", pred)):
        q = p[valid]
        centre = np.array([lower_median(q[:, i][np.isfinite(q[:, i])]) for i in range(3)])
        dist = np.linalg.norm(q - centre, axis=-1)
        scales[name] = lower_median(dist[np.isfinite(dist)])
    pred_scale = float(np.clip(scales["pred"], *SCALE_CLIP))
    pred *= scales["gt"] / pred_scale
    info.update(gt_scale=scales["gt"], pred_scale=pred_scale)
    return pred, gt, info


def central_crop(x: np.ndarray, size: int = CROP) -> np.ndarray:
    """[S, H, W, ...] -> [S, size, size, ...] around (H // 2, W // 2)."""
    h, w = x.shape[1:3]
    if h < size or w < size:
        raise ValueError(f"frames of {h}x{w} pixels are smaller than the protocol's central {size}x{size} crop")
    t, l = h // 2 - size // 2, w // 2 - size // 2
    return x[:, t:t + size, l:l + size]


def _subsample(x: np.ndarray, limit: Optional[int], rng: np.random.Generator) -> np.ndarray:
    if limit is None or x.shape[0] <= limit:
        return x
    return x[rng.choice(x.shape[0], limit, replace=False)]


# ---------------------------------------------------------------- the metric

def nearest_metrics(gt_points: np.ndarray, pred_points: np.ndarray, gt_normals: np.ndarray,
                    pred_normals: np.ndarray) -> dict[str, float]:
    """Step 7 on two aligned [N, 3] / [M, 3] clouds with their unit normals -> the row's numbers."""
    _, kdtree = require_libraries()
    d_acc, i_acc = kdtree(gt_points).query(pred_points, workers=-1)
    d_comp, i_comp = kdtree(pred_points).query(gt_points, workers=-1)
    nc1 = np.abs(np.sum(gt_normals[i_acc] * pred_normals, axis=-1))
    nc2 = np.abs(np.sum(gt_normals * pred_normals[i_comp], axis=-1))
    out = {"acc": float(np.mean(d_acc)), "acc_med": float(np.median(d_acc)),
           "comp": float(np.mean(d_comp)), "comp_med": float(np.median(d_comp)),
           "nc1": float(np.mean(nc1)), "nc1_med": float(np.median(nc1)),
           "nc2": float(np.mean(nc2)), "nc2_med": float(np.median(nc2))}
    out["nc"] = 0.5 * (out["nc1"] + out["nc2"])
    out["nc_med"] = 0.5 * (out["nc1_med"] + out["nc2_med"])
    return out


def protocol_metrics(pred_points: np.ndarray, gt_points: np.ndarray, valid: np.ndarray, *, crop: int = CROP,
                     icp_threshold: float = ICP_THRESHOLD, max_points: Optional[int] = MAX_POINTS,
                     seed: int = 0) -> dict[str, Any]:
    """One scene's row of the FastVGGT protocol (see the module docstring).

    Args:
      pred_points: [S, H, W, 3] predicted points in the model's world (frame 0's camera).
      gt_points: [S, H, W, 3] ground truth in frame 0's camera (`points_in_first_camera`), same pixel grid.
      valid: [S, H, W] valid ground-truth pixels.
      max_points: cap of each cloud (None: all points); seed: its random subsampling.
    Returns:
      {acc, acc_med, comp, comp_med, nc, nc_med, nc1, nc1_med, nc2, nc2_med, num_points_pred,
       num_points_gt, icp_fitness, gt_scale, pred_scale, gt_shift_z, pred_shift_z}.
    Raises:
      ValueError on mismatched shapes, or when a cloud has fewer than 30 points after the crop (normals
      need 30 neighbours).
    """
    o3d, _ = require_libraries()
    pred, gt, info = normalise(pred_points, gt_points, valid)
    mask = central_crop(np.asarray(valid, bool), crop)
    p = central_crop(pred, crop)[mask]
    g = central_crop(gt, crop)[mask]
    p = p[np.all(np.isfinite(p), -1)]
    g = g[np.all(np.isfinite(g), -1)]
    rng = np.random.default_rng(seed)
    p, g = _subsample(p, max_points, rng), _subsample(g, max_points, rng)
    if min(p.shape[0], g.shape[0]) < 30:
        raise ValueError(f"only {p.shape[0]} predicted / {g.shape[0]} ground-truth points in the central "
                         f"{crop}x{crop} pixels of the valid frames: too few to fit normals (30 neighbours)")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pcd_gt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(g))
    reg = o3d.pipelines.registration.registration_icp(
        pcd, pcd_gt, icp_threshold, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint())
    pcd.transform(reg.transformation)
    pcd.estimate_normals()
    pcd_gt.estimate_normals()
    row = nearest_metrics(np.asarray(pcd_gt.points), np.asarray(pcd.points), np.asarray(pcd_gt.normals),
                          np.asarray(pcd.normals))
    row.update(num_points_pred=int(p.shape[0]), num_points_gt=int(g.shape[0]), icp_fitness=float(reg.fitness),
               **info)
    return row


def view_metrics(pred_points: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray, cam_to_world: np.ndarray,
                 **kwargs: Any) -> dict[str, Any]:
    """The row from a prediction and the GT views themselves: pred_points [S, H, W, 3] (the model's world),
    depth [S, H, W] metres (<= 0 invalid), intrinsics [S, 3, 3], cam_to_world [S, 4, 4] (OpenCV axes), all
    on the same pixel grid; kwargs: those of protocol_metrics."""
    gt, valid = points_in_first_camera(depth, intrinsics, cam_to_world)
    return protocol_metrics(pred_points, gt, valid, **kwargs)


def mean_row(rows: list[dict]) -> dict[str, float]:
    """Per-key mean over scenes of the numeric entries the rows share (the protocol's table row)."""
    if not rows:
        return {}
    keys = [k for k in rows[0] if all(isinstance(r.get(k), (int, float)) and not isinstance(r.get(k), bool)
                                      for r in rows)]
    return {k: float(np.mean([r[k] for r in rows])) for k in keys}
