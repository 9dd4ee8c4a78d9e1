"""FastVGGT's 7-Scenes / NRGBD protocol: the loaders (httm_jax.eval.datasets), the metric (httm_jax.eval.protocol)
and `httm-vggt eval-dataset` end to end, on tiny synthetic scenes written in both layouts: 640 x 480 frames of
the inside of a box room rendered with numpy (exact depth, known poses, a checker texture)."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from PIL import Image

import box_room
from box_room import HI, LO, on_box
from httm_jax.eval import datasets
from httm_jax.eval import protocol

W, H = 640, 480


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def pose(i: int) -> np.ndarray:
    """Camera-to-world (OpenCV axes) of frame i: inside the room, turning and moving a little (the centres
    not on one line, which the Sim(3) fit of the pose metrics needs)."""
    m = np.eye(4)
    m[:3, :3] = rot_y(0.04 * i) @ np.array([[1, 0, 0], [0, np.cos(0.05), -np.sin(0.05)],
                                             [0, np.sin(0.05), np.cos(0.05)]])
    m[:3, 3] = [0.08 * i - 0.3, 0.1 + 0.02 * (i % 3), -0.4 + 0.03 * i]
    return m


def render(c2w: np.ndarray, f: float) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [H, W, 3] uint8, depth [H, W] metres) of the box room seen from c2w with focal f, centre (320, 240)."""
    return box_room.render(c2w, np.array([[f, 0.0, 320.0], [0.0, f, 240.0], [0.0, 0.0, 1.0]]), (W, H))


def write_png16(path: pathlib.Path, depth_m: np.ndarray, invalid=None) -> None:
    mm = np.round(depth_m * 1000).astype(np.uint16)
    if invalid is not None:
        mm[invalid] = 65535 if path.name.endswith(".proj.png") else 0
    Image.fromarray(mm).save(path)


def make_seven_scenes(root: pathlib.Path, frames: int = 11, seqs=(1,)) -> pathlib.Path:
    for s in seqs:
        seq = root / "chess" / f"seq-{s:02d}"
        seq.mkdir(parents=True)
        for i in range(frames):
            rgb, depth = render(pose(i), 525.0)
            invalid = np.zeros((H, W), bool)
            invalid[:40, :60] = True                              # 65535 in the top-left corner
            Image.fromarray(rgb).save(seq / f"frame-{i:06d}.color.png")
            write_png16(seq / f"frame-{i:06d}.depth.proj.png", depth, invalid)
            np.savetxt(seq / f"frame-{i:06d}.pose.txt", pose(i))
    (root / "chess" / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in seqs))
    return root


def make_nrgbd(root: pathlib.Path, frames: int = 8, nan_frames=(4,)) -> pathlib.Path:
    scene = root / "kitchen"
    (scene / "images").mkdir(parents=True)
    (scene / "depth").mkdir()
    lines = []
    for i in range(frames):
        rgb, depth = render(pose(i), 554.2562584220408)
        Image.fromarray(rgb).save(scene / "images" / f"img{i}.png")
        write_png16(scene / "depth" / f"depth{i}.png", depth)
        gl = pose(i) @ np.diag([1.0, -1.0, -1.0, 1.0])           # OpenCV -> OpenGL camera axes
        if i in nan_frames:
            gl = np.full((4, 4), np.nan)
        lines += [" ".join(f"{x:.9f}" for x in row) for row in gl]
    (scene / "poses.txt").write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="module")
def seven(tmp_path_factory):
    return make_seven_scenes(tmp_path_factory.mktemp("7scenes"))


@pytest.fixture(scope="module")
def nrgbd(tmp_path_factory):
    return make_nrgbd(tmp_path_factory.mktemp("nrgbd"))


def expected_intrinsics(f: float) -> np.ndarray:
    """The protocol's intrinsics for a 640 x 480 frame: scale s = 392 / 480 (+ 1e-8) to 522 x 392 about the
    pixel corner, then 2 columns cropped on each side to 518."""
    s = max(518 / 640, 392 / 480) + 1e-8
    cx = (320 + 0.5) * s - 0.5 * (640 * s - 522) - 0.5 - 2
    cy = (240 + 0.5) * s - 0.5 * (480 * s - 392) - 0.5
    return np.array([[f * s, 0, cx], [0, f * s, cy], [0, 0, 1]])


# ---------------------------------------------------------------- loaders

def test_seven_scenes_split_stride_intrinsics_axes_and_invalid_depth(seven):
    refs = datasets.list_scenes("7scenes", seven, kf=5)
    assert [r.name for r in refs] == ["chess/seq-01"]
    assert refs[0].frame_ids == ("000000", "000005", "000010") and refs[0].num_files == 11
    scene = datasets.load_scene(refs[0])
    assert scene.images.shape == (3, 392, 518, 3) and scene.images.dtype == np.uint8
    assert scene.depth.shape == (3, 392, 518)
    np.testing.assert_allclose(scene.intrinsics[0], expected_intrinsics(525.0), atol=1e-9)
    np.testing.assert_allclose(scene.cam_to_world[1], pose(5), atol=1e-12)
    # 65535 is invalid: the top-left 40 x 60 source pixels map to about 33 x 47 output pixels
    assert np.all(scene.depth[:, :30, :40] == 0) and np.all(scene.depth[:, 40:, 60:] > 0)
    # the cropped depth unprojected with the cropped intrinsics and the pose lands on the room's walls
    pts, valid = protocol.points_in_first_camera(scene.depth, scene.intrinsics, scene.cam_to_world)
    world = pts @ pose(0)[:3, :3].T + pose(0)[:3, 3]
    assert np.percentile(on_box(world[valid]), 99) < 0.02


def test_nrgbd_opengl_poses_stride_and_nan_pose_skipped(nrgbd):
    refs = datasets.list_scenes("nrgbd", nrgbd, kf=2)
    assert [r.name for r in refs] == ["kitchen"] and refs[0].frame_ids == ("0", "2", "4", "6")
    assert datasets.list_scenes("nrgbd", nrgbd, kf=10)[0].frame_ids == ("0", "4")   # min(kf, n // 2) = 4
    with pytest.warns(UserWarning, match="1 of 4 keyframes skipped for a non-finite pose"):
        scene = datasets.load_scene(refs[0])
    assert scene.frame_ids == ["0", "2", "6"] and scene.skipped == ["4"]
    np.testing.assert_allclose(scene.cam_to_world[2], pose(6), atol=1e-8)         # back in OpenCV axes
    np.testing.assert_allclose(scene.intrinsics[0], expected_intrinsics(554.2562584220408), atol=1e-9)
    pts, valid = protocol.points_in_first_camera(scene.depth, scene.intrinsics, scene.cam_to_world)
    world = pts @ pose(0)[:3, :3].T + pose(0)[:3, 3]
    assert valid.mean() > 0.99 and np.percentile(on_box(world[valid]), 99) < 0.02


def test_crop_resize_follows_the_protocol():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    idx = np.arange(H * W, dtype=np.float64).reshape(H, W)            # depth = source pixel index
    k = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
    out_img, out_dep, out_k = datasets.crop_resize(img, idx.astype(np.float32), k)
    ref = np.asarray(Image.fromarray(img).resize((522, 392), Image.Resampling.LANCZOS))[:, 2:520]
    np.testing.assert_array_equal(out_img, ref)
    np.testing.assert_allclose(out_k, expected_intrinsics(525.0), atol=1e-9)
    rows, cols = np.divmod(out_dep.astype(np.int64), W)
    # OpenCV INTER_NEAREST: source = floor(dst * in / out), before the 2-column crop
    np.testing.assert_array_equal(rows[:, 0], np.floor(np.arange(392) * (480 / 392)).astype(int))
    np.testing.assert_array_equal(cols[0], np.floor((np.arange(518) + 2) * (640 / 522)).astype(int))


def test_read_depth_validity(tmp_path):
    mm = np.array([[0, 1, 999, 10000, 10001, 65535]], np.uint16)
    Image.fromarray(mm).save(tmp_path / "d.png")
    d = datasets.read_depth_mm(tmp_path / "d.png", invalid=65535)
    np.testing.assert_allclose(d, [[0, 0.001, 0.999, 10.0, 0, 0]], rtol=1e-6)
    assert d.dtype == np.float32


def test_layout_errors_name_the_expected_file(tmp_path, seven):
    bad = tmp_path / "bad7"
    (bad / "chess" / "seq-01").mkdir(parents=True)
    with pytest.raises(datasets.DatasetLayoutError, match=r"chess/TestSplit\.txt not found"):
        datasets.list_scenes("7scenes", bad)
    with pytest.raises(datasets.DatasetLayoutError, match="holds no scene folders"):
        datasets.list_scenes("7scenes", tmp_path / "bad7" / "chess" / "seq-01")
    # a 7-Scenes copy with only the raw depth: the error names depth.proj.png and where it comes from
    raw = make_seven_scenes(tmp_path / "raw7", frames=2)
    for f in (raw / "chess" / "seq-01").glob("*.depth.proj.png"):
        f.rename(f.with_name(f.name.replace(".depth.proj.png", ".depth.png")))
    ref = datasets.list_scenes("7scenes", raw, kf=1)[0]
    with pytest.raises(datasets.DatasetLayoutError, match=r"frame-000000\.depth\.proj\.png not found.*SimpleRecon"):
        datasets.load_scene(ref)
    nr = tmp_path / "badn"
    (nr / "room" / "images").mkdir(parents=True)
    with pytest.raises(datasets.DatasetLayoutError, match=r"room/poses\.txt not found"):
        datasets.list_scenes("nrgbd", nr)
    with pytest.raises(datasets.DatasetLayoutError, match="not found in the 7scenes test scenes"):
        datasets.list_scenes("7scenes", seven, scenes=["office"])
    with pytest.raises(datasets.DatasetLayoutError, match="is one 7scenes scene .* --scenes chess"):
        datasets.list_scenes("7scenes", seven / "chess")


def test_too_few_valid_frames_is_an_error(tmp_path):
    root = make_nrgbd(tmp_path, frames=4, nan_frames=(0, 2))
    ref = datasets.list_scenes("nrgbd", root, kf=1)[0]
    (root / "kitchen" / "depth" / "depth3.png").unlink()
    with pytest.raises(datasets.DatasetLayoutError, match=r"depth3\.png not found"):
        datasets.load_scene(ref)
    write_png16(root / "kitchen" / "depth" / "depth3.png", np.zeros((H, W)))
    with pytest.warns(UserWarning, match="2 of 4 keyframes skipped"), \
            pytest.raises(ValueError, match="only 1 of 4 keyframes .* at least 2"):
        datasets.load_scene(ref)


# ---------------------------------------------------------------- the metric

@pytest.fixture(scope="module")
def gt_scene(nrgbd):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = datasets.load_scene(datasets.list_scenes("nrgbd", nrgbd, kf=2)[0])
    pts, valid = protocol.points_in_first_camera(scene.depth, scene.intrinsics, scene.cam_to_world)
    return scene, pts, valid


def _sim3(points, s, angle, t):
    r = rot_y(angle) @ np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                                 [0, 0, 1]])
    return s * points @ r.T + np.asarray(t)


def test_lower_median_is_torch_nanmedian():
    assert protocol.lower_median(np.array([4.0, 1.0, 3.0, 2.0])) == 2.0
    assert protocol.lower_median(np.array([5.0, 1.0, 3.0])) == 3.0
    assert np.isnan(protocol.lower_median(np.array([])))


def test_gt_moved_by_a_sim3_scores_zero(gt_scene):
    _, gt, valid = gt_scene
    row = protocol.protocol_metrics(gt, gt, valid)
    assert row["acc"] < 1e-9 and row["comp"] < 1e-9 and row["nc"] > 0.999
    # scale and z offset are removed by the normalisation, an x / y shift by ICP
    row = protocol.protocol_metrics(_sim3(gt, 3.7, 0.0, [0.01, -0.008, 1.3]), gt, valid)
    assert row["pred_scale"] / row["gt_scale"] == pytest.approx(3.7, rel=1e-9)
    assert max(row[k] for k in ("acc", "acc_med", "comp", "comp_med")) < 1e-6 and row["nc"] > 0.999
    # a small rotation too: Open3D's 30 point-to-point iterations leave a sub-millimetre residual on walls
    row = protocol.protocol_metrics(_sim3(gt, 3.7, np.radians(0.2), [0.01, -0.008, 1.3]), gt, valid)
    for k in ("acc", "acc_med", "comp", "comp_med"):
        assert row[k] < 1.5e-3, (k, row[k])
    assert row["nc"] > 0.99 and row["icp_fitness"] == 1.0
    assert set(protocol.ROW_KEYS) <= set(row)


def test_noise_of_known_size_gives_that_accuracy(gt_scene):
    """Each predicted point pushed 2 cm off its wall (random side): Acc and Comp ~ 2 cm."""
    _, gt, valid = gt_scene
    world = gt @ pose(0)[:3, :3].T + pose(0)[:3, 3]
    axis = np.argmin(np.minimum(np.abs(world - LO), np.abs(world - HI)), -1)   # the wall's normal axis
    normal_world = np.eye(3)[axis]
    normal = normal_world @ pose(0)[:3, :3]                            # into frame 0's camera
    sign = np.random.default_rng(0).choice([-1.0, 1.0], size=valid.shape)[..., None]
    row = protocol.protocol_metrics(gt + 0.02 * sign * normal, gt, valid)
    assert row["acc"] == pytest.approx(0.02, rel=0.2)
    assert row["comp"] == pytest.approx(0.02, rel=0.3)


def test_a_swapped_frame_raises_the_error(gt_scene):
    """Frame 1's depth placed at frame 2's camera (the frames of two poses swapped): Acc / Comp grow."""
    scene, gt, valid = gt_scene
    poses = scene.cam_to_world.copy()
    poses[1] = scene.cam_to_world[2]
    swapped, _ = protocol.points_in_first_camera(scene.depth, scene.intrinsics, poses)
    clean = protocol.view_metrics(gt, scene.depth, scene.intrinsics, scene.cam_to_world)
    bad = protocol.view_metrics(swapped, scene.depth, scene.intrinsics, scene.cam_to_world)
    assert bad["acc"] > 0.01 > 100 * clean["acc"] and bad["comp"] > 0.005


def test_metric_input_errors(gt_scene):
    _, gt, valid = gt_scene
    with pytest.raises(ValueError, match="same pixel grid"):
        protocol.protocol_metrics(gt[:2], gt, valid)
    with pytest.raises(ValueError, match="too few"):
        protocol.protocol_metrics(gt, gt, np.zeros_like(valid))


# ---------------------------------------------------------------- end to end

@pytest.mark.slow
def test_eval_dataset_end_to_end_resumes(nrgbd, seven, tiny_checkpoint, tmp_path, capsys):
    from httm_jax.cli import main

    out = tmp_path / "ev"
    args = ["eval-dataset", "nrgbd", "--root", str(nrgbd), "--checkpoint", str(tiny_checkpoint), "--kf", "2",
            "--method", "dense", "httm", "--out", str(out), "--max-points", "5000"]
    assert main(args + ["--quiet"]) == 0
    res = json.loads((out / "results.json").read_text(),
                     parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    runs = {r["config"]["method"]: r for r in res["runs"]}
    assert set(runs) == {"dense", "httm"}
    row = runs["httm"]["scenes"][0]
    assert row["frames"] == 3 and row["skipped_frames"] == ["4"]
    assert row["tokens_kept"] == {"q": pytest.approx(0.2), "kv": pytest.approx(0.3)}
    assert all(np.isfinite(row["points"][k]) for k in protocol.ROW_KEYS)
    # the tiny random model predicts unusable cameras (fy = inf) for some frames: their depth + cameras row is
    # then not scored, with the reason, instead of a number over part of the frames
    if "depth" in row:
        assert all(np.isfinite(row["depth"][k]) for k in protocol.ROW_KEYS)
    else:
        assert "cameras are unusable" in row["depth_not_scored"]
        assert runs["httm"]["scored"] == {"points": 1, "depth": 0, "poses": 1}
    # camera poses through evo, both variants, and the trajectory plot beside the row
    assert set(row["poses"]) == {"fastvggt", "corrected", "pairs"}
    assert all(np.isfinite(row["poses"]["corrected"][k]) for k in ("ate", "are", "rpe_rot", "rpe_trans"))
    assert 0.0 <= row["poses"]["pairs"]["AUC@30"] <= 1.0 and runs["httm"]["scored"]["poses"] == 1
    assert len(list(out.glob("runs/nrgbd-httm-*/kitchen/trajectory.png"))) == 1
    table = (out / "table.md").read_text()
    assert "| HTTM (q 0.2, kv 0.3) · point head" in table and "NRGBD Acc med" in table
    assert "Camera poses" in table and "corrected (camera-to-world)" in table
    printed = capsys.readouterr().out
    assert "VGGT · point head" in printed

    rows = sorted(out.glob("runs/*/*/row.json"))
    stamps = [p.stat().st_mtime_ns for p in rows]
    assert main(args) == 0                                             # resumed: nothing recomputed
    assert "0 to run" in capsys.readouterr().err
    assert [p.stat().st_mtime_ns for p in rows] == stamps
    # a second dataset joins the same table
    assert main(["eval-dataset", "7scenes", "--root", str(seven), "--checkpoint", str(tiny_checkpoint),
                 "--kf", "5", "--method", "dense", "--out", str(out), "--max-points", "5000", "--quiet"]) == 0
    assert "7 Scenes Acc" in (out / "table.md").read_text()


def test_eval_dataset_refuses_a_foreign_folder_and_a_bad_root(nrgbd, tiny_checkpoint, tmp_path, capsys):
    from httm_jax.cli import main

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    base = ["eval-dataset", "nrgbd", "--checkpoint", str(tiny_checkpoint), "--quiet"]
    assert main(base + ["--root", str(nrgbd), "--out", str(foreign)]) == 1
    assert "not one we wrote" in capsys.readouterr().err
    assert (foreign / "notes.txt").read_text() == "keep"
    assert main(base + ["--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")]) == 1
    assert "is not a folder" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    assert main(base + ["--root", str(nrgbd), "--out", str(nrgbd / "results")]) == 1
    assert "inside --root" in capsys.readouterr().err and not (nrgbd / "results").exists()
    # a scene that fails (too few valid frames) leaves no folder behind
    few = make_nrgbd(tmp_path / "few", frames=4, nan_frames=(0, 2, 3))
    assert main(base + ["--root", str(few), "--kf", "1", "--out", str(tmp_path / "o2")]) == 1
    assert "at least 2" in capsys.readouterr().err and not (tmp_path / "o2").exists()


def test_eval_protocol_fastvggt_on_a_prediction_made_from_the_gt(seven, tmp_path, capsys):
    """`httm-vggt eval PRED GT --protocol fastvggt`: a prediction equal to the GT moved by a Sim(3) scores ~0."""
    from httm_jax.cli import main
    from httm_jax.eval import evaluation

    seq = seven / "chess" / "seq-01"
    (seq / "intrinsics.txt").write_text("525 0 320\n0 525 240\n0 0 1\n")
    try:
        gt = evaluation.load_ground_truth(seq)
        names = [f"frame-{i:06d}.color.png" for i in (0, 3, 6, 9)]
        grid = np.zeros((4, 392, 518, 3))
        pred = evaluation.Prediction(frames=names, extrinsics=np.zeros((4, 3, 4)), points_depth=grid, points_map=grid,
                                     depth_conf=grid[..., 0] + 1, points_conf=grid[..., 0] + 1,
                                     original_size_wh=np.array([[640, 480]] * 4), mode="crop")
        index = evaluation.match_frames(names, gt.frames)
        world, valid = evaluation.gt_on_prediction_grid(gt, pred, index)
        e0 = gt.extrinsics[index[0]]
        cam0 = world @ e0[:, :3].T + e0[:, 3]
        moved = _sim3(cam0, 0.4, 0.0, [0.001, -0.001, -0.2])
        e = np.stack([gt.extrinsics[i] for i in index])
        np.savez(tmp_path / "predictions.npz", frames=np.array(names), extrinsics=e, world_points=moved,
                 world_points_from_depth=moved, original_size_wh=pred.original_size_wh, mode=np.array("crop"))
        res = evaluation.evaluate(tmp_path, seq, protocol="fastvggt", points="pointmap")
        assert res["protocol"] == "fastvggt" and res["acc"] < 1e-6 and res["comp"] < 1e-6 and res["nc"] > 0.999
        assert main(["eval", str(tmp_path), str(seq), "--protocol", "fastvggt", "--quiet"]) == 0
        out = capsys.readouterr().out
        assert "FastVGGT" in out and "acc_med" in out
        assert main(["eval", str(tmp_path), str(seq), "--protocol", "fastvggt", "--align", "se3"]) == 1
        assert "belong to the sim3 protocol" in capsys.readouterr().err
    finally:
        (seq / "intrinsics.txt").unlink()


@pytest.mark.slow
def test_offload_kept_layers_gives_the_same_rows(nrgbd, tiny_checkpoint, tmp_path, monkeypatch):
    """runner.run(offload_kept_layers=True) over DPT chunks of 2 runs the staged host-offload steps and writes
    the rows of the run without it (eval-dataset --offload-kept-layers)."""
    import dataclasses

    from httm_jax.eval import runner
    from httm_jax.run import offload

    config, params = runner.load_model(str(tiny_checkpoint), "float32")
    model = (dataclasses.replace(config, dpt_frames_chunk=2), params)
    built = []
    init = offload.OffloadedSteps.__init__
    monkeypatch.setattr(offload.OffloadedSteps, "__init__", lambda self, *a, **k: (built.append(1), init(self, *a, **k))[1])
    rows = {}
    for off in (False, True):
        res = runner.run("nrgbd", nrgbd, str(tiny_checkpoint), out=tmp_path / f"ev{off}", kf=2, methods=["httm"],
                         max_points=5000, model=model, offload_kept_layers=off, log=lambda m: None)
        rows[off] = res["runs"][0]["scenes"][0]
        assert len(built) == int(off)
    for k in protocol.ROW_KEYS:
        assert rows[True]["points"][k] == pytest.approx(rows[False]["points"][k], rel=1e-4, abs=1e-6), k
