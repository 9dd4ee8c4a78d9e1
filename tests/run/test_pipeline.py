"""The reconstruction pipeline end to end with the tiny model (tests/fixtures/tiny), on 3 small frames
(518 x 42 after preprocessing): the CLI with --colmap --glb (each output opened by its consumer), the Python
API giving the same numbers as the CLI, video input from a clip the test encodes itself (same frame shape,
so the compiled executable is reused), and one-line messages for missing extras."""
import dataclasses
import json
import pathlib
import sys

import numpy as np
import pytest
from PIL import Image

from httm_jax import safety
from httm_jax import cli
from httm_jax import run as pipeline

FIX = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "tiny"


@pytest.fixture(scope="module")
def ckpt(tiny_checkpoint):
    """The tiny golden model converted with the real converter (conftest.tiny_checkpoint)."""
    return tiny_checkpoint


def _scene(i, w=1036, h=84):
    """A frame of a moving pattern (so video frames differ)."""
    v, u = np.mgrid[0:h, 0:w]
    img = np.stack([(u * 255 // w), (v * 255 // h), np.full_like(u, 40)], -1).astype(np.uint8)
    img[:, 60 * i: 60 * i + 50, 2] = 255
    return img


@pytest.fixture(scope="module")
def frames_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("frames")
    for i in range(3):
        Image.fromarray(_scene(i)).save(d / f"f{i}.png")
    return d


@pytest.fixture(scope="module")
def cli_recon(tmp_path_factory, ckpt, frames_dir):
    out = tmp_path_factory.mktemp("run") / "rec"
    rc = cli.main(["reconstruct", str(frames_dir), "--out", str(out), "--checkpoint", str(ckpt), "--colmap", "--glb",
                   "--conf-threshold", "30", "--no-preview", "--quiet"])
    assert rc == 0
    return out


@pytest.mark.slow
def test_cli_writes_colmap_and_glb_that_their_consumers_read(cli_recon, frames_dir):
    from httm_jax.utils.preprocess import intrinsics_to_original

    out = cli_recon
    names = sorted(p.name for p in out.iterdir())
    assert names == [safety.MARKER, "cameras.json", "images", "points.ply", "predictions.npz", "scene.glb", "sparse"]
    pred = np.load(out / "predictions.npz")
    s, h, w = pred["depth"].shape[:3]
    assert (s, h, w) == (3, 42, 518)
    pycolmap = pytest.importorskip("pycolmap", reason="pip install pycolmap")
    from httm_jax.io.export import unusable_cameras

    model = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    usable = [i for i in range(s) if not unusable_cameras(pred["extrinsics"], pred["intrinsics"])[i]]
    assert usable and len(model.images) == len(usable)            # unusable predicted cameras are left out
    # the COLMAP model describes the input images (original size), images/ holds the inputs themselves
    k0 = intrinsics_to_original(pred["intrinsics"], pred["preprocess"])
    by_name = {img.name: img for img in model.images.values()}
    for i in usable:
        img = by_name[f"f{i}.png"]
        cam = model.cameras[img.camera_id]
        assert (cam.width, cam.height) == tuple(pred["original_size_wh"][i])
        k = k0[i]
        np.testing.assert_allclose(cam.params, [k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5], rtol=1e-6)
        pose = img.cam_from_world() if callable(img.cam_from_world) else img.cam_from_world
        np.testing.assert_allclose(pose.matrix(), pred["extrinsics"][i], atol=1e-5)
        assert (out / "images" / img.name).read_bytes() == (frames_dir / img.name).read_bytes()
    conf = pred["depth_conf"]
    depth_points = np.all(np.isfinite(pred["world_points_from_depth"]), -1)  # frames with unusable cameras: none
    assert len(model.points3D) == int(np.sum((conf >= np.percentile(conf, 30)) & depth_points))
    trimesh = pytest.importorskip("trimesh", reason="pip install trimesh")
    scene = trimesh.load(out / "scene.glb")
    from httm_jax.io.export import read_ply

    assert len(scene.geometry["points"].vertices) == len(read_ply(out / "points.ply")[0])   # points.ply's points
    assert sorted(k for k in scene.geometry if k.startswith("camera_")) == [f"camera_{i:03d}" for i in range(s)]
    cams = json.loads((out / "cameras.json").read_text())
    assert all("time_s" not in f for f in cams["frames"]) and "video" not in cams["run"]


@pytest.mark.slow
def test_python_api_matches_the_cli(cli_recon, ckpt, frames_dir, tmp_path):
    from httm_jax import load_pretrained
    from httm_jax.ops.config import HTTMConfig

    model, params = load_pretrained(str(ckpt), dtype=None)
    model = model.clone(config=dataclasses.replace(model.config, merge=HTTMConfig()))
    rec = pipeline.reconstruct([frames_dir], model, params)
    pred = np.load(cli_recon / "predictions.npz")
    for k in ("depth", "depth_conf", "world_points", "extrinsics", "intrinsics", "world_points_from_depth"):
        np.testing.assert_allclose(getattr(rec, k), pred[k], rtol=1e-5, atol=1e-6, err_msg=k)
    np.testing.assert_array_equal(rec.images, pred["images"])
    assert rec.frame_names == ["f0.png", "f1.png", "f2.png"] and rec.frame_times is None
    info = rec.save(tmp_path / "api", preview=False)
    assert info["files"] == ["predictions.npz", "points.ply", "cameras.json"]
    back = pipeline.Reconstruction.load(tmp_path / "api")
    np.testing.assert_array_equal(back.depth, rec.depth)
    assert back.frame_names == rec.frame_names and back.mode == "crop"


def test_one_step_forward_drops_the_echo_and_donates_the_batch(ckpt):
    """The pipeline's one-step program is model.apply(..., return_images=False) with the batch donated: XLA
    aliases the batch's device copy to world_points (the one output of its shape), the outputs equal
    model.apply's less `images`, and a host batch can be run twice (each call transfers a fresh copy)."""
    import jax

    from httm_jax import load_pretrained

    model, params = load_pretrained(str(ckpt), dtype=None)
    batch = np.random.default_rng(0).uniform(size=(1, 2, 28, 42, 3)).astype(np.float32)
    forward = pipeline.compile_forward(model.config, params, batch)
    memory = forward.compiled.memory_analysis()
    assert memory.alias_size_in_bytes == batch.nbytes
    out = pipeline.run_forward(forward, params, batch)
    again = pipeline.run_forward(forward, params, batch)
    ref = jax.jit(model.apply)(params, batch)
    assert set(ref) - set(out) == {"images"} and "images" not in out
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(ref[k]), err_msg=k)
        np.testing.assert_array_equal(np.asarray(again[k]), np.asarray(out[k]), err_msg=k)


@pytest.mark.slow
def test_long_runs_report_steps_and_an_eta_with_the_same_outputs(cli_recon, ckpt, frames_dir, tmp_path, capsys):
    # 3 frames in DPT chunks of 2: aggregator, camera head, 2 chunks per head (the last overlapping).
    out = tmp_path / "rec"
    assert cli.main(["reconstruct", str(frames_dir), "--out", str(out), "--checkpoint", str(ckpt),
                     "--frames-chunk", "2", "--no-preview"]) == 0
    err = " ".join(capsys.readouterr().err.split())
    assert "inference: depth head 1/2 took" in err and "ETA" in err and "for the 3 chunk(s) left" in err
    staged, single = np.load(out / "predictions.npz"), np.load(cli_recon / "predictions.npz")
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        np.testing.assert_allclose(staged[k], single[k], rtol=1e-5, atol=1e-6, err_msg=k)

    from httm_jax import load_pretrained

    model, params = load_pretrained(str(ckpt), dtype=None)
    steps = []
    pipeline.reconstruct([frames_dir], model, params, frames_chunk=2, on_step=lambda *a: steps.append(a))
    assert steps == [("aggregator", 1, 6), ("camera head", 2, 6), ("depth head 1/2", 3, 6),
                     ("depth head 2/2", 4, 6), ("point head 1/2", 5, 6), ("point head 2/2", 6, 6)]


def _write_clip(path, n=15, rate=10):
    av = pytest.importorskip("av", reason="pip install 'httm-jax[video]' (PyAV) for video input")
    with av.open(str(path), "w") as c:
        stream = c.add_stream("mpeg4", rate=rate)
        stream.width, stream.height, stream.pix_fmt = 1036, 84, "yuv420p"
        for i in range(n):
            for packet in stream.encode(av.VideoFrame.from_ndarray(_scene(i % 8), format="rgb24")):
                c.mux(packet)
        for packet in stream.encode():
            c.mux(packet)


@pytest.mark.slow
def test_video_input_samples_frames_and_records_their_times(ckpt, tmp_path):
    clip = tmp_path / "clip.mp4"
    _write_clip(clip)                                  # 1.5 s at 10 fps
    frames = pipeline.load_frames([clip], fps=4, max_frames=3)
    assert frames.times_s == [0.0, 0.3, 0.5] and frames.names == ["clip_00000", "clip_00001", "clip_00002"]
    assert frames.images.shape == (3, 42, 518, 3) and frames.original_size_wh.tolist() == [[1036, 84]] * 3
    out = tmp_path / "rec"
    assert cli.main(["reconstruct", str(clip), "--fps", "2", "--out", str(out), "--checkpoint", str(ckpt),
                     "--colmap", "--no-preview", "--quiet"]) == 0
    cams = json.loads((out / "cameras.json").read_text())
    assert [f["time_s"] for f in cams["frames"]] == [0.0, 0.5, 1.0]
    assert cams["run"]["video"]["fps"] == 2.0 and cams["run"]["video"]["path"] == str(clip)
    pred = np.load(out / "predictions.npz")
    np.testing.assert_array_equal(pred["frame_times"], [0.0, 0.5, 1.0])
    from httm_jax.io.export import unusable_cameras

    bad = unusable_cameras(pred["extrinsics"], pred["intrinsics"])     # left out of the COLMAP export
    assert sorted(p.name for p in (out / "images").iterdir()) == [f"clip_{i:05d}.png" for i in range(3) if not bad[i]]


def test_bad_video_arguments(tmp_path, capsys, frames_dir):
    with pytest.raises(ValueError, match="video input only"):
        pipeline.load_frames([frames_dir], fps=2)
    clip = tmp_path / "clip.mp4"
    _write_clip(clip, n=3)
    with pytest.raises(ValueError, match="only input"):
        pipeline.load_frames([clip, frames_dir])
    with pytest.raises(ValueError, match="--fps"):
        pipeline.load_frames([clip], fps=0)
    (tmp_path / "bad.mp4").write_bytes(b"not a video")
    assert cli.main(["reconstruct", str(tmp_path / "bad.mp4"), "--out", str(tmp_path / "o"), "--quiet"]) == 1
    assert "cannot open video" in capsys.readouterr().err and not (tmp_path / "o").exists()


@pytest.mark.parametrize("module, argv_extra, extra", [("av", [], "video"), ("trimesh", ["--glb"], "glb")])
def test_missing_extra_is_one_line(monkeypatch, tmp_path, capsys, frames_dir, module, argv_extra, extra):
    monkeypatch.setitem(sys.modules, module, None)              # import -> ImportError
    inputs = [str(tmp_path / "clip.mp4")] if module == "av" else [str(frames_dir)]
    if module == "av":
        (tmp_path / "clip.mp4").write_bytes(b"")
    rc = cli.main(["reconstruct", *inputs, "--out", str(tmp_path / "o"), *argv_extra, "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and f"pip install 'httm-jax[{extra}]'" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
