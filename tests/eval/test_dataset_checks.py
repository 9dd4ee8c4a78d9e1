"""eval-dataset's inputs checked before any scene runs, each bad file named with the fix: 8-bit depth maps,
all-zero / singular poses, a poses.txt line of 3 numbers, a depth map of another size, a stride longer than
the scene; a resumed run recomputes a scene whose files changed; a stopped run or a full disk leaves no new
--out behind; --q / --kv without an HTTM row refused."""
import errno
import os

import numpy as np
import pytest
from PIL import Image

from test_eval_protocol import H, W, make_nrgbd, make_seven_scenes

from httm_jax import safety
from httm_jax.eval import datasets, runner


def _strip(s):
    return " ".join(s.split())


def test_an_8_bit_single_channel_depth_map_is_refused(tmp_path):
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    bad = root / "kitchen" / "depth" / "depth2.png"
    Image.fromarray(np.full((H, W), 200, np.uint8)).save(bad)
    ref = datasets.list_scenes("nrgbd", root, kf=1)[0]
    for call in (lambda: datasets.check_scene(ref), lambda: datasets.load_scene(ref),
                 lambda: datasets.read_depth_mm(bad)):
        with pytest.raises(datasets.DatasetLayoutError, match=r"depth2\.png is an 8-bit single-channel image "
                                                              r"\(PIL mode L\).*16-bit PNG in millimetres"):
            call()


def test_all_zero_and_singular_poses_are_refused_naming_the_file(tmp_path):
    root = make_seven_scenes(tmp_path / "s", frames=4)
    f = root / "chess" / "seq-01" / "frame-000002.pose.txt"
    np.savetxt(f, np.zeros((4, 4)))
    ref = datasets.list_scenes("7scenes", root, kf=1)[0]
    with pytest.raises(datasets.DatasetLayoutError, match=r"frame-000002\.pose\.txt is all zeros"):
        datasets.check_scene(ref)
    m = np.eye(4)
    m[2, :3] = 0
    np.savetxt(f, m)
    with pytest.raises(datasets.DatasetLayoutError, match=r"frame-000002\.pose\.txt is not invertible"):
        datasets.load_scene(ref)
    n = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    lines = (n / "kitchen" / "poses.txt").read_text().splitlines()
    lines[4:8] = ["0 0 0 0"] * 4
    (n / "kitchen" / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(datasets.DatasetLayoutError, match=r"poses\.txt \(pose 1, non-empty lines 5-8\) is all zeros"):
        datasets.check_scene(datasets.list_scenes("nrgbd", n, kf=1)[0])


def test_a_poses_line_of_three_numbers_is_named(tmp_path):
    n = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    lines = (n / "kitchen" / "poses.txt").read_text().splitlines()
    lines[5] = "1 0 0"
    (n / "kitchen" / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(datasets.DatasetLayoutError, match=r"poses\.txt, non-empty line 6 holds 3 numbers \('1 0 0'\)"):
        datasets.read_nrgbd_poses(n / "kitchen" / "poses.txt")


def test_a_depth_map_of_another_size_names_the_files(tmp_path):
    n = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    Image.fromarray(np.full((100, 700), 2000, np.uint16)).save(n / "kitchen" / "depth" / "depth1.png")
    ref = datasets.list_scenes("nrgbd", n, kf=1)[0]
    with pytest.raises(datasets.DatasetLayoutError) as e:
        datasets.load_scene(ref)
    msg = str(e.value)
    assert "frame 1 of nrgbd kitchen" in msg and "img1.png" in msg and "depth1.png" in msg, msg
    assert f"the colour image is {W}x{H}, resized to its depth map's 700x100" in msg, msg


def test_a_stride_longer_than_the_scene_is_refused_by_name(tmp_path):
    root = make_seven_scenes(tmp_path / "s", frames=4)
    with pytest.raises(datasets.DatasetLayoutError, match=r"--kf 10 over the 4 frame\(s\) of .*seq-01 leaves 1 "
                                                          r"keyframe\(s\); the protocol needs at least 2: "
                                                          r"pass --kf 3 or less"):
        datasets.list_scenes("7scenes", root, kf=10)


def test_every_scene_is_checked_before_the_first_runs(tmp_path):
    """The second scene's missing depth map is found before the model loads (the checkpoint does not exist)."""
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    second = root / "office"
    os.rename(make_nrgbd(tmp_path / "n2", frames=4, nan_frames=()) / "kitchen", second)
    (second / "depth" / "depth3.png").unlink()
    with pytest.raises(datasets.DatasetLayoutError, match=r"office/depth/depth3\.png not found"):
        runner.run("nrgbd", root, str(tmp_path / "no_checkpoint"), out=tmp_path / "o", kf=1)
    assert not (tmp_path / "o").exists()


def _fake_scene_rows(monkeypatch):
    """The model's part replaced by a row of the scene (what a stop or a full disk interrupts is the write)."""
    monkeypatch.setattr(runner, "evaluate_scene",
                        lambda scene, *a, **k: ({"scene": scene.ref.name, "frames": scene.num_frames, "seconds": 0.1,
                                                  "tokens_kept": {"q": 1.0, "kv": 1.0}}, {"gt": None}))


@pytest.mark.parametrize("fault", ["sigint", "disk_full"])
def test_a_stopped_or_full_run_leaves_no_new_out(tmp_path, monkeypatch, fault):
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    _fake_scene_rows(monkeypatch)

    def plot(path, *a, **k):
        if fault == "sigint":
            raise KeyboardInterrupt
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(runner.poses, "plot_trajectories", plot)
    out = tmp_path / "o"
    if fault == "sigint":
        with pytest.raises(KeyboardInterrupt):
            runner.run("nrgbd", root, "ckpt", out=out, kf=1, model=(None, None), log=lambda m: None)
    else:
        with pytest.raises(safety.OutputWriteError) as e:
            runner.run("nrgbd", root, "ckpt", out=out, kf=1, model=(None, None), log=lambda m: None)
        assert "no space left" in str(e.value).lower() and "kitchen" in str(e.value) \
            and "row.json" in str(e.value), str(e.value)
    assert not out.exists(), sorted(str(p) for p in out.rglob("*"))


def test_a_resumed_run_recomputes_a_scene_whose_files_changed(tmp_path, monkeypatch):
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    _fake_scene_rows(monkeypatch)
    monkeypatch.setattr(runner.poses, "plot_trajectories", lambda path, *a, **k: path.write_bytes(b"png"))
    out = tmp_path / "o"
    logs = []
    kw = dict(out=out, kf=1, methods=["dense"], model=(None, None), log=logs.append)
    runner.run("nrgbd", root, "ckpt", **kw)
    row = next(out.glob("runs/*/kitchen/row.json"))
    stamp = row.stat().st_mtime_ns
    logs.clear()
    runner.run("nrgbd", root, "ckpt", **kw)
    assert "0 to run" in logs[0] and row.stat().st_mtime_ns == stamp
    d = root / "kitchen" / "depth" / "depth2.png"
    os.utime(d, ns=(d.stat().st_atime_ns, d.stat().st_mtime_ns + 10**9))
    logs.clear()
    runner.run("nrgbd", root, "ckpt", **kw)
    text = _strip(" ".join(logs))
    assert "kitchen [VGGT]: the scene's files changed since its row" in text and "recomputed" in text, text
    assert "1 to run" in text
    assert row.stat().st_mtime_ns != stamp


@pytest.mark.parametrize("option", [["--q", "0.5"], ["--kv", "0.1"]])
def test_httm_fractions_without_an_httm_row_are_refused(tmp_path, capsys, option):
    from httm_jax.cli import main

    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    rc = main(["eval-dataset", "nrgbd", "--root", str(root), "--checkpoint", str(tmp_path / "none"), "--method",
               "dense", "fastvggt", "--out", str(tmp_path / "o"), "--quiet", *option])
    err = _strip(capsys.readouterr().err)
    assert rc == 1 and f"{option[0]} only applies with --method httm" in err, err
    assert not (tmp_path / "o").exists()


def test_the_signal_guard_takes_back_a_new_out_before_its_first_row(tmp_path, monkeypatch):
    """What the guard does on SIGINT / SIGTERM (safety.cleanup_live, then the process exits without unwinding):
    the new --out, holding only the marker and the row's emptied runs/ folder, is removed."""
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    _fake_scene_rows(monkeypatch)
    out = tmp_path / "o"
    seen = {}

    def plot(path, *a, **k):
        safety.cleanup_live()
        seen["out_left"] = out.exists()
        raise KeyboardInterrupt

    monkeypatch.setattr(runner.poses, "plot_trajectories", plot)
    with pytest.raises(KeyboardInterrupt):
        runner.run("nrgbd", root, "ckpt", out=out, kf=1, model=(None, None), log=lambda m: None)
    assert seen == {"out_left": False}


def _two_scene_root(tmp_path):
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    os.rename(make_nrgbd(tmp_path / "n2", frames=4, nan_frames=()) / "kitchen", root / "office")
    return root


@pytest.mark.parametrize("fault", ["sigint", "disk_full"])
def test_a_stopped_resumed_run_says_which_rows_stay_and_that_it_resumes(tmp_path, monkeypatch, capsys, fault):
    """A run over an earlier --out (2 rows) adds a method; its second new row is stopped (or the disk is full):
    the one line says 3 rows are kept (2 from earlier runs, 1 from this one) and that the same command resumes,
    through the command line and through the signal guard's note (safety.stop_notes)."""
    from httm_jax.cli import main

    root = _two_scene_root(tmp_path)
    _fake_scene_rows(monkeypatch)
    monkeypatch.setattr(runner, "load_model", lambda *a, **k: (None, None))
    out = tmp_path / "o"
    base = ["eval-dataset", "nrgbd", "--root", str(root), "--checkpoint", "ckpt", "--kf", "1", "--out", str(out),
            "--quiet", "--method", "dense"]
    monkeypatch.setattr(runner.poses, "plot_trajectories", lambda path, *a, **k: path.write_bytes(b"png"))
    assert main(base) == 0
    capsys.readouterr()
    plots, guard = [], []

    def plot(path, *a, **k):
        plots.append(path)
        if len(plots) == 1:
            return path.write_bytes(b"png")
        safety.cleanup_live()                     # what the signal guard runs before its line
        guard.extend(safety.stop_notes())
        if fault == "sigint":
            raise KeyboardInterrupt
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(runner.poses, "plot_trajectories", plot)
    rc = main(base + ["fastvggt"])
    err = _strip(capsys.readouterr().err)
    kept = f"3 scene row(s) kept in {out} (2 from earlier runs, 1 from this one); the same command again resumes " \
           "with the 1 left"
    assert rc == (130 if fault == "sigint" else 1), err
    assert kept in err and len(err.splitlines()) == 1, err
    assert ("interrupted" in err) if fault == "sigint" else ("no space left" in err.lower() and "row.json" in err), err
    assert guard == [kept]
    assert len(list(out.glob("runs/*/*/row.json"))) == 3
    monkeypatch.setattr(runner.poses, "plot_trajectories", lambda path, *a, **k: path.write_bytes(b"png"))
    logs = []
    runner.run("nrgbd", root, "ckpt", out=out, kf=1, methods=["dense", "fastvggt"], model=(None, None),
               log=logs.append)
    assert "1 to run (3 already in" in logs[0], logs


def test_a_stop_before_any_row_still_says_nothing_was_written(tmp_path, monkeypatch, capsys):
    from httm_jax.cli import main

    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    _fake_scene_rows(monkeypatch)
    monkeypatch.setattr(runner, "load_model", lambda *a, **k: (None, None))

    def plot(path, *a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner.poses, "plot_trajectories", plot)
    out = tmp_path / "o"
    assert main(["eval-dataset", "nrgbd", "--root", str(root), "--checkpoint", "ckpt", "--kf", "1", "--out", str(out),
                 "--quiet", "--method", "dense"]) == 130
    assert "interrupted; nothing was written" in capsys.readouterr().err and not out.exists()


# ---------------------------------------------------------------- --devices N

def test_sharding_rule_of_each_method():
    """HTTM splits over D devices only when a device's frames are a multiple of its temporal block (30); dense
    and FastVGGT whenever D divides the frames."""
    httm, dense, fast = (runner.method(n) for n in ("httm", "dense", "fastvggt"))
    for m in (httm, dense, fast):
        runner.check_devices(m, 120, 2)               # 60 frames a device: two whole groups of 30
        runner.check_devices(m, 100, 1)
    for m in (dense, fast):
        runner.check_devices(m, 100, 2)
        with pytest.raises(ValueError, match=r"kitchen: 7 frames cannot be split evenly over 2 devices"):
            runner.check_devices(m, 7, 2, "kitchen")
    for frames, devices, local in ((100, 2, 50), (1000, 8, 125), (20, 2, 10), (30, 2, 15)):
        with pytest.raises(ValueError) as e:
            runner.check_devices(httm, frames, devices, "chess/seq-01")
        msg = _strip(str(e.value))
        assert msg.startswith(f"chess/seq-01: --devices {devices} would change the HTTM (q 0.2, kv 0.3) method"), msg
        assert "must give the numbers of one device" in msg and f"are {local} a device" in msg, msg
        assert "--devices 1" in msg and f"multiple of {30 * devices}" in msg, msg


def test_devices_for_httm_refused_before_the_model_loads(tmp_path, monkeypatch):
    """NRGBD: 4 keyframes over 2 devices (2 a device, HTTM's block 30): refused before the model loads, the
    scene named; the dense rows of the same run go on (the model's part faked)."""
    root = make_nrgbd(tmp_path / "n", frames=4, nan_frames=())
    calls = []
    monkeypatch.setattr(runner, "load_model", lambda *a, **k: calls.append("load") or (None, None))
    with pytest.raises(ValueError, match=r"kitchen: --devices 2 would change the HTTM"):
        runner.run("nrgbd", root, "ckpt", out=tmp_path / "o", kf=1, methods=["dense", "httm"], devices=2,
                   log=lambda m: None)
    assert calls == [] and not (tmp_path / "o").exists()
    _fake_scene_rows(monkeypatch)
    monkeypatch.setattr(runner.poses, "plot_trajectories", lambda path, *a, **k: path.write_bytes(b"png"))
    runner.run("nrgbd", root, "ckpt", out=tmp_path / "o", kf=1, methods=["dense"], devices=2, log=lambda m: None)
    assert calls == ["load"]
