"""Bundle adjustment (io.sfm) on a synthetic scene with known cameras: noisy initial poses and points are
refined by pycolmap toward the truth; track filtering, triangulation and query points; the tiny model end to
end through the CLI with --ba writes a model pycolmap reads."""
import numpy as np
import pytest

from httm_jax.io.colmap import SparseModel, camera_params
from httm_jax.io.sfm import (bundle_adjust, grid_query_points, keypoint_query_points, query_frame_indices,
                             tracks_model, triangulate)

pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap: the bundle adjuster")


def _rot(axis_angle):
    a = np.asarray(axis_angle, np.float64)
    th = np.linalg.norm(a)
    if th < 1e-12:
        return np.eye(3)
    k = a / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx


def scene(s=5, n=300, w=160, h=120, seed=0):
    """S cameras on an arc looking at N points in a box 3-5 units ahead: (extrinsics [S, 3, 4], K [S, 3, 3]
    (COLMAP pixel convention), points [N, 3], size)."""
    rng = np.random.default_rng(seed)
    ext = np.zeros((s, 3, 4))
    for i in range(s):
        r = _rot([0.02 * i, -0.12 * i, 0.01 * i])
        c = np.array([0.4 * i, 0.05 * i, 0.0])            # camera centre
        ext[i, :, :3], ext[i, :, 3] = r, -r @ c
    k = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])[None].repeat(s, 0)
    pts = np.stack([rng.uniform(-1.5, 2.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(3.0, 5.0, n)], -1)
    return ext, k, pts, (w, h)


def project(ext, k, pts):
    cam = np.einsum("sij,nj->nsi", ext[:, :, :3], pts) + ext[None, :, :, 3]
    return np.einsum("sij,nsj->nsi", k, cam / cam[..., 2:3])[..., :2], cam[..., 2]


def model_of(ext, k, pts, size, xy, seen):
    params, sz, cam = camera_params(k - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]), [size] * len(ext))
    n_idx, s_idx = np.nonzero(seen)
    return SparseModel("PINHOLE", params, sz, cam, ext, [f"{i}.png" for i in range(len(ext))], pts,
                       np.full((len(pts), 3), 128, np.uint8), n_idx, s_idx, xy[n_idx, s_idx])


def centres(ext):
    return -np.einsum("sji,sj->si", ext[:, :, :3], ext[:, :, 3])


def test_bundle_adjustment_lowers_error_and_moves_cameras_toward_the_truth():
    ext, k, pts, size = scene()
    rng = np.random.default_rng(1)
    xy, z = project(ext, k, pts)
    xy = xy + rng.normal(0, 0.3, xy.shape)                 # observation noise: 0.3 px
    seen = (z > 0) & np.all((xy >= 0) & (xy <= np.array(size)), -1)
    noisy = ext.copy()
    for i in range(2, len(ext)):                           # cameras 0 and 1 fix the gauge: left exact
        r = _rot(rng.normal(0, 0.02, 3)) @ ext[i, :, :3]
        c = centres(ext[i:i + 1])[0] + rng.normal(0, 0.1, 3)
        noisy[i, :, :3], noisy[i, :, 3] = r, -r @ c
    init = model_of(noisy, k, pts + rng.normal(0, 0.05, pts.shape), size, xy, seen)
    steps = []
    refined, stats = bundle_adjust(init, max_reproj_error=50.0, on_step=lambda *a: steps.append(a))
    assert stats["termination"] == "CONVERGENCE"
    seen_twice = init.select(np.ones(init.obs_point.size, bool), 2)      # points seen once are left out
    assert stats["mean_reprojection_error_before"] == pytest.approx(seen_twice.mean_error())
    assert stats["mean_reprojection_error_after"] < 0.5 and stats["mean_reprojection_error_before"] > 3
    assert stats["tracks_kept"] == seen_twice.num_points > 0.9 * len(pts)
    assert [s[1:] for s in steps] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    before = np.linalg.norm(centres(noisy) - centres(ext), axis=-1)[2:]
    after = np.linalg.norm(centres(refined.extrinsics) - centres(ext), axis=-1)[2:]
    assert np.all(after < 0.3 * before), (before, after)
    np.testing.assert_array_equal(refined.camera_params, init.camera_params)        # intrinsics held
    # with the focal lengths refined too, the error still falls (on this narrow scene focal length and depth
    # trade off, so the cameras are not compared)
    _, stats_f = bundle_adjust(init, max_reproj_error=50.0, refine_focal_length=True, max_iterations=30)
    assert stats_f["mean_reprojection_error_after"] < 0.5
    # a written model reads back in pycolmap with the same error
    from httm_jax.io.colmap import write_sparse_model
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        write_sparse_model(d, refined)
        rec = pycolmap.Reconstruction(d)
        stored = np.array([rec.points3D[i + 1].error for i in range(refined.num_points)])
        rec.update_point_3d_errors()                          # pycolmap's own reprojection of every track
        np.testing.assert_allclose([rec.points3D[i + 1].error for i in range(refined.num_points)], stored,
                                   rtol=1e-6)
        np.testing.assert_allclose(stored, refined.point_errors(), rtol=1e-9)


def test_bundle_adjustment_drops_outliers():
    ext, k, pts, size = scene(n=100)
    xy, _ = project(ext, k, pts)
    xy[:5, 2] += 40.0                                       # five observations 40 px off
    init = model_of(ext, k, pts, size, xy, np.ones(xy.shape[:2], bool))
    refined, stats = bundle_adjust(init, max_reproj_error=4.0)
    assert stats["observations"] <= init.obs_point.size - 5 and stats["mean_reprojection_error_after"] < 0.5


def test_triangulate_recovers_points():
    ext, k, pts, _ = scene(n=50)
    xy, _ = project(ext, k, pts)
    seen = np.ones(xy.shape[:2], bool)
    seen[:, 2:] = False                                     # two views suffice
    np.testing.assert_allclose(triangulate(ext, k, xy, seen), pts, atol=1e-6)
    seen[0, 1] = False
    assert np.isnan(triangulate(ext, k, xy, seen)[0]).all()


def test_query_points():
    valid = np.zeros((40, 60), bool)
    valid[5:35, 10:50] = True
    g = grid_query_points(valid, 100)
    assert 0 < len(g) <= 100 and valid[g[:, 1].astype(int), g[:, 0].astype(int)].all()
    img = np.zeros((40, 60, 3), np.uint8)
    img[10:20, 20:30] = 255                                  # a bright square: four corners
    kp = keypoint_query_points(img, valid, 8)
    corners = {(20, 10), (29, 10), (20, 19), (29, 19)}
    found = {(int(x), int(y)) for x, y in kp}
    assert all(min(abs(x - cx) + abs(y - cy) for x, y in found) <= 2 for cx, cy in corners), found
    assert query_frame_indices(10, 3) == [0, 4, 9] and query_frame_indices(2, 5) == [0, 1]
    with pytest.raises(ValueError, match="must be >= 1"):
        query_frame_indices(3, 0)


def test_tracks_model_filters_and_maps_to_the_original_resolution():
    from httm_jax.utils.preprocess import preprocess_transform, to_processed

    ext, k_orig, pts, (w0, h0) = scene(s=3, n=40, w=1036, h=784)
    t = np.stack([preprocess_transform((w0, h0), "crop", (392, 518))] * 3)
    xy_orig, _ = project(ext, k_orig, pts)                   # COLMAP pixels of the originals
    xy_proc = to_processed(xy_orig - 0.5, t[None])            # -> processed pixels (centres at integers)
    # processed intrinsics: the original ones mapped through the resize
    k = k_orig.copy()
    k[:, :2] *= 0.5
    k[:, 0, 2], k[:, 1, 2] = to_processed(np.stack([k_orig[:, 0, 2] - 0.5, k_orig[:, 1, 2] - 0.5], -1), t).T
    q = np.round(xy_proc[:, 0]).astype(int)                  # query pixels of frame 0
    depth_points = np.full((3, 392, 518, 3), np.nan)
    depth_points[0, q[:, 1], q[:, 0]] = pts
    vis = np.ones((3, len(pts)))
    vis[1, :10] = 0.0                                        # invisible in frame 1: still seen by 0 and 2
    vis[1:, 10:15] = 0.0                                      # seen by frame 0 only: dropped
    tracks = [{"frame": 0, "queries": q, "track": np.transpose(xy_proc, (1, 0, 2)), "vis": vis, "conf": None}]
    images = np.zeros((3, 392, 518, 3), np.uint8)
    model, stats = tracks_model(tracks, ext, k, t, depth_points, images, ["a", "b", "c"], max_reproj_error=2.0)
    assert stats["tracks_predicted"] == 40 and stats["tracks_kept"] == 35
    assert stats["observations"] == 35 * 3 - 10
    assert tuple(model.camera_size_wh[0]) == (1036, 784)
    np.testing.assert_allclose(model.camera_params[0], [150, 150, 518, 392], atol=1e-9)
    assert model.mean_error() < 2.0        # the query pixel is rounded: < 1 processed px = 2 original px


# ---------------------------------------------------------------- the tiny model end to end

def _frames(folder, n=3, size=(1036, 84)):
    from PIL import Image

    folder.mkdir()
    rng = np.random.default_rng(0)
    base = rng.integers(0, 256, (size[1] // 4, size[0] // 4 + 3 * n, 3), dtype=np.uint8)
    for i in range(n):                                          # a texture sliding left: something to track
        crop = base[:, 3 * i: 3 * i + size[0] // 4]
        Image.fromarray(crop).resize(size, Image.NEAREST).save(folder / f"f{i}.png")
    return folder


def _consistent_geometry(rec):
    """The tiny model's own cameras are degenerate (its pose encoding decodes to an infinite focal length), so
    the geometry is replaced by a consistent synthetic scene of the same shape; frames, preprocessing and the
    track head's input stay the model's."""
    import dataclasses

    from test_export_colmap import synthetic_recon

    geo = synthetic_recon(s=rec.num_frames, h=rec.image_size_hw[0], w=rec.image_size_hw[1])
    return dataclasses.replace(rec, **{k: getattr(geo, k) for k in ("depth", "depth_conf", "world_points",
                                                                   "world_points_conf", "world_points_from_depth",
                                                                   "extrinsics", "intrinsics", "pose_enc")})


LOOSE = dict(query_frames=2, query_points=48, vis_thresh=0.0, conf_thresh=0.0, max_reproj_error=1e4)


@pytest.mark.slow
def test_tiny_model_tracks_bundle_adjust_and_export(tmp_path, tiny_track_checkpoint):
    from httm_jax import load_pretrained
    from httm_jax import run as pipeline

    model, params = load_pretrained(str(tiny_track_checkpoint), dtype=None)
    rec = _consistent_geometry(pipeline.reconstruct([_frames(tmp_path / "frames")], model, params))
    cfg = pipeline.BundleAdjustConfig(**LOOSE)
    steps = []
    tracks = pipeline.predict_tracks(rec, model, params, cfg, on_step=lambda *a: steps.append(a))
    assert steps == [("tracks of frame 0", 1, 2), ("tracks of frame 2", 2, 2)]
    assert [t["frame"] for t in tracks] == [0, 2]
    for t in tracks:
        n = len(t["queries"])
        assert 0 < n <= 48 and t["track"].shape == (3, n, 2) and t["vis"].shape == t["conf"].shape == (3, n)
        # the query frame's track starts at its query pixels (the track head's first frame is the query frame)
        np.testing.assert_allclose(t["track"][t["frame"]], t["queries"], atol=1e-3)
    steps.clear()
    sparse, stats = pipeline.bundle_adjust(rec, None, None, cfg, tracks=tracks, on_step=lambda *a: steps.append(a))
    assert [s[1:] for s in steps] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    assert stats["tracks_predicted"] == sum(len(t["queries"]) for t in tracks)
    assert 0 < stats["tracks_kept"] <= stats["tracks_predicted"]
    assert np.isfinite(stats["mean_reprojection_error_after"])
    assert stats["mean_reprojection_error_after"] <= stats["mean_reprojection_error_before"]
    assert "px" in pipeline.describe_bundle_adjustment(stats)
    out = tmp_path / "out"
    info = rec.save(out, colmap=True, nerfstudio=True, sparse=sparse, preview=False)
    assert {"sparse/0/", "transforms.json"} <= set(info["files"])
    m = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(m.images) == 3 and len(m.points3D) == stats["tracks_kept"]
    assert {(c.width, c.height) for c in m.cameras.values()} == {(1036, 84)}
    assert min(len(p.track.elements) for p in m.points3D.values()) >= 2
    assert m.compute_mean_reprojection_error() == pytest.approx(
        np.mean(sparse.point_errors()), rel=1e-4)


def test_tiny_model_refusals(tmp_path, tiny_checkpoint, tiny_track_checkpoint):
    from httm_jax import load_pretrained
    from httm_jax import run as pipeline

    frames = _frames(tmp_path / "frames")
    model, params = load_pretrained(str(tiny_checkpoint), dtype=None)          # converted without the track head
    rec = _consistent_geometry(pipeline.reconstruct([frames], model, params))
    with pytest.raises(ValueError, match="needs the track head's weights"):
        pipeline.bundle_adjust(rec, model, params)
    # the tiny model's own cameras: an infinite focal length is refused by name, before any tracking
    model, params = load_pretrained(str(tiny_track_checkpoint), dtype=None)
    raw = pipeline.reconstruct([frames], model, params)
    with pytest.raises(ValueError, match="cannot start from the predicted cameras"):
        pipeline.bundle_adjust(raw, model, params)
    with pytest.raises(ValueError, match="query method 'sift' is unknown"):
        pipeline.BundleAdjustConfig(query_method="sift")


@pytest.mark.slow
def test_cli_ba_end_to_end(tmp_path, tiny_track_checkpoint, monkeypatch, capsys):
    """httm-vggt reconstruct --colmap --nerfstudio --ba on the tiny model (its geometry made consistent, see
    _consistent_geometry): the model pycolmap reads, the BA line, the statistics in cameras.json."""
    import json

    from httm_jax import cli
    from httm_jax.run import reconstruction

    real_decode = reconstruction.decode              # the name run.reconstruct calls
    monkeypatch.setattr(reconstruction, "decode", lambda *a, **k: _consistent_geometry(real_decode(*a, **k)))
    out = tmp_path / "out"
    frames = _frames(tmp_path / "frames")
    argv = ["reconstruct", str(frames), "--out", str(out), "--checkpoint", str(tiny_track_checkpoint),
            "--colmap", "--nerfstudio", "--ba", "--ba-query-frames", "2", "--ba-query-points", "48",
            "--ba-vis-thresh", "0", "--ba-conf-thresh", "0", "--ba-max-error", "10000", "--shared-camera",
            "--camera-model", "SIMPLE_PINHOLE", "--no-preview", "--merge", "none"]
    assert cli.main(argv) == 0, capsys.readouterr().err
    cap = capsys.readouterr()
    assert "bundle adjustment: mean reprojection error" in " ".join(cap.err.split())
    assert "bundle adjustment: mean reprojection error" in " ".join(cap.out.split())      # the summary
    m = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert len(m.cameras) == 1 and m.cameras[1].model == pycolmap.CameraModelId.SIMPLE_PINHOLE
    run = json.loads((out / "cameras.json").read_text())["run"]
    assert run["merge"] == "dense"                          # --merge none: the README's spelling of dense
    ba = run["bundle_adjustment"]
    assert ba["tracks_kept"] == len(m.points3D) > 0
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] == "SIMPLE_PINHOLE" and meta["w"] == 1036 and len(meta["frames"]) == 3


def test_cli_ba_usage_errors(tmp_path, capsys):
    from httm_jax import cli

    base = ["reconstruct", "--out", str(tmp_path / "o"), "--quiet"]
    assert cli.main(base + ["--ba"]) == 1
    assert "add --colmap and/or --nerfstudio" in " ".join(capsys.readouterr().err.split())
    assert cli.main(base + ["--shared-camera"]) == 1
    assert "add one of them" in " ".join(capsys.readouterr().err.split())
    assert cli.main(base + ["--colmap", "--ba", "--ba-query-points", "0"]) == 1
    assert "query_points=0 must be >= 1" in " ".join(capsys.readouterr().err.split())
    assert not (tmp_path / "o").exists()


def test_cli_ba_without_pycolmap_names_the_pip_line(tmp_path, monkeypatch, capsys):
    import sys

    from httm_jax import cli

    monkeypatch.setitem(sys.modules, "pycolmap", None)        # import pycolmap -> ImportError
    rc = cli.main(["reconstruct", "--out", str(tmp_path / "o"), "--quiet", "--colmap", "--ba"])
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 1 and "pip install 'httm-jax[colmap]'" in err and "--ba" in err, err
    assert not (tmp_path / "o").exists()


def test_cli_ba_with_a_checkpoint_without_the_track_head(tmp_path, tiny_checkpoint, capsys):
    from httm_jax import cli

    frames = _frames(tmp_path / "frames")
    rc = cli.main(["reconstruct", str(frames), "--out", str(tmp_path / "o"), "--checkpoint", str(tiny_checkpoint),
                   "--colmap", "--ba", "--quiet"])
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 1 and "needs the track head's weights" in err, err
    assert not (tmp_path / "o").exists()


def test_ba_names_the_unusable_value_and_checks_query_frames_first(tmp_path):
    """fy infinite, fx finite: the message quotes fy; more query frames than frames: refused before tracking."""
    import dataclasses

    from test_export_colmap import synthetic_recon

    from httm_jax import run as pipeline

    pytest.importorskip("pycolmap", reason="pip install pycolmap")
    rec = synthetic_recon(s=2)
    with pytest.raises(ValueError, match=r"--ba-query-frames 5 is more than the 2 frames: pass at most 2"):
        pipeline.bundle_adjust(rec, None, None, pipeline.BundleAdjustConfig(query_frames=5))
    intr = rec.intrinsics.copy()
    intr[1, 1, 1] = np.inf
    with pytest.raises(ValueError, match=r"view_1.jpg \(fy = inf\); run without --ba"):
        pipeline.bundle_adjust(dataclasses.replace(rec, intrinsics=intr), None, None, tracks=[])
