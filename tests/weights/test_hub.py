"""httm_jax.weights.hub: load_pretrained from a Hugging Face hub repo id, converted once, cached, verified, offline.

Every test runs against a hub cache built in a temporary folder exactly as huggingface_hub lays it out
(models--ORG--NAME/blobs/<sha256>, snapshots/<commit>/FILE -> ../../blobs/<sha256>, refs/main), holding the
tiny fixture's weights (conftest.tiny_source) and a config.json, with HF_HUB_OFFLINE=1, HF_HUB_CACHE and
HTTM_JAX_CACHE pointing into tmp: nothing touches the network (the online paths are reached through
huggingface_hub's own functions, monkeypatched to raise its own errors).
"""
from __future__ import annotations

import hashlib
import json
import os
import pathlib
import threading

import numpy as np
import pytest

from convert import cli as convert_cli
from httm_jax.weights import convert as convert_core
from httm_jax.weights import checkpoint as ckpt
from httm_jax.weights import hub, load
from httm_jax.weights.config import read_config

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIX = ROOT / "tests" / "fixtures" / "tiny"
REPO = "tiny-org/VGGT-tiny"
C1, C2 = "1" * 40, "2" * 40


def _reference_config() -> dict:
    """The tiny model's config in constructor-argument form (the golden config.json), track head off."""
    d = json.loads((FIX / "config.json").read_text())
    d["enable_track"] = False
    return d


def add_snapshot(hub_cache: pathlib.Path, repo: str, commit: str, files: dict[str, bytes], ref: str | None = "main"):
    """One commit of a repo in a hub cache, laid out as huggingface_hub writes it."""
    repo_dir = hub_cache / ("models--" + repo.replace("/", "--"))
    snap = repo_dir / "snapshots" / commit
    (repo_dir / "blobs").mkdir(parents=True, exist_ok=True)
    snap.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        sha = hashlib.sha256(data).hexdigest()
        blob = repo_dir / "blobs" / sha
        if not blob.exists():
            blob.write_bytes(data)
        (snap / name).symlink_to(os.path.relpath(blob, snap))
    if ref is not None:
        (repo_dir / "refs").mkdir(exist_ok=True)
        (repo_dir / "refs" / ref).write_text(commit)
    return repo_dir


@pytest.fixture
def env(tmp_path, monkeypatch):
    """HF_HUB_OFFLINE=1, HF_HUB_CACHE and HTTM_JAX_CACHE in tmp (hub reads them on every call)."""
    hub_cache, cache = tmp_path / "hf" / "hub", tmp_path / "httm_cache"
    hub_cache.mkdir(parents=True)
    for var in ("HF_TOKEN", "HF_HOME", "HUGGINGFACE_HUB_CACHE", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(hub_cache))
    monkeypatch.setenv("HTTM_JAX_CACHE", str(cache))
    return hub_cache, cache


@pytest.fixture
def conversions(monkeypatch):
    """Counts the real converter's runs (it still converts)."""
    calls = []
    real = convert_core.convert_checkpoint

    def counted(*a, **k):
        calls.append(a[0])
        return real(*a, **k)

    monkeypatch.setattr(convert_core, "convert_checkpoint", counted)
    return calls


@pytest.fixture(scope="module")
def reference(tiny_checkpoint):
    """The tiny fixture loaded directly (converted with httm-vggt-convert): what every hub load must equal."""
    return ckpt.load_folder(tiny_checkpoint)


@pytest.fixture
def repo(env, tiny_source):
    hub_cache, _ = env
    weights = pathlib.Path(tiny_source[0]).read_bytes()
    add_snapshot(hub_cache, REPO, C1, {"model.safetensors": weights,
                                       "config.json": json.dumps(_reference_config()).encode()})
    return hub_cache / ("models--" + REPO.replace("/", "--"))


def _assert_same(got, want):
    (model, params), (ref_model, ref_params) = got, want
    assert model.config == ref_model.config
    flat, ref = (dict(ckpt.flatten_tree(p)) for p in (params, ref_params))
    assert flat.keys() == ref.keys()
    for k in ref:
        assert np.asarray(flat[k]).dtype == np.asarray(ref[k]).dtype, k
        np.testing.assert_array_equal(np.asarray(flat[k]), np.asarray(ref[k]), err_msg="/".join(k))


def _entries(cache: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in (cache / "checkpoints").glob("*/*"))


def _response(status: int):
    """What huggingface_hub's HTTP errors read from the response they carry (its HTTP client's type varies
    across versions)."""
    import types

    return types.SimpleNamespace(status_code=status, headers={}, request=None)


# ------------------------------------------------------------------------------------------ names
def test_names_local_paths_win_then_repo_ids(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert hub.parse_name("facebook/VGGT-1B") == hub.Name("hub", repo_id="facebook/VGGT-1B")
    assert hub.parse_name("facebook/VGGT-1B@" + C1) == hub.Name("hub", repo_id="facebook/VGGT-1B", revision=C1)
    assert hub.parse_name("weights/model.safetensors").kind == "local"    # a torch file name is never a repo
    assert hub.parse_name("vggt_1b").kind == "local"
    assert hub.parse_name("a/b/c").kind == "local"
    (tmp_path / "facebook" / "VGGT-1B").mkdir(parents=True)                # a folder of that name is here:
    assert hub.parse_name("facebook/VGGT-1B") == hub.Name("local", path=pathlib.Path("facebook/VGGT-1B"))
    assert hub.parse_name("hf://facebook/VGGT-1B").kind == "hub"          # ... hf:// still means the hub
    assert hub.parse_name(pathlib.Path("org/name")).kind == "local"
    with pytest.raises(hub.HubError, match="not a hub repo id"):
        hub.parse_name("hf://not/a/repo")


def test_env_is_read_on_every_call(tmp_path, monkeypatch):
    for var in ("HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE", "HF_HOME", "HTTM_JAX_CACHE", "HF_HUB_OFFLINE",
                "TRANSFORMERS_OFFLINE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert hub.hf_cache_dir() == tmp_path / "xdg" / "huggingface" / "hub"
    assert hub.cache_dir() == tmp_path / "xdg" / "httm_jax"
    assert not hub.hub_offline() and hub.hub_offline(local_files_only=True)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hfhome"))
    assert hub.hf_cache_dir() == tmp_path / "hfhome" / "hub"
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hc"))
    monkeypatch.setenv("HTTM_JAX_CACHE", str(tmp_path / "ours"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert hub.hf_cache_dir() == tmp_path / "hc" and hub.cache_dir() == tmp_path / "ours" and hub.hub_offline()


# ------------------------------------------------------------------------------------------ configs
def test_config_json_in_the_mixin_form_ours_or_a_clear_error(tmp_path):
    from httm_jax.weights.errors import ConfigError
    from httm_jax.models.vggt import VGGTConfig

    f = tmp_path / "config.json"
    mixin = {"img_size": 518, "patch_size": 14, "embed_dim": 1024, "enable_camera": True, "enable_point": True,
             "enable_depth": True, "enable_track": True}          # what PyTorchModelHubMixin writes for VGGT
    f.write_text(json.dumps(mixin))
    assert read_config(f) == VGGTConfig()
    f.write_text(json.dumps({"img_size": 252, "enable_track": False}))  # only the arguments passed (older mixins)
    cfg = read_config(f)
    assert cfg == VGGTConfig(img_size=252, enable_track=False)
    small = VGGTConfig.from_reference_dict(_reference_config())
    f.write_text(json.dumps(small.to_dict()))                     # ours
    assert read_config(f) == small
    assert read_config(None) == VGGTConfig()        # no config.json: VGGT-1B
    f.write_text(json.dumps({"architectures": ["Foo"], "hidden_size": 8}))
    with pytest.raises(ConfigError) as e:
        read_config(f)
    msg = str(e.value)
    assert str(f) in msg and "['architectures', 'hidden_size']" in msg and "config=" in msg


# ------------------------------------------------------------------------------------------ load and cache
def test_first_load_converts_the_next_reads_only_the_cache(repo, env, conversions, reference, monkeypatch):
    _, cache = env
    got = load.load_pretrained(REPO, progress=False)
    _assert_same(got, reference)
    assert len(conversions) == 1
    [entry] = _entries(cache)
    assert entry.parent.name == "models--tiny-org--VGGT-tiny" and entry.name.startswith(C1[:12] + "-float32-")
    key = ckpt.read_manifest(entry)["cache_key"]
    blob = os.path.realpath(repo / "snapshots" / C1 / "model.safetensors")
    assert key["source"] == {"repo": REPO, "commit": C1, "file": "model.safetensors",
                             "file_hash": os.path.basename(blob)}
    assert key["dtype"] == "float32" and key["converter_version"] == convert_core.CONVERTER_VERSION
    # the source can no longer be read: garbage in its blob, and the converter refuses to run
    pathlib.Path(blob).write_bytes(b"garbage")

    def no(*a, **k):
        raise AssertionError("the converter ran on a cached load")

    monkeypatch.setattr(convert_core, "convert_checkpoint", no)
    _assert_same(load.load_pretrained(REPO, progress=False), reference)
    import httm_jax

    _assert_same(httm_jax.load_pretrained(REPO, progress=False, revision=C1), reference)   # the public name


def test_a_new_revision_converts_anew_and_a_pinned_one_stays(repo, env, conversions, reference, tiny_source):
    hub_cache, cache = env
    load.load_pretrained(REPO, progress=False)
    add_snapshot(hub_cache, REPO, C2, {"model.safetensors": pathlib.Path(tiny_source[0]).read_bytes(),
                                       "config.json": json.dumps(_reference_config()).encode()})
    _assert_same(load.load_pretrained(REPO, progress=False), reference)       # main moved to C2
    assert len(conversions) == 2 and len(_entries(cache)) == 2
    load.load_pretrained(REPO, revision=C1, progress=False)                   # pinned: the cached C1
    load.load_pretrained(f"{REPO}@{C2}", progress=False)
    assert len(conversions) == 2
    load.load_pretrained(REPO, revision=C1, dtype="bfloat16", progress=False)   # stored dtype is in the key
    assert len(conversions) == 3
    with pytest.raises(ValueError, match="give one"):
        load.load_pretrained(f"{REPO}@{C2}", revision=C1)


def test_a_corrupt_cache_is_detected_and_rebuilt(repo, env, conversions, reference):
    _, cache = env
    load.load_pretrained(REPO, progress=False)
    [entry] = _entries(cache)
    chunk = max((f for f in (entry / "params").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    notes = []
    _assert_same(load.load_pretrained(REPO, progress=False, on_note=notes.append), reference)
    assert len(conversions) == 2 and len(notes) == 1 and "damaged" in notes[0] and "checksums" in notes[0]
    assert _entries(cache) == [entry]
    _assert_same(load.load_pretrained(REPO, progress=False), reference)
    assert len(conversions) == 2


def test_concurrent_loads_convert_once_and_leave_no_partial_folder(repo, env, conversions, reference):
    _, cache = env
    results, errors = [], []

    def resolve_once():
        try:
            results.append(load.resolve(REPO, progress=False).folder)
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=resolve_once) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    assert len(conversions) == 1 and len(set(results)) == 1
    assert [p.name for p in (cache / "checkpoints" / results[0].parent.name).iterdir()] == [results[0].name]
    _assert_same(load.load_pretrained(REPO, progress=False), reference)


_CHILD = """
import sys
from httm_jax.weights import convert as core
from httm_jax.weights import load
calls = []
real = core.convert_checkpoint
core.convert_checkpoint = lambda *a, **k: (calls.append(1), real(*a, **k))[1]
r = load.resolve(sys.argv[1], progress=False)
print("RESULT", r.folder, len(calls))
"""


@pytest.mark.slow
def test_two_processes_converting_at_once(repo, env, reference):
    """Two interpreters resolve the same repo at the same moment: one converts, the other waits on the key's
    lock and then reads that conversion; one complete cache entry, no temporary folder left."""
    import subprocess
    import sys

    _, cache = env
    child_env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    procs = [subprocess.Popen([sys.executable, "-c", _CHILD, REPO], env=child_env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    results = [line.split()[1:] for out, _ in outs for line in out.splitlines() if line.startswith("RESULT")]
    assert len({folder for folder, _ in results}) == 1
    assert sorted(int(n) for _, n in results) == [0, 1]          # exactly one of them converted
    [entry] = _entries(cache)
    assert [p.name for p in entry.parent.iterdir()] == [entry.name]
    _assert_same(ckpt.load_folder(entry), reference)


def test_disk_full_while_converting_leaves_nothing(repo, env, orbax_disk_full):
    from httm_jax.safety import OutputWriteError

    _, cache = env
    orbax_disk_full()
    with pytest.raises(OutputWriteError) as e:
        load.load_pretrained(REPO, progress=False)
    assert "no space left on device" in e.value.strerror and "HTTM_JAX_CACHE" in e.value.strerror
    left = [p for p in (cache / "checkpoints").rglob("*") if not p.is_dir() or p.name.startswith(".")]
    assert left == [] and _entries(cache) == []          # no entry, no temporary folder, no stray file


def test_a_local_torch_file_is_converted_once(env, tiny_source, conversions, reference):
    src, cfg = tiny_source
    _assert_same(load.load_pretrained(src, config=cfg, progress=False), reference)
    _assert_same(load.load_pretrained(str(src), config=cfg, progress=False), reference)
    assert len(conversions) == 1


def test_a_snapshot_folder_uses_its_config_json(env, tiny_source, tmp_path, conversions, reference):
    """A folder holding model.safetensors + config.json (e.g. `hf download REPO --local-dir DIR`)."""
    d = tmp_path / "local_dir"
    d.mkdir()
    (d / "model.safetensors").write_bytes(pathlib.Path(tiny_source[0]).read_bytes())
    (d / "config.json").write_text(json.dumps(_reference_config()))
    _assert_same(load.load_pretrained(d, progress=False), reference)
    _assert_same(load.load_pretrained(str(d), progress=False), reference)
    assert len(conversions) == 1


def test_a_converted_folder_loads_as_it_is(tiny_checkpoint, env, conversions, reference):
    _assert_same(load.load_pretrained(tiny_checkpoint), reference)
    assert conversions == []
    with pytest.raises(ValueError, match="hub repo ids only"):
        load.load_pretrained(tiny_checkpoint, revision="main")


# ------------------------------------------------------------------------------------------ .pt fallback
@pytest.mark.parametrize("filename", ["model.pt", "model_tracker_fixed_e20.pt"])
def test_model_pt_is_the_fallback(env, tiny_source, reference, filename):
    """A repo with model.pt only (or facebook/VGGT_tracker_fixed's file name): it is chosen (weights_only).
    Without torch the message names the extra; with torch the conversion equals the fixture's."""
    hub_cache, _ = env
    try:
        import torch
    except ImportError:
        torch = None
    if torch is None:
        data = b"PK\x03\x04 not read without torch"
    else:
        import io

        from safetensors.numpy import load_file

        buf = io.BytesIO()
        torch.save({k: torch.from_numpy(v) for k, v in load_file(tiny_source[0]).items()}, buf)
        data = buf.getvalue()
    add_snapshot(hub_cache, REPO, C1, {filename: data, "config.json": json.dumps(_reference_config()).encode()})
    if torch is None:
        with pytest.raises(convert_core.SourceError, match="PyTorch") as e:
            load.load_pretrained(REPO, progress=False)
        assert filename in str(e.value)
    else:
        _assert_same(load.load_pretrained(REPO, progress=False), reference)


# ------------------------------------------------------------------------------------------ errors
def test_offline_with_nothing_cached_names_the_download_line(env):
    hub_cache, cache = env
    with pytest.raises(hub.HubError) as e:
        load.load_pretrained("facebook/VGGT-1B", revision=C1, progress=False)
    msg = str(e.value)
    assert "offline" in msg
    assert (f"hf download facebook/VGGT-1B model.safetensors config.json --revision {C1} --cache-dir {hub_cache}"
            in msg)
    assert f"it fills {hub_cache / 'models--facebook--VGGT-1B'}" in msg
    assert "no local file or folder 'facebook/VGGT-1B' here" in msg     # in case a local path was meant
    assert not cache.exists() or _entries(cache) == []


def test_weights_cached_but_config_not(env, tiny_source):
    hub_cache, _ = env
    add_snapshot(hub_cache, REPO, C1, {"model.safetensors": pathlib.Path(tiny_source[0]).read_bytes()})
    with pytest.raises(hub.HubError, match=f"hf download {REPO} config.json --revision main"):
        load.load_pretrained(REPO, progress=False)


def test_gated_repo_without_a_token(env, monkeypatch):
    import huggingface_hub
    from huggingface_hub.errors import GatedRepoError

    def gated(repo_id, filename, **kw):
        raise GatedRepoError("403 Client Error: access to this model is restricted", response=_response(403))

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", gated)
    monkeypatch.delenv("HF_HUB_OFFLINE")
    with pytest.raises(hub.HubError) as e:
        load.load_pretrained("facebook/VGGT-1B-Commercial", progress=False)
    msg = str(e.value)
    assert "gated" in msg and "no token" in msg and "HF_TOKEN" in msg and "hf auth login" in msg
    assert "https://huggingface.co/facebook/VGGT-1B-Commercial" in msg


def test_a_repo_without_known_weights_lists_what_it_has(env, monkeypatch):
    """Online: the hub says model.safetensors / model.pt do not exist; the message lists the repo's files.
    Offline: the cache's .no_exist markers say the same."""
    import huggingface_hub
    from huggingface_hub.errors import RemoteEntryNotFoundError

    hub_cache, _ = env
    add_snapshot(hub_cache, "org/other", C1, {"README.md": b"# hi", "weights.npz": b"x"})
    no_exist = hub_cache / "models--org--other" / ".no_exist" / C1
    no_exist.mkdir(parents=True)
    for f in hub.WEIGHTS_FILES:
        (no_exist / f).write_bytes(b"")
    with pytest.raises(hub.HubError) as e:
        load.load_pretrained("org/other", progress=False)
    assert "holds no weights file we know" in str(e.value) and "README.md, weights.npz" in str(e.value)

    def missing(repo_id, filename, **kw):
        raise RemoteEntryNotFoundError("404 Client Error: Entry Not Found", response=_response(404))

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", missing)
    monkeypatch.setattr(huggingface_hub, "list_repo_files", lambda repo_id, **kw: ["README.md", "tf_model.h5"])
    monkeypatch.delenv("HF_HUB_OFFLINE")
    with pytest.raises(hub.HubError) as e:
        load.load_pretrained("org/other2", progress=False)
    assert "org/other2@main holds no weights file we know" in str(e.value) and "tf_model.h5" in str(e.value)


def test_arguments_reach_hf_hub_download(env, monkeypatch, repo):
    """token=, revision=, local_files_only= and the cache folder go to every hf_hub_download call."""
    import huggingface_hub

    seen = []
    real = huggingface_hub.hf_hub_download

    def spy(repo_id, filename, **kw):
        seen.append((filename, kw))
        return real(repo_id, filename, **kw)

    monkeypatch.setattr(huggingface_hub, "hf_hub_download", spy)
    monkeypatch.delenv("HF_HUB_OFFLINE")
    load.resolve(REPO, revision="main", token="hf_x", local_files_only=True, progress=False)
    hub_cache, _ = env
    assert [f for f, _ in seen] == ["model.safetensors", "config.json"]
    for _, kw in seen:
        assert kw["token"] == "hf_x" and kw["local_files_only"] is True and kw["cache_dir"] == str(hub_cache)
    assert seen[0][1]["revision"] == "main" and seen[1][1]["revision"] == C1   # config at the weights' commit


# ------------------------------------------------------------------------------------------ CLIs
def test_convert_cli_with_a_repo_id(repo, env, tmp_path, capsys, reference):
    out = tmp_path / "converted"
    assert convert_cli.main([REPO, str(out), "-q"]) == 0, capsys.readouterr().err
    _assert_same(ckpt.load_folder(out), reference)
    assert convert_cli.main(["facebook/none", str(tmp_path / "x"), "-q"]) == 1
    err = capsys.readouterr().err
    assert "hf download facebook/none model.safetensors config.json" in err and len(err.strip().splitlines()) <= 3


@pytest.mark.slow
def test_reconstruct_cli_with_a_repo_id(repo, env, tmp_path, capsys, conversions):
    from PIL import Image

    from httm_jax import cli

    img = tmp_path / "f.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 256, (56, 1036, 3), dtype=np.uint8)).save(img)
    rc = cli.main(["reconstruct", str(img), "--out", str(tmp_path / "rec"), "--checkpoint", REPO, "--merge", "none",
                   "--quiet", "--no-preview"])
    assert rc == 0, capsys.readouterr().err
    run = json.loads((tmp_path / "rec" / "cameras.json").read_text())["run"]
    assert run["checkpoint"] == REPO and run["random_weights"] is False and len(conversions) == 1
    rc = cli.main(["reconstruct", str(img), "--out", str(tmp_path / "rec2"), "--checkpoint", "facebook/VGGT-1B",
                   "--quiet"])
    err = " ".join(capsys.readouterr().err.split())
    assert rc == 1 and "hf download facebook/VGGT-1B model.safetensors" in err and "Traceback" not in err
    assert not (tmp_path / "rec2").exists()
