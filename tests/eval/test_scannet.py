"""FastVGGT's ScanNet protocol (httm_jax.eval.scannet) and `eval-dataset scannet` end to end, on a synthetic
scene written in ScanNet's layout (tests/eval/scannet_synth.py: a box room, known poses, 16-bit depth in mm,
ScanNet's intrinsics files, a mesh written with Open3D, ids without an image and poses with inf / nan)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import scannet_synth as synth
from httm_jax.eval.datasets import DatasetLayoutError
from httm_jax.eval import poses, scannet
from httm_jax.eval import protocol


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(ROOT, MESHES) with the synthetic scene and a second scene folder the sampling leaves out."""
    d = tmp_path_factory.mktemp("scannet")
    synth.make_scannet(d / "scans_test", d / "scans")
    (d / "scans_test" / "scene0001_00" / "color").mkdir(parents=True)
    (d / "scans_test" / "scene0001_00" / "pose").mkdir()
    return d / "scans_test", d / "scans"


@pytest.fixture(scope="module")
def scene(data):
    ref = scannet.list_scenes(*data, num_scenes=1)[0]
    with pytest.warns(UserWarning, match=r"2 pose file\(s\) invalid .*ids 6, 8"):
        return scannet.load_scene(ref, frames=4)


def gt_prediction(scene):
    """The ground truth as a prediction: depth points in the first frame's camera (NaN where invalid), a
    confidence of 10 there (0 elsewhere), and the world-to-camera extrinsics of the model's world."""
    gt, valid = scannet.gt_in_first_camera(scene)
    rel = np.linalg.inv(scene.cam_to_world[0]) @ scene.cam_to_world
    return gt, valid, np.where(valid[..., None], gt, np.nan), np.where(valid, 10.0, 0.0), np.linalg.inv(rel)


# ---------------------------------------------------------------- the selection rules

def test_scene_sampling_rule():
    names = [f"scene{i:04d}_00" for i in range(50)]
    assert scannet.sample_scenes(names[::-1], 15) == names[0:43:3]        # every 50 // 15 = 3rd, 15 of them
    assert scannet.sample_scenes(names[:20], 15) == names[:15]            # 20 // 15 = 1: the first 15
    assert scannet.sample_scenes(names[:31], 15) == names[0:29:2]         # 31 // 15 = 2
    assert scannet.sample_scenes(names[:7], 15) == names[:7]
    with pytest.raises(ValueError, match="num_scenes=0"):
        scannet.sample_scenes(names, 0)


def test_frame_selection_rule_with_gaps_and_invalid_poses():
    images = [0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 12]           # no image for 3 and 11
    valid_poses = [1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]     # 0 and 6 invalid (inf / nan)
    # usable: 1 2 4 5 7 8 9 10 12 (9 ids); the first, then every (9 - 1) // (frames - 1)-th of the other 8
    assert scannet.select_frames(images, valid_poses, 4) == ([1, 2, 5, 8], 2)
    assert scannet.select_frames(images, valid_poses, 5) == ([1, 2, 5, 8, 10], 2)
    assert scannet.select_frames(images, valid_poses, 3) == ([1, 2, 8], 4)
    assert scannet.select_frames(images, valid_poses, 9) == ([1, 2, 4, 5, 7, 8, 9, 10, 12], 1)
    assert scannet.select_frames(images[::-1], valid_poses, 20)[0] == [1, 2, 4, 5, 7, 8, 9, 10, 12]
    # a long scene: 2400 usable frames at 1000 keyframes is the first plus every second frame
    ids = [i for i in range(2500) if i % 50 != 7][:2400]
    sel, step = scannet.select_frames(ids, ids, 1000)
    assert step == 2 and len(sel) == 1000 and sel[:4] == [ids[0], ids[1], ids[3], ids[5]]
    assert sel[1:] == ids[1:1999:2]                         # 999 more: every second one
    with pytest.raises(ValueError, match="frames=1"):
        scannet.select_frames(ids, ids, 1)


def test_pose_files_in_id_order_and_the_invalid_ones(tmp_path):
    for i, text in ((10, "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"), (2, "1 0 0 1 0 1 0 2 0 0 1 3 0 0 0 1"),
                    (3, "inf " * 16), (4, "nan " * 16), (5, "1 2 3"), (7, "not a pose")):
        (tmp_path / f"{i}.txt").write_text(text)
    ids, c2w, bad = scannet.read_poses(tmp_path)
    assert ids == [2, 10] and sorted(bad) == [3, 4, 5, 7]
    np.testing.assert_array_equal(c2w[0][:3, 3], [1, 2, 3])
    (tmp_path / "x1.txt").write_text("1")
    with pytest.raises(DatasetLayoutError, match=r"x1\.txt: the file name must be the frame id"):
        scannet.read_poses(tmp_path)


# ---------------------------------------------------------------- the layout

def test_scene_frames_reference_and_ground_truth(data, scene):
    assert [r.name for r in scannet.list_scenes(*data, num_scenes=1)] == ["scene0000_00"]
    # usable ids 0 1 2 4 5 7 9: the first plus every 6 // 3 = 2nd of the rest
    assert scene.frame_ids == [0, 1, 4, 7] and scene.reference_id == 0
    assert scene.counts == {"images": 9, "valid_poses": 8, "invalid_poses": 2, "usable": 7, "step": 2}
    assert scene.frames.images.shape == (4, 392, 518, 3)                 # 320 x 240 -> 518 x 392 (crop mode)
    np.testing.assert_allclose(scene.cam_to_world[2], synth.pose(4), atol=1e-9)
    np.testing.assert_allclose(scene.reference_c2w, synth.pose(0), atol=1e-9)
    # ScanNet's depth on the model's grid through both cameras' intrinsics lands on the room's walls
    gt, valid = scannet.gt_in_first_camera(scene)
    world = gt @ synth.pose(0)[:3, :3].T + synth.pose(0)[:3, 3]
    assert valid.mean() > 0.95
    assert np.percentile(synth.on_box(world[valid]), 99) < 2e-3
    # ... and at the right place: the colour pixel's own ray (a depth sample is at most ~1 depth pixel away)
    ray = np.linalg.inv(synth.K_COLOR) @ np.array([160.0, 120.0, 1.0])
    x, y = (160.0 + 0.5) * 518 / 320 - 0.5, (120.0 + 0.5) * 392 / 240 - 0.5
    p = gt[0, int(round(y)), int(round(x))]
    assert np.degrees(np.arccos(p @ ray / np.linalg.norm(p) / np.linalg.norm(ray))) < 1.2
    assert scene.mesh_points.shape == (8 * synth.MESH_WH[0] * synth.MESH_WH[1], 3)


def test_layout_errors_name_the_missing_file(data, tmp_path):
    root, meshes = data
    with pytest.raises(DatasetLayoutError, match="needs --gt-mesh"):
        scannet.list_scenes(root, None)
    with pytest.raises(DatasetLayoutError, match="is one ScanNet scene .* --scenes scene0000_00"):
        scannet.list_scenes(root / "scene0000_00", meshes)
    with pytest.raises(DatasetLayoutError, match=r"scene0001_00/scene0001_00_vh_clean_2\.ply not found"):
        scannet.list_scenes(root, meshes, scenes=["scene0001_00"])
    with pytest.raises(DatasetLayoutError, match=r"--scenes \['scene9'\] not found"):
        scannet.list_scenes(root, meshes, scenes=["scene9"])
    bad = tmp_path / "root"
    (bad / "scene0000_00" / "color").mkdir(parents=True)
    with pytest.raises(DatasetLayoutError, match=r"scene0000_00/pose not found"):
        scannet.list_scenes(bad, meshes)
    # a copy without ScanNet's intrinsics, then without one depth map
    cp = tmp_path / "cp"
    shutil.copytree(root / "scene0000_00", cp / "scene0000_00")
    ref = scannet.list_scenes(cp, meshes, scenes=["scene0000_00"])[0]
    (cp / "scene0000_00" / "depth" / "4.png").unlink()
    with pytest.raises(DatasetLayoutError, match=r"depth map .*depth/4\.png not found"):
        scannet.load_scene(ref, frames=4, warn=lambda m: None)
    (cp / "scene0000_00" / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(DatasetLayoutError, match=r"intrinsic_depth\.txt not found"):
        scannet.load_scene(ref, frames=4, warn=lambda m: None)
    # intrinsics of other images than these (a resized copy whose K was not scaled)
    k = np.eye(4)
    k[:3, :3] = synth.K_DEPTH * [[4], [4], [1]]
    synth.write_matrix(cp / "scene0000_00" / "intrinsic" / "intrinsic_depth.txt", k)
    with pytest.raises(DatasetLayoutError, match="far from the centre of the 640x480 depth maps"):
        scannet.load_scene(ref, frames=4, warn=lambda m: None)


def test_scenes_the_protocol_skips(tmp_path):
    meshes = tmp_path / "m"
    synth.make_scannet(tmp_path / "a", meshes, ids=(0, 1, 2, 3), no_image=(), inf_pose=(0, 1, 2, 3), nan_pose=(),
                       depth=False)
    ref = scannet.list_scenes(tmp_path / "a", meshes)[0]
    with pytest.raises(scannet.SceneSkipped, match="no valid pose"):
        scannet.load_scene(ref, warn=lambda m: None)
    synth.make_scannet(tmp_path / "b", meshes / "b", ids=(0, 1, 2, 3), no_image=(1,), inf_pose=(2,), nan_pose=(),
                       depth=False)
    ref = scannet.list_scenes(tmp_path / "b", meshes / "b")[0]
    with pytest.raises(scannet.SceneSkipped, match="2 frame.* the protocol needs 3"):
        scannet.load_scene(ref, warn=lambda m: None)


# ---------------------------------------------------------------- the metrics

def test_the_ground_truth_as_prediction_scores_zero(scene):
    gt, valid, pts, conf, w2c = gt_prediction(scene)
    row = protocol.protocol_metrics(gt, gt, valid)
    assert row["acc"] < 1e-9 and row["comp"] < 1e-9 and row["nc"] > 0.999
    pose, _ = poses.pose_row(w2c, scene.cam_to_world, scene.reference_c2w, scene.frame_ids)
    for v in poses.VARIANTS:
        assert max(pose[v][k] for k in poses.FIGURES) < 1e-9
    ch = scannet.chamfer_rows(scene, pts, conf, 3.0)
    assert ch["confident_points"] == int(valid.sum()) and ch["corrected"] == ch["fastvggt"]
    # the mesh holds every valid view, the prediction 4 of them: the 5 cm voxel centroids differ by millimetres
    assert ch["fastvggt"]["chamfer_distance"] < 0.03
    assert ch["fastvggt"]["scale_factor"] == pytest.approx(1.0, abs=0.01)


def test_the_reference_pose_quirk(tmp_path):
    """Frame 0 has a valid pose but no image: FastVGGT's reference (pose 0) is not the model's first frame
    (frame 1), which misplaces the cloud in its variant only."""
    meshes = tmp_path / "m"
    synth.make_scannet(tmp_path / "r", meshes, no_image=(0, 3), mesh_ids=(1, 2, 4, 5))
    ref = scannet.list_scenes(tmp_path / "r", meshes)[0]
    sc = scannet.load_scene(ref, frames=4, warn=lambda m: None)
    assert sc.reference_id == 0 and sc.frame_ids == [1, 2, 4, 5]
    _, _, pts, conf, w2c = gt_prediction(sc)
    ch = scannet.chamfer_rows(sc, pts, conf)
    assert ch["corrected"]["chamfer_distance"] < 0.04 and ch["fastvggt"]["chamfer_distance"] > 0.08
    pose, _ = poses.pose_row(w2c, sc.cam_to_world, sc.reference_c2w, sc.frame_ids)
    assert max(pose["corrected"][k] for k in poses.FIGURES) < 1e-9
    assert pose["fastvggt"]["ate"] > 5e-4                # GT relative to pose 0, the prediction to frame 1


def test_chamfer_follows_its_definition():
    """Identical clouds: 0; a scaled and shifted copy: 0 after the bounding-box fit; the distances are Open3D's
    voxel clouds' nearest distances clipped at 0.5; the cap is numpy's legacy generator seeded with 33."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    mesh = np.concatenate([rng.uniform([-2, -1, 0], [2, 1, 0.001], (4000, 3)),
                           rng.uniform([-2, 0.999, 0], [2, 1, 3], (4000, 3))])
    ref = np.eye(4)
    ref[:3, :3] = synth.rot(1, 0.3)
    ref[:3, 3] = [1.0, 0.5, -2.0]
    local = (mesh - ref[:3, 3]) @ ref[:3, :3]                     # the mesh in the reference camera
    assert scannet.chamfer_row(local, ref, mesh)["chamfer_distance"] < 1e-12
    row = scannet.chamfer_row(3.0 * local + [0.2, 0.0, -0.1], ref, mesh)
    assert row["chamfer_distance"] < 1e-9 and row["scale_factor"] == pytest.approx(1 / 3.0, rel=1e-9)
    # a rotated cloud is not undone (no ICP in this protocol)
    assert scannet.chamfer(mesh @ synth.rot(2, 0.2).T, mesh)["chamfer_distance"] > 0.05
    # the definition, with a far cluster whose distances are clipped
    pred = np.concatenate([mesh[:3000] + rng.normal(0, 0.03, (3000, 3)), rng.uniform(9, 10, (300, 3))])
    got = scannet.chamfer(pred, mesh)
    a, b = (o3d.geometry.PointCloud(o3d.utility.Vector3dVector(x)).voxel_down_sample(0.05) for x in (pred, mesh))
    a, b = np.asarray(a.points), np.asarray(b.points)
    acc = np.minimum(cKDTree(b).query(a)[0], 0.5).mean()
    comp = np.minimum(cKDTree(a).query(b)[0], 0.5).mean()
    assert got["acc"] == pytest.approx(acc, rel=1e-9) and got["comp"] == pytest.approx(comp, rel=1e-9)
    assert got["chamfer_distance"] == pytest.approx(acc + comp, rel=1e-9) and got["acc"] > 0.05
    capped = scannet.chamfer(pred, mesh, cap=1000)
    keep = pred[np.random.RandomState(33).choice(pred.shape[0], 1000, replace=False)]
    keep_gt = mesh[np.random.RandomState(33).choice(mesh.shape[0], 1000, replace=False)]
    assert capped == scannet.chamfer(keep, keep_gt, cap=1000)


def test_no_confident_depth_is_not_scored(scene):
    _, valid, pts, _, _ = gt_prediction(scene)
    with pytest.raises(scannet.NotScored, match=r"confidence >= 3 \(--depth-conf\)"):
        scannet.chamfer_rows(scene, pts, np.full(valid.shape, 2.9), 3.0)
    assert scannet.chamfer_rows(scene, pts, np.full(valid.shape, 2.9), 2.5)["confident_points"] == valid.sum()


def test_the_command_line_options():
    from httm_jax.cli import build_parser
    from httm_jax.cli.eval_dataset import _scannet_kwargs

    base = ["eval-dataset", "scannet", "--root", "R", "--checkpoint", "C", "--out", "O"]
    p = build_parser()
    assert _scannet_kwargs(p.parse_args(base)) == {"gt_mesh": None, "frames": 1000, "num_scenes": 15,
                                                   "min_scene_frames": None, "depth_conf": 3.0}
    a = p.parse_args(base + ["--gt-mesh", "M", "--frames", "500", "--num-scenes", "3", "--depth-conf", "2",
                             "--min-scene-frames", "2000"])
    assert _scannet_kwargs(a) == {"gt_mesh": "M", "frames": 500, "num_scenes": 3, "min_scene_frames": 2000,
                                  "depth_conf": 2.0}


def test_min_scene_frames_filters_before_the_sampling(data):
    root, meshes = data
    assert [r.name for r in scannet.list_scenes(root, meshes, 2, min_scene_frames=5)] == ["scene0000_00"]
    with pytest.raises(DatasetLayoutError, match="no scene .* 10 colour images or more"):
        scannet.list_scenes(root, meshes, 2, min_scene_frames=10)


# ---------------------------------------------------------------- end to end

@pytest.mark.slow
def test_eval_dataset_scannet_end_to_end_resumes(data, tiny_checkpoint, tmp_path):
    from httm_jax.eval import results
    from httm_jax.eval import runner as eval_dataset

    root, meshes = data
    out = tmp_path / "ev"
    logs: list[str] = []
    kw = dict(out=out, gt_mesh=meshes, frames=4, num_scenes=1, methods=["dense"], max_points=5000,
              log=logs.append)
    eval_dataset.run("scannet", root, str(tiny_checkpoint), **kw)
    res = json.loads((out / "results.json").read_text(),
                     parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    (run,) = res["runs"]
    assert run["config"]["protocol"] == results.SCANNET_PROTOCOL and run["config"]["frames"] == 4
    (row,) = run["scenes"]
    assert row["scene"] == "scene0000_00" and row["frames"] == 4 and row["step"] == 2
    assert row["first_frame_id"] == 0 and row["reference_id"] == 0 and row["invalid_poses"] == 2
    # the tiny random model: whatever is scored is finite, whatever is not says why
    for k in ("points", "depth", "poses", "chamfer"):
        assert k in row or isinstance(row.get(f"{k}_not_scored"), str), k
    if "poses" in row:
        assert all(np.isfinite(row["poses"][v][f]) for v in poses.VARIANTS for f in poses.FIGURES)
        assert 0.0 <= row["poses"]["pairs"]["AUC@30"] <= 1.0
        assert (next(out.glob("runs/*/scene0000_00")) / "trajectory.png").is_file()
    if "chamfer" in row:
        assert np.isfinite(row["chamfer"]["fastvggt"]["chamfer_distance"])
        assert run["scored"]["fastvggt_scannet"] == 1
        assert set(run["mean"]["fastvggt_scannet"]) <= set(results.SCANNET_MEANS)
    assert row["tokens_kept"] == {"q": 1.0, "kv": 1.0}
    table = (out / "table.md").read_text()
    assert "ScanNet Acc" in table and "· 4 frames ·" in table and "ScanNet, FastVGGT's protocol" in table
    assert "Camera poses" in table or "poses_not_scored" in row
    stamps = [p.stat().st_mtime_ns for p in out.glob("runs/*/*/row.json")]
    logs.clear()
    eval_dataset.run("scannet", root, str(tiny_checkpoint), **kw)        # resumed: nothing recomputed
    assert any("0 to run" in m for m in logs)
    assert [p.stat().st_mtime_ns for p in out.glob("runs/*/*/row.json")] == stamps
