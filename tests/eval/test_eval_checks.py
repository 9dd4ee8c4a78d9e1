"""`httm-vggt eval`: a frame dropped from the metrics for an unusable predicted camera is said (name and
count), and ground-truth extrinsics of all zeros are refused."""
import numpy as np
import pytest

from httm_jax.eval.evaluation import evaluate
from httm_jax.utils.predictions import ArrayInputError


def _pair(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(3, 14, 14, 3))
    ext = np.tile(np.eye(4)[:3], (3, 1, 1))
    ext[1, 0, 3], ext[2, 1, 3] = 1.0, 0.5
    np.savez(tmp_path / "gt.npz", world_points=gt, extrinsics=ext, frames=np.array(["a", "b", "c"]))
    return gt, ext


def test_a_frame_without_finite_depth_points_is_named(tmp_path):
    gt, ext = _pair(tmp_path)
    pred = gt.copy()
    depth_pts = gt.copy()
    depth_pts[1] = np.nan                               # frame b: its predicted camera was unusable
    np.savez(tmp_path / "p.npz", frames=np.array(["a.png", "b.png", "c.png"]), extrinsics=ext, world_points=pred,
             world_points_from_depth=depth_pts)
    with pytest.warns(UserWarning, match=r"1 of 3 frames are left out of the reconstruction metrics: no finite "
                                         r"predicted point at their valid pixels \(b\.png\) \(depth \+ cameras"):
        m = evaluate(tmp_path / "p.npz", tmp_path / "gt.npz", align="none")
    assert m["num_frames"] == 3 and m["num_points"] == 2 * 14 * 14


def test_all_zero_gt_extrinsics_are_refused(tmp_path):
    gt, ext = _pair(tmp_path)
    np.savez(tmp_path / "p.npz", frames=np.array(["a.png", "b.png", "c.png"]), extrinsics=ext, world_points=gt)
    zero = ext.copy()
    zero[2] = 0.0
    np.savez(tmp_path / "gt0.npz", world_points=gt, extrinsics=zero, frames=np.array(["a", "b", "c"]))
    with pytest.raises(ArrayInputError, match=r"`extrinsics` of frame\(s\) \[2\] are all zeros"):
        evaluate(tmp_path / "p.npz", tmp_path / "gt0.npz", align="none")


def test_all_zero_gt_pose_file_is_refused(tmp_path):
    from PIL import Image

    gt = tmp_path / "gt"
    (gt / "depth").mkdir(parents=True)
    (gt / "pose").mkdir()
    (gt / "intrinsics.txt").write_text("100 0 7\n0 100 7\n0 0 1\n")
    for i, n in enumerate(["a", "b"]):
        Image.fromarray(np.full((14, 14), 2000, np.uint16)).save(gt / "depth" / f"{n}.png")
        np.savetxt(gt / "pose" / f"{n}.txt", np.eye(4) if i == 0 else np.zeros((4, 4)))
    ext = np.tile(np.eye(4)[:3], (2, 1, 1))
    np.savez(tmp_path / "p.npz", frames=np.array(["a.png", "b.png"]), extrinsics=ext,
             world_points=np.ones((2, 14, 14, 3)))
    with pytest.raises(ValueError, match=r"ground-truth poses of frames \['b'\] are all zeros"):
        evaluate(tmp_path / "p.npz", gt, align="none")
