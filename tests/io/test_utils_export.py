"""Export: PLY round trip, camera JSON, preview, atomic output folder (nothing half-written)."""
import json
import math

import numpy as np
import pytest
from PIL import Image

from httm_jax.safety import MARKER, write_marker
from httm_jax.io.export import (OutputExistsError, atomic_output_dir, cameras_dict, colored_points,
                                   confidence_mask, read_ply, write_ply, write_reconstruction)


def _synthetic(s=3, h=14, w=28):
    rng = np.random.default_rng(0)
    ext = np.zeros((s, 3, 4), np.float32)
    ext[:, :, :3] = np.eye(3)
    ext[:, 0, 3] = -np.arange(s)                # centres at x = 0, 1, 2
    intr = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]], np.float32)[None].repeat(s, 0)
    depth = rng.uniform(1, 2, (s, h, w, 1)).astype(np.float32)
    conf = np.tile(np.arange(h * w, dtype=np.float32).reshape(h, w) + 1.0, (s, 1, 1))
    return {
        "depth": depth, "depth_conf": conf,
        "world_points": rng.normal(size=(s, h, w, 3)).astype(np.float32), "world_points_conf": conf,
        "extrinsics": ext, "intrinsics": intr,
        "pose_enc": np.zeros((s, 9), np.float32),
        "images": rng.uniform(0, 1, (s, h, w, 3)).astype(np.float32),
    }


def test_ply_round_trip(tmp_path):
    pts = np.random.default_rng(1).normal(size=(50, 3)).astype(np.float32)
    cols = np.random.default_rng(2).integers(0, 256, (50, 3)).astype(np.uint8)
    write_ply(tmp_path / "a.ply", pts, cols)
    p2, c2 = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(p2, pts)
    np.testing.assert_array_equal(c2, cols)
    write_ply(tmp_path / "b.ply", pts)
    p3, c3 = read_ply(tmp_path / "b.ply")
    assert c3 is None and np.array_equal(p3, pts)
    head = (tmp_path / "a.ply").read_bytes()[:200]
    assert b"element vertex 50" in head and b"property uchar red" in head


def test_confidence_mask_and_points():
    conf = np.arange(100, dtype=np.float32).reshape(1, 10, 10) + 1.0   # VGGT confidences are >= 1
    assert confidence_mask(conf, 0).all()
    assert confidence_mask(conf, 50).sum() == 50        # percentile 50.5: the values 51..100
    with pytest.raises(ValueError, match="percentile"):
        confidence_mask(conf, 100)
    pts = np.zeros((1, 10, 10, 3), np.float32)
    pts[0, 0, 0] = np.nan
    img = np.ones((1, 10, 10, 3), np.float32)
    p, c = colored_points(pts, img, np.ones((1, 10, 10), bool))
    assert p.shape == (99, 3) and c.dtype == np.uint8 and (c == 255).all()
    p, _ = colored_points(pts, img, np.ones((1, 10, 10), bool), max_points=10)
    assert p.shape == (10, 3)


def test_cameras_dict():
    r = _synthetic()
    cams = cameras_dict(r["extrinsics"], r["intrinsics"], (14, 28), ["a", "b", "c"], r["pose_enc"])
    json.dumps(cams)
    assert cams["num_frames"] == 3 and cams["frames"][2]["center"] == [2.0, 0.0, 0.0]
    assert math.isclose(cams["frames"][0]["fov_deg"]["w"], math.degrees(2 * math.atan(14 / 20)))
    assert "camera-from-world" in cams["convention"]


def test_atomic_dir_failure_leaves_nothing(tmp_path):
    out = tmp_path / "out"
    with pytest.raises(RuntimeError):
        with atomic_output_dir(out) as tmp:
            (tmp / "half.npz").write_bytes(b"partial")
            raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    # A folder of other files is never replaced, not even with force.
    out.mkdir()
    (out / "old.txt").write_text("keep me")
    for force in (False, True):
        with pytest.raises(OutputExistsError, match="not one we wrote"):
            with atomic_output_dir(out, force=force):
                pass
    # One of our reconstructions is refused without force and kept intact when a forced write fails.
    write_marker(out, "reconstruction", entries=["old.txt"])
    with pytest.raises(OutputExistsError, match="--force"):
        with atomic_output_dir(out):
            pass
    with pytest.raises(RuntimeError):
        with atomic_output_dir(out, force=True) as tmp:
            raise RuntimeError("boom")
    assert (out / "old.txt").read_text() == "keep me" and len(list(tmp_path.iterdir())) == 1
    with atomic_output_dir(out, force=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "new.txt"] and len(list(tmp_path.iterdir())) == 1
    # An empty folder is fine without force; a file in the way is not.
    empty = tmp_path / "empty"
    empty.mkdir()
    with atomic_output_dir(empty) as tmp:
        (tmp / "x").write_text("x")
    assert (empty / "x").exists()
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputExistsError, match="is a file"):
        with atomic_output_dir(tmp_path / "file", force=True):
            pass


def test_write_reconstruction(tmp_path):
    r = _synthetic()
    out = tmp_path / "recon"
    info = write_reconstruction(out, r, ["f0.png", "f1.png", "f2.png"], conf_threshold=50, meta={"merge": "httm"})
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "cameras.json", "points.ply", "predictions.npz",
                                                      "preview.png"]
    pred = np.load(out / "predictions.npz")
    for k in ("depth", "depth_conf", "world_points", "world_points_conf", "world_points_from_depth",
              "extrinsics", "intrinsics", "pose_enc", "images", "frames"):
        assert k in pred, k
    assert pred["images"].dtype == np.uint8 and list(pred["frames"]) == ["f0.png", "f1.png", "f2.png"]
    # Frame 1 sits at x = 1 with identity rotation: its unprojected points are shifted by +1 in x.
    d = pred["depth"][1, ..., 0]
    u = np.arange(28)[None, :]
    np.testing.assert_allclose(pred["world_points_from_depth"][1, ..., 0], (u - 14) * d / 20 + 1, rtol=1e-5)
    pts, cols = read_ply(out / "points.ply")
    assert info["num_points"] == pts.shape[0] == 3 * 14 * 28 // 2      # upper half of the confidences
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["run"]["merge"] == "httm" and cams["frames"][1]["name"] == "f1.png"
    with Image.open(out / "preview.png") as im:
        assert im.size[0] > 100 and im.size[1] > 100
    with pytest.raises(OutputExistsError):
        write_reconstruction(out, r, ["a", "b", "c"])
    with pytest.raises(ValueError, match="missing"):
        write_reconstruction(tmp_path / "x", {"depth": r["depth"]}, ["a", "b", "c"])
    assert not (tmp_path / "x").exists()
