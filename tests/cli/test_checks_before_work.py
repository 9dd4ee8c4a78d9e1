"""`httm-vggt reconstruct`: what the arguments and the image files decide is refused before the checkpoint is
resolved or the model loads (a missing checkpoint path would be the error otherwise), with one rule for
options that only shape another."""
import numpy as np
import pytest
from PIL import Image

from httm_jax import cli


def _strip(s):
    return " ".join(s.split())


def _frames(folder, sizes):
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i, (w, h) in enumerate(sizes):
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(folder / f"f{i}.png")
    return folder


def _run(tmp_path, capsys, *argv):
    rc = cli.main(["reconstruct", "--out", str(tmp_path / "o"), "--quiet", "--checkpoint",
                   str(tmp_path / "no_such_checkpoint"), *argv])
    err = _strip(capsys.readouterr().err)
    assert rc == 1 and not (tmp_path / "o").exists()
    assert "no_such_checkpoint" not in err, err          # refused before the checkpoint is looked at
    return err


@pytest.mark.parametrize("option", [["--ba-query-points", "5"], ["--ba-query-frames", "2"],
                                    ["--ba-query-method", "keypoints"], ["--ba-max-error", "3"],
                                    ["--ba-refine-focal"]])
def test_ba_settings_without_ba_are_refused(tmp_path, capsys, option):
    err = _run(tmp_path, capsys, str(_frames(tmp_path / "f", [(56, 28)] * 2)), "--colmap", *option)
    assert f"{option[0]} only applies with --ba: add --ba, or drop {option[0]}" in err, err


def test_export_camera_options_without_an_export_are_refused(tmp_path, capsys):
    err = _run(tmp_path, capsys, str(_frames(tmp_path / "f", [(56, 28)] * 2)), "--shared-camera",
               "--camera-model", "SIMPLE_PINHOLE")
    assert ("--camera-model / --shared-camera only apply with --colmap / --nerfstudio: add one of them, or drop "
            "--camera-model / --shared-camera") in err, err


def test_ba_query_frames_over_the_frame_count(tmp_path, capsys):
    pytest.importorskip("pycolmap", reason="pip install pycolmap")
    err = _run(tmp_path, capsys, str(_frames(tmp_path / "f", [(56, 28)] * 2)), "--colmap", "--ba",
               "--ba-query-frames", "5")
    assert "--ba-query-frames 5 is more than the 2 frames given: pass at most 2" in err, err


def test_shared_camera_with_mixed_sizes(tmp_path, capsys):
    err = _run(tmp_path, capsys, str(_frames(tmp_path / "f", [(56, 28), (56, 28), (70, 28)])), "--colmap",
               "--shared-camera")
    assert "--shared-camera needs frames of one size; these have 2 sizes (56x28 (f0.png), 70x28 (f2.png))" in err


def test_study_refuses_an_output_in_its_frames_folder(tmp_path, capsys):
    frames = _frames(tmp_path / "f", [(56, 28)] * 2)
    for out in (frames / "study.json", tmp_path / "f" / "." / "s.json"):
        rc = cli.main(["study", str(frames), "--out", str(out), "--quiet", "--checkpoint", str(tmp_path / "none")])
        err = _strip(capsys.readouterr().err)
        assert rc == 1 and f"--out {out} lies in {frames}, the folder this command reads frames from" in err, err
        assert "choose --out outside it" in err
    assert sorted(p.name for p in frames.iterdir()) == ["f0.png", "f1.png"]
