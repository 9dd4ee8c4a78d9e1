"""Camera-trajectory metrics of a reconstruction against ground-truth poses: ATE, ARE and RPE through evo
(its trajectory and metric classes: nothing of it rewritten here), the pose AUC@30 of the VGGT paper over
all frame pairs, and a plot of both trajectories after alignment.

Two variants, each labelled in the rows:

- "fastvggt": the trajectory evaluation of FastVGGT's ScanNet script (eval/eval_scannet.py with
  vggt/utils/eval_utils.py of mystorm16/FastVGGT, read, none of it copied), kept so that its figures can be
  compared. The ground-truth camera-to-world poses are first moved into the reference pose's camera
  (inv(reference) @ c2w); then BOTH trajectories handed to evo are world-to-camera matrices: the ground truth
  inverted back, the prediction the model's extrinsics as they are. evo's Sim(3) Umeyama fit is computed on
  the translation columns of those matrices (which are -R c, not camera centres) and applied from the left,
  then its origin alignment moves the first estimated matrix onto the first reference one. A similarity of
  the predicted world acts on world-to-camera matrices from the right, so this removes the prediction's
  scale but not a rotation or a shift of its world: a ground truth moved rigidly does not score 0.
- "corrected": camera-to-world poses on both sides (positions are camera centres), evo's Sim(3) Umeyama fit
  and nothing else (no origin alignment, which would undo the least-squares fit). A prediction that equals
  the ground truth up to a similarity of the world scores 0.

Figures of both (RMSE, as FastVGGT reports them): ATE = APE of the translation part (units of the ground
truth), ARE = APE of the rotation angle in degrees, RPE rotation / translation over delta = 1 frame with all
pairs of that delta (consecutive frames). FastVGGT's script calls evo.main_ape / evo.main_rpe with align,
correct_scale and align_origin together; from evo 1.34 on those functions refuse that combination (and
their keyword-only signature refuses its est_name), so here the same steps are called one by one
(PosePath3D.align, then align_origin) and the metrics computed by evo.core.metrics.APE / RPE.

AUC@30 and RRA / RTA (httm_jax.utils.metrics.pose_metrics): relative rotation and translation-direction
errors over every frame pair i < j; they depend on neither the world frame nor its scale.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Optional, Sequence

import numpy as np

VARIANTS = ("fastvggt", "corrected")
VARIANT_LABELS = {"fastvggt": "FastVGGT-comparable (world-to-camera)", "corrected": "corrected (camera-to-world)"}
FIGURES = ("ate", "are", "rpe_rot", "rpe_trans")
FIGURE_LABELS = {"ate": "ATE", "are": "ARE (deg)", "rpe_rot": "RPE rot (deg)", "rpe_trans": "RPE trans"}
MIN_POSES = 3                                   # Umeyama's fit needs three non-collinear positions


def require_evo():
    """evo's trajectory and metric modules, or ImportError naming the install line (the `eval` extra)."""
    try:
        from evo.core import metrics, trajectory
    except ImportError as e:
        raise ImportError(f"camera-pose metrics need evo ({e}): pip install 'httm-jax[eval]'") from None
    return trajectory, metrics


@dataclasses.dataclass
class Trajectories:
    """One variant's result: figures {ate, are, rpe_rot, rpe_trans, scale}, the reference and the aligned
    estimated positions [S, 3] (what the plot draws) and the per-frame APE translation errors [S]."""
    figures: dict
    reference_xyz: np.ndarray
    estimate_xyz: np.ndarray
    ape_errors: np.ndarray


def as_matrices(poses: np.ndarray, what: str) -> np.ndarray:
    """[S, 3, 4] or [S, 4, 4] -> [S, 4, 4] float64, or ValueError naming `what` when not finite."""
    p = np.asarray(poses, np.float64)
    if p.ndim != 3 or p.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"{what} must be [S, 3, 4] or [S, 4, 4] poses, got shape {p.shape}")
    out = np.tile(np.eye(4), (p.shape[0], 1, 1))
    out[:, :3, :] = p[:, :3, :]
    if not np.all(np.isfinite(out)):
        bad = np.nonzero(~np.all(np.isfinite(out), axis=(1, 2)))[0]
        raise ValueError(f"{what} of frame(s) {bad[:8].tolist()} are not finite")
    return out


def _trajectory(mats: np.ndarray, stamps: np.ndarray):
    """evo trajectory of [S, 4, 4] poses (rotations through a quaternion, as FastVGGT builds them)."""
    from scipy.spatial.transform import Rotation

    trajectory, _ = require_evo()
    xyzw = Rotation.from_matrix(mats[:, :3, :3]).as_quat()
    return trajectory.PoseTrajectory3D(positions_xyz=mats[:, :3, 3].copy(),
                                       orientations_quat_wxyz=xyzw[:, [3, 0, 1, 2]], timestamps=stamps)


def _figures(ref, est) -> dict:
    """evo's APE / RPE RMSEs of two aligned trajectories (module docstring)."""
    _, metrics = require_evo()
    rel = metrics.PoseRelation
    out = {}
    for key, metric in (
            ("ate", metrics.APE(rel.translation_part)),
            ("are", metrics.APE(rel.rotation_angle_deg)),
            ("rpe_rot", metrics.RPE(rel.rotation_angle_deg, delta=1, delta_unit=metrics.Unit.frames,
                                    rel_delta_tol=0.01, all_pairs=True)),
            ("rpe_trans", metrics.RPE(rel.translation_part, delta=1, delta_unit=metrics.Unit.frames,
                                      rel_delta_tol=0.01, all_pairs=True))):
        metric.process_data((ref, est))
        out[key] = float(metric.get_statistic(metrics.StatisticsType.rmse))
        if key == "ate":
            out["_ape_errors"] = np.asarray(metric.error, np.float64)
    return out


def _evaluate(ref_mats: np.ndarray, est_mats: np.ndarray, stamps: np.ndarray, origin: bool) -> Trajectories:
    ref, est = _trajectory(ref_mats, stamps), _trajectory(est_mats, stamps)
    _, _, scale = est.align(ref, correct_scale=True)
    if origin:
        est.align_origin(ref)
    figs = _figures(ref, est)
    errors = figs.pop("_ape_errors")
    figs["scale"] = float(scale)
    return Trajectories(figs, np.asarray(ref.positions_xyz), np.asarray(est.positions_xyz), errors)


def _check(pred_w2c, gt_c2w, frame_ids):
    pred = as_matrices(pred_w2c, "predicted extrinsics")
    gt = as_matrices(gt_c2w, "ground-truth poses")
    if pred.shape != gt.shape:
        raise ValueError(f"{pred.shape[0]} predicted cameras for {gt.shape[0]} ground-truth poses: they must match")
    if pred.shape[0] < MIN_POSES:
        raise ValueError(f"{pred.shape[0]} camera(s): the Sim(3) alignment needs at least {MIN_POSES}")
    stamps = np.arange(pred.shape[0], dtype=np.float64) if frame_ids is None else np.asarray(frame_ids, np.float64)
    if stamps.shape != (pred.shape[0],):
        raise ValueError(f"{stamps.size} frame ids for {pred.shape[0]} cameras")
    return pred, gt, stamps


def fastvggt_variant(pred_w2c: np.ndarray, gt_c2w: np.ndarray, reference_c2w: np.ndarray,
                     frame_ids: Optional[Sequence[int]] = None) -> Trajectories:
    """FastVGGT's trajectory figures (module docstring).

    Args:
      pred_w2c: [S, 3, 4] / [S, 4, 4] predicted world-to-camera extrinsics (the model's world: frame 0's camera).
      gt_c2w: [S, 4, 4] ground-truth camera-to-world poses of the same frames.
      reference_c2w: [4, 4] the pose the ground truth is expressed relative to (FastVGGT: the first valid pose
        file of the scene, which need not be frame 0's).
      frame_ids: [S] timestamps of the trajectories (FastVGGT: the frame ids; no figure depends on them).
    """
    pred, gt, stamps = _check(pred_w2c, gt_c2w, frame_ids)
    ref = as_matrices(np.asarray(reference_c2w)[None], "reference pose")[0]
    gt_w2c = np.linalg.inv(np.linalg.inv(ref) @ gt)
    return _evaluate(gt_w2c, pred, stamps, origin=True)


def corrected_variant(pred_w2c: np.ndarray, gt_c2w: np.ndarray,
                      frame_ids: Optional[Sequence[int]] = None) -> Trajectories:
    """Camera-to-world trajectories, Sim(3)-aligned by evo (module docstring); arguments of fastvggt_variant.
    The ground truth is expressed in its frame 0's camera first (the figures do not depend on that choice; it
    keeps the numbers of a far-away world origin well conditioned)."""
    pred, gt, stamps = _check(pred_w2c, gt_c2w, frame_ids)
    return _evaluate(np.linalg.inv(gt[0]) @ gt, np.linalg.inv(pred), stamps, origin=False)


def pose_row(pred_w2c: np.ndarray, gt_c2w: np.ndarray, reference_c2w: Optional[np.ndarray] = None,
             frame_ids: Optional[Sequence[int]] = None) -> tuple[dict, dict]:
    """Every pose figure of one scene -> (row, {variant: Trajectories} for the plot).

    row: {"fastvggt": {ate, are, rpe_rot, rpe_trans, scale}, "corrected": {...}, "pairs": {AUC@30, RRA@5,
    RTA@5, ..., num_pairs}}. reference_c2w: FastVGGT's reference pose (None: gt_c2w[0]).
    Raises ValueError (non-finite or too few poses) naming the problem.
    """
    from httm_jax.utils.metrics import pose_metrics

    from evo import EvoException

    gt = as_matrices(gt_c2w, "ground-truth poses")
    ref = gt[0] if reference_c2w is None else reference_c2w
    try:
        traj = {"fastvggt": fastvggt_variant(pred_w2c, gt, ref, frame_ids),
                "corrected": corrected_variant(pred_w2c, gt, frame_ids)}
    except EvoException as e:                  # e.g. camera centres on one line: no Umeyama fit
        raise ValueError(f"evo cannot align the trajectories: {e}") from None
    row: dict[str, Any] = {v: dict(t.figures) for v, t in traj.items()}
    pairs = pose_metrics(as_matrices(pred_w2c, "predicted extrinsics")[:, :3], np.linalg.inv(gt)[:, :3])
    row["pairs"] = {k: float(v) for k, v in pairs.items()}
    return row, traj


def plot_trajectories(path, traj: dict, title: str = "") -> pathlib.Path:
    """A PNG of each variant's trajectories seen from above (x-z plane): the ground truth dashed, the aligned
    estimate coloured by its APE translation error. The FastVGGT-comparable panel draws what its script draws
    (translation columns of world-to-camera matrices), the corrected one camera centres."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5.2 * len(traj), 4.6), dpi=90)
    FigureCanvasAgg(fig)
    for k, (variant, t) in enumerate(traj.items()):
        ax = fig.add_subplot(1, len(traj), k + 1)
        ax.plot(t.reference_xyz[:, 0], t.reference_xyz[:, 2], "--", color="gray", label="ground truth")
        ax.plot(t.estimate_xyz[:, 0], t.estimate_xyz[:, 2], "-", color="0.75", lw=0.8)
        sc = ax.scatter(t.estimate_xyz[:, 0], t.estimate_xyz[:, 2], c=t.ape_errors, s=9, cmap="jet", vmin=0.0,
                        label="estimate (aligned)")
        fig.colorbar(sc, ax=ax, label="APE translation")
        f = t.figures
        ax.set_title(f"{VARIANT_LABELS.get(variant, variant)}\nATE {f['ate']:.3f}, ARE {f['are']:.2f} deg",
                     fontsize=9)
        ax.set_xlabel("x")
        ax.set_ylabel("z")
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = pathlib.Path(path)
    fig.savefig(path, format="png")
    return path
