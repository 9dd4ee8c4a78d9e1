"""run.compile_cache: the program cache in front of JAX's persistent compilation cache. A second compile of the
same shapes in a fresh process neither traces the model nor compiles it, and gives the same bits; a damaged
entry warns once and is traced again; another key, shape, dtype or donation is another entry; the opt-outs
(HTTM_JAX_COMPILE_CACHE=0, enable_compile_cache(False), `httm-vggt --no-compile-cache`) turn it off."""
from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.run import compile_cache
from httm_jax.run.compile_cache import (ENV, compile_cached, enable_compile_cache, program_key, programs_folder)

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture
def programs(tmp_path, monkeypatch):
    """The program cache on in a fresh folder for one test (the process's state restored after it)."""
    saved = dict(compile_cache._state, warned=set(compile_cache._state["warned"]))
    monkeypatch.setenv(ENV, str(tmp_path / "cc"))
    enable_compile_cache(True)
    assert programs_folder() == tmp_path / "cc" / "programs"
    yield programs_folder()
    compile_cache._state.clear()
    compile_cache._state.update(saved)


class _Counted:
    """A fresh fn(p, x) -> {"y": x @ p["w"] + 1, "s": sum(x)} at each call of the object (jax reuses a trace of
    the same function object in-process, which a new run never can), and the count of their traces."""

    def __init__(self):
        self.traces = 0

    def __call__(self):
        def fn(p, x):
            self.traces += 1
            return {"y": x @ p["w"] + 1.0, "s": jnp.sum(x)}

        return fn


def _args(n=3, dtype=np.float32):
    rng = np.random.default_rng(0)
    return {"w": jnp.asarray(rng.standard_normal((4, 4)), dtype)}, rng.standard_normal((n, 4)).astype(dtype)


def _entries(folder):
    return sorted(p.name for p in folder.iterdir())


def test_hit_skips_the_trace_and_gives_the_same_bits(programs):
    fn = _Counted()
    p, x = _args()
    first = compile_cached(fn(), (p, x), key="fn", name="t")(p, x)
    assert fn.traces == 1 and len(_entries(programs)) == 1 and _entries(programs)[0].startswith("t-")
    again = compile_cached(fn(), (p, x), key="fn", name="t")(p, x)
    assert fn.traces == 1                                     # read back: fn not traced
    for k in first:
        np.testing.assert_array_equal(np.asarray(again[k]), np.asarray(first[k]))
    direct = jax.jit(fn())(p, x)
    np.testing.assert_allclose(np.asarray(first["y"]), np.asarray(direct["y"]), rtol=1e-6)


def test_other_key_shape_dtype_or_donation_misses(programs):
    fn = _Counted()
    p, x = _args()
    compile_cached(fn(), (p, x), key="fn", name="t")
    p16, x16 = _args(dtype=np.float16)
    for args, key, donate in (((p, x), "other", ()), (_args(n=6), "fn", ()), ((p16, x16), "fn", ()),
                              ((p, x), "fn", (1,))):
        before = fn.traces
        compile_cached(fn(), args, key=key, donate_argnums=donate, name="t")
        assert fn.traces == before + 1, (key, donate)
    assert len(_entries(programs)) == 5
    keys = {program_key("fn", (p, x)), program_key("other", (p, x)), program_key("fn", _args(n=6)),
            program_key("fn", (p, x), (1,))}
    assert len(keys) == 4 and program_key("fn", (p, x)) == program_key("fn", _args())


def test_a_trace_time_setting_is_part_of_the_key(programs):
    p, x = _args()
    k = program_key("fn", (p, x))
    with jax.default_matmul_precision("bfloat16"):
        assert program_key("fn", (p, x)) != k


@pytest.mark.parametrize("damage", ["garbage", "truncated", "bitflip"])
def test_damaged_entry_falls_back_and_warns_once(programs, damage):
    fn = _Counted()
    p, x = _args()
    want = compile_cached(fn(), (p, x), key="fn", name="t")(p, x)
    (entry,) = programs.iterdir()
    good = entry.read_bytes()

    def spoil():
        if damage == "garbage":
            entry.write_bytes(b"not a program")
        elif damage == "truncated":
            entry.write_bytes(good[: len(good) // 2])
        else:
            entry.write_bytes(good[:-10] + bytes([good[-10] ^ 1]) + good[-9:])

    spoil()
    with pytest.warns(RuntimeWarning, match="damaged cached program") as record:
        got = compile_cached(fn(), (p, x), key="fn", name="t")(p, x)
    assert len(record) == 1 and fn.traces == 2                # traced again, one warning, no traceback
    for k in want:
        np.testing.assert_array_equal(np.asarray(got[k]), np.asarray(want[k]))
    compile_cached(fn(), (p, x), key="fn", name="t")
    assert fn.traces == 2                                       # rewritten whole: read back
    good = entry.read_bytes()
    spoil()
    with warnings.catch_warnings():
        warnings.simplefilter("error")                         # the same damage again: no second warning
        compile_cached(fn(), (p, x), key="fn", name="t")
    assert fn.traces == 3


def test_entry_of_another_key_is_refused(programs):
    fn = _Counted()
    p, x = _args()
    compile_cached(fn(), (p, x), key="a", name="t")
    compile_cached(fn(), (p, x), key="b", name="t")
    a, b = (programs / f"t-{program_key(k, (p, x))}.jaxprog" for k in "ab")
    b.write_bytes(a.read_bytes())                               # a renamed entry: its header names key a
    with pytest.warns(RuntimeWarning, match="another key"):
        compile_cached(fn(), (p, x), key="b", name="t")
    assert fn.traces == 3


def test_no_temporary_files_left(programs):
    fn = _Counted()
    for n in (1, 2, 3):
        compile_cached(fn(), _args(n=n), key="fn", name="t")
    assert all(name.endswith(".jaxprog") for name in _entries(programs)) and len(_entries(programs)) == 3


@pytest.mark.parametrize("how", ["env", "argument", "flag"])
def test_opt_outs_turn_the_program_cache_off(programs, monkeypatch, how):
    if how == "env":
        monkeypatch.setenv(ENV, "0")
        enable_compile_cache(True)
    elif how == "argument":
        enable_compile_cache(False)
    else:
        from httm_jax import cli

        assert cli.main(["--no-compile-cache", "view", str(programs / "no-such-run")]) != 0
        assert os.environ[ENV] == "0"
        enable_compile_cache(True)                              # what run.reconstruct does: still off
    assert programs_folder() is None
    fn = _Counted()
    p, x = _args()
    compile_cached(fn(), (p, x), key="fn", name="t")
    compile_cached(fn(), (p, x), key="fn", name="t")
    assert fn.traces == 2 and _entries(programs) == []


_CHILD = textwrap.dedent("""
    import functools, json, sys, time
    sys.path.insert(0, sys.argv[1])
    import _jax_env
    jax = _jax_env.configure_jax()
    import numpy as np
    from httm_jax.models.vggt import VGGT, random_params
    from httm_jax.run.compile_cache import enable_compile_cache
    from httm_jax.run.forward import compile_forward
    from httm_jax.weights.config import read_config

    hits = []
    jax.monitoring.register_event_listener(lambda name, **kw: hits.append(name))
    enable_compile_cache(True)
    staged = sys.argv[4] == "staged"         # DPT chunks of one frame: the staged steps (run.StagedForward)
    cfg = read_config(sys.argv[2], enable_track=False, **({"dpt_frames_chunk": 1} if staged else {}))
    params = random_params(cfg, seed=1)
    batch = np.random.default_rng(0).random((1, 2, cfg.img_size, cfg.img_size, 3), np.float32)
    traces = [0]
    def counted(call):
        @functools.wraps(call)
        def traced(self, *a, **k):
            traces[0] += 1
            return call(self, *a, **k)
        return traced
    for name in ("__call__", "aggregate", "camera", "depth", "points"):
        setattr(VGGT, name, counted(getattr(VGGT, name)))   # counts traces of the model and its steps
    t = time.perf_counter()
    forward = compile_forward(cfg, params, batch)
    seconds = time.perf_counter() - t
    out = forward(params, batch)
    np.savez(sys.argv[3], **{k: np.asarray(v) for k, v in out.items() if k != "pose_enc_list"})
    print(json.dumps({"traces": traces[0], "seconds": seconds,
                      "xla_hits": hits.count("/jax/compilation_cache/cache_hits")}))
""")


@pytest.mark.slow
@pytest.mark.parametrize("mode,entries", [("one", 1), ("staged", 4)])
def test_second_process_neither_traces_nor_compiles(tmp_path, mode, entries):
    """compile_forward of the tiny model in two fresh processes sharing a fresh cache, as one executable and as
    the staged steps (aggregator, camera head, depth and point heads): the second process does not trace the
    model, reads its executables from JAX's cache, and gives bit-identical outputs."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu", HTTM_JAX_COMPILE_CACHE=str(tmp_path / "cc"),
               JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla"))
    runs = []
    for i in range(2):
        res = subprocess.run([sys.executable, "-c", _CHILD, str(ROOT / "tests"),
                              str(ROOT / "tests" / "fixtures" / "tiny" / "config.json"), str(tmp_path / f"out{i}.npz"), mode],
                             env=env, capture_output=True, text=True, timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
        assert "Traceback" not in res.stderr and "compile cache:" not in res.stderr, res.stderr[-3000:]
        runs.append(json.loads(res.stdout.strip().splitlines()[-1]))
    cold, warm = runs
    assert cold["traces"] >= 1 and warm["traces"] == 0, runs
    assert warm["xla_hits"] >= 1, runs
    assert len(list((tmp_path / "cc" / "programs").iterdir())) == entries
    a, b = np.load(tmp_path / "out0.npz"), np.load(tmp_path / "out1.npz")
    assert sorted(a.files) == sorted(b.files) and a.files
    for k in a.files:
        np.testing.assert_array_equal(b[k], a[k], err_msg=k)
