"""Camera-pose metrics (httm_jax.eval.poses): evo's ATE / ARE / RPE in FastVGGT's world-to-camera variant and
the corrected camera-to-world one, checked against their definitions computed here with numpy (Umeyama from
httm_jax.utils.metrics, angles and RMSEs by hand), on trajectories with known similarities and noise."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from httm_jax.eval import poses
from httm_jax.utils.metrics import rotation_angle_deg, umeyama

S = 14


def trajectory(seed: int = 0) -> np.ndarray:
    """[S, 4, 4] camera-to-world poses of a camera walking and turning (centres not on one line)."""
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (S, 1, 1))
    c2w[:, :3, :3] = Rotation.from_euler("xyz", np.cumsum(rng.normal(size=(S, 3)) * 0.12, 0)).as_matrix()
    c2w[:, :3, 3] = np.cumsum(rng.normal(size=(S, 3)) * 0.25, 0) + [3.0, -1.0, 2.0]
    return c2w


def similarity(s: float, angles_deg, t) -> np.ndarray:
    g = np.eye(4)
    g[:3, :3] = s * Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()
    g[:3, 3] = t
    return g


def as_prediction(c2w_world: np.ndarray) -> np.ndarray:
    """A prediction as VGGT gives it: world-to-camera extrinsics [S, 3, 4] of poses c2w_world (rotation
    parts orthonormal; a scale of the world lives in the translations)."""
    r = c2w_world[:, :3, :3]
    scale = np.cbrt(np.linalg.det(r))[:, None, None]
    r = r / scale
    w2c = np.zeros((c2w_world.shape[0], 3, 4))
    w2c[:, :, :3] = np.swapaxes(r, 1, 2)
    w2c[:, :, 3] = -np.einsum("sji,sj->si", r, c2w_world[:, :3, 3])
    return w2c


def rmse(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def figures_by_definition(ref: np.ndarray, est: np.ndarray, origin: bool) -> dict:
    """The module's figures from their definitions: est's positions Sim(3)-fitted onto ref's (Umeyama),
    applied from the left (scale on the translations), optionally the first estimated pose moved onto the
    first reference one; then ATE / ARE over frames and RPE over consecutive pairs (RMSE)."""
    s, r, t = umeyama(est[:, :3, 3], ref[:, :3, 3])
    al = est.copy()
    al[:, :3, :3] = r @ est[:, :3, :3]
    al[:, :3, 3] = s * est[:, :3, 3] @ r.T + t
    if origin:
        al = (ref[0] @ np.linalg.inv(al[0])) @ al
    ate = rmse(np.linalg.norm(al[:, :3, 3] - ref[:, :3, 3], axis=-1))
    are = rmse(rotation_angle_deg(ref[:, :3, :3], al[:, :3, :3]))
    q_rel = np.linalg.inv(ref[:-1]) @ ref[1:]
    p_rel = np.linalg.inv(al[:-1]) @ al[1:]
    e = np.linalg.inv(q_rel) @ p_rel
    return {"ate": ate, "are": are, "rpe_rot": rmse(rotation_angle_deg(np.eye(3), e[:, :3, :3])),
            "rpe_trans": rmse(np.linalg.norm(e[:, :3, 3], axis=-1)), "scale": s}


def noisy(c2w: np.ndarray, seed: int, pos: float = 0.03, ang_deg: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = c2w.copy()
    out[:, :3, :3] = Rotation.from_rotvec(np.radians(ang_deg) * rng.normal(size=(S, 3))).as_matrix() @ c2w[:, :3, :3]
    out[:, :3, 3] += pos * rng.normal(size=(S, 3))
    return out


def test_the_ground_truth_itself_scores_zero():
    gt = trajectory()
    pred = as_prediction(np.linalg.inv(gt[0]) @ gt)          # the model's world: frame 0's camera
    row, _ = poses.pose_row(pred, gt)
    for v in poses.VARIANTS:
        assert max(row[v][k] for k in poses.FIGURES) < 1e-9, (v, row[v])
        assert row[v]["scale"] == pytest.approx(1.0, abs=1e-12)
    assert row["pairs"]["AUC@30"] == 1.0 and row["pairs"]["num_pairs"] == S * (S - 1) / 2


def test_a_known_sim3_plus_noise_gives_the_defined_figures():
    """Prediction = (noisy GT) moved by a similarity of scale 0.37: evo's figures equal the definitions, the
    corrected variant recovers the scale and measures the noise, a rigid world motion costs it nothing."""
    gt = trajectory()
    g = similarity(0.37, [12.0, -30.0, 5.0], [0.4, -2.0, 1.1])
    est_c2w = g @ noisy(gt, 1)
    row, traj = poses.pose_row(as_prediction(est_c2w), gt)
    est_c2w_unit = np.linalg.inv(np.concatenate([as_prediction(est_c2w), np.tile([[[0, 0, 0, 1.0]]], (S, 1, 1))], 1))
    want = figures_by_definition(np.linalg.inv(gt[0]) @ gt, est_c2w_unit, origin=False)
    for k in (*poses.FIGURES, "scale"):
        assert row["corrected"][k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), k
    assert row["corrected"]["scale"] == pytest.approx(1 / 0.37, rel=0.05)
    # 3 cm of position noise per axis, 1 degree per axis of rotation noise: the aligned figures are of that size
    assert 0.02 < row["corrected"]["ate"] < 0.06
    assert 0.8 < row["corrected"]["are"] < 2.5
    np.testing.assert_allclose(traj["corrected"].reference_xyz, (np.linalg.inv(gt[0]) @ gt)[:, :3, 3], atol=1e-12)
    # the same prediction without noise: corrected 0, FastVGGT's variant not (the world was also rotated)
    row0, _ = poses.pose_row(as_prediction(g @ gt), gt)
    assert max(row0["corrected"][k] for k in poses.FIGURES) < 1e-9
    assert row0["fastvggt"]["ate"] > 0.05 and row0["fastvggt"]["are"] > 5.0


def test_the_fastvggt_variant_follows_its_definition():
    """World-to-camera matrices on both sides, the GT relative to the reference pose, Sim(3) then origin."""
    gt = trajectory(2)
    reference = gt[0]
    est = noisy(np.linalg.inv(gt[0]) @ gt, 3)
    pred = as_prediction(est)
    t = poses.fastvggt_variant(pred, gt, reference, frame_ids=np.arange(S) * 2)
    ref_w2c = np.linalg.inv(np.linalg.inv(reference) @ gt)
    pred4 = np.concatenate([pred, np.tile([[[0, 0, 0, 1.0]]], (S, 1, 1))], 1)
    want = figures_by_definition(ref_w2c, pred4, origin=True)
    for k in (*poses.FIGURES, "scale"):
        assert t.figures[k] == pytest.approx(want[k], rel=1e-9, abs=1e-12), k
    # the origin alignment puts the first estimated matrix on the first reference one
    np.testing.assert_allclose(t.estimate_xyz[0], ref_w2c[0, :3, 3], atol=1e-12)


def test_what_the_fastvggt_variant_removes():
    """A scale of the predicted world: removed (0); a rotation or shift of it: not (the quirk); the corrected
    variant removes all three."""
    gt = trajectory(4)
    first = np.linalg.inv(gt[0]) @ gt
    scaled, _ = poses.pose_row(as_prediction(similarity(2.5, [0, 0, 0], [0, 0, 0]) @ first), gt)
    assert max(scaled["fastvggt"][k] for k in poses.FIGURES) < 1e-9
    assert scaled["fastvggt"]["scale"] == pytest.approx(0.4, rel=1e-9)
    for g in (similarity(1.0, [0, 25, 0], [0, 0, 0]), similarity(1.0, [0, 0, 0], [0.8, 0, -0.5])):
        row, _ = poses.pose_row(as_prediction(g @ first), gt)
        assert max(row["corrected"][k] for k in poses.FIGURES) < 1e-9
        assert row["fastvggt"]["ate"] > 0.05, row["fastvggt"]
        assert row["pairs"]["AUC@30"] == 1.0                # relative poses do not see the world's frame


def test_the_reference_pose_enters_the_fastvggt_variant_only():
    gt = trajectory(5)
    pred = as_prediction(np.linalg.inv(gt[0]) @ gt)
    other = trajectory(6)[0]                                 # a reference that is not frame 0's pose
    row, _ = poses.pose_row(pred, gt, reference_c2w=other)
    assert row["fastvggt"]["ate"] > 0.05 or row["fastvggt"]["are"] > 1.0
    assert max(row["corrected"][k] for k in poses.FIGURES) < 1e-9


def test_unusable_inputs_are_refused_with_the_reason():
    gt = trajectory()
    pred = as_prediction(np.linalg.inv(gt[0]) @ gt)
    with pytest.raises(ValueError, match="at least 3"):
        poses.pose_row(pred[:2], gt[:2])
    bad = pred.copy()
    bad[4, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"predicted extrinsics of frame\(s\) \[4\] are not finite"):
        poses.pose_row(bad, gt)
    with pytest.raises(ValueError, match="must match"):
        poses.pose_row(pred[:5], gt)
    line = gt.copy()
    line[:, :3, 3] = np.linspace(0, 1, S)[:, None] * [1.0, 0.5, 0.2]   # centres on one line: no Umeyama fit
    with pytest.raises(ValueError, match="evo cannot align"):
        poses.pose_row(as_prediction(np.linalg.inv(line[0]) @ line), line)


def test_the_trajectory_plot(tmp_path):
    gt = trajectory()
    _, traj = poses.pose_row(as_prediction(noisy(np.linalg.inv(gt[0]) @ gt, 7)), gt)
    p = poses.plot_trajectories(tmp_path / "trajectory.png", traj, "scene · method")
    with Image.open(p) as im:
        assert im.format == "PNG" and im.size[0] > 600 and im.size[1] > 300
