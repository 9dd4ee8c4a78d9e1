"""Issue 13: nothing lost, nothing silently wrong. One test (or a few) per class:

1. --force never deletes what is not ours (both CLIs, run for real).
2. a full disk during the real orbax write (a 2 MB tmpfs when mounting works, else the error tensorstore
   raises, injected), SIGINT / SIGTERM sent to a real subprocess during the write and during compilation,
   SIGKILL's leftovers removed by the next run, asyncio noise on a truncated chunk.
3. values: every PIL mode at its real range or refused, tiny / huge images, arrays given to the model,
   NaN weights and outputs, strict JSON, integer / NaN tensors at conversion, checksums at load.
4. messages: the field the user wrote, the mismatch headline, `bench` from any folder, usage checks.
"""
from __future__ import annotations

import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from PIL import Image

from convert import cli as convert_cli
from httm_jax.weights import checkpoint as ckpt
from httm_jax import cli, safety
from httm_jax.utils import preprocess

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "tiny"


def _ls(p):
    return sorted(x.name for x in pathlib.Path(p).iterdir())


def _strip(s):
    return " ".join(s.split())


_NATIVE_LOG = re.compile(r"^(WARNING: All log messages before absl::InitializeLog\(\)|[IWEF]\d{4} \d\d:\d\d:\d\d)")


def _our_lines(err: str) -> list[str]:
    """The non-empty stderr lines of our program: without the C++ log lines (absl / glog prefix) that jax's
    CUDA plugin prints at import on a machine without a GPU, before any of our code runs."""
    return [x for x in err.strip().splitlines() if x.strip() and not _NATIVE_LOG.match(x)]


@pytest.fixture(scope="module")
def tiny_src(tiny_source):
    """The tiny golden weights without the track head + our-format config (conftest.tiny_source)."""
    return tiny_source


@pytest.fixture(scope="module")
def tiny_ckpt(tiny_checkpoint):
    """The converted tiny golden model (conftest.tiny_checkpoint)."""
    return tiny_checkpoint


def _convert(src, dst, cfg, *extra):
    return convert_cli.main([str(src), str(dst), "--config", str(cfg), "-q", *extra])


def _frame(path, w=1036, h=56, seed=0):
    Image.fromarray(np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)).save(path)
    return path


# ================================================================================ 1. --force
def test_convert_force_never_deletes_the_source_or_other_files(tiny_src, tmp_path, capsys, monkeypatch):
    src, cfg = tiny_src
    dl = tmp_path / "dl"
    dl.mkdir()
    (dl / "model.safetensors").write_bytes(src.read_bytes())
    # DST holds SRC: refused before any work, even with --force.
    assert _convert(dl / "model.safetensors", dl, cfg, "--force") == 1
    assert "holds the input" in _strip(capsys.readouterr().err)
    assert _ls(dl) == ["model.safetensors"]
    # A folder of unrelated files: refused with --force too.
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep")
    assert _convert(src, mine, cfg, "--force") == 1
    assert "not one we wrote" in _strip(capsys.readouterr().err) and _ls(mine) == ["notes.txt"]
    # The working folder (and a folder above it).
    monkeypatch.chdir(mine)
    for dst in (".", str(tmp_path)):
        assert _convert(src, dst, cfg, "--force") == 1
        assert "working folder" in _strip(capsys.readouterr().err)
    assert _ls(mine) == ["notes.txt"]
    # A checkpoint of ours: --force needed, then replaced; nothing else left beside it.
    ours = tmp_path / "ours"
    assert _convert(src, ours, cfg) == 0
    assert _convert(src, ours, cfg) == 1 and "--force" in capsys.readouterr().err
    assert _convert(src, ours, cfg, "--force") == 0
    assert "httm_checkpoint.json" in _ls(ours) and _ls(tmp_path) == ["dl", "mine", "ours"]


def test_reconstruct_force_never_deletes_inputs_or_other_files(tmp_path, capsys, monkeypatch, tiny_ckpt):
    frames = tmp_path / "frames"
    frames.mkdir()
    _frame(frames / "a.png")
    ck = ["--checkpoint", str(tiny_ckpt), "--quiet"]
    cases = [([str(frames), "--out", str(frames)], "is the input"),
             ([str(frames / "a.png"), "--out", str(tmp_path)], "holds the input")]
    for argv, needle in cases:
        assert cli.main(["reconstruct", *argv, "--force", *ck]) == 1
        assert needle in _strip(capsys.readouterr().err)
    monkeypatch.chdir(frames)
    assert cli.main(["reconstruct", ".", "--out", ".", "--force", *ck]) == 1
    assert "working folder" in _strip(capsys.readouterr().err)
    other = tmp_path / "other"
    other.mkdir()
    (other / "thesis.tex").write_text("years of work")
    assert cli.main(["reconstruct", str(frames), "--out", str(other), "--force", *ck]) == 1
    assert "not one we wrote" in _strip(capsys.readouterr().err)
    # the checkpoint is an input too
    assert cli.main(["reconstruct", str(frames), "--out", str(tiny_ckpt.parent), "--force", *ck]) == 1
    assert _ls(frames) == ["a.png"] and _ls(other) == ["thesis.tex"] and (tiny_ckpt / "params").is_dir()


def test_check_output_target_rules(tmp_path):
    rec = tmp_path / "rec"
    rec.mkdir()
    safety.write_marker(rec, "reconstruction")
    (rec / "cameras.json").write_text("{}")
    with pytest.raises(safety.UnsafeOutputError, match="a reconstruction, not a checkpoint"):
        safety.check_output_target(rec, kind="checkpoint", force=True)
    assert safety.check_output_target(rec, kind="reconstruction", force=True) == rec
    (tmp_path / "link").symlink_to(rec)
    with pytest.raises(safety.UnsafeOutputError, match="symbolic link"):
        safety.check_output_target(tmp_path / "link", kind="reconstruction", force=True)


# ================================================================================ 2. faults
def _mount_tmpfs(path: pathlib.Path, size: str) -> bool:
    path.mkdir()
    if os.geteuid() != 0:
        return False
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    return r.returncode == 0


@pytest.mark.slow
def test_disk_full_during_the_orbax_write(tiny_src, tmp_path, capsys, orbax_disk_full):
    """The real converter entry point (`python -m convert.cli`) onto a 2 MB tmpfs (the tiny checkpoint needs
    ~9 MB); without mount rights, the error tensorstore raises on ENOSPC is injected in-process."""
    src, cfg = tiny_src
    small = tmp_path / "small"
    mounted = _mount_tmpfs(small, "2m")
    try:
        if mounted:
            env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
            r = subprocess.run([sys.executable, "-m", "convert.cli", str(src), str(small / "ck"), "--config",
                                str(cfg), "-q"], env=env, capture_output=True, text=True, timeout=300)
            rc, err = r.returncode, r.stderr
        else:
            orbax_disk_full()
            rc, err = _convert(src, small / "ck", cfg), capsys.readouterr().err
        assert rc == 1, err
        lines = _our_lines(err)
        assert len(lines) == 1 and "no space left on device while writing" in err and str(small) in err, err
        assert _ls(small) == []                   # the writer has exited (subprocess) or raised (in-process)
        if mounted:                               # reconstruct: leave ~40 KB free, then the export fails
            free = os.statvfs(small).f_bavail * os.statvfs(small).f_frsize
            (small / "filler").write_bytes(bytes(max(free - 40_000, 0)))
            rc = cli.main(["reconstruct", str(_frame(tmp_path / "f.png")), "--out", str(small / "rec"),
                           "--config", str(FIX / "config.json"), "--quiet", "--no-preview"])
            err = capsys.readouterr().err
            assert rc == 1 and "no space left on device while writing" in err and "Traceback" not in err, err
            assert _ls(small) == ["filler"]
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(small)], check=False)


# The children restore SIGINT's default first: a test run started in the background of a non-interactive
# shell inherits SIGINT ignored, which the guard (rightly) keeps ignored, so the signal would be lost. They
# say READY when the state under test is reached and then wait for the signal without a time limit: the
# test never races a fixed sleep.
_CHILD = textwrap.dedent("""
    import signal, sys, threading
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sys.argv = ["x"] + sys.argv[1:]
    from httm_jax import safety
    which, when = sys.argv[1], sys.argv[2]
    if which == "convert":
        from convert.cli import console_main, main
        safety.install_signal_guard("httm-vggt-convert")
        from httm_jax.weights import checkpoint as ck
        real = ck._orbax_save
        def slow(d, v):
            if when == "before":
                print("READY", flush=True)
            real(d, v)
            if when == "after":
                print("READY", flush=True)
                threading.Event().wait()
        ck._orbax_save = slow
        sys.exit(main(sys.argv[3:]))
    else:
        import jax
        from httm_jax import cli
        from httm_jax.run import reconstruction
        from httm_jax.models.vggt import VGGT
        safety.install_signal_guard("httm-vggt")
        def compile_(config, params, batch, **kwargs):
            lowered = jax.jit(VGGT(config).apply).lower(params, batch)
            print("READY", flush=True)              # XLA compilation starts now
            lowered.compile()
            threading.Event().wait()                # a signal that lands after compilation still ends the run
        reconstruction.compile_forward = compile_     # where run.reconstruct looks it up
        sys.exit(cli.main(sys.argv[3:]))
""")


def _child(args, tmp_path, compile_cache=True):
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    if not compile_cache:            # the child must really compile (a cached executable skips XLA entirely)
        env.pop("JAX_COMPILATION_CACHE_DIR", None)
        env["HTTM_JAX_COMPILE_CACHE"] = "0"
    return subprocess.Popen([sys.executable, "-c", _CHILD, *args], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _deadline(seconds: float) -> float:
    """A deadline for a subprocess step, scaled up on a loaded machine (load average per core above 1)."""
    try:
        load = os.getloadavg()[0] / (os.cpu_count() or 1)
    except OSError:
        load = 1.0
    return seconds * max(1.0, load) * 2.0


def _wait_ready(p, timeout=240):
    """Block until the child prints READY (its readiness condition); fail with its stderr if it exits."""
    import selectors

    end = time.monotonic() + _deadline(timeout)
    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    while time.monotonic() < end:
        if sel.select(timeout=1.0):
            line = p.stdout.readline()
            if "READY" in line:
                return
            if not line and p.poll() is not None:
                raise AssertionError(p.stderr.read())
        elif p.poll() is not None:
            raise AssertionError(p.stderr.read())
    p.kill()
    raise AssertionError("child never got ready")


@pytest.mark.slow
@pytest.mark.parametrize("sig,when", [(signal.SIGINT, "after"), (signal.SIGTERM, "after"),
                                      (signal.SIGINT, "before")])
def test_signal_during_the_checkpoint_write(tiny_src, tmp_path, sig, when):
    src, cfg = tiny_src
    p = _child(["convert", when, str(src), str(tmp_path / "ck"), "--config", str(cfg), "-q"], tmp_path)
    _wait_ready(p)
    p.send_signal(sig)
    out, err = p.communicate(timeout=_deadline(60))
    if when == "before" and p.returncode == 0:           # the tiny write can finish before the signal lands
        assert _ls(tmp_path / "ck") == ["config.json", "httm_checkpoint.json", "params"]
        return
    assert p.returncode == 128 + sig, err
    lines = _our_lines(err)
    assert len(lines) == 1 and signal.Signals(sig).name in err and "nothing was written" in err, err
    assert _ls(tmp_path) == [], _ls(tmp_path)           # the child has exited: nothing can appear later


@pytest.mark.slow
def test_sigint_during_compile_no_crash_and_nothing_left(tmp_path, tiny_ckpt):
    _frame(tmp_path / "a.png")
    p = _child(["recon", "-", "reconstruct", str(tmp_path / "a.png"), "--out", str(tmp_path / "rec"),
                "--checkpoint", str(tiny_ckpt), "--quiet"], tmp_path, compile_cache=False)
    _wait_ready(p)                                # now inside XLA compilation
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=_deadline(120))
    assert p.returncode == 130, (p.returncode, err)   # not -11 (SIGSEGV)
    assert "Traceback" not in err and "SIGINT" in err
    assert _ls(tmp_path) == ["a.png"]


@pytest.mark.slow
def test_stale_temporaries_of_a_killed_run_are_removed(tiny_src, tmp_path):
    src, cfg = tiny_src
    p = _child(["convert", "after", str(src), str(tmp_path / "ck"), "--config", str(cfg), "-q"], tmp_path)
    _wait_ready(p)
    p.kill()                                      # SIGKILL: no cleanup possible
    p.wait(timeout=_deadline(30))
    left = _ls(tmp_path)
    assert len(left) == 1 and left[0].startswith(".ck.httm-tmp-"), left
    with pytest.warns(UserWarning, match="left by an earlier run"):
        assert _convert(src, tmp_path / "ck", cfg) == 0
    assert _ls(tmp_path) == ["ck"]
    # a temporary we cannot attribute (no pid in its name) is named, not removed
    (tmp_path / ".ck.partial-abc123").mkdir()
    with pytest.warns(UserWarning, match="did not finish"):
        assert _convert(src, tmp_path / "ck", cfg, "--force") == 0
    assert (tmp_path / ".ck.partial-abc123").is_dir()


@pytest.mark.slow
def test_truncated_chunk_one_message_no_asyncio_noise(tiny_ckpt, tmp_path):
    """The real entry point (`python -m httm_jax.cli`): one message, no orbax / asyncio report on stderr."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_ckpt, bad)
    chunks = sorted((f for f in (bad / "params").rglob("*") if f.is_file() and f.stat().st_size > 4096),
                    key=lambda f: -f.stat().st_size)
    chunks[0].write_bytes(chunks[0].read_bytes()[:100])
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-m", "httm_jax.cli", "reconstruct", str(_frame(tmp_path / "a.png")),
                        "--out", str(tmp_path / "o"), "--checkpoint", str(bad), "--quiet"], env=env,
                       capture_output=True, text=True, timeout=300)
    err = r.stderr
    assert r.returncode == 1 and "cannot restore" in err, err
    for noise in ("Traceback", "Task exception", "Exception ignored", "asyncio"):
        assert noise not in err, err
    assert not (tmp_path / "o").exists()


# ================================================================================ 3. values
def test_every_pil_mode_at_its_real_range_or_refused(tmp_path):
    g = np.linspace(0, 1, 28 * 28, dtype=np.float64).reshape(28, 28)
    x16 = np.round(g * 65535).astype(np.uint16)
    Image.fromarray(x16).save(tmp_path / "g16.png")            # PIL: I;16 (or I)
    Image.fromarray((g * 255).round().astype(np.uint8)).save(tmp_path / "g8.png")
    Image.fromarray(g.astype(np.float32)).save(tmp_path / "f.tif")
    with pytest.warns(UserWarning, match="enlarged"):
        a16, a8, af = (preprocess.load_and_preprocess_images([tmp_path / n], mode="pad")
                       for n in ("g16.png", "g8.png", "f.tif"))
    assert a16.mean() < 0.99 and abs(a16.mean() - a8.mean()) < 0.01 and abs(af.mean() - a8.mean()) < 0.01
    with Image.open(tmp_path / "g16.png") as im:
        assert im.mode.startswith("I")
    Image.fromarray((g * 4).astype(np.float32)).save(tmp_path / "big.tif")
    with pytest.raises(preprocess.ImageLoadError, match="outside"):
        preprocess.load_and_preprocess_images([tmp_path / "big.tif"])
    Image.new("LAB", (28, 28)).save(tmp_path / "lab.tif")
    with pytest.raises(preprocess.ImageLoadError, match="'LAB' is not supported"):
        preprocess.load_and_preprocess_images([tmp_path / "lab.tif"])
    for mode in ("1", "L", "P", "RGB", "RGBA", "LA", "CMYK", "YCbCr"):
        with pytest.warns(UserWarning):
            im = Image.new(mode, (100, 100), color=None if mode in ("P",) else 0)
            ext = "jpg" if mode in ("CMYK", "YCbCr") else "png"
            im.save(tmp_path / f"m.{ext}")
            x = preprocess.load_and_preprocess_images([tmp_path / f"m.{ext}"])
        assert x.dtype == np.float32 and 0 <= x.min() <= x.max() <= 1


def test_tiny_and_huge_images(tmp_path, monkeypatch):
    Image.new("RGB", (10, 10)).save(tmp_path / "tiny.png")
    with pytest.warns(UserWarning, match="only 10x10 pixels: it is enlarged 51.8x"):
        preprocess.load_and_preprocess_images([tmp_path / "tiny.png"])
    Image.new("RGB", (300, 200)).save(tmp_path / "huge.png")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 20_000)    # 60,000 pixels > 2x: PIL's bomb error
    with pytest.raises(preprocess.ImageLoadError, match="larger than the limit of 20,000 pixels"):
        preprocess.load_and_preprocess_images([tmp_path / "huge.png"])
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 40_000)    # between 1x and 2x: PIL only warns; we refuse
    with pytest.raises(preprocess.ImageLoadError, match="limit"):
        preprocess.load_and_preprocess_images([tmp_path / "huge.png"])


def test_arrays_given_to_the_model(tiny_ckpt):
    import httm_jax

    x8 = np.full((1, 14, 28, 3), 128, np.uint8)
    np.testing.assert_allclose(preprocess.check_image_array(x8), 128 / 255, rtol=1e-6)
    np.testing.assert_allclose(preprocess.check_image_array(x8.astype(np.uint16) * 257), 128 / 255, rtol=1e-6)
    with pytest.raises(ValueError, match="divide by 255"):
        preprocess.check_image_array(x8.astype(np.float32))
    bad = np.full((1, 14, 28, 3), 0.5, np.float32)
    bad[0, 3, 4, 1] = np.nan
    with pytest.raises(ValueError, match="1 NaN/Inf"):
        preprocess.check_image_array(bad)
    model, params = httm_jax.load_pretrained(tiny_ckpt)
    with pytest.raises(ValueError, match="dtype uint8"):
        model.apply(params, x8)
    with pytest.raises(ValueError, match="NaN"):
        model.apply(params, bad)
    with pytest.raises(ValueError, match="outside"):
        model.apply(params, x8.astype(np.float32))


@pytest.mark.slow
def test_nan_weights_are_an_error_not_zero_points(tiny_ckpt, tmp_path, capsys):
    import httm_jax

    model, params = httm_jax.load_pretrained(tiny_ckpt)
    import jax

    nan = jax.tree_util.tree_map(lambda v: np.full(v.shape, np.nan, np.float32), params)
    ckpt.save_pretrained(tmp_path / "nan_ck", nan, model.config)
    rc = cli.main(["reconstruct", str(_frame(tmp_path / "a.png")), "--out", str(tmp_path / "o"),
                   "--checkpoint", str(tmp_path / "nan_ck"), "--quiet", "--no-preview"])
    err = _strip(capsys.readouterr().err)
    assert rc == 1 and "non-finite" in err and "nothing was written" in err, err
    assert not (tmp_path / "o").exists()


def test_strict_json_everywhere():
    s = safety.dumps_strict({"a": float("nan"), "b": [np.float32(np.inf), np.arange(2)], "c": np.float64(1.5)})
    assert json.loads(s, parse_constant=lambda c: pytest.fail(c)) == {"a": None, "b": [None, [0, 1]], "c": 1.5}
    from httm_jax.io import export

    r = {"depth": np.ones((1, 14, 28, 1), np.float32), "depth_conf": np.ones((1, 14, 28), np.float32),
         "world_points": np.ones((1, 14, 28, 3), np.float32), "world_points_conf": np.ones((1, 14, 28), np.float32),
         "pose_enc": np.full((1, 9), np.nan, np.float32)}
    with pytest.raises(export.NonFiniteOutputError, match="pose_enc 100%"):
        export.check_finite_outputs(r)
    r["pose_enc"][0, :8] = 0.5
    (note,) = export.check_finite_outputs(r)
    assert "pose_enc 11.1%" in note and "null" in note


def test_integer_and_nan_tensors_at_conversion(tmp_path, tiny_src, capsys):
    from safetensors.numpy import load_file, save_file

    src, cfg = tiny_src
    state = load_file(src)
    k = "aggregator.camera_token"
    save_file({**state, k: state[k].astype(np.int64)}, tmp_path / "int.safetensors")
    assert _convert(tmp_path / "int.safetensors", tmp_path / "o", cfg) == 1
    assert f"1 tensors are not floating point: {k} (I64)" in _strip(capsys.readouterr().err)
    bad = state[k].copy()
    bad.flat[0] = np.nan
    save_file({**state, k: bad}, tmp_path / "nan.safetensors")
    assert _convert(tmp_path / "nan.safetensors", tmp_path / "o", cfg) == 1
    assert f"1 tensors hold NaN or Inf values: {k} (1 values)" in _strip(capsys.readouterr().err)
    assert _ls(tmp_path) == ["int.safetensors", "nan.safetensors"]


def test_checksums_recorded_and_verified(tiny_ckpt, tmp_path):
    import shutil

    import httm_jax

    m = json.loads((tiny_ckpt / "httm_checkpoint.json").read_text())
    assert set(m["checksums"]) == set(m["leaves"]) and all(v.startswith("crc32:") for v in m["checksums"].values())
    bad = tmp_path / "bad"
    shutil.copytree(tiny_ckpt, bad)
    leaf = "params/aggregator/camera_token"
    (arr,) = [d for d in (bad / "params").rglob("*camera_token") if d.is_dir()]   # orbax: one zarr array per leaf
    files = [f for f in arr.rglob("*") if f.is_file() and not f.name.startswith(".")]
    chunk = max(files, key=lambda f: f.stat().st_size)      # the data chunk (not the .zarray metadata)
    chunk.write_bytes(bytes(chunk.stat().st_size))            # zero-filled, same size
    with pytest.raises(ckpt.CheckpointError, match="do not match the checksums.*camera_token"):
        httm_jax.load_pretrained(bad)
    httm_jax.load_pretrained(bad, verify=False)               # stated opt-out: loads the damaged data
    assert leaf in m["checksums"]


# ================================================================================ 4. messages
def test_config_errors_name_the_field_the_user_wrote(tmp_path, tiny_src, capsys):
    src, _ = tiny_src
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"embed_dim": -4}))
    assert _convert(src, tmp_path / "o", cfg) == 1
    err = capsys.readouterr().err
    assert "embed_dim=-4" in err and "dim_in" not in err, err


def test_mismatch_is_one_headline_then_capped_lists(tiny_src, tmp_path, capsys):
    src, _ = tiny_src
    assert convert_cli.main([str(src), str(tmp_path / "o"), "-q"]) == convert_cli.EXIT_MISMATCH
    err = capsys.readouterr().err
    head = err.splitlines()[0]
    assert "does not fit the assumed model" in head and "default VGGT-1B config" in head
    assert "embed_dim 64, depth 6" in head and "embed_dim 1024" in head
    assert len(err.splitlines()) < 70 and "more" in err
    # --check: the same report; `SRC --check DST` (the README's form) is no usage error
    assert convert_cli.main([str(src), "--check", "x"]) == convert_cli.EXIT_MISMATCH
    assert "does not fit the assumed model" in capsys.readouterr().err


def test_usage_checks_before_inference(tmp_path, capsys, tiny_ckpt):
    only_dirs = tmp_path / "scenes"
    (only_dirs / "kitchen").mkdir(parents=True)
    assert cli.main(["reconstruct", str(only_dirs), "--out", str(tmp_path / "o")]) == 1
    err = _strip(capsys.readouterr().err)
    assert "only folders: kitchen" in err and "empty" not in err
    t0 = time.perf_counter()
    assert cli.main(["reconstruct", "--out", str(tmp_path / "o"), "--max-points", "-5",
                     "--checkpoint", str(tiny_ckpt)]) == 1
    assert "--max-points -5 must be >= 1" in capsys.readouterr().err
    assert cli.main(["bench", "--repeats", "0"]) == 1
    assert "--repeats 0 must be >= 1" in capsys.readouterr().err
    assert cli.main(["eval", str(tmp_path), str(tmp_path), "--max-points", "-1"]) == 1
    assert time.perf_counter() - t0 < 20                        # no model was built


@pytest.mark.slow
def test_bench_from_any_folder_without_the_checkout(tmp_path):
    """`httm-vggt bench` as an installed package runs it: from another folder, `benchmarks` unimportable."""
    code = ("import sys; sys.modules['benchmarks'] = None; from httm_jax import cli; "
            "sys.exit(cli.main(sys.argv[1:]))")
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    r = subprocess.run([sys.executable, "-c", code, "bench", "--frames", "2", "--merge", "dense,httm", "--height",
                        "28", "--width", "42", "--repeats", "1", "--json", "lat.json", "--config",
                        str(FIX / "config.json")], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    (row,) = json.loads((tmp_path / "lat.json").read_text())["rows"]
    assert row["frames"] == 2 and row["dense_s"] > 0 and row["httm_s"] > 0 and "httm_speedup" in r.stdout
