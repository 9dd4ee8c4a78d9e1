"""scene.glb (`--glb`) opened back with trimesh: the points of points.ply (coloured, turned to glTF's y-up
axes) and one frustum per camera, its apex at the camera centre."""
import numpy as np
import pytest

from httm_jax.io.glb import GLB_FROM_WORLD
from httm_jax.io.export import read_ply
from tests.io.test_export_colmap import synthetic_recon


def test_glb_points_and_frustums_read_back_with_trimesh(tmp_path):
    trimesh = pytest.importorskip("trimesh", reason="pip install 'httm-jax[glb]' (trimesh) for scene.glb")
    rec = synthetic_recon()
    out = tmp_path / "rec"
    info = rec.save(out, glb=True, preview=False)
    assert "scene.glb" in info["files"]
    assert (out / "scene.glb").read_bytes()[:4] == b"glTF"
    scene = trimesh.load(out / "scene.glb")
    ply_pts, ply_rgb = read_ply(out / "points.ply")
    cloud = scene.geometry["points"]
    assert isinstance(cloud, trimesh.PointCloud)
    np.testing.assert_allclose(cloud.vertices, ply_pts @ GLB_FROM_WORLD.T, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(cloud.colors)[:, :3], ply_rgb)
    pred = np.load(out / "predictions.npz")
    ext = pred["extrinsics"].astype(np.float64)
    centres = -np.einsum("sji,sj->si", ext[:, :, :3], ext[:, :, 3])
    for i, c in enumerate(centres):
        frustum = scene.geometry[f"camera_{i:03d}"]
        assert isinstance(frustum, trimesh.path.Path3D) and len(frustum.vertices) == 16      # 8 segments
        verts = np.asarray(frustum.vertices)
        assert np.min(np.linalg.norm(verts - c @ GLB_FROM_WORLD.T, axis=1)) < 1e-5   # the apex
        # the far corners lie in front of the camera (positive depth in its own axes)
        world = verts @ GLB_FROM_WORLD.T
        cam_z = (world @ ext[i, :, :3].T + ext[i, :, 3])[:, 2]
        assert np.sum(cam_z > 1e-6) >= 4


def test_missing_trimesh_is_one_line(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "trimesh", None)        # import trimesh -> ImportError
    from httm_jax.io import MissingExtraError

    with pytest.raises(MissingExtraError, match=r"pip install 'httm-jax\[glb\]'"):
        synthetic_recon().save(tmp_path / "r", glb=True, preview=False)
    assert not (tmp_path / "r").exists()
