"""COLMAP export (`--colmap`) read back by its real consumer, pycolmap: cameras, poses and points against
predictions.npz, and every point projecting onto the pixel it came from. Synthetic cameras and depth (no
model), so the check is exact; tests/run/test_pipeline.py runs the same export through the CLI."""
import pathlib

import numpy as np
import pytest
from PIL import Image

from httm_jax.run import Reconstruction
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


# ---------------------------------------------------------------- at the original resolution

def scene_from_files(tmp_path, sizes, mode="crop", suffixes=None, seed=0):
    """Original image files of the given (w, h) sizes, preprocessed for real (pipeline.load_frames), with
    synthetic cameras and depth on the processed frames: a Reconstruction whose every field is consistent."""
    from httm_jax.run import load_frames

    rng = np.random.default_rng(seed)
    src = tmp_path / "src"
    src.mkdir()
    suffixes = suffixes or [".png"] * len(sizes)
    for i, ((w0, h0), suf) in enumerate(zip(sizes, suffixes)):
        Image.fromarray(rng.integers(0, 256, (h0, w0, 3), dtype=np.uint8)).save(src / f"im{i}{suf}")
    frames = load_frames([src], mode=mode)
    s, h, w = frames.images.shape[:3]
    rec = synthetic_recon(s=s, h=h, w=w, seed=seed)
    return Reconstruction(**{k: getattr(rec, k) for k in Reconstruction.ARRAYS if k != "images"},
                          images=np.round(frames.images * 255).astype(np.uint8), frame_names=frames.names,
                          original_size_wh=frames.original_size_wh, mode=mode, preprocess=frames.transforms,
                          sources=frames.paths)


def _pose(img):
    return img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world


def test_colmap_at_the_original_resolution(tmp_path):
    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap")
    from httm_jax.utils.preprocess import intrinsics_to_original, to_original

    rec = scene_from_files(tmp_path, [(1036, 84), (1036, 84), (1100, 90)], suffixes=[".jpg", ".png", ".png"])
    assert rec.preprocess[0].tolist() == [1036, 84, 518, 42, 0, 0]
    out = tmp_path / "rec"
    rec.save(out, colmap=True, conf_threshold=0.0, max_points=1500, preview=False)
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    k0 = intrinsics_to_original(rec.intrinsics, rec.preprocess)
    for i in range(rec.num_frames):
        img = model.images[i + 1]
        cam = model.cameras[img.camera_id]
        w0, h0 = rec.preprocess[i, :2]
        assert (cam.width, cam.height) == (w0, h0) and cam.model == pycolmap.CameraModelId.PINHOLE
        np.testing.assert_allclose(cam.params, [k0[i, 0, 0], k0[i, 1, 1], k0[i, 0, 2] + 0.5, k0[i, 1, 2] + 0.5])
        # images/: the input files themselves (the JPEG copied byte for byte, not re-encoded)
        assert img.name == f"im{i}{'.jpg' if i == 0 else '.png'}"
        assert (out / "images" / img.name).read_bytes() == pathlib.Path(rec.sources[i]).read_bytes()
    # every point projects onto its observation, which is its processed pixel mapped to the original
    pred = np.load(out / "predictions.npz")
    assert pred["preprocess"].tolist() == rec.preprocess.tolist()
    checked = 0
    for pid, p in list(model.points3D.items())[::11]:
        (el,) = p.track.elements
        img = model.images[el.image_id]
        xy = np.asarray(model.cameras[img.camera_id].img_from_cam(_pose(img) * p.xyz)).reshape(-1)[:2]
        obs = np.asarray(img.points2D[el.point2D_idx].xy)
        np.testing.assert_allclose(xy, obs, atol=1e-4)
        f = el.image_id - 1
        proc = rec.world_points_from_depth[f]
        hit = np.argwhere(np.all(np.abs(proc - np.asarray(p.xyz, np.float32)) < 1e-6, -1))
        assert len(hit) >= 1
        v, u = hit[0]
        np.testing.assert_allclose(obs, to_original([u, v], rec.preprocess[f]) + 0.5, atol=1e-6)
        checked += 1
    assert checked > 50


def test_colmap_shared_simple_pinhole_camera(tmp_path):
    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap")

    rec = scene_from_files(tmp_path, [(1036, 84)] * 3)
    out = tmp_path / "rec"
    rec.save(out, colmap=True, camera_model="SIMPLE_PINHOLE", shared_camera=True, max_points=500, preview=False)
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(model.cameras) == 1 and {im.camera_id for im in model.images.values()} == {1}
    cam = model.cameras[1]
    k0 = rec.original_intrinsics()
    assert cam.model == pycolmap.CameraModelId.SIMPLE_PINHOLE and (cam.width, cam.height) == (1036, 84)
    np.testing.assert_allclose(cam.params, [((k0[:, 0, 0] + k0[:, 1, 1]) / 2).mean(), k0[:, 0, 2].mean() + 0.5,
                                            k0[:, 1, 2].mean() + 0.5])
    # the stored errors are the true reprojection errors through the shared camera (not 0)
    stored = np.array([p.error for p in model.points3D.values()])
    model.update_point_3d_errors()
    np.testing.assert_allclose([p.error for p in model.points3D.values()], stored, rtol=1e-5, atol=1e-5)
    assert stored.max() > 0


def test_colmap_refusals_before_anything_is_written(tmp_path):
    rec = scene_from_files(tmp_path, [(1036, 84), (1100, 90)])
    with pytest.raises(ValueError, match="--shared-camera needs frames of one size"):
        rec.save(tmp_path / "a", colmap=True, shared_camera=True, preview=False)
    with pytest.raises(ValueError, match="camera model 'OPENCV' is unknown"):
        rec.save(tmp_path / "a", colmap=True, camera_model="OPENCV", preview=False)
    rec.sources = None                                    # e.g. a reconstruction loaded without its inputs
    with pytest.raises(ValueError, match="original 1036x84 image is needed"):
        rec.save(tmp_path / "a", nerfstudio=True, preview=False)
    assert not (tmp_path / "a").exists()


def test_depth_and_points_at_the_original_resolution(tmp_path):
    """at_original_resolution: each original pixel's point reprojects onto it through the original camera; at
    the original pixel under a processed pixel centre the depth is that pixel's; cropped rows are invalid."""
    from httm_jax.utils.preprocess import to_original

    rec = scene_from_files(tmp_path, [(300, 700), (300, 700)])         # crop: 518 x 1204 -> 518 x 518
    t = rec.preprocess[1]
    assert t.tolist()[:4] == [300, 700, 518, 1204] and t[5] == -343
    o = rec.at_original_resolution(1)
    h0, w0 = o["depth"].shape
    assert (w0, h0) == (300, 700) and o["world_points"].shape == (700, 300, 3)
    rows = np.nonzero(o["valid"].any(1))[0]
    assert rows[0] > 100 and rows[-1] < 600 and o["valid"][rows].all()          # the cropped top and bottom
    assert np.isnan(o["depth"][0]).all()
    v, u = np.mgrid[rows[0]:rows[-1]:37, 0:w0:23]
    cam = (o["world_points"][v, u].astype(np.float64) @ o["extrinsics"][:, :3].T) + o["extrinsics"][:, 3]
    k = o["intrinsics"]
    np.testing.assert_allclose(cam[..., 0] / cam[..., 2] * k[0, 0] + k[0, 2], u, atol=1e-3)
    np.testing.assert_allclose(cam[..., 1] / cam[..., 2] * k[1, 1] + k[1, 2], v, atol=1e-3)
    np.testing.assert_allclose(cam[..., 2], o["depth"][v, u], rtol=1e-5)
    # the depth at an original pixel is the bilinear blend of the four processed pixels around where it lands
    from httm_jax.utils.preprocess import to_processed

    for x, y in ((10, 300), (150, 351), (298, 450)):
        pu, pv = to_processed([x, y], t)
        u0, v0 = int(np.floor(pu)), int(np.floor(pv))
        a, b = pu - u0, pv - v0
        d = rec.depth[1, :, :, 0].astype(np.float64)
        want = ((1 - b) * ((1 - a) * d[v0, u0] + a * d[v0, u0 + 1])
                + b * ((1 - a) * d[v0 + 1, u0] + a * d[v0 + 1, u0 + 1]))
        assert o["depth"][y, x] == pytest.approx(want, rel=1e-6)
        np.testing.assert_allclose(to_original([pu, pv], t), [x, y], atol=1e-9)
    with pytest.raises(IndexError, match="out of range"):
        rec.at_original_resolution(2)


def test_decoded_frames_go_to_images_at_their_original_size(tmp_path):
    """A video's frames (decoded, no file): images/ gets them as PNG at their original size."""
    rec = scene_from_files(tmp_path, [(1036, 84)] * 2)
    rng = np.random.default_rng(5)
    originals = [Image.fromarray(rng.integers(0, 256, (84, 1036, 3), dtype=np.uint8)) for _ in range(2)]
    rec.sources, rec.originals = None, originals
    rec.save(tmp_path / "r", nerfstudio=True, max_points=100, preview=False)
    for i, name in enumerate(["im0.png", "im1.png"]):
        with Image.open(tmp_path / "r" / "images" / name) as im:
            np.testing.assert_array_equal(np.asarray(im), np.asarray(originals[i]))
