"""Metrics on synthetic scenes with known answers.

Tolerances: the metrics run in float64; exact answers are checked to 1e-9 (alignment round-off), values
that are exact only up to the small scale change the Umeyama fit makes (see the checkerboard test) to 1%.
"""
import math

import numpy as np
import pytest

from httm_jax.utils.metrics import (apply_sim3, chamfer, nearest_distances, pose_auc, pose_metrics,
                                    reconstruction_metrics, relative_pose_errors, umeyama)


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k


def _plane(n=30):
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    return np.stack([u, v, np.zeros_like(u)], -1)  # [n, n, 3], spacing 1


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(100, 3))
    r = _rot([1, 2, 3], 70)
    dst = apply_sim3(src, 2.5, r, [1.0, -2.0, 0.5])
    s, rot, t = umeyama(src, dst)
    assert abs(s - 2.5) < 1e-9
    np.testing.assert_allclose(rot, r, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-9)
    s, rot, _ = umeyama(src, apply_sim3(src, 1.0, r, [0, 0, 0]), with_scale=False)
    assert s == 1.0 and np.allclose(rot, r)
    # A mirror image is fitted by a proper rotation, never a reflection.
    _, rot, _ = umeyama(src, src * [1, 1, -1])
    assert np.linalg.det(rot) > 0
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(src[:2], dst[:2])
    with pytest.raises(ValueError, match="same point"):
        umeyama(np.ones((5, 3)), dst[:5])


def test_nearest_distances_brute_force_matches_kdtree(monkeypatch):
    rng = np.random.default_rng(1)
    q, r = rng.normal(size=(300, 3)), rng.normal(size=(500, 3))
    exact = np.sqrt(((q[:, None] - r[None]) ** 2).sum(-1)).min(1)
    np.testing.assert_allclose(nearest_distances(q, r), exact, atol=1e-9)
    import builtins
    real_import = builtins.__import__

    def no_scipy(name, *a, **k):
        if name.startswith("scipy"):
            raise ImportError("scipy hidden for this test")
        return real_import(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_scipy)
    np.testing.assert_allclose(nearest_distances(q, r, chunk=64), exact, atol=1e-6)


def test_chamfer_known_answers():
    gt = _plane().reshape(-1, 3)
    zero = chamfer(gt, gt)
    assert all(v == 0.0 for v in zero.values())
    # Lifted by d < spacing: every nearest neighbour is the point straight below/above.
    d = 0.25
    lifted = chamfer(gt + [0, 0, d], gt)
    for k in ("accuracy", "accuracy_median", "completeness", "completeness_median", "chamfer"):
        assert abs(lifted[k] - d) < 1e-12, k
    # Half of the GT missing from the prediction: accuracy 0, completeness = mean distance of the missing
    # half (columns 15..29 of a 30-wide grid) to column 14: mean of 1..15 = 8.
    half = _plane()[:, :15].reshape(-1, 3)
    m = chamfer(half, gt)
    assert m["accuracy"] == 0.0 and abs(m["completeness"] - 4.0) < 1e-12  # half the points at 0, half mean 8
    with pytest.raises(ValueError, match="non-empty"):
        chamfer(np.zeros((0, 3)), gt)


def test_reconstruction_metrics_perfect_and_similarity():
    gt = _plane() + np.random.default_rng(2).normal(scale=0.3, size=(30, 30, 3))
    assert reconstruction_metrics(gt, gt)["chamfer"] < 1e-12
    # A prediction off by an arbitrary similarity scores 0 after the Sim(3) fit, and the fit reports 1/s.
    pred = apply_sim3(gt, 0.2, _rot([0, 1, 1], 40), [5.0, 1.0, -3.0])
    m = reconstruction_metrics(pred, gt)
    assert m["chamfer"] < 1e-9 and abs(m["alignment_scale"] - 5.0) < 1e-9
    # Without alignment the same prediction is far off.
    assert reconstruction_metrics(pred, gt, align="none")["chamfer"] > 1.0


def test_reconstruction_metrics_known_perturbation():
    # Checkerboard of +-d along the plane normal, then an arbitrary similarity. The Umeyama fit removes the
    # similarity; the +-d offsets are balanced, so they survive with their size d up to the fitted scale
    # var_xy / (var_xy + d^2) ~ 1 - 3e-5 here.
    gt = _plane()
    d = 0.2
    checker = np.where((np.add.outer(np.arange(30), np.arange(30)) % 2) == 0, d, -d)
    noisy = gt + np.stack([0 * checker, 0 * checker, checker], -1)
    pred = apply_sim3(noisy, 3.0, _rot([1, 0, 0], 25), [0.0, 2.0, 1.0])
    m = reconstruction_metrics(pred, gt)
    assert abs(m["accuracy"] - d) < 0.01 * d and abs(m["completeness"] - d) < 0.01 * d
    # The mask drops pixels: only the +d ones left -> they are fitted away entirely (a translation).
    m2 = reconstruction_metrics(pred, gt, mask=checker > 0)
    assert m2["accuracy"] < 1e-9
    with pytest.raises(ValueError, match="valid points"):
        reconstruction_metrics(pred, gt, mask=np.zeros((30, 30), bool))


def _cameras(centres, rots=None):
    """Camera-from-world [S, 3, 4] for world-frame centres and camera-to-world rotations (default I)."""
    c = np.asarray(centres, float)
    rots = [np.eye(3)] * len(c) if rots is None else rots
    out = []
    for ci, rwc in zip(c, rots):
        rcw = rwc.T
        out.append(np.concatenate([rcw, (-rcw @ ci)[:, None]], 1))
    return np.stack(out)


CENTRES = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0.5, 0]]


def test_pose_metrics_perfect_and_gauge_free():
    gt = _cameras(CENTRES, [_rot([0, 1, 0], 10 * i) for i in range(5)])
    m = pose_metrics(gt, gt)
    assert m["RRA@5"] == m["RTA@5"] == m["AUC@30"] == 1.0 and m["num_pairs"] == 10
    # A global similarity of the world (another gauge, another scale) changes nothing.
    r, s, t = _rot([1, 1, 0], 33), 4.0, np.array([1.0, 2.0, 3.0])
    world_sim = []
    for e in gt:
        # x_w' = s r x_w + t  ->  E' = [R r^T | s t_c - R r^T t]
        rr = e[:, :3] @ r.T
        world_sim.append(np.concatenate([rr, (s * e[:, 3] - rr @ t)[:, None]], 1))
    m2 = pose_metrics(np.stack(world_sim), gt)
    assert m2["rotation_error_mean_deg"] < 1e-5 and m2["translation_error_mean_deg"] < 1e-5


def test_pose_metrics_known_rotation_perturbation():
    # The last camera turns by 40 degrees about the world z axis around its own centre. All centres lie in
    # the z = 0 plane, so every relative translation towards it also turns by exactly 40 degrees.
    gt = _cameras(CENTRES)
    rots = [np.eye(3)] * 4 + [_rot([0, 0, 1], 40)]
    pred = _cameras(CENTRES, rots)
    r_err, t_err = relative_pose_errors(pred, gt, translation_ambiguity=False)
    i, j = np.triu_indices(5, 1)
    np.testing.assert_allclose(r_err, np.where(j == 4, 40.0, 0.0), atol=1e-5)
    np.testing.assert_allclose(t_err, np.where(j == 4, 40.0, 0.0), atol=1e-5)
    m = pose_metrics(pred, gt)
    assert m["RRA@30"] == pytest.approx(6 / 10) and m["RTA@30"] == pytest.approx(6 / 10)
    assert m["AUC@30"] == pytest.approx(6 / 10)        # the 4 bad pairs never count, the 6 good always do
    assert m["rotation_error_mean_deg"] == pytest.approx(16.0, abs=1e-5)


def test_pose_metrics_known_translation_perturbation():
    # Three cameras, no rotation: GT centres (0,0,0), (1,0,0), (0,1,0); predicted camera 2 at (1,1,0).
    # Pair (0,2): direction (0,-1) vs (-1,-1): 45 deg; pair (1,2): (1,-1) vs (0,-1): 45 deg; pair (0,1): 0.
    gt = _cameras([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    pred = _cameras([[0, 0, 0], [1, 0, 0], [1, 1, 0]])
    r_err, t_err = relative_pose_errors(pred, gt)
    np.testing.assert_allclose(r_err, 0, atol=1e-6)
    np.testing.assert_allclose(t_err, [0, 45, 45], atol=1e-6)
    m = pose_metrics(pred, gt)
    assert m["RTA@30"] == pytest.approx(1 / 3) and m["RRA@30"] == 1.0
    assert m["AUC@30"] == pytest.approx(1 / 3)
    # Errors of 0.5, 10.5 and 29.5 degrees: fractions below k = 1..30 -> mean = (30 + 20 + 1) / 90.
    assert pose_auc(np.array([0.5, 10.5, 29.5]), np.zeros(3)) == pytest.approx(51 / 90)
    with pytest.raises(ValueError, match="must match"):
        pose_metrics(pred[:2], gt)
