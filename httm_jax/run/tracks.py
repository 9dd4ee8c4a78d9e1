"""The track head on a reconstruction: `predict_tracks` (query points on chosen frames, tracked through the
sequence) and `bundle_adjust` (a COLMAP bundle adjustment of the predicted cameras with those tracks)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from httm_jax.run.reconstruction import Reconstruction


@dataclasses.dataclass(frozen=True)
class BundleAdjustConfig:
    """Settings of bundle_adjust (see io.sfm for what each filter does).

    query_frames: frames whose pixels are tracked (spread over the sequence; each costs one forward pass of
    the aggregator and the track head); query_points: pixels per query frame; query_method: "grid" or
    "keypoints" (corners); vis_thresh / conf_thresh: the track head's visibility and confidence an
    observation needs; max_reproj_error (original pixels); min_track_length (>= 2); refine_focal_length;
    camera_model / shared_camera: the cameras refined (as the export writes them).
    """
    query_frames: int = 3
    query_points: int = 1024
    query_method: str = "grid"
    vis_thresh: float = 0.2
    conf_thresh: float = 0.2
    max_reproj_error: float = 8.0
    min_track_length: int = 2
    refine_focal_length: bool = False
    max_iterations: int = 100
    camera_model: str = "PINHOLE"
    shared_camera: bool = False

    def __post_init__(self):
        from httm_jax.io.sfm import QUERY_METHODS

        if self.query_method not in QUERY_METHODS:
            raise ValueError(f"query method {self.query_method!r} is unknown: choose {' or '.join(QUERY_METHODS)}")
        for name in ("query_frames", "query_points", "max_iterations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.min_track_length < 2:
            raise ValueError(f"min_track_length={self.min_track_length} must be >= 2 (one view does not "
                             "constrain a point)")
        if not self.max_reproj_error > 0:
            raise ValueError(f"max_reproj_error={self.max_reproj_error} must be > 0 (pixels)")
        for name in ("vis_thresh", "conf_thresh"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name}={getattr(self, name)} must be in [0, 1)")


def require_track_head(params) -> None:
    """ValueError unless params ({"params": ...} or the inner tree) hold the track head's weights."""
    inner = params.get("params", params) if hasattr(params, "get") else params
    if not (hasattr(inner, "keys") and "track_head" in inner):
        raise ValueError("--ba needs the track head's weights, and these parameters have none: convert the "
                         "released checkpoint with the default config (httm-vggt-convert keeps track_head.* "
                         "unless the config sets enable_track false)")


def predict_tracks(recon: Reconstruction, model, params, cfg: BundleAdjustConfig = BundleAdjustConfig(), *,
                   on_step: Optional[Callable[[str, int, int], None]] = None) -> list[dict]:
    """The track head's tracks of query pixels (io.sfm.grid_query_points / keypoint_query_points on
    confident, non-padded pixels) of cfg.query_frames frames -> [{"frame", "queries" [N, 2], "track" [S, N, 2],
    "vis" [S, N], "conf" [S, N]}] in processed pixels.

    The track head follows pixels of the sequence's first frame, so each query frame q runs the aggregator and
    the track head on the frames reordered to put q first (the reference does the same); one compilation
    serves all (query sets are padded to one size).
    """
    import jax

    from httm_jax.io.sfm import grid_query_points, keypoint_query_points, query_frame_indices
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.run.forward import compile_tracks
    from httm_jax.utils.metrics import confidence_mask

    require_track_head(params)
    config = model if isinstance(model, VGGTConfig) else model.config
    config = dataclasses.replace(config, enable_track=True, enable_camera=False, enable_depth=False,
                                 enable_point=False)
    s, (h, w) = recon.num_frames, recon.image_size_hw
    t = recon.preprocess
    v, u = np.mgrid[0:h, 0:w]
    conf_ok = confidence_mask(recon.depth_conf, 50.0)                 # the confident half of the pixels
    queries = []
    for q in query_frame_indices(s, cfg.query_frames):
        on_image = (u >= t[q, 4]) & (u < t[q, 4] + t[q, 2]) & (v >= t[q, 5]) & (v < t[q, 5] + t[q, 3])
        valid = on_image & conf_ok[q] & np.all(np.isfinite(recon.world_points_from_depth[q]), -1)
        pts = (grid_query_points(valid, cfg.query_points) if cfg.query_method == "grid"
               else keypoint_query_points(recon.images[q], valid, cfg.query_points))
        if len(pts):
            queries.append((q, pts))
    if not queries:
        raise ValueError("no pixel of the query frames is confident enough to track: nothing to adjust")
    n = max(len(p) for _, p in queries)
    images = recon.images.astype(np.float32) / np.float32(255.0)
    track = compile_tracks(config, params, images[None], np.zeros((1, n, 2), np.float32))
    out = []
    for k, (q, pts) in enumerate(queries):
        order = np.array([q] + [i for i in range(s) if i != q])
        padded = np.concatenate([pts, np.repeat(pts[:1], n - len(pts), 0)]).astype(np.float32)
        res = jax.device_get(track(params, images[order][None], padded[None]))
        back = np.argsort(order)                                      # reordered frame j -> frame order[j]
        conf = res.get("conf")
        out.append({"frame": q, "queries": pts,
                    "track": np.asarray(res["track"][0], np.float64)[back][:, :len(pts)],
                    "vis": np.asarray(res["vis"][0], np.float64)[back][:, :len(pts)],
                    "conf": None if conf is None else np.asarray(conf[0], np.float64)[back][:, :len(pts)]})
        if on_step is not None:
            on_step(f"tracks of frame {q}", k + 1, len(queries))
    return out


def bundle_adjust(recon: Reconstruction, model, params, cfg: BundleAdjustConfig = BundleAdjustConfig(), *,
                  tracks: Optional[Sequence[dict]] = None,
                  on_step: Optional[Callable[[str, int, int], None]] = None):
    """The reconstruction's cameras and points refined with its own tracks (predict_tracks -> io.sfm.tracks_model
    -> io.sfm.bundle_adjust), at the original image resolution -> (io.colmap.SparseModel for
    Reconstruction.save(sparse=...), stats: {"tracks_predicted", "tracks_kept", "observations",
    "mean_reprojection_error_before", "mean_reprojection_error_after", ...}).

    model / params: the model and its parameters, the track head included; cfg: BundleAdjustConfig;
    tracks: predict_tracks' output (or tracks of another tracker in its format) instead of running the track
    head (model and params are then unused)."""
    from httm_jax.io import require
    from httm_jax.io.sfm import bundle_adjust as adjust, tracks_model

    require("pycolmap", "colmap", "bundle adjustment (--ba)")              # before the track head runs
    if recon.num_frames < 2:
        raise ValueError("bundle adjustment needs at least two frames")
    if tracks is None and cfg.query_frames > recon.num_frames:
        raise ValueError(f"--ba-query-frames {cfg.query_frames} is more than the {recon.num_frames} frames: pass at "
                         f"most {recon.num_frames}")
    from httm_jax.io.export import shown, unusable_camera_reasons

    bad = unusable_camera_reasons(recon.extrinsics, recon.intrinsics, recon.frame_names)
    if bad:
        raise ValueError(f"bundle adjustment cannot start from the predicted cameras: {len(bad)} frame(s) have a "
                         f"non-finite or non-positive focal length or pose: {shown(bad)}; run without --ba")
    if tracks is None:
        tracks = predict_tracks(recon, model, params, cfg, on_step=on_step)
    sparse, stats = tracks_model(tracks, recon.extrinsics, recon.intrinsics, recon.preprocess,
                                 recon.world_points_from_depth, recon.images, recon.frame_names,
                                 camera_model=cfg.camera_model, shared=cfg.shared_camera,
                                 vis_thresh=cfg.vis_thresh, conf_thresh=cfg.conf_thresh,
                                 max_reproj_error=cfg.max_reproj_error, min_track_length=cfg.min_track_length)
    refined, ba = adjust(sparse, max_reproj_error=cfg.max_reproj_error, min_track_length=cfg.min_track_length,
                         refine_focal_length=cfg.refine_focal_length, max_iterations=cfg.max_iterations,
                         on_step=on_step)
    stats = {**stats, **ba, "tracks_before_adjustment": stats["tracks_kept"]}
    return refined, stats


def describe_bundle_adjustment(stats: Mapping[str, Any]) -> str:
    """One line: the mean reprojection error before and after and the tracks kept."""
    return (f"bundle adjustment: mean reprojection error {stats['mean_reprojection_error_before']:.3f} -> "
            f"{stats['mean_reprojection_error_after']:.3f} px; {stats['tracks_kept']:,} of "
            f"{stats['tracks_predicted']:,} tracks kept ({stats['observations']:,} observations; "
            f"{stats['termination']})")
