"""Bundle adjustment of a reconstruction with VGGT's own tracks (pycolmap's bundle adjuster).

    queries = grid_query_points(valid, n) | keypoint_query_points(image, valid, n)   # pixels of a query frame
    (tracks through all frames: pipeline.predict_tracks, the model's track head)
    model, stats = tracks_model(tracks, ...)          # filtered, triangulated, outliers dropped
    model, stats = bundle_adjust(model)               # refined poses, focal lengths and points; outliers dropped

Everything here is numpy (pycolmap only in bundle_adjust) and works at the original image resolution in
COLMAP's pixel convention (io.colmap). A track is a query pixel of one frame followed through every frame; an
observation is kept where the track head calls it visible and confident and it lies on the image (not on
padding); a track needs min_track_length kept observations. Its 3D point is the better (lower mean reprojection
error) of the query pixel's depth point and the linear triangulation of its observations; observations that
reproject farther than max_reproj_error pixels are dropped, before and after the adjustment.
"""

from __future__ import annotations

from typing import Any, Callable, Optional, Sequence

import numpy as np

from httm_jax.io.colmap import SparseModel, camera_params, from_pycolmap, to_pycolmap

QUERY_METHODS = ("grid", "keypoints")


def query_frame_indices(num_frames: int, count: int) -> list[int]:
    """`count` query frames spread evenly over the sequence, frame 0 first."""
    if count < 1:
        raise ValueError(f"--ba-query-frames {count} must be >= 1")
    return sorted({int(round(x)) for x in np.linspace(0, num_frames - 1, min(count, num_frames))})


def _take(candidates: np.ndarray, score: Optional[np.ndarray], n: int) -> np.ndarray:
    """n of the [K, 2] candidates: the n best by score, or spread evenly when score is None."""
    if candidates.shape[0] <= n:
        return candidates
    if score is None:
        idx = np.linspace(0, candidates.shape[0] - 1, n).round().astype(np.int64)
    else:
        idx = np.sort(np.argsort(-score, kind="stable")[:n])
    return candidates[idx]


def grid_query_points(valid: np.ndarray, n: int) -> np.ndarray:
    """[H, W] bool (pixels that may be queried) -> [<= n, 2] (x, y) integer pixels on a regular grid."""
    valid = np.asarray(valid, bool)
    h, w = valid.shape
    count = int(valid.sum())
    if count == 0:
        return np.zeros((0, 2), np.float64)
    step = max(1, int(np.floor(np.sqrt(count / max(n, 1)))))
    v, u = np.mgrid[step // 2:h:step, step // 2:w:step]
    keep = valid[v, u]
    return _take(np.stack([u[keep], v[keep]], -1).astype(np.float64), None, n)


def keypoint_query_points(image: np.ndarray, valid: np.ndarray, n: int, radius: int = 3) -> np.ndarray:
    """Corners (Shi-Tomasi: the smaller eigenvalue of the structure tensor, local maxima in a
    (2 radius + 1)^2 window) of [H, W, 3] image -> [<= n, 2] (x, y) integer pixels, strongest first kept."""
    g = np.asarray(image, np.float64).mean(-1) if np.ndim(image) == 3 else np.asarray(image, np.float64)
    gy, gx = np.gradient(g)

    def box(x: np.ndarray, r: int) -> np.ndarray:      # sum over a (2r + 1)^2 window, edges replicated
        c = np.cumsum(np.cumsum(np.pad(x, r + 1, mode="edge"), 0), 1)
        k = 2 * r + 1
        return c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]

    a, b, c = box(gx * gx, 1)[:g.shape[0], :g.shape[1]], box(gx * gy, 1)[:g.shape[0], :g.shape[1]], \
        box(gy * gy, 1)[:g.shape[0], :g.shape[1]]
    resp = (a + c) / 2 - np.sqrt(((a - c) / 2) ** 2 + b * b)
    pad = np.pad(resp, radius, mode="constant", constant_values=-np.inf)
    h, w = resp.shape
    local_max = np.ones_like(resp, bool)
    for dy in range(-radius, radius + 1):
        for dx in range(-radius, radius + 1):
            if dy or dx:
                local_max &= resp >= pad[radius + dy: radius + dy + h, radius + dx: radius + dx + w]
    keep = local_max & np.asarray(valid, bool) & (resp > 1e-9)
    v, u = np.nonzero(keep)
    return _take(np.stack([u, v], -1).astype(np.float64), resp[v, u], n)


def triangulate(extrinsics: np.ndarray, intrinsics: np.ndarray, xy: np.ndarray, observed: np.ndarray
                ) -> np.ndarray:
    """Linear (DLT) triangulation in normalised camera coordinates.

    extrinsics [S, 3, 4], intrinsics [S, 3, 3] (the pixel convention of xy), xy [N, S, 2], observed [N, S]
    bool -> [N, 3] (nan where fewer than two views observe the point)."""
    kinv = np.linalg.inv(np.asarray(intrinsics, np.float64))
    homo = np.concatenate([np.asarray(xy, np.float64), np.ones(xy.shape[:-1] + (1,))], -1)
    nrm = np.einsum("sij,nsj->nsi", kinv, homo)
    p = np.asarray(extrinsics, np.float64)
    wgt = np.asarray(observed, np.float64)[..., None]
    rows = np.concatenate([nrm[..., 0:1] * p[None, :, 2] - p[None, :, 0],
                           nrm[..., 1:2] * p[None, :, 2] - p[None, :, 1]], 1)    # [N, 2S, 4]
    rows = rows * np.concatenate([wgt, wgt], 1)
    _, _, vt = np.linalg.svd(rows)
    x = vt[:, -1]
    with np.errstate(divide="ignore", invalid="ignore"):
        pts = x[:, :3] / x[:, 3:4]
    pts[np.asarray(observed).sum(1) < 2] = np.nan
    return pts


def _reprojection(points: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray, xy: np.ndarray
                  ) -> np.ndarray:
    """[N, 3] points, cameras [S], observations xy [N, S, 2] -> [N, S] pixel errors (inf behind a camera)."""
    cam = np.einsum("sij,nj->nsi", extrinsics[:, :, :3], points) + extrinsics[None, :, :, 3]
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = np.einsum("sij,nsj->nsi", intrinsics, cam / z[..., None])[..., :2]
        err = np.linalg.norm(proj - xy, axis=-1)
    return np.where((z > 0) & np.isfinite(err), err, np.inf)


def tracks_model(tracks: Sequence[dict], extrinsics: np.ndarray, intrinsics: np.ndarray, transforms: np.ndarray,
                 depth_points: np.ndarray, images: np.ndarray, image_names: Sequence[str], *,
                 camera_model: str = "PINHOLE", shared: bool = False, vis_thresh: float = 0.2,
                 conf_thresh: float = 0.2, max_reproj_error: float = 8.0, min_track_length: int = 2
                 ) -> tuple[SparseModel, dict[str, Any]]:
    """Tracks of the track head -> a SparseModel at the original resolution, with the statistics of the filters.

    Args:
      tracks: one dict per query frame: {"frame": q, "queries": [N, 2] processed pixels (integers) of frame q,
        "track": [S, N, 2] processed pixels, "vis": [S, N], "conf": [S, N] (None: not used)}.
      extrinsics [S, 3, 4], intrinsics [S, 3, 3] (processed frames), transforms [S, 6]
      (utils.preprocess.preprocess_transform); depth_points [S, H, W, 3] (the depth unprojected) and images
      [S, H, W, 3] uint8 give each track's initial point and colour at its query pixel.
    """
    from httm_jax.utils.preprocess import intrinsics_to_original, to_original

    t = np.asarray(transforms, np.int64)
    ext = np.asarray(extrinsics, np.float64)
    k_orig = intrinsics_to_original(intrinsics, t)
    params, size, image_camera = camera_params(k_orig, t[:, :2], camera_model, shared)
    s = ext.shape[0]
    xy_all, ok_all, init_all, rgb_all = [], [], [], []
    for tr in tracks:
        q = int(tr["frame"])
        qu, qv = np.asarray(tr["queries"], np.float64).round().astype(np.int64).T
        track = np.transpose(np.asarray(tr["track"], np.float64), (1, 0, 2))          # [N, S, 2]
        ok = np.transpose(np.asarray(tr["vis"]) > vis_thresh)
        if tr.get("conf") is not None:
            ok &= np.transpose(np.asarray(tr["conf"]) > conf_thresh)
        # on the resized image (not padding, not cropped away) of each frame
        rel = track - t[None, :, 4:6]
        ok &= np.all(np.isfinite(track), -1) & (rel[..., 0] >= -0.5) & (rel[..., 1] >= -0.5)
        ok &= (rel[..., 0] <= t[None, :, 2] - 0.5) & (rel[..., 1] <= t[None, :, 3] - 0.5)
        track[:, q] = np.stack([qu, qv], -1)                   # the query frame observes its own pixel
        ok[:, q] = True
        xy_all.append(to_original(track, t[None]) + 0.5)
        ok_all.append(ok)
        init_all.append(np.asarray(depth_points, np.float64)[q, qv, qu])
        rgb_all.append(np.asarray(images)[q, qv, qu])
    xy = np.concatenate(xy_all) if xy_all else np.zeros((0, s, 2))
    ok = np.concatenate(ok_all) if ok_all else np.zeros((0, s), bool)
    init = np.concatenate(init_all) if init_all else np.zeros((0, 3))
    rgb = np.concatenate(rgb_all) if rgb_all else np.zeros((0, 3), np.uint8)
    predicted = int(xy.shape[0])
    ok &= (ok.sum(1) >= min_track_length)[:, None]

    # the written camera (SIMPLE_PINHOLE / shared: not exactly k_orig) is the one the errors are measured with
    written = SparseModel(camera_model, params, size, image_camera, ext, list(image_names), np.zeros((0, 3)),
                          np.zeros((0, 3), np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
    k_cols = written.image_intrinsics()
    tri = triangulate(ext, k_cols, xy, ok)

    def mean_err(p):
        e = _reprojection(np.nan_to_num(p), ext, k_cols, xy)
        e = np.where(np.all(np.isfinite(p), -1)[:, None], e, np.inf)
        with np.errstate(invalid="ignore"):
            return np.where(ok, e, 0).sum(1) / np.maximum(ok.sum(1), 1), e

    e_depth, err_depth = mean_err(init)
    e_tri, err_tri = mean_err(tri)
    use_tri = e_tri < e_depth
    pts = np.where(use_tri[:, None], tri, init)
    err = np.where(use_tri[:, None], err_tri, err_depth)
    ok &= err <= max_reproj_error
    ok &= (ok.sum(1) >= min_track_length)[:, None]
    keep = ok.any(1)
    n_idx, s_idx = np.nonzero(ok[keep])
    model = SparseModel(camera_model, params, size, image_camera, ext, list(image_names), pts[keep],
                        rgb[keep].astype(np.uint8), n_idx.astype(np.int64), s_idx.astype(np.int64),
                        xy[keep][n_idx, s_idx])
    stats = {"tracks_predicted": predicted, "tracks_kept": int(keep.sum()),
             "observations": int(ok.sum()), "triangulated": int((use_tri & keep).sum()),
             "mean_track_length": float(ok[keep].sum(1).mean()) if keep.any() else 0.0}
    return model, stats


def bundle_adjust(model: SparseModel, *, max_reproj_error: float = 8.0, min_track_length: int = 2,
                  refine_focal_length: bool = False, max_iterations: int = 100,
                  on_step: Optional[Callable[[str, int, int], None]] = None) -> tuple[SparseModel, dict[str, Any]]:
    """pycolmap's bundle adjustment of model's poses and points (and focal lengths with refine_focal_length:
    off by default, as on short baselines focal length and depth trade off; principal points fixed; the first
    two cameras' poses fix the gauge), then observations reprojecting farther than max_reproj_error
    dropped. Returns (refined model, {"mean_reprojection_error_before", "..._after", "tracks_kept",
    "observations", "termination"}); a non-finite result is a ValueError."""
    from httm_jax.io import require

    pycolmap = require("pycolmap", "colmap", "bundle adjustment (--ba)")
    min_track_length = max(int(min_track_length), 2)          # a point seen once constrains nothing
    model = model.select(np.ones(model.obs_point.size, bool), min_track_length)
    if model.num_points == 0:
        raise ValueError("bundle adjustment has no tracks to work with: every track failed the visibility / "
                         "confidence / reprojection filters (try --ba-query-points higher, or a real checkpoint)")
    if len(model.image_names) < 2:
        raise ValueError("bundle adjustment needs at least two frames")
    before = model.mean_error()
    step = on_step or (lambda *a: None)
    # Two rounds, as COLMAP's mapper does: a robust (Cauchy) loss first, so that wrong tracks do not drag the
    # cameras, then the observations within max_reproj_error refined in least squares.
    refined, summary = model, None
    for r, loss in enumerate(("CAUCHY", "TRIVIAL")):
        step(f"bundle adjustment {r + 1}/2", 2 * r + 1, 4)
        rec = to_pycolmap(refined)
        options = pycolmap.BundleAdjustmentOptions(print_summary=False, refine_focal_length=refine_focal_length,
                                                   refine_principal_point=False, refine_extra_params=False,
                                                   min_track_length=min_track_length)
        options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, loss)
        options.ceres.solver_options.max_num_iterations = int(max_iterations)
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in sorted(rec.images):
            config.add_image(image_id)
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
        summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
        if not summary.is_solution_usable():
            raise ValueError(f"bundle adjustment failed ({summary.termination_type}); nothing was written: run "
                             "without --ba")
        refined = from_pycolmap(rec, refined)
        if not (np.all(np.isfinite(refined.points)) and np.all(np.isfinite(refined.extrinsics))
                and np.all(np.isfinite(refined.camera_params))):
            raise ValueError("bundle adjustment diverged (non-finite poses or points); nothing was written: "
                             "run without --ba")
        refined = refined.select(refined.observation_errors() <= max_reproj_error, min_track_length)
        step(f"bundle adjustment {r + 1}/2: filter", 2 * r + 2, 4)
        if refined.num_points == 0:
            raise ValueError(f"no track is left within {max_reproj_error} px after bundle adjustment: "
                             "raise --ba-max-error or run without --ba")
    stats = {"mean_reprojection_error_before": before, "mean_reprojection_error_after": refined.mean_error(),
             "tracks_kept": refined.num_points, "observations": int(refined.obs_point.size),
             "termination": str(summary.termination_type).rsplit(".", 1)[-1]}
    return refined, stats
