"""`eval-dataset scannet` checks every scene's files before the first scene runs, as 7-Scenes / NRGBD do
(httm_jax.eval.scannet.check_scene, called where datasets.check_scene is): a second scene without a pose file,
with an unreadable colour image, without its mesh or a depth map, is refused before the model is loaded, the
message naming the file."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from PIL import Image

import scannet_synth as synth
from httm_jax.eval import runner, scannet
from httm_jax.eval.datasets import DatasetLayoutError

SECOND = "scene0001_00"


@pytest.fixture(scope="module")
def two_scenes(tmp_path_factory):
    """(ROOT, MESHES) with two complete synthetic scenes (the second a copy of the first)."""
    d = tmp_path_factory.mktemp("scannet2")
    root, meshes = d / "scans_test", d / "scans"
    synth.make_scannet(root, meshes)
    shutil.copytree(root / synth.SCENE, root / SECOND)
    (meshes / SECOND).mkdir()
    shutil.copy(meshes / synth.SCENE / f"{synth.SCENE}_vh_clean_2.ply", meshes / SECOND / f"{SECOND}_vh_clean_2.ply")
    return root, meshes


@pytest.fixture
def layout(two_scenes, tmp_path):
    """A fresh copy of both scenes to break."""
    root, meshes = (tmp_path / p.name for p in two_scenes)
    for src, dst in zip(two_scenes, (root, meshes)):
        shutil.copytree(src, dst)
    return root, meshes


def _garbage(path):
    path.write_bytes(b"not an image")


def _eight_bit(path):
    Image.fromarray(np.full((480, 640), 200, np.uint8)).save(path)


BREAKS = {                            # what is broken in the second scene -> what the message must name
    "pose": (lambda s, m: (s / "pose" / "4.txt").unlink(), rf"pose file \S*{SECOND}/pose/4\.txt not found for colour "
                                                             rf"image \S*{SECOND}/color/4\.jpg"),
    "colour": (lambda s, m: _garbage(s / "color" / "1.jpg"), rf"cannot read colour image \S*{SECOND}/color/1\.jpg"),
    "mesh": (lambda s, m: m.unlink(), rf"ground-truth mesh \S*{SECOND}_vh_clean_2\.ply not found"),
    "mesh not a PLY": (lambda s, m: m.write_text("solid\n"), rf"{SECOND}_vh_clean_2\.ply is not a PLY file"),
    "depth": (lambda s, m: (s / "depth" / "4.png").unlink(), rf"depth map \S*{SECOND}/depth/4\.png not found"),
    "8-bit depth": (lambda s, m: _eight_bit(s / "depth" / "7.png"), rf"{SECOND}/depth/7\.png is an 8-bit"),
    "intrinsics": (lambda s, m: (s / "intrinsic" / "intrinsic_depth.txt").unlink(),
                   rf"depth intrinsics \S*{SECOND}/intrinsic/intrinsic_depth\.txt not found"),
}


def _no_model(monkeypatch):
    """The model's part replaced by a record of its calls: a refused run must never reach it."""
    calls = []
    monkeypatch.setattr(runner, "load_model", lambda *a, **k: calls.append("load_model") or (None, None))
    monkeypatch.setattr(runner, "evaluate_scene", lambda scene, *a, **k: calls.append(scene.ref.name) or (
        {"scene": scene.ref.name, "frames": scene.num_frames, "seconds": 0.1, "tokens_kept": {"q": 1.0, "kv": 1.0}},
        None))
    return calls


@pytest.mark.parametrize("broken", list(BREAKS))
def test_a_bad_second_scene_is_refused_before_the_model_loads(layout, tmp_path, monkeypatch, broken):
    root, meshes = layout
    calls = _no_model(monkeypatch)
    brk, message = BREAKS[broken]
    brk(root / SECOND, meshes / SECOND / f"{SECOND}_vh_clean_2.ply")
    out = tmp_path / "o"
    with pytest.raises(DatasetLayoutError, match=message):
        runner.run("scannet", root, "ckpt", out=out, gt_mesh=meshes, frames=4, num_scenes=2, methods=["dense"],
                   log=lambda m: None)
    assert calls == [] and not out.exists()


def test_the_intact_scenes_pass_and_run(layout, tmp_path, monkeypatch):
    root, meshes = layout
    calls = _no_model(monkeypatch)
    refs = scannet.list_scenes(root, meshes, num_scenes=2)
    assert [scannet.check_scene(r, 4) for r in refs] == [4, 4]
    assert scannet.check_scene(refs[0], 100) == 7                  # every usable frame: ids 0 1 2 4 5 7 9
    runner.run("scannet", root, "ckpt", out=tmp_path / "o", gt_mesh=meshes, frames=4, num_scenes=2, methods=["dense"],
               log=lambda m: None)
    assert calls == ["load_model", synth.SCENE, SECOND]


def test_a_scene_the_protocol_skips_passes_the_check(tmp_path):
    """No valid pose: not a layout error (the run skips it with a warning, as FastVGGT's script does)."""
    meshes = tmp_path / "m"
    synth.make_scannet(tmp_path / "a", meshes, ids=(0, 1, 2, 3), no_image=(), inf_pose=(0, 1, 2, 3), nan_pose=(),
                       depth=False)
    assert scannet.check_scene(scannet.list_scenes(tmp_path / "a", meshes)[0]) == 0
