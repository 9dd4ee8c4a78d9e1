"""Every command as safe as `reconstruct`: no writer replaces a user's file or an input, nothing half-written
is left, every eval input is validated up front, nothing non-finite is reported as a result, every option
does what it says. In-process through cli.main (one line per refusal, exit 1, no traceback) unless a real
signal or a real small tmpfs is needed."""
from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from PIL import Image

from httm_jax import cli, safety
from httm_jax.safety import temps
from httm_jax.io import export

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _ls(p):
    return sorted(x.name for x in pathlib.Path(p).iterdir())


def _strip(s):
    return " ".join(s.split())


def _fails(capsys, argv, *needles):
    got = cli.main(argv)
    err = _strip(capsys.readouterr().err)
    assert got == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, (n, err)
    return err


def _recon_arrays(s=2, h=14, w=28, seed=0):
    rng = np.random.default_rng(seed)
    ext = np.zeros((s, 3, 4), np.float32)
    ext[:, :, :3] = np.eye(3)
    ext[:, 0, 3] = -np.arange(s)
    intr = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]], np.float32)[None].repeat(s, 0)
    conf = np.tile(np.arange(h * w, dtype=np.float32).reshape(h, w) + 1.0, (s, 1, 1))
    return {"depth": rng.uniform(1, 2, (s, h, w, 1)).astype(np.float32), "depth_conf": conf,
            "world_points": rng.normal(size=(s, h, w, 3)).astype(np.float32), "world_points_conf": conf,
            "extrinsics": ext, "intrinsics": intr, "pose_enc": np.zeros((s, 9), np.float32),
            "images": rng.uniform(0, 1, (s, h, w, 3)).astype(np.float32),
            "original_size_wh": np.array([[w, h]] * s), "mode": np.array("crop")}


def _recon(folder, **kw):
    arrays = _recon_arrays(**kw)
    export.write_reconstruction(folder, arrays, [f"f{i}.png" for i in range(arrays["depth"].shape[0])],
                                preview=False)
    return folder


def _mount_tmpfs(path: pathlib.Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


# ================================================================================ the safe-output helper
def test_file_outputs_are_replaced_only_when_ours_and_forced(tmp_path):
    user = tmp_path / "notes.json"
    user.write_text('{"mine": 1}')
    for force in (False, True):
        with pytest.raises(safety.UnsafeOutputError, match="not a file we wrote"):
            safety.write_output_file(user, "{}", force=force)
    assert user.read_text() == '{"mine": 1}'
    ours = tmp_path / "ours.json"
    safety.write_output_file(ours, safety.signed_json({"a": 1}, "test"))
    assert safety.is_ours(ours)
    with pytest.raises(safety.UnsafeOutputError, match="pass --force"):
        safety.write_output_file(ours, "{}")
    safety.write_output_file(ours, safety.signed_json({"a": 2}, "test"), force=True)
    assert json.loads(ours.read_text())["a"] == 2
    (tmp_path / "d").mkdir()
    with pytest.raises(safety.UnsafeOutputError, match="is a folder"):
        safety.check_output_file(tmp_path / "d", force=True)
    os.mkfifo(tmp_path / "fifo.json")
    with pytest.raises(safety.UnsafeOutputError, match="not a regular file"):
        safety.check_output_file(tmp_path / "fifo.json", force=True)
    (tmp_path / "link.json").symlink_to(ours)
    with pytest.raises(safety.UnsafeOutputError, match="symbolic link"):
        safety.check_output_file(tmp_path / "link.json", force=True)
    with pytest.raises(safety.UnsafeOutputError, match="is the input"):        # even a file of ours
        safety.check_output_file(ours, force=True, inputs=[ours])
    # a failed writer leaves nothing: no temporary, no folder created for it
    with pytest.raises(RuntimeError):
        with safety.atomic_file(tmp_path / "new" / "deep" / "x.png") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("boom")
    assert _ls(tmp_path) == ["d", "fifo.json", "link.json", "notes.json", "ours.json"]


def test_stale_trash_and_temporaries_of_a_killed_run_are_recognised(tmp_path, monkeypatch):
    dead = 2**22 + 12345                                   # above pid_max's default: no such process
    while temps._pid_alive(dead):
        dead += 1
    trash = tmp_path / f"..ck.httm-tmp-{dead}-ab12cd34.httm-trash-{dead}-ef56ab78"
    (trash / "params" / "a" / "b").mkdir(parents=True)
    tmpfile = tmp_path / f".v.html.httm-tmp-{dead}-0a0b0c0d"
    tmpfile.write_text("half")
    assert temps.parse_temp_name(trash.name) == ("ck", "httm-trash", dead)
    notes = safety.clean_stale(tmp_path / "ck") + safety.clean_stale(tmp_path / "v.html")
    assert len(notes) == 2 and all("killed" in n for n in notes), notes
    assert _ls(tmp_path) == []
    # the trash a removal makes carries our PID (a later run can attribute it)
    (tmp_path / "x").mkdir()
    seen = []
    real_rmtree = shutil.rmtree
    monkeypatch.setattr(shutil, "rmtree", lambda p, **k: (seen.append(pathlib.Path(p).name), real_rmtree(p, **k)))
    safety.remove_tree(tmp_path / "x", settle=0.0)
    monkeypatch.undo()
    assert temps.parse_temp_name(seen[0]) == ("x", "httm-trash", os.getpid()) and _ls(tmp_path) == []


# ================================================================================ lost or left behind
def test_reconstruct_force_refuses_our_folder_holding_a_users_file(tmp_path, capsys, tiny_checkpoint):
    rec = _recon(tmp_path / "REC")
    (rec / "my_notes.txt").write_text("keep")
    frame = tmp_path / "a.png"
    Image.new("RGB", (28, 14)).save(frame)
    _fails(capsys, ["reconstruct", str(frame), "--out", str(rec), "--force", "--checkpoint", str(tiny_checkpoint),
                    "--quiet"], "also holds my_notes.txt", "which we did not write")
    assert (rec / "my_notes.txt").read_text() == "keep" and "predictions.npz" in _ls(rec)
    marker = json.loads((rec / safety.MARKER).read_text())
    assert set(marker["entries"]) == {safety.MARKER, "predictions.npz", "points.ply", "cameras.json"}


def test_view_never_overwrites_an_input_or_a_folder(tmp_path, capsys):
    rec = _recon(tmp_path / "REC")
    npz = (rec / "predictions.npz").read_bytes()
    _fails(capsys, ["view", str(rec), "--out", str(rec / "predictions.npz"), "--force"], "is the input")
    (tmp_path / "D").mkdir()
    _fails(capsys, ["view", str(rec), "--out", str(tmp_path / "D"), "--force"], "is a folder")
    (rec / "user.html").write_text("<html>mine</html>")
    _fails(capsys, ["view", str(rec), "--out", str(rec / "user.html"), "--force"], "part of the input")
    assert (rec / "predictions.npz").read_bytes() == npz and _ls(tmp_path / "D") == []
    assert cli.main(["view", str(rec), "--quiet"]) == 0
    _fails(capsys, ["view", str(rec)], "pass --force")
    assert cli.main(["view", str(rec), "--force", "--quiet"]) == 0 and safety.is_ours(rec / "viewer.html")
    # a missing folder is named as the user wrote it (no internal temporary)
    err = _fails(capsys, ["view", str(tmp_path / "nope")], f"no reconstruction at {tmp_path / 'nope'}")
    assert "httm-tmp" not in err and ".partial" not in err
    # all-NaN points: refused, no 0-point page
    nan = _recon(tmp_path / "NAN")
    with np.load(nan / "predictions.npz") as z:
        arrays = dict(z)
    arrays["world_points_from_depth"][:] = np.nan
    export.write_npz(nan / "predictions.npz", arrays)
    _fails(capsys, ["view", str(nan)], "no point to show", "NaN")
    assert "viewer.html" not in _ls(nan)
    assert [n for n in _ls(tmp_path) if n.startswith(".")] == []


def _gt_npz(path, s=2, h=14, w=28, **fields):
    ext = np.zeros((s, 3, 4))
    ext[:, :, :3] = np.eye(3)
    ext[:, 0, 3] = -np.arange(s)
    rng = np.random.default_rng(1)
    base = {"extrinsics": ext, "frames": np.array([f"f{i}.png" for i in range(s)]),
            "world_points": rng.normal(size=(s, h, w, 3))}
    base.update(fields)
    np.savez(path, **{k: v for k, v in base.items() if v is not None})
    return path


def test_eval_json_is_checked_before_work_and_never_an_input(tmp_path, capsys):
    rec = _recon(tmp_path / "REC")
    gt = _gt_npz(tmp_path / "gt.npz")
    user = tmp_path / "metrics.json"
    user.write_text("my numbers")
    for extra in ([], ["--force"]):
        _fails(capsys, ["eval", str(rec), str(gt), "--json", str(user), *extra], "--json", "not a file we wrote")
    _fails(capsys, ["eval", str(rec), str(gt), "--json", str(rec / "predictions.npz"), "--force"],
           "is part of the input")
    _fails(capsys, ["eval", str(rec), str(gt), "--json", str(gt), "--force"], "is the input")
    out = tmp_path / "m.json"
    assert cli.main(["eval", str(rec), str(gt), "--json", str(out), "--quiet"]) == 0
    first = json.loads(out.read_text())
    assert first["written_by"].startswith("httm_jax eval") and first["num_frames"] == 2
    _fails(capsys, ["eval", str(rec), str(gt), "--json", str(out)], "pass --force")
    assert cli.main(["eval", str(rec), str(gt), "--json", str(out), "--force", "--quiet"]) == 0
    assert user.read_text() == "my numbers" and [n for n in _ls(tmp_path) if n.startswith(".")] == []


def test_view_and_eval_on_a_full_disk_leave_nothing(tmp_path, capsys):
    rec = _recon(tmp_path / "REC")
    gt = _gt_npz(tmp_path / "gt.npz")
    small = tmp_path / "small"
    if not _mount_tmpfs(small, "1m"):
        pytest.skip("needs mount rights for a real small tmpfs")
    try:
        free = os.statvfs(small).f_bavail * os.statvfs(small).f_frsize
        (small / "filler").write_bytes(bytes(max(free - 8_192, 0)))     # room for the probe, not the page
        err = _fails(capsys, ["view", str(rec), "--out", str(small / "v.html")],
                     f"no space left on device while writing {small / 'v.html'}")
        assert len(err.splitlines()) == 1
        assert _ls(small) == ["filler"]
        (small / "filler").write_bytes(bytes(free))                      # full: refused before any work
        rc = cli.main(["eval", str(rec), str(gt), "--json", str(small / "m.json"), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 1 and "no space left on device" in err and "Traceback" not in err, err
        assert _ls(small) == ["filler"]
    finally:
        subprocess.run(["umount", "-l", str(small)], check=False)


def test_bench_and_study_outputs_checked_before_any_work(tmp_path, capsys):
    user = tmp_path / "lat.json"
    user.write_text("mine")
    _fails(capsys, ["bench", "--frames", "2", "--json", str(user)], "not a file we wrote")
    _fails(capsys, ["bench", "--frames", "2", "--json", str(user), "--force"], "not a file we wrote")
    frames = tmp_path / "frames"
    frames.mkdir()
    Image.new("RGB", (28, 14)).save(frames / "a.png")
    (tmp_path / "st.png").write_bytes(b"\x89PNG my plot")
    _fails(capsys, ["study", str(frames), "--out", str(tmp_path / "st.json"), "--force"], "st.png",
           "not a file we wrote")
    for argv, needle in ((["--repeats", "0"], "--repeats 0 must be >= 1"),
                         (["--max-frames", "0"], "--max-frames 0 must be >= 1"),
                         (["--max-frames", "-1"], "--max-frames -1 must be >= 1"),
                         (["--width", "0"], "--width 0 must be a positive multiple of 14")):
        _fails(capsys, ["study", str(frames), "--out", str(tmp_path / "s2.json"), *argv], needle)
    for cmd in ("reconstruct", "study"):
        with pytest.raises(SystemExit) as e:                # argparse: usage error, exit 2, naming the option
            cli.main([cmd, str(frames), "--out", str(tmp_path / "o"), "--seed", "-5"])
        err = _strip(capsys.readouterr().err)
        assert e.value.code == 2 and "argument --seed: -5 must be >= 0" in err, err
    assert user.read_text() == "mine" and _ls(tmp_path) == ["frames", "lat.json", "st.png"]


# ================================================================================ inputs
def test_unreadable_frame_entries_and_fifos_are_named(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    Image.new("RGB", (28, 14)).save(frames / "a.png")
    os.mkfifo(frames / "b.png")
    _fails(capsys, ["reconstruct", str(frames), "--out", str(tmp_path / "o")], "b.png", "FIFO")
    _fails(capsys, ["reconstruct", str(frames / "b.png"), "--out", str(tmp_path / "o")], "b.png", "FIFO")
    os.unlink(frames / "b.png")
    (frames / "c.png").symlink_to(tmp_path / "gone.png")
    _fails(capsys, ["reconstruct", str(frames), "--out", str(tmp_path / "o")], "c.png", "broken symbolic link")
    assert not (tmp_path / "o").exists()


_EVAL_CASES = [
    # (GT npz fields, needle): every field checked up front, one line naming the field and its shape
    ({"frames": np.array(["f0.png", "f1.png", "f2.png"])}, "`frames` has shape [3]"),
    ({"world_points": np.zeros((1, 14, 28, 3))}, "`world_points` has shape [1, 14, 28, 3]"),
    ({"frames": np.array("f0.png")}, "`frames` has shape []"),
    ({"extrinsics": np.eye(4)[:3]}, "`extrinsics` has shape [3, 4]"),
    ({"mask": np.ones((2, 7, 28), bool)}, "`mask` has shape [2, 7, 28]"),
    ({"extrinsics": np.full((2, 3, 4), np.nan)}, "`extrinsics` has shape [2, 3, 4] (float64): 24 NaN/Inf"),
    ({"world_points": None, "depth": np.ones((2, 14, 28)), "intrinsics": np.eye(2)[None].repeat(2, 0)},
     "`intrinsics` has shape [2, 2, 2]"),
    ({"world_points": None, "depth": np.ones((2, 14, 28)), "intrinsics": np.zeros((2, 3, 3))}, "focal length <= 0"),
    ({"frames": np.array([{"a": 1}, None], dtype=object)}, "`frames` cannot be read (it holds pickled Python"),
]


def test_eval_inputs_validated_up_front(tmp_path, capsys):
    rec = _recon(tmp_path / "REC", s=2)
    for i, (fields, needle) in enumerate(_EVAL_CASES):
        _fails(capsys, ["eval", str(rec), str(_gt_npz(tmp_path / f"g{i}.npz", **fields))], needle)
    (tmp_path / "garbage.npz").write_bytes(b"\x80\x04not a zip")
    _fails(capsys, ["eval", str(rec), str(tmp_path / "garbage.npz")], "garbage.npz is not a readable .npz")
    # a GT folder: poses.txt of the wrong count names the file; a zero / NaN depth scale names the option
    g = tmp_path / "gtdir"
    (g / "depth").mkdir(parents=True)
    for n in ("f0", "f1"):
        Image.fromarray(np.full((14, 28), 1500, np.uint16)).save(g / "depth" / f"{n}.png")
    np.savetxt(g / "intrinsics.txt", [[20, 0, 14], [0, 20, 7], [0, 0, 1]])
    np.savetxt(g / "poses.txt", np.eye(4)[None].repeat(3, 0).reshape(-1, 4))
    _fails(capsys, ["eval", str(rec), str(g)], f"{g / 'poses.txt'} holds 48 numbers", "2 depth maps")
    np.savetxt(g / "poses.txt", np.eye(4)[None].repeat(2, 0).reshape(-1, 4))
    for scale in ("0", "nan", "-3"):
        _fails(capsys, ["eval", str(rec), str(g), "--depth-scale", scale], f"--depth-scale {float(scale)}")
    # too few valid points: the cause is named
    Image.fromarray(np.zeros((14, 28), np.uint16)).save(g / "depth" / "f0.png")
    Image.fromarray(np.zeros((14, 28), np.uint16)).save(g / "depth" / "f1.png")
    _fails(capsys, ["eval", str(rec), str(g)], "no ground-truth depth is valid", "--depth-scale 1000")
    _fails(capsys, ["eval", str(rec), str(_gt_npz(tmp_path / "m.npz", mask=np.zeros((2, 14, 28), bool)))],
           "mask all False")


def test_eval_refuses_non_finite_metrics_and_quiet_keeps_warnings(tmp_path, capsys):
    rec = _recon(tmp_path / "REC", s=3)
    with np.load(rec / "predictions.npz") as z:
        arrays = dict(z)
    arrays["extrinsics"][1] = np.nan                      # a degenerate predicted camera: pose errors are NaN
    arrays["frames"] = np.array(["x0.png", "y1.png", "z2.png"])
    export.write_npz(rec / "predictions.npz", arrays)
    gt = _gt_npz(tmp_path / "gt.npz", s=3, frames=np.array(["a.png", "b.png", "c.png"]))
    err = _fails(capsys, ["eval", str(rec), str(gt), "--quiet", "--json", str(tmp_path / "m.json")],
                 "are not finite", "RRA@5", "nothing is reported")
    assert "pairing them in order" in err                 # a warning survives --quiet
    assert not (tmp_path / "m.json").exists()


def test_unusable_cameras_are_left_out_as_the_warning_says(tmp_path):
    arrays = _recon_arrays(s=3)
    arrays["intrinsics"][1, 1, 1] = np.inf                # fy = inf: finite points, flattened onto y = 0
    info = export.write_reconstruction(tmp_path / "r", arrays, ["a", "b", "c"], conf_threshold=0.0, preview=False)
    assert any("unusable cameras" in w and "b" in w for w in info["warnings"]), info["warnings"]
    with np.load(tmp_path / "r" / "predictions.npz") as z:
        wp = z["world_points_from_depth"]
    assert np.isnan(wp[1]).all() and np.isfinite(wp[[0, 2]]).all()
    pts, _ = export.read_ply(tmp_path / "r" / "points.ply")
    n = 14 * 28                                           # frame 1's points come from the point head instead
    assert pts.shape[0] == 3 * n == info["num_points"]
    np.testing.assert_array_equal(pts[n:2 * n], arrays["world_points"][1].reshape(-1, 3))
    np.testing.assert_allclose(pts[:n], wp[0].reshape(-1, 3), rtol=1e-6)
    assert not np.all(pts[n:2 * n, 1] == 0.0)                             # not flattened onto y = 0


# ================================================================================ checkpoints and the model
def test_checkpoint_config_and_manifest_are_verified(tiny_checkpoint, tmp_path):
    import httm_jax
    from httm_jax.weights import checkpoint as ckpt

    with pytest.raises(ValueError, match=r"override depth=3 conflicts with the config stored"):
        httm_jax.load_pretrained(tiny_checkpoint, overrides={"depth": 3})
    bad = tmp_path / "bad"
    shutil.copytree(tiny_checkpoint, bad)
    cfg = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps(cfg, indent=4))            # re-indented: the same config
    ckpt.stored_config(bad)
    cfg["dpt"]["features"] = cfg["dpt"]["features"] // 2 if "dpt" in cfg else 0
    (bad / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ckpt.CheckpointError, match="config.json does not match the checksum"):
        httm_jax.load_pretrained(bad)
    shutil.copy(tiny_checkpoint / "config.json", bad / "config.json")
    m = json.loads((bad / ckpt.MANIFEST_FILE).read_text())
    m["config_checksum"] = "crc32:00000000"
    (bad / ckpt.MANIFEST_FILE).write_text(json.dumps(m))
    with pytest.raises(ckpt.CheckpointError, match="does not match its own checksum"):
        httm_jax.load_pretrained(bad)


def test_jit_checked_model_apply_refuses_bad_images(tiny_checkpoint):
    import httm_jax
    from httm_jax.models.vggt import jit_checked

    model, params = httm_jax.load_pretrained(tiny_checkpoint)
    run = jit_checked(model)
    x = np.full((1, 14, 28, 3), 0.5, np.float32)
    assert np.isfinite(np.asarray(run(params, x)["depth"])).all()
    with pytest.raises(ValueError, match="outside"):
        run(params, x * 255.0)                                  # the same executable: no recompile
    x[0, 3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="1 NaN/Inf"):
        run(params, x)


# ================================================================================ a real signal
_WRITER = textwrap.dedent("""
    import signal, sys, threading
    signal.signal(signal.SIGINT, signal.default_int_handler)   # as at a terminal (a test runner may ignore it)
    from httm_jax import safety
    safety.install_signal_guard("writer")
    with safety.atomic_files(sys.argv[1], sys.argv[2]) as (a, b):
        a.write_text("half of the json")
        b.write_bytes(b"half of the png")
        print("READY", flush=True)
        threading.Event().wait()
""")


def test_sigint_while_writing_files_leaves_nothing(tmp_path):
    from tests.run.test_faults import _deadline, _wait_ready

    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    p = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path / "s.json"), str(tmp_path / "s.png")],
                         cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_ready(p)
    assert len(_ls(tmp_path)) == 2                      # the two temporaries exist
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=_deadline(60))
    assert p.returncode == 130 and "SIGINT" in err and "Traceback" not in err, err
    assert _ls(tmp_path) == []
