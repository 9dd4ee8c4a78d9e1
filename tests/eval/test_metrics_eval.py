"""`evaluate` on synthetic ground truth written in the documented layouts, with known answers.

A synthetic room (a slanted plane with bumps) is seen by 3 cameras; GT depth is written as 16-bit PNG in
millimetres and the prediction is made from the same quantised depth, so a perfect prediction scores 0 up
to float round-off (1e-6 m).
"""
import math

import numpy as np
import pytest
from PIL import Image

from httm_jax.eval.evaluation import evaluate, load_ground_truth, match_frames
from httm_jax.utils.metrics import apply_sim3

H, W = 350, 518          # crop-mode size of a 518x350 image (no resize) ...
H2, W2 = 700, 1036       # ... and of a 1036x700 one (resized by 1/2)


def _rot_y(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _scene(h, w, f):
    """3 cameras (camera-to-world), intrinsics, and mm-quantised depth maps [3, h, w]."""
    c2w = []
    for i in range(3):
        m = np.eye(4)
        m[:3, :3] = _rot_y(8 * i)
        m[:3, 3] = [0.3 * i, 0.05 * i, 0.0]
        c2w.append(m)
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    depth = np.stack([2.0 + 0.4 * np.sin(u / 40.0 + i) * np.cos(v / 30.0) + 0.001 * u for i in range(3)])
    depth = np.round(depth * 1000) / 1000
    return np.stack(c2w), k, depth


def _unproject(depth, k, c2w):
    h, w = depth.shape
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    cam = np.stack([(u - k[0, 2]) * depth / k[0, 0], (v - k[1, 2]) * depth / k[1, 1], depth], -1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def _write_gt(root, c2w, k, depth, names, layout="generic", opengl=False):
    root.mkdir()
    (root / "intrinsics.txt").write_text("\n".join(" ".join(f"{x:.10g}" for x in r) for r in k))
    poses = c2w @ np.diag([1.0, -1, -1, 1]) if opengl else c2w
    if layout == "generic":
        (root / "depth").mkdir()
        (root / "pose").mkdir()
    for i, n in enumerate(names):
        png = Image.fromarray(np.round(depth[i] * 1000).astype(np.uint16))
        if layout == "generic":
            png.save(root / "depth" / f"{n}.png")
            np.savetxt(root / "pose" / f"{n}.txt", poses[i])
        elif layout == "7scenes":
            png.save(root / f"{n}.depth.png")
            np.savetxt(root / f"{n}.pose.txt", poses[i])
        elif layout == "nrgbd":
            (root / "depth").mkdir(exist_ok=True)
            png.save(root / "depth" / f"{n}.png")
    if layout == "nrgbd":
        np.savetxt(root / "poses.txt", poses.reshape(-1, 4))


def _write_pred(path, frames, ext_c2w, pts, orig_wh, conf=None):
    ext = np.linalg.inv(ext_c2w)[:, :3]
    conf = np.ones(pts.shape[:3], np.float32) if conf is None else conf
    np.savez(path, frames=np.array(frames), extrinsics=ext.astype(np.float32),
             world_points=pts.astype(np.float32), world_points_from_depth=pts.astype(np.float32),
             depth_conf=conf, world_points_conf=conf,
             original_size_wh=np.array([orig_wh] * len(frames)), mode=np.array("crop"))


def test_perfect_and_similarity_transformed_prediction(tmp_path):
    c2w, k, depth = _scene(H, W, 400.0)
    names = ["000010", "000020", "000030"]
    _write_gt(tmp_path / "gt", c2w, k, depth, names)
    pts = np.stack([_unproject(depth[i], k, c2w[i]) for i in range(3)])
    frames = [f"{n}.jpg" for n in names]
    _write_pred(tmp_path / "perfect.npz", frames, c2w, pts, (W, H))
    m = evaluate(tmp_path / "perfect.npz", tmp_path / "gt")
    assert m["num_frames"] == 3 and m["num_points"] == 200_000     # 3 * 350 * 518 pixels, subsampled
    assert m["chamfer"] < 1e-6 and abs(m["alignment_scale"] - 1) < 1e-9
    assert m["RRA@5"] == m["RTA@5"] == m["AUC@30"] == 1.0
    # Same scene in another frame and scale (the prediction's gauge): identical scores.
    s, r, t = 0.37, _rot_y(50), np.array([1.0, -2.0, 3.0])
    sim = np.eye(4)
    sim[:3, :3], sim[:3, 3] = s * r, t
    c2w_sim = sim @ c2w
    c2w_sim[:, :3, :3] /= s       # keep the rotation part orthonormal: the camera centres move by the Sim(3)
    _write_pred(tmp_path / "sim.npz", frames, c2w_sim, apply_sim3(pts, s, r, t), (W, H))
    m = evaluate(tmp_path / "sim.npz", tmp_path / "gt", max_points=20_000)
    assert m["chamfer"] < 1e-6 and abs(m["alignment_scale"] - 1 / s) < 1e-6
    assert m["rotation_error_mean_deg"] < 1e-4 and m["translation_error_mean_deg"] < 1e-3
    # Without alignment the gauge shows.
    assert evaluate(tmp_path / "sim.npz", tmp_path / "gt", align="none", max_points=5_000)["chamfer"] > 0.5


def test_known_perturbations(tmp_path):
    c2w, k, depth = _scene(H, W, 400.0)
    names = ["frame-000000", "frame-000001", "frame-000002"]
    _write_gt(tmp_path / "gt", c2w, k, depth, names, layout="7scenes")
    pts = np.stack([_unproject(depth[i], k, c2w[i]) for i in range(3)])
    # A checkerboard +-1 mm offset along the world y axis (a uniform shift would be a translation). The GT
    # points are ~5 mm apart (f = 400 px at 2 m), so each shifted point's nearest GT point is its own pixel's:
    # accuracy = completeness = 1 mm exactly.
    d = 0.001
    sign = np.where(np.arange(W)[None, :] % 2 == 0, 1.0, -1.0)
    pert = pts.copy()
    pert[..., 1] += d * sign
    frames = [f"{n}.color.png" for n in names]
    # Last camera turned by 20 degrees about its own y axis: 2 of 3 pairs off by 20 deg in rotation.
    c2w_p = c2w.copy()
    c2w_p[2, :3, :3] = c2w[2, :3, :3] @ _rot_y(20)
    _write_pred(tmp_path / "pert.npz", frames, c2w_p, pert, (W, H))
    m = evaluate(tmp_path / "pert.npz", tmp_path / "gt", align="none", max_points=None)
    for key in ("accuracy", "accuracy_median", "completeness", "completeness_median"):
        assert abs(m[key] - d) < 1e-6, key      # float32 storage of ~2 m coordinates: ~2e-7 m
    assert m["RRA@15"] == pytest.approx(1 / 3) and m["RRA@30"] == 1.0
    assert m["rotation_error_mean_deg"] == pytest.approx(40 / 3, abs=1e-3)


def test_resampled_ground_truth(tmp_path):
    # GT depth at 1036x700; the prediction is at 518x350 (crop mode halves it): predicted pixel (u, v)
    # samples GT pixel (2u, 2v), and a prediction made from exactly those depths scores 0.
    c2w, k, depth = _scene(H2, W2, 800.0)
    names = ["img0", "img1", "img2"]
    _write_gt(tmp_path / "gt", c2w, k, depth, [f"depth{i}" for i in range(3)], layout="nrgbd", opengl=True)
    k_half = k.copy()
    k_half[:2] /= 2
    pts = np.stack([_unproject(depth[i][::2, ::2], k_half, c2w[i]) for i in range(3)])
    _write_pred(tmp_path / "p.npz", [f"{n}.png" for n in names], c2w, pts, (W2, H2))
    m = evaluate(tmp_path / "p.npz", tmp_path / "gt", pose_convention="opengl")
    assert m["chamfer"] < 1e-6 and m["AUC@30"] == 1.0
    # Reading OpenGL poses as OpenCV flips the cameras: the poses and the geometry no longer fit.
    assert evaluate(tmp_path / "p.npz", tmp_path / "gt")["chamfer"] > 1e-2


def test_confidence_filter_and_npz_ground_truth(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(2, 14, 14, 3))
    ext = np.tile(np.eye(4)[:3], (2, 1, 1))
    ext[1, 0, 3] = 1.0
    np.savez(tmp_path / "gt.npz", world_points=gt, extrinsics=ext, frames=np.array(["a", "b"]))
    pred = gt.copy()
    conf = np.ones((2, 14, 14), np.float32) * 10
    pred[0, :7] += 1.0                      # bad pixels with low confidence
    conf[0, :7] = 1.0
    np.savez(tmp_path / "p.npz", frames=np.array(["a.png", "b.png"]), extrinsics=ext, world_points=pred,
             world_points_from_depth=pred, depth_conf=conf, world_points_conf=conf)
    assert evaluate(tmp_path / "p.npz", tmp_path / "gt.npz", align="none")["chamfer"] > 0.1
    m = evaluate(tmp_path / "p.npz", tmp_path / "gt.npz", align="none", conf_threshold=25)
    assert m["chamfer"] < 1e-12 and m["num_points"] == 2 * 14 * 14 - 7 * 14


def test_matching_and_errors(tmp_path):
    assert match_frames(["frame-000020.color.png", "frame-000000.color.png"],
                        ["frame-000000", "frame-000010", "frame-000020"]) == [2, 0]
    assert match_frames(["img3.png", "img1.png"], ["depth1", "depth2", "depth3"]) == [2, 0]
    with pytest.warns(UserWarning, match="in order"):
        assert match_frames(["x.png", "y.png"], ["a", "b"]) == [0, 1]
    with pytest.raises(ValueError, match="cannot pair"):
        match_frames(["x.png"], ["a", "b"])
    c2w, k, depth = _scene(28, 28, 20.0)
    _write_gt(tmp_path / "gt", c2w, k, depth, ["0", "1", "2"])
    (tmp_path / "gt" / "intrinsics.txt").unlink()
    with pytest.raises(ValueError, match="intrinsics.txt"):
        load_ground_truth(tmp_path / "gt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no depth maps"):
        load_ground_truth(tmp_path / "empty")
    with pytest.raises(ValueError, match="no predictions"):
        evaluate(tmp_path / "empty", tmp_path / "gt")
    (tmp_path / "gt" / "intrinsics.txt").write_text("1 2 3")
    with pytest.raises(ValueError, match="3x3"):
        load_ground_truth(tmp_path / "gt")
