"""`httm-vggt` end to end with the tiny model (tests/fixtures/tiny) on the bundled sample frames, every bad
input, eval on a reconstruction's own geometry, and the bench argument checks (failure behaviour:
tests/run/test_faults.py; the parser and the shared options: tests/cli/test_parser.py).

Cost control: the model runs use a checkpoint converted (httm-vggt-convert) from the tiny golden weights, so
nothing compiles an init; one small run uses random weights (hidden --config) to check the warning. Frames of
the bad-input cases are 1036 pixels wide and short, so they preprocess to 518 x 28..42.
"""
import json
import pathlib

import numpy as np
import pytest
from PIL import Image

from httm_jax import cli
from httm_jax.safety import MARKER, write_marker
from httm_jax.io.export import read_ply, without_unusable_cameras
from httm_jax.utils.geometry import unproject_depth_map_to_point_map
from httm_jax.utils.pose_enc import pose_encoding_to_extri_intri

FIX = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "tiny"
MERGE = "httm"


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoint):
    """The tiny golden model converted with the real converter (conftest.tiny_checkpoint)."""
    return tiny_checkpoint


@pytest.fixture(scope="module")
def TINY(ckpt):
    return ["--checkpoint", str(ckpt)]


def _strip(s):
    return " ".join(s.split())


def _frame(path, w, h, seed=0):
    rng = np.random.default_rng(seed)
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
    return path


@pytest.fixture(scope="module")
def recon(tmp_path_factory, TINY):
    """One reconstruction of the bundled frames with --merge httm --compare --force into a non-empty DIR."""
    out = tmp_path_factory.mktemp("cli") / "recon"
    out.mkdir()
    write_marker(out, "reconstruction", entries=["stale.txt"])   # an earlier reconstruction of ours: --force
    (out / "stale.txt").write_text("replaced by --force")                # replaces what it wrote
    import io
    import contextlib

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["reconstruct", "--out", str(out), "--merge", MERGE, "--compare", "--force", "--quiet",
                       *TINY])
    return rc, out, buf.getvalue()


def test_reconstruct_bundled_frames(recon):
    rc, out, stdout = recon
    assert rc == 0, stdout
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "cameras.json", "points.ply", "predictions.npz",
                                                      "preview.png"]
    text = _strip(stdout)
    stages = ["preprocess", "load model", "compile", "inference", "export", "total"]
    if MERGE != "none":
        stages += ["compile (dense)", "inference (dense)", f"speed-up of {MERGE} over dense attention"]
    for stage in stages:
        assert stage in text, stage
    pred = np.load(out / "predictions.npz")
    s, h, w = 4, 350, 518                                 # 518x346 JPEGs -> height round(346/14)*14
    assert pred["depth"].shape == (s, h, w, 1) and pred["world_points"].shape == (s, h, w, 3)
    assert pred["depth_conf"].shape == pred["world_points_conf"].shape == (s, h, w)
    assert pred["extrinsics"].shape == (s, 3, 4) and pred["intrinsics"].shape == (s, 3, 3)
    assert pred["pose_enc"].shape == (s, 9) and pred["images"].dtype == np.uint8
    assert list(pred["frames"]) == [f"kitchen_{i:02d}.jpg" for i in range(4)]
    assert pred["original_size_wh"].tolist() == [[518, 346]] * 4 and str(pred["mode"]) == "crop"
    for k in ("depth", "depth_conf", "world_points", "world_points_conf"):
        assert np.all(np.isfinite(pred[k])), k
    # The cameras are the decoded pose encoding, and the depth points are the depth seen through them.
    ext, intr = pose_encoding_to_extri_intri(pred["pose_enc"], (h, w))
    np.testing.assert_allclose(pred["extrinsics"], np.asarray(ext), atol=1e-6)
    np.testing.assert_allclose(pred["intrinsics"], np.asarray(intr), rtol=1e-6)
    pts = np.asarray(unproject_depth_map_to_point_map(pred["depth"], pred["extrinsics"], pred["intrinsics"]))
    pts = without_unusable_cameras(pts, pred["extrinsics"], pred["intrinsics"])   # those frames: NaN
    np.testing.assert_allclose(pred["world_points_from_depth"], pts, rtol=1e-5, atol=1e-5)
    # points.ply: the upper half of the depth confidences (default --conf-threshold 50), coloured.
    ply_pts, ply_rgb = read_ply(out / "points.ply")
    assert abs(ply_pts.shape[0] - s * h * w / 2) <= 0.01 * s * h * w and ply_rgb.shape == ply_pts.shape
    cams = json.loads((out / "cameras.json").read_text())
    assert cams["num_frames"] == 4 and cams["run"]["merge"] == MERGE and cams["run"]["random_weights"] is False
    with Image.open(out / "preview.png") as im:
        assert im.format == "PNG"
    assert not (out / "stale.txt").exists()
    assert [p.name for p in out.parent.iterdir()] == ["recon"]        # no temp folders left behind


def test_eval_of_a_reconstruction_against_its_own_geometry(recon, tmp_path, capsys):
    _, out, _ = recon
    pred = np.load(out / "predictions.npz")
    # GT = the prediction's own depth points in another gauge (scaled, moved): a perfect score.
    gt_pts = 3.0 * pred["world_points_from_depth"].astype(np.float64) + [1.0, 2.0, 3.0]
    ext = pred["extrinsics"].astype(np.float64).copy()
    ext[:, :, 3] *= 3.0
    ext[:, :, 3] -= np.einsum("sij,j->si", ext[:, :, :3], [1.0, 2.0, 3.0])
    np.savez(tmp_path / "gt.npz", world_points=gt_pts, extrinsics=ext, frames=pred["frames"])
    rc = cli.main(["eval", str(out), str(tmp_path / "gt.npz"), "--json", str(tmp_path / "m.json"), "--quiet"])
    assert rc == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["chamfer"] < 1e-4 * np.nanmean(np.abs(gt_pts)) and abs(m["alignment_scale"] - 3.0) < 1e-3
    assert m["RRA@5"] == 1.0 and m["RTA@5"] == 1.0 and m["AUC@30"] == 1.0
    assert "accuracy" in capsys.readouterr().out


@pytest.mark.slow
def test_mixed_sizes_and_fewer_frames_than_the_temporal_block(tmp_path, capsys, monkeypatch, TINY):
    frames = tmp_path / "frames"
    frames.mkdir()
    _frame(frames / "a.png", 1036, 56, 0)       # -> 518 x 28
    _frame(frames / "b.png", 1036, 84, 1)       # -> 518 x 42: padded with white, with a warning
    out = tmp_path / "out"
    argv = ["reconstruct", str(frames), "--out", str(out), "--merge", MERGE, "--dtype", "bfloat16",
            "--frames-chunk", "1", *TINY]
    # A failure while writing (here: a full disk) leaves nothing behind.
    import httm_jax.io.export as export

    def disk_full(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(export, "write_ply", disk_full)
    assert cli.main(argv) == 1
    assert f"no space left on device while writing {out}" in _strip(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]
    monkeypatch.undo()

    rc = cli.main(argv)
    err = _strip(capsys.readouterr().err)
    assert rc == 0, err
    assert "different sizes" in err and "temporal block" in err
    pred = np.load(out / "predictions.npz")
    assert pred["depth"].shape == (2, 42, 518, 1) and pred["depth"].dtype == np.float32
    assert np.all(np.isfinite(pred["depth"]))
    assert (pred["images"][0, :7] == 255).all()     # white padding on top of the shorter frame
    assert json.loads((out / "cameras.json").read_text())["run"]["dtype"] == "bfloat16"


@pytest.mark.slow
def test_single_frame_random_weights(tmp_path, capsys):
    img = _frame(tmp_path / "one.png", 1036, 56)
    out = tmp_path / "out"
    rc = cli.main(["reconstruct", str(img), "--out", str(out), "--merge", MERGE, "--no-preview",
                   "--config", str(FIX / "config.json")])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "RANDOM weights" in _strip(captured.err) and "meaningless" in _strip(captured.out)
    assert np.load(out / "predictions.npz")["depth"].shape == (1, 28, 518, 1)
    assert json.loads((out / "cameras.json").read_text())["run"]["random_weights"] is True
    assert not (out / "preview.png").exists()


def _fails(argv, capsys, *needles):
    rc = cli.main(argv)
    err = _strip(capsys.readouterr().err)
    assert rc == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err


def test_bad_inputs_fail_cleanly(tmp_path, capsys, TINY):
    out = tmp_path / "out"
    empty = tmp_path / "empty"
    empty.mkdir()
    _fails(["reconstruct", str(empty), "--out", str(out), *TINY], capsys, "no image files", "empty")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "readme.txt").write_text("x")
    _fails(["reconstruct", str(notes), "--out", str(out), *TINY], capsys, "no image files", "readme.txt")
    bad = tmp_path / "bad"
    bad.mkdir()
    _frame(bad / "good.png", 1036, 56)
    (bad / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (bad / "text.png").write_text("hello")
    _fails(["reconstruct", str(bad), "--out", str(out), *TINY], capsys, "broken.jpg", "text.png")
    _fails(["reconstruct", str(tmp_path / "missing.png"), "--out", str(out), *TINY], capsys, "not found")
    _fails(["reconstruct", "--out", str(out), "--conf-threshold", "100", *TINY], capsys, "percentile")
    _fails(["reconstruct", "--out", str(out), "--frames-chunk", "0", *TINY], capsys, "--frames-chunk")
    _fails(["reconstruct", "--out", str(out), "--checkpoint", str(tmp_path / "nockpt")], capsys,
           "checkpoint not found")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["bad", "empty", "notes"]
    # A non-empty DIR without --force: refused before any work, untouched.
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    _fails(["reconstruct", "--out", str(out), *TINY], capsys, "not empty", "--force")
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    with pytest.raises(SystemExit):
        cli.main(["reconstruct", "--out", str(out), "--merge", "tome"])
    assert cli.main([]) == 2


def test_checkpoint_whose_config_does_not_match(ckpt, tmp_path, capsys):
    import shutil

    bad = tmp_path / "bad_ckpt"
    shutil.copytree(ckpt, bad)
    cfg = json.loads((bad / "config.json").read_text())
    cfg["camera_head"]["trunk_depth"] = 3                  # the stored params have 2 trunk blocks
    (bad / "config.json").write_text(json.dumps(cfg))
    out = tmp_path / "out"
    _fails(["reconstruct", "--out", str(out), "--checkpoint", str(bad)], capsys, "does not match", str(bad))
    assert not out.exists()
    (bad / "config.json").unlink()
    _fails(["reconstruct", "--out", str(out), "--checkpoint", str(bad)], capsys, str(bad))
    assert not out.exists()


def test_bench_argument_errors(capsys):
    # the benchmark itself runs in tests/run/test_faults.py::test_bench_from_any_folder_without_the_checkout
    assert cli.main(["bench", "--frames", "two"]) == 1
    assert cli.main(["bench", "--merge", "tome"]) == 1
    assert cli.main(["bench", "--merge", "none"]) == 1          # the registry's one spelling: dense
    assert "choose from dense, fastvggt, httm" in _strip(capsys.readouterr().err)
    assert cli.main(["bench", "--height", "30"]) == 1
    assert cli.main(["bench", "--repeats", "0"]) == 1


@pytest.mark.slow
def test_study_cli(tmp_path, TINY, capsys):
    """`httm-vggt study`: dense + two configs on two small frames: JSON, plot, summary."""
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(2):
        _frame(frames / f"f{i}.png", 56, 42, seed=i)
    out = tmp_path / "s.json"
    argv = ["study", str(frames), *TINY, "--grid", "q=0.2", "kv=0.3", "--options", "paper", "dst_ratio=0.5",
            "--out", str(out), "--width", "56", "--repeats", "1", "--no-point-head", "--quiet"]
    assert cli.main(argv) == 0
    res = json.loads(out.read_text())
    assert [r["name"] for r in res["rows"]] == ["paper q=0.2 kv=0.3", "dst_ratio=0.5 q=0.2 kv=0.3"]
    r = res["rows"][0]
    assert set(r["error"]) >= {"depth", "points", "pose_enc"} and all(v >= 0 for v in r["error"].values())
    assert len(r["q_kept"]) == len(r["layers"]) and r["flops"]["total"] < res["dense"]["flops"]["total"]
    # top-r keeps the paper's token count: keys exactly; query rows up to clusters emptied by their outliers
    assert res["rows"][1]["k_kept"] == r["k_kept"]
    np.testing.assert_allclose(res["rows"][1]["q_kept"], r["q_kept"], atol=1.0)
    assert out.with_suffix(".png").exists()
    assert res["summary"]["paper"] == "paper q=0.2 kv=0.3"
    assert cli.main(argv) == 1                              # an existing --out needs --force
    assert "--force" in capsys.readouterr().err


@pytest.mark.slow
def test_offload_kept_layers_gives_the_same_reconstruction(recon, tmp_path, TINY):
    """--offload-kept-layers over DPT chunks of 2 (the staged run: one program per aggregator segment, the layers
    in host memory) writes the reconstruction of the one-device run without it, and records the setting."""
    _, ref, _ = recon
    out = tmp_path / "off"
    rc = cli.main(["reconstruct", "--out", str(out), "--merge", MERGE, "--offload-kept-layers", "--frames-chunk",
                   "2", "--quiet", "--no-preview", *TINY])
    assert rc == 0
    a, b = np.load(ref / "predictions.npz"), np.load(out / "predictions.npz")
    for k in ("depth", "world_points", "pose_enc", "depth_conf"):
        np.testing.assert_allclose(b[k], a[k], rtol=1e-4, atol=1e-5, err_msg=k)
    run = json.loads((out / "cameras.json").read_text())["run"]
    assert run["offload_kept_layers"] is True
    assert json.loads((ref / "cameras.json").read_text())["run"]["offload_kept_layers"] is False
