"""nerfstudio transforms.json (`--nerfstudio`): the documented format (nerfstudio's "data conventions" page:
camera_model, fl_x / fl_y / cx / cy / w / h shared or per frame, frames[].file_path, transform_matrix
camera-to-world in OpenGL camera axes, ply_file_path), and a known point projecting to the same pixel through
transforms.json (nerfstudio's camera model) as through the COLMAP model pycolmap reads."""
import json

import numpy as np
import pytest

from test_export_colmap import scene_from_files

from httm_jax.io.export import read_ply


def _project_nerfstudio(c2w_gl, fx, fy, cx, cy, x):
    """nerfstudio's pinhole: camera rays (u - cx) / fx, -(v - cy) / fy, -1 in OpenGL axes (y up, z back)."""
    w2c = np.linalg.inv(np.asarray(c2w_gl))
    p = w2c[:3, :3] @ x + w2c[:3, 3]
    return np.array([cx + fx * p[0] / -p[2], cy - fy * p[1] / -p[2]]), -p[2]


@pytest.mark.parametrize("shared", [False, True])
def test_transforms_json_format_and_projection(tmp_path, shared):
    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap")
    sizes = [(1036, 84)] * 3
    rec = scene_from_files(tmp_path, sizes)
    out = tmp_path / "rec"
    info = rec.save(out, colmap=True, nerfstudio=True, shared_camera=shared, max_points=400, preview=False)
    assert {"transforms.json", "sparse_pc.ply", "images/", "sparse/0/"} <= set(info["files"])
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] == "PINHOLE" and meta["ply_file_path"] == "sparse_pc.ply"
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h")
    assert all(k in meta for k in keys) == shared
    assert len(meta["frames"]) == rec.num_frames
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    pts, cols = read_ply(out / meta["ply_file_path"])
    assert pts.shape == (len(model.points3D), 3) and cols is not None
    x = np.array([0.2, -0.1, 2.6])                               # a known point in front of every camera
    for i, fr in enumerate(meta["frames"]):
        intr = meta if shared else fr
        assert all(k in fr for k in keys) != shared
        assert (out / fr["file_path"]).is_file() and fr["file_path"].startswith("images/")
        assert (intr["w"], intr["h"]) == sizes[i]
        c2w = np.asarray(fr["transform_matrix"])
        assert c2w.shape == (4, 4) and np.allclose(c2w[3], [0, 0, 0, 1])
        np.testing.assert_allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-6)         # float32 predictions
        img = model.find_image_with_name(fr["file_path"].split("/", 1)[1])
        cam = model.cameras[img.camera_id]
        pose = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        want = np.asarray(cam.img_from_cam(pose * x)).reshape(-1)[:2]
        got, depth = _project_nerfstudio(c2w, intr["fl_x"], intr["fl_y"], intr["cx"], intr["cy"], x)
        assert depth > 0
        np.testing.assert_allclose(got, want, atol=1e-4)
        # the camera centre is the OpenCV camera's; its viewing direction is -z of the OpenGL frame
        ext = rec.extrinsics[i].astype(np.float64)
        np.testing.assert_allclose(c2w[:3, 3], -ext[:, :3].T @ ext[:, 3], atol=1e-6)
        np.testing.assert_allclose(-c2w[:3, 2], ext[2, :3], atol=1e-6)


def test_nerfstudio_alone_writes_images_but_no_colmap_model(tmp_path):
    rec = scene_from_files(tmp_path, [(1036, 84)] * 2)
    info = rec.save(tmp_path / "r", nerfstudio=True, camera_model="SIMPLE_PINHOLE", max_points=100, preview=False)
    assert "sparse/0/" not in info["files"] and not (tmp_path / "r" / "sparse").exists()
    meta = json.loads((tmp_path / "r" / "transforms.json").read_text())
    assert meta["camera_model"] == "SIMPLE_PINHOLE"
    assert all(fr["fl_x"] == fr["fl_y"] for fr in meta["frames"])
    assert sorted(p.name for p in (tmp_path / "r" / "images").iterdir()) == ["im0.png", "im1.png"]


@pytest.mark.parametrize("shared", [False, True])
def test_unusable_camera_left_out_of_every_export(tmp_path, shared):
    """A frame whose predicted fy is inf: no inf in cameras.bin, no null in transforms.json, its image out of
    both, and a warning for each format naming the frame and the value."""
    import dataclasses

    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap")
    rec = scene_from_files(tmp_path, [(1036, 84)] * 3)
    intr = rec.intrinsics.copy()
    intr[1, 1, 1] = np.inf
    rec = dataclasses.replace(rec, intrinsics=intr)
    out = tmp_path / "rec"
    info = rec.save(out, colmap=True, nerfstudio=True, shared_camera=shared, max_points=400, preview=False)
    text = (out / "transforms.json").read_text()
    assert "null" not in text and "Infinity" not in text
    meta = json.loads(text)
    assert [fr["file_path"] for fr in meta["frames"]] == ["images/im0.png", "images/im2.png"]
    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert sorted(im.name for im in model.images.values()) == ["im0.png", "im2.png"]
    for cam in model.cameras.values():
        assert np.all(np.isfinite(cam.params)), cam.params
    assert sorted(p.name for p in (out / "images").iterdir()) == ["im0.png", "im2.png"]
    colmap = [w for w in info["warnings"] if "COLMAP model" in w]
    nerf = [w for w in info["warnings"] if "transforms.json" in w]
    assert len(colmap) == len(nerf) == 1, info["warnings"]
    assert "im1.png (fy = inf)" in colmap[0] and "im1.png (fy = inf)" in nerf[0]


def test_every_camera_unusable_refuses_the_export(tmp_path):
    import dataclasses

    rec = scene_from_files(tmp_path, [(1036, 84)] * 2)
    intr = rec.intrinsics.copy()
    intr[:, 0, 0] = np.nan
    rec = dataclasses.replace(rec, intrinsics=intr)
    with pytest.raises(ValueError, match=r"every predicted camera is unusable \(im0.png \(fx = nan\)"):
        rec.save(tmp_path / "r", nerfstudio=True, max_points=100, preview=False)
    assert not (tmp_path / "r").exists()
