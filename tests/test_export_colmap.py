"""COLMAP export (`--colmap`) read back by its real consumer, pycolmap: cameras, poses and points against
predictions.npz, and every point projecting onto the pixel it came from. Synthetic cameras and depth (no
model), so the check is exact; tests/test_pipeline.py runs the same export through the CLI."""
import numpy as np
import pytest
from PIL import Image

from httm_jax.pipeline import Reconstruction
from httm_jax.utils.geometry import unproject_depth_map_to_point_map
from httm_jax.utils.pose_enc import extri_intri_to_pose_encoding


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def synthetic_recon(s=3, h=28, w=42, seed=0) -> Reconstruction:
    """S cameras on an arc looking at a wavy wall 2-3 units away; depth, points and cameras consistent."""
    rng = np.random.default_rng(seed)
    ext = np.zeros((s, 3, 4), np.float32)
    for i in range(s):
        rot = _rot_y(0.15 * i) @ _rot_x(0.05 * i)
        ext[i, :, :3] = rot
        ext[i, :, 3] = [-0.3 * i, 0.05 * i, 0.1 * i]
    ext[0, :, :3], ext[0, :, 3] = np.eye(3), 0.0                      # frame 0 is the world frame
    fx = fy = 0.9 * w
    intr = np.array([[fx, 0, w / 2], [0, fy, h / 2], [0, 0, 1]], np.float32)[None].repeat(s, 0)
    intr[1:, 0, 0] *= 1.1                                               # frames need not share a camera
    v, u = np.mgrid[0:h, 0:w]
    depth = (2.5 + 0.3 * np.sin(u / 5.0)[None] + 0.2 * np.cos(v / 4.0)[None] + 0.05 * np.arange(s)[:, None, None])
    depth = depth[..., None].astype(np.float32)
    conf = rng.uniform(1.0, 5.0, (s, h, w)).astype(np.float32)
    images = np.stack([np.stack([u * 255 // w, v * 255 // h, np.full_like(u, 60 * (i + 1))], -1)
                       for i in range(s)]).astype(np.uint8)
    pts = np.asarray(unproject_depth_map_to_point_map(depth, ext, intr), np.float32)
    pose_enc = np.asarray(extri_intri_to_pose_encoding(ext[None], intr[None], (h, w)))[0].astype(np.float32)
    return Reconstruction(depth=depth, depth_conf=conf, world_points=pts + 0.01, world_points_conf=conf,
                          world_points_from_depth=pts, extrinsics=ext, intrinsics=intr, pose_enc=pose_enc,
                          images=images, frame_names=[f"view_{i}.jpg" for i in range(s)],
                          original_size_wh=np.asarray([[w, h]] * s), mode="crop")


def test_colmap_model_read_back_with_pycolmap(tmp_path):
    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap: the COLMAP model is checked with it")
    rec = synthetic_recon()
    out = tmp_path / "rec"
    info = rec.save(out, colmap=True, conf_threshold=40.0, max_points=None, preview=False)
    assert {"sparse/0/", "images/"} <= set(info["files"])
    pred = np.load(out / "predictions.npz")
    s, h, w = pred["depth"].shape[:3]
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(model.cameras) == len(model.images) == s

    for i in range(s):
        cam = model.cameras[i + 1]
        assert cam.model == pycolmap.CameraModelId.PINHOLE and (cam.width, cam.height) == (w, h)
        k = pred["intrinsics"][i]
        np.testing.assert_allclose(cam.params, [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5], rtol=1e-6)
        img = model.images[i + 1]
        assert img.camera_id == i + 1 and img.name == f"view_{i}.png"
        pose = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        np.testing.assert_allclose(pose.matrix(), pred["extrinsics"][i], atol=1e-6)
        # images/ holds the frames at the cameras' resolution
        with Image.open(out / "images" / img.name) as im:
            assert im.size == (w, h)
            np.testing.assert_array_equal(np.asarray(im), pred["images"][i])

    # Points: exactly the confident depth points (the mask of points.ply), coloured, one observation each.
    conf = pred["depth_conf"]
    keep = conf >= np.percentile(conf, 40.0)
    assert len(model.points3D) == int(keep.sum())
    xyz = np.stack([p.xyz for p in model.points3D.values()])
    rgb = np.stack([p.color for p in model.points3D.values()])
    order = np.lexsort(xyz.T[::-1])
    ref_xyz, ref_rgb = pred["world_points_from_depth"][keep], pred["images"][keep]
    ref_order = np.lexsort(ref_xyz.T[::-1].astype(np.float64))
    np.testing.assert_allclose(xyz[order], ref_xyz[ref_order], atol=1e-6)
    np.testing.assert_array_equal(rgb[order], ref_rgb[ref_order])

    # Each point projects, through its image's camera and pose, onto the pixel it came from; that pixel is its
    # recorded 2D observation (COLMAP pixel centres at +0.5).
    checked = 0
    for pid, p in list(model.points3D.items())[::7]:
        (el,) = p.track.elements
        img = model.images[el.image_id]
        cam = model.cameras[img.camera_id]
        pose = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        xy = np.asarray(cam.img_from_cam(pose * p.xyz)).reshape(-1)[:2]
        obs = img.points2D[el.point2D_idx]
        assert obs.point3D_id == pid
        np.testing.assert_allclose(xy, obs.xy, atol=2e-3)
        u, v = (np.asarray(obs.xy) - 0.5).round().astype(int)
        assert keep[el.image_id - 1, v, u]
        np.testing.assert_allclose(p.xyz, pred["world_points_from_depth"][el.image_id - 1, v, u], atol=1e-6)
        checked += 1
    assert checked > 50


def test_colmap_subsamples_to_max_points_and_names_repeated_stems(tmp_path):
    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap")
    rec = synthetic_recon()
    rec.frame_names = ["a/x.jpg", "b/x.jpg", "c/y.jpg"]
    rec.save(tmp_path / "r", colmap=True, conf_threshold=0.0, max_points=100, preview=False)
    model = pycolmap.Reconstruction(str(tmp_path / "r" / "sparse" / "0"))
    assert len(model.points3D) == 100
    assert sorted(im.name for im in model.images.values()) == ["00000_x.png", "00001_x.png", "00002_y.png"]
    assert sum(len(im.points2D) for im in model.images.values()) == 100
