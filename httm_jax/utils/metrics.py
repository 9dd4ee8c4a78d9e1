"""Reconstruction and pose metrics (numpy, float64): Sim(3) Umeyama alignment, Chamfer accuracy and
completeness, relative rotation / translation errors (RRA, RTA) and the pose AUC.

Definitions used here (those of the VGGT / DUSt3R-style evaluations):
- Alignment: the similarity (s, R, t) minimising sum_i |dst_i - (s R src_i + t)|^2 over corresponding points
  (Umeyama 1991), reflection excluded.
- Accuracy: mean distance from each predicted point to its nearest ground-truth point; completeness: mean
  distance from each ground-truth point to its nearest predicted point; Chamfer ("overall"): their average.
  Medians are reported too. Units are those of the ground truth.
- Pose errors over every frame pair (i < j), on the relative pose from camera i to camera j
  (T_ij = E_j E_i^-1, with camera-from-world extrinsics E): the rotation error is the angle of
  R_ij_pred^T R_ij_gt; the translation error is the angle between t_ij_pred and t_ij_gt (scale-free; with
  `translation_ambiguity`, min(e, 180 - e), as VGGT's and PoseDiffusion's evaluations do). Both in degrees.
  Neither depends on the global frame or scale, so no alignment is needed.
- RRA@x / RTA@x: fraction of pairs whose rotation / translation error is below x degrees.
- AUC@30: for each integer threshold k = 1..30, the fraction of pairs whose max(rotation, translation)
  error is below k (the last bin includes 30), averaged over k.
"""

from __future__ import annotations

import numpy as np


# ---------------------------------------------------------------- alignment

def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity taking src onto dst.

    Args:
      src, dst: [N, 3] corresponding points (N >= 3, not all collinear).
      with_scale: False fixes s = 1 (a rigid fit).
    Returns:
      (s, R [3, 3], t [3]) with dst ~= s * src @ R.T + t.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"umeyama needs two [N, 3] arrays of the same shape, got {src.shape} and {dst.shape}")
    if src.shape[0] < 3:
        raise ValueError(f"umeyama needs at least 3 corresponding points, got {src.shape[0]}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = np.mean(np.sum(xs * xs, axis=1))
    if var_s <= 1e-20:
        raise ValueError("umeyama: the source points are all the same point; no alignment is defined")
    cov = xd.T @ xs / src.shape[0]
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rot = u @ np.diag(sign) @ vt
    s = float(np.sum(d * sign) / var_s) if with_scale else 1.0
    t = mu_d - s * rot @ mu_s
    return s, rot, t


def apply_sim3(points: np.ndarray, s: float, rot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """[..., 3] points -> s R p + t."""
    return s * np.asarray(points, dtype=np.float64) @ np.asarray(rot).T + np.asarray(t)


# ---------------------------------------------------------------- Chamfer

def nearest_distances(query: np.ndarray, ref: np.ndarray, chunk: int = 2048) -> np.ndarray:
    """For each of [N, 3] query points, the Euclidean distance to its nearest point of [M, 3] ref -> [N].

    Uses scipy's KD-tree when scipy is installed; otherwise an exact chunked brute force (O(N M)).
    """
    query = np.asarray(query, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(ref, dtype=np.float64).reshape(-1, 3)
    if ref.shape[0] == 0:
        raise ValueError("nearest_distances: the reference point set is empty")
    try:
        from scipy.spatial import cKDTree
    except ImportError:
        cKDTree = None
    if cKDTree is not None:
        return cKDTree(ref).query(query, k=1)[0]
    out = np.empty(query.shape[0])
    ref_sq = np.sum(ref * ref, axis=1)
    for i in range(0, query.shape[0], chunk):
        q = query[i:i + chunk]
        d2 = np.sum(q * q, axis=1)[:, None] - 2.0 * q @ ref.T + ref_sq[None]
        out[i:i + chunk] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


def chamfer(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Accuracy / completeness of [N, 3] predicted points against [M, 3] ground-truth points.

    Returns {accuracy, accuracy_median, completeness, completeness_median, chamfer}.
    """
    pred = np.asarray(pred, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt, dtype=np.float64).reshape(-1, 3)
    if pred.shape[0] == 0 or gt.shape[0] == 0:
        raise ValueError(f"chamfer needs non-empty point sets, got {pred.shape[0]} predicted and "
                         f"{gt.shape[0]} ground-truth points")
    acc = nearest_distances(pred, gt)
    comp = nearest_distances(gt, pred)
    return {
        "accuracy": float(acc.mean()),
        "accuracy_median": float(np.median(acc)),
        "completeness": float(comp.mean()),
        "completeness_median": float(np.median(comp)),
        "chamfer": float(0.5 * (acc.mean() + comp.mean())),
    }


# ---------------------------------------------------------------- poses

def _as_rt(extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e = np.asarray(extrinsics, dtype=np.float64)
    if e.ndim != 3 or e.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must be [S, 3, 4] or [S, 4, 4], got shape {e.shape}")
    return e[:, :3, :3], e[:, :3, 3]


def relative_poses(extrinsics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative poses of every pair i < j (camera i -> camera j), in np.triu_indices(S, 1) order.

    Args:
      extrinsics: [S, 3, 4] camera-from-world.
    Returns:
      (R_ij [P, 3, 3], t_ij [P, 3]) with R_ij = R_j R_i^T, t_ij = t_j - R_ij t_i, P = S (S - 1) / 2.
    """
    rot, t = _as_rt(extrinsics)
    i, j = np.triu_indices(rot.shape[0], 1)
    r_ij = rot[j] @ np.swapaxes(rot[i], -1, -2)
    t_ij = t[j] - np.einsum("pab,pb->pa", r_ij, t[i])
    return r_ij, t_ij


def rotation_angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Angle in degrees of R_a^T R_b for [..., 3, 3] rotations."""
    rel = np.swapaxes(r_a, -1, -2) @ r_b
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    # sin from the skew part: atan2 keeps small angles exact, where arccos(cos) would turn a 1e-7 round-off
    # of float32 inputs into ~0.03 degrees.
    skew = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                     rel[..., 1, 0] - rel[..., 0, 1]], -1)
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    return np.degrees(np.arctan2(sin, cos))


def direction_angle_deg(a: np.ndarray, b: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Angle in degrees between [..., 3] vectors (0 where either is zero-length)."""
    na = np.linalg.norm(a, axis=-1)
    nb = np.linalg.norm(b, axis=-1)
    cos = np.sum(a * b, axis=-1) / np.maximum(na * nb, eps)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def relative_pose_errors(pred_extrinsics: np.ndarray, gt_extrinsics: np.ndarray,
                         translation_ambiguity: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise rotation and translation-direction errors in degrees, each [S (S - 1) / 2]."""
    pr, pt = relative_poses(pred_extrinsics)
    gr, gt = relative_poses(gt_extrinsics)
    if pr.shape != gr.shape:
        raise ValueError(f"prediction has {np.asarray(pred_extrinsics).shape[0]} cameras, ground truth "
                         f"{np.asarray(gt_extrinsics).shape[0]}: they must match")
    r_err = rotation_angle_deg(pr, gr)
    t_err = direction_angle_deg(pt, gt)
    if translation_ambiguity:
        t_err = np.minimum(t_err, 180.0 - t_err)
    return r_err, t_err


def pose_auc(r_err: np.ndarray, t_err: np.ndarray, max_threshold: int = 30) -> float:
    """Mean over k = 1..max_threshold of the fraction of pairs with max(r_err, t_err) below k degrees."""
    err = np.maximum(np.asarray(r_err), np.asarray(t_err))
    if err.size == 0 or not np.all(np.isfinite(err)):
        return float("nan")
    hist, _ = np.histogram(err, bins=np.arange(max_threshold + 1))
    return float(np.mean(np.cumsum(hist) / err.size))


def pose_metrics(pred_extrinsics: np.ndarray, gt_extrinsics: np.ndarray,
                 thresholds: tuple[int, ...] = (5, 15, 30), auc_threshold: int = 30,
                 translation_ambiguity: bool = True) -> dict[str, float]:
    """RRA@x, RTA@x for each threshold, AUC@auc_threshold and the mean errors; NaN for fewer than 2 cameras."""
    r_err, t_err = relative_pose_errors(pred_extrinsics, gt_extrinsics, translation_ambiguity)
    if not (np.all(np.isfinite(r_err)) and np.all(np.isfinite(t_err))):
        # a non-finite camera: a threshold count or histogram would silently drop its pairs; every pose
        # metric is NaN instead, which callers report as not finite
        r_err = t_err = np.full(r_err.shape, np.nan)
    out: dict[str, float] = {"num_pairs": float(r_err.size)}
    for x in thresholds:
        out[f"RRA@{x}"] = float(np.mean(r_err < x)) if r_err.size and np.isfinite(r_err).all() else float("nan")
        out[f"RTA@{x}"] = float(np.mean(t_err < x)) if t_err.size and np.isfinite(t_err).all() else float("nan")
    out[f"AUC@{auc_threshold}"] = pose_auc(r_err, t_err, auc_threshold)
    out["rotation_error_mean_deg"] = float(r_err.mean()) if r_err.size else float("nan")
    out["translation_error_mean_deg"] = float(t_err.mean()) if t_err.size else float("nan")
    return out


def reconstruction_metrics(pred_points: np.ndarray, gt_points: np.ndarray, mask: np.ndarray | None = None,
                           align: str = "sim3", max_points: int | None = 200_000,
                           seed: int = 0) -> dict[str, float]:
    """Chamfer metrics of per-pixel corresponding point maps after an alignment fitted on them.

    Args:
      pred_points, gt_points: [..., 3] point maps with the same shape (pixel i of one corresponds to pixel i
        of the other).
      mask: [...] bool, the pixels to use (valid ground truth, confident prediction); None: all.
      align: "sim3" (Umeyama with scale), "se3" (rigid) or "none".
      max_points: subsample the masked pixels to at most this many (deterministic, `seed`) before fitting
        and measuring; None keeps all.
    Returns:
      chamfer() metrics plus alignment_scale and num_points.
    """
    pred = np.asarray(pred_points, dtype=np.float64)
    gt = np.asarray(gt_points, dtype=np.float64)
    if pred.shape != gt.shape or pred.shape[-1] != 3:
        raise ValueError(f"point maps must have the same [..., 3] shape, got {pred.shape} and {gt.shape}")
    m = np.ones(pred.shape[:-1], bool) if mask is None else np.asarray(mask, bool)
    if m.shape != pred.shape[:-1]:
        raise ValueError(f"mask shape {m.shape} does not match the point maps' {pred.shape[:-1]}")
    m = m & np.all(np.isfinite(pred), -1) & np.all(np.isfinite(gt), -1)
    p, g = pred[m], gt[m]
    if p.shape[0] < 3:
        raise ValueError(f"only {p.shape[0]} valid points to evaluate: check the ground-truth depth and the mask")
    if max_points is not None and p.shape[0] > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(p.shape[0], max_points, replace=False))
        p, g = p[idx], g[idx]
    if align not in ("sim3", "se3", "none"):
        raise ValueError(f"align={align!r} is unknown: choose sim3, se3 or none")
    s = 1.0
    if align != "none":
        s, rot, t = umeyama(p, g, with_scale=(align == "sim3"))
        p = apply_sim3(p, s, rot, t)
    out = chamfer(p, g)
    out["alignment_scale"] = float(s)
    out["num_points"] = float(p.shape[0])
    return out


def confidence_mask(conf: np.ndarray, percentile: float, min_conf: float = 1e-5) -> np.ndarray:
    """Keep pixels whose confidence is at least the given percentile of all confidences (0 keeps all)."""
    conf = np.asarray(conf)
    if not 0.0 <= percentile < 100.0:
        raise ValueError(f"conf threshold {percentile!r} must be a percentile in [0, 100)")
    thr = np.percentile(conf, percentile) if percentile > 0 else -np.inf
    return (conf >= thr) & (conf > min_conf) & np.isfinite(conf)
