"""httm-vggt-convert and load_pretrained: tiny golden round trip, .pt path, header-only coverage of VGGT-1B,
refusal to overwrite, atomicity on failure, bf16 output, errors that name the file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import struct

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

import httm_jax
from convert import cli
from httm_jax.weights import convert as core
from httm_jax.weights.sources import SourceError, open_source
from httm_jax.weights import checkpoint as ckpt
from httm_jax.weights import safetensors_io as st
from httm_jax.weights import keys as weights
from httm_jax.models.vggt import VGGTConfig
from httm_jax.weights.config import read_config

N_1B_KEYS = 1797
N_1B_PARAMS = 1_256_537_516


# ---------------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def tiny(fixtures_dir):
    """The tiny golden checkpoint and its config.json (reference format), as the CLI gets them."""
    src = fixtures_dir / "tiny" / "weights.safetensors"
    cfg_json = fixtures_dir / "tiny" / "config.json"
    config = read_config(cfg_json)
    state = dict(st.iter_tensors(st.read_header(src)))
    return dict(src=src, cfg_json=cfg_json, config=config, state=state)


@pytest.fixture(scope="module")
def converted(tiny, tmp_path_factory):
    dst = tmp_path_factory.mktemp("out") / "tiny_ckpt"
    rc = cli.main([str(tiny["src"]), str(dst), "--config", str(tiny["cfg_json"]), "-q"])
    assert rc == 0
    return dst


@pytest.fixture(scope="module")
def loaded(converted):
    return httm_jax.load_pretrained(converted)


def _flat(tree, prefix=()):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, prefix + (k,)))
        else:
            out[prefix + (k,)] = v
    return out


def _siblings(folder: pathlib.Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# ---------------------------------------------------------------------------------------------- round trip
def test_convert_writes_orbax_params_config_and_manifest(converted, tiny):
    assert sorted(os.listdir(converted)) == ["config.json", "httm_checkpoint.json", "params"]
    assert VGGTConfig.from_dict(json.loads((converted / "config.json").read_text())) == tiny["config"]
    m = json.loads((converted / "httm_checkpoint.json").read_text())
    assert m["format"] == ckpt.FORMAT and m["dtype"] == "float32"
    assert m["parameters"] == sum(v.size for v in tiny["state"].values())
    assert not [p for p in converted.parent.iterdir() if p.name.startswith(".")]  # no temp folder left


def test_loaded_params_equal_the_reference_mapping(loaded, tiny):
    model, params = loaded
    assert model.config == tiny["config"]
    ref = weights.from_torch_state_dict(tiny["state"], target=ckpt.abstract_target(tiny["config"]))
    got, want = _flat(params), _flat(ref)
    assert got.keys() == want.keys()
    cpu = jax.devices("cpu")[0]
    for k in want:  # exact: conversion only moves and transposes values
        assert isinstance(got[k], jax.Array) and got[k].devices() == {cpu}
        np.testing.assert_array_equal(np.asarray(got[k]), want[k], err_msg="/".join(k))


def test_loaded_model_matches_golden(loaded, tiny, fixtures_dir):
    model, params = loaded
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    images = jnp.asarray(case["images"].transpose(0, 1, 3, 4, 2))  # torch [B,S,3,H,W] -> [B,S,H,W,3]
    out = jax.jit(model.apply)(params, images, jnp.asarray(case["query_points"]))
    # Tolerances (fp32, highest matmul precision): the golden README's ~1e-5 relative on poses and ~1e-4 on
    # dense maps; measured ~1e-6 here. Loading adds nothing: params are bit-equal to the direct mapping.
    tol = {"pose_enc": 1e-5, "depth": 1e-4, "depth_conf": 1e-4, "world_points": 1e-4, "world_points_conf": 1e-4,
           "track": 1e-4, "vis": 1e-4, "conf": 1e-4}
    for name, rtol in tol.items():
        got, want = np.asarray(out[name]), case[name]
        assert got.shape == want.shape, name
        scale = float(np.abs(want).max())
        np.testing.assert_allclose(got, want, rtol=rtol, atol=rtol * scale, err_msg=name)


def test_same_through_a_pt_file(tiny, loaded, tmp_path):
    torch = pytest.importorskip("torch", reason="torch is not installed: the .pt path needs httm-jax[torch]")
    pt = tmp_path / "model.pt"
    torch.save({k: torch.from_numpy(np.array(v)) for k, v in tiny["state"].items()}, pt)
    dst = tmp_path / "from_pt"
    assert cli.main([str(pt), str(dst), "--config", str(tiny["cfg_json"]), "-q"]) == 0
    _, a = httm_jax.load_pretrained(dst)
    _, b = loaded
    fa, fb = _flat(a), _flat(b)
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(np.asarray(fa[k]), np.asarray(fb[k]), err_msg="/".join(k))


def test_pt_reader_handles_bf16_and_wrapped_state_dicts(tmp_path):
    torch = pytest.importorskip("torch", reason="torch is not installed: the .pt path needs httm-jax[torch]")
    sd = {"a.weight": torch.randn(5, 3).to(torch.bfloat16), "b": torch.arange(6, dtype=torch.float32).reshape(2, 3).T}
    pt = tmp_path / "m.pth"
    torch.save({"model": sd, "epoch": 3}, pt)  # training checkpoints wrap the state dict
    src = open_source(pt)
    assert src.format == "torch" and src.shapes() == {"a.weight": (5, 3), "b": (3, 2)}
    got = dict(src.iter_tensors())
    assert got["a.weight"].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(got["a.weight"].astype(np.float32), sd["a.weight"].float().numpy())
    np.testing.assert_array_equal(got["b"], sd["b"].numpy())
    bad = tmp_path / "cut.pt"
    bad.write_bytes(pt.read_bytes()[:200])
    with pytest.raises(SourceError, match=str(bad)):
        open_source(bad)


def test_pt_without_torch_names_the_extra(tmp_path, monkeypatch, capsys):
    pt = tmp_path / "model.pt"
    pt.write_bytes(b"PK\x03\x04 not really")
    monkeypatch.setitem(__import__("sys").modules, "torch", None)  # import torch -> ImportError
    with pytest.raises(SourceError, match=r'pip install "httm-jax\[torch\]"'):
        open_source(pt)
    assert cli.main([str(pt), str(tmp_path / "dst"), "-q"]) == cli.EXIT_ERROR
    assert "httm-jax[torch]" in capsys.readouterr().err
    assert not (tmp_path / "dst").exists()


def test_bf16_output(tiny, converted, loaded, tmp_path):
    dst = tmp_path / "bf16"
    assert cli.main([str(tiny["src"]), str(dst), "--config", str(tiny["cfg_json"]), "--dtype", "bfloat16", "-q"]) == 0
    assert json.loads((dst / "httm_checkpoint.json").read_text())["dtype"] == "bfloat16"
    _, p16 = httm_jax.load_pretrained(dst)
    _, p32 = loaded
    f16, f32 = _flat(p16), _flat(p32)
    for k in f32:
        assert f16[k].dtype == jnp.bfloat16, k
        np.testing.assert_array_equal(np.asarray(f16[k]), np.asarray(f32[k]).astype(ml_dtypes.bfloat16))
    # the stored bf16 checkpoint is half the size of the fp32 one
    size = lambda d: sum(f.stat().st_size for f in (d / "params").rglob("*") if f.is_file())  # noqa: E731
    assert size(dst) < 0.6 * size(converted)


def test_load_casts_and_places_on_a_given_sharding(converted, loaded):
    mesh = jax.sharding.Mesh(np.array(jax.devices()[:1]), ("frames",))
    rep = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    seen = []

    def place(path, leaf):
        seen.append(path)
        return rep

    _, params = httm_jax.load_pretrained(converted, sharding=place, dtype="bfloat16")
    got, ref = _flat(params), _flat(loaded[1])
    assert len(seen) == len(ref) and all(p.startswith("params/") for p in seen)
    for k, v in got.items():  # cast while restoring, onto the requested sharding
        assert v.sharding == rep and v.dtype == jnp.bfloat16, k
        np.testing.assert_array_equal(np.asarray(v), np.asarray(ref[k]).astype(ml_dtypes.bfloat16))
    with pytest.raises(ValueError, match="sharding must be"):
        httm_jax.load_pretrained(converted, sharding="cpu")


def test_load_with_config_overrides(converted, loaded):
    model, params = httm_jax.load_pretrained(converted, overrides={"enable_track": False, "enable_point": False,
                                                                   "dtype": "bfloat16"})
    assert model.config.dtype == "bfloat16" and not model.config.enable_track
    assert set(params["params"]) == {"aggregator", "camera_head", "depth_head"}  # unused heads are not read
    got, ref = _flat(params), _flat(loaded[1])
    for k, v in got.items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(ref[k]))
    with pytest.raises(ValueError, match="not VGGTConfig fields"):
        httm_jax.load_pretrained(converted, overrides={"heads": 3})
    with pytest.raises(ckpt.CheckpointError, match="mis-shaped"):
        httm_jax.load_pretrained(converted, overrides={"num_register_tokens": 2,
                                                       "dino": dataclasses.replace(loaded[0].config.dino,
                                                                                   num_register_tokens=2)})


# ---------------------------------------------------------------------------------------------- --check on 1B
def _header_only(path: pathlib.Path, shapes: dict) -> pathlib.Path:
    """A safetensors file with a real header (F32, offsets of the real sizes) and no data section."""
    header, pos = {}, 0
    for k, shape in sorted(shapes.items()):
        n = int(np.prod(shape)) * 4
        header[k] = {"dtype": "F32", "shape": list(shape), "data_offsets": [pos, pos + n]}
        pos += n
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw)
    return path


@pytest.fixture(scope="module")
def keys_1b(fixtures_dir):
    keys = json.loads((fixtures_dir / "vggt_1b_keys.json").read_text())
    assert len(keys) == N_1B_KEYS
    core.abstract_target(VGGTConfig())  # built once for the module (the default config is VGGT-1B)
    return keys


def test_check_1b_header_only_full_coverage(keys_1b, tmp_path, capsys):
    f = _header_only(tmp_path / "model.safetensors", keys_1b)
    assert f.stat().st_size < 1_000_000  # header only: the 5 GB of data are absent
    assert cli.main([str(f), "--check"]) == cli.EXIT_OK
    out = capsys.readouterr().out
    assert f"{N_1B_KEYS:,} tensors" in out and f"{N_1B_PARAMS:,} parameters" in out
    assert "coverage: complete" in out
    assert "truncated" in out  # and it says that converting this file would fail


@pytest.mark.parametrize("fault", ["removed", "extra", "wrong_shape"])
def test_check_1b_names_the_faulty_key(keys_1b, tmp_path, capsys, fault):
    keys = dict(keys_1b)
    key = "aggregator.global_blocks.7.mlp.fc1.weight"
    if fault == "removed":
        del keys[key]
    elif fault == "extra":
        key = "aggregator.global_blocks.7.mlp.fc3.weight"
        keys[key] = [16, 16]
    else:
        keys[key] = [4096, 1000]
    f = _header_only(tmp_path / "model.safetensors", keys)
    assert cli.main([str(f), "--check"]) == cli.EXIT_MISMATCH
    err = capsys.readouterr().err
    assert key in err or (fault == "removed" and "aggregator.global_blocks.mlp.fc1.kernel[7]" in err), err


def test_check_lists_every_fault_at_once(keys_1b, tmp_path):
    keys = dict(keys_1b)
    del keys["camera_head.pose_branch.fc1.weight"]
    keys["camera_head.unknown.bias"] = [3]
    keys["depth_head.scratch.output_conv1.weight"] = [1, 2, 3, 3]
    report = core.check_checkpoint(_header_only(tmp_path / "m.safetensors", keys), VGGTConfig())
    assert not report.ok
    msg = str(report.error)
    for k in ("camera_head.pose_branch.fc1.kernel", "camera_head.unknown.bias", "depth_head.scratch.output_conv1"):
        assert k in msg, k


# ---------------------------------------------------------------------------------------------- safety
def test_refuses_to_overwrite_without_force(tiny, tmp_path, capsys):
    dst = tmp_path / "out"
    dst.mkdir()
    (dst / "keep.txt").write_text("mine")
    args = [str(tiny["src"]), str(dst), "--config", str(tiny["cfg_json"]), "-q"]
    for extra in ([], ["--force"]):                      # not ours: refused, even with --force
        assert cli.main(args + extra) == cli.EXIT_ERROR
        err = " ".join(capsys.readouterr().err.split())
        assert "not one we wrote" in err and "even with --force" in err
    assert _siblings(dst) == ["keep.txt"]
    (dst / "keep.txt").unlink()
    assert cli.main(args) == cli.EXIT_OK
    assert cli.main(args) == cli.EXIT_ERROR              # ours: needs --force
    err = " ".join(capsys.readouterr().err.split())
    assert "already holds a checkpoint" in err and "--force" in err
    assert cli.main(args + ["--force"]) == cli.EXIT_OK
    assert sorted(os.listdir(dst)) == ["config.json", "httm_checkpoint.json", "params"]
    assert _siblings(tmp_path) == ["out"]  # neither the temp folder nor the old one is left behind


def test_truncated_file_names_the_file_and_leaves_nothing(tiny, tmp_path, capsys):
    bad = tmp_path / "cut.safetensors"
    data = pathlib.Path(tiny["src"]).read_bytes()
    bad.write_bytes(data[: len(data) - 1000])
    rc = cli.main([str(bad), str(tmp_path / "out"), "--config", str(tiny["cfg_json"]), "-q"])
    assert rc == cli.EXIT_ERROR
    err = capsys.readouterr().err
    assert str(bad) in err and "truncated" in err and "Traceback" not in err
    assert _siblings(tmp_path) == ["cut.safetensors"]


@pytest.mark.parametrize("damage", ["header_length", "json", "overlap"])
def test_corrupt_header_names_the_file(tmp_path, damage):
    f = tmp_path / "bad.safetensors"
    st.write_safetensors(f, {"a": np.zeros((2, 3), np.float32), "b": np.ones(4, np.float32)})
    raw = bytearray(f.read_bytes())
    (n,) = struct.unpack("<Q", raw[:8])
    if damage == "header_length":
        raw[:8] = struct.pack("<Q", 2**40)
    elif damage == "json":
        raw[8:12] = b"@@@@"
    else:
        h = json.loads(raw[8:8 + n])
        h["b"]["data_offsets"] = [8, 24]
        enc = json.dumps(h).encode().ljust(n)
        raw[8:8 + n] = enc[:n] if len(enc) == n else enc
        raw[:8] = struct.pack("<Q", len(enc))
    f.write_bytes(bytes(raw))
    with pytest.raises(st.SafetensorsError, match=str(f)):
        st.read_header(f)


def test_failure_while_writing_leaves_nothing(tiny, tmp_path, monkeypatch):
    def boom(directory, variables):
        pathlib.Path(directory).mkdir(parents=True)
        (pathlib.Path(directory) / "partial").write_text("x")
        raise OSError(28, "No space left on device", str(directory))

    monkeypatch.setattr(ckpt, "_orbax_save", boom)
    args = [str(tiny["src"]), str(tmp_path / "out"), "--config", str(tiny["cfg_json"]), "-q"]
    assert cli.main(args) == cli.EXIT_ERROR
    assert _siblings(tmp_path) == []
    old = tmp_path / "out"  # with --force, a failed conversion keeps the old destination
    old.mkdir()
    (old / "keep.txt").write_text("mine")
    assert cli.main(args + ["--force"]) == cli.EXIT_ERROR
    assert _siblings(tmp_path) == ["out"] and _siblings(old) == ["keep.txt"]


def test_mismatched_config_fails_before_writing(tiny, tmp_path, capsys):
    cfg = dict(json.loads(pathlib.Path(tiny["cfg_json"]).read_text()))
    cfg["camera_head"] = dict(cfg["camera_head"], trunk_depth=3)
    bad_cfg = tmp_path / "cfg.json"
    bad_cfg.write_text(json.dumps(cfg))
    out = tmp_path / "out"
    assert cli.main([str(tiny["src"]), str(out), "--config", str(bad_cfg), "-q"]) == cli.EXIT_MISMATCH
    assert "camera_head.trunk" in capsys.readouterr().err
    assert _siblings(tmp_path) == ["cfg.json"]


def test_usage_errors(tiny, tmp_path, capsys):
    assert cli.main([str(tiny["src"])]) == cli.EXIT_USAGE  # no DST without --check
    assert cli.main([str(tmp_path / "nope.safetensors"), str(tmp_path / "o")]) == cli.EXIT_ERROR
    assert "no such file" in capsys.readouterr().err
    assert cli.main([str(tiny["src"]), str(tmp_path / "o"), "--config", str(tmp_path / "c.json")]) == cli.EXIT_ERROR
    assert cli.main([str(tiny["src"]), str(tmp_path / "o"), "--dtype", "int8"]) == cli.EXIT_USAGE
    assert _siblings(tmp_path) == []


def test_config_formats_are_detected(fixtures_dir, tmp_path):
    ref = read_config(fixtures_dir / "tiny" / "config.json")
    assert read_config(fixtures_dir / "tiny" / "config.json") == ref
    ours = tmp_path / "ours.json"
    ours.write_text(json.dumps(ref.to_dict()))
    assert read_config(ours) == ref
    assert read_config(None) == VGGTConfig()


def _as_an_older_writer_left_it(folder: pathlib.Path, mlp_chunk_tokens) -> None:
    """Rewrite a converted folder's config.json as a writer without today's default wrote it: mlp_chunk_tokens
    absent ("absent") or null, the manifest signed again (what that writer's manifest held)."""
    from httm_jax.weights.manifest import MANIFEST_FILE, dump_manifest, json_checksum, manifest_checksum

    cfg = json.loads((folder / "config.json").read_text())
    del cfg["mlp_chunk_tokens"]
    if mlp_chunk_tokens != "absent":
        cfg["mlp_chunk_tokens"] = mlp_chunk_tokens
    (folder / "config.json").write_text(json.dumps(cfg, indent=1) + "\n")
    m = json.loads((folder / MANIFEST_FILE).read_text())
    m["config_checksum"] = json_checksum(cfg)
    m["manifest_checksum"] = manifest_checksum(m)
    (folder / MANIFEST_FILE).write_text(dump_manifest(m))


@pytest.mark.parametrize("stored, want", [("absent", 32768), (None, None)], ids=["absent", "null"])
def test_a_stored_config_without_mlp_chunk_tokens_loads(converted, tiny, tmp_path, stored, want):
    """A config.json written before mlp_chunk_tokens defaulted to 32768 loads: without the field the default
    applies, null keeps the whole MLP (what the file says); read_config reads both the same way, and nothing
    else of the config changes."""
    assert json.loads((converted / "config.json").read_text())["mlp_chunk_tokens"] == 32768
    folder = _copy(converted, tmp_path / "older")
    _as_an_older_writer_left_it(folder, stored)
    assert ("mlp_chunk_tokens" in json.loads((folder / "config.json").read_text())) == (stored != "absent")
    model, params = httm_jax.load_pretrained(folder)
    assert model.config == dataclasses.replace(tiny["config"], mlp_chunk_tokens=want)
    assert ckpt.stored_config(folder) == model.config
    assert read_config(folder / "config.json") == model.config
    chunked, _ = httm_jax.load_pretrained(folder, overrides={"mlp_chunk_tokens": 32768})   # the run-time switch
    assert chunked.config == dataclasses.replace(model.config, mlp_chunk_tokens=32768)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(
        httm_jax.load_pretrained(converted)[1])


# ---------------------------------------------------------------------------------------------- load errors
def test_load_errors_are_clear(converted, tmp_path):
    with pytest.raises(FileNotFoundError, match="httm-vggt-convert"):
        httm_jax.load_pretrained(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ckpt.CheckpointError, match="config.json"):
        httm_jax.load_pretrained(tmp_path / "empty")
    f = tmp_path / "model.safetensors"
    f.write_bytes(b"x")
    with pytest.raises(core.SourceError, match="model.safetensors"):   # a torch file is converted (httm_jax.weights.hub)
        httm_jax.load_pretrained(f)
    with pytest.raises(ckpt.CheckpointError, match="convert it first"):   # the folder loader refuses files
        ckpt.load_folder(f)


def _copy(src: pathlib.Path, dst: pathlib.Path) -> pathlib.Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


def _write_config(folder: pathlib.Path, cfg: dict) -> None:
    """Store another config in a checkpoint with its checksums updated (a consistent checkpoint whose config
    does not fit its params; an edit without them is refused by the checksum first)."""
    (folder / "config.json").write_text(json.dumps(cfg))
    m = json.loads((folder / ckpt.MANIFEST_FILE).read_text())
    m["config_checksum"] = ckpt.json_checksum(cfg)
    m["manifest_checksum"] = ckpt.manifest_checksum(m)
    (folder / ckpt.MANIFEST_FILE).write_text(json.dumps(m))


def test_load_detects_config_that_does_not_fit(converted, tmp_path):
    bad = _copy(converted, tmp_path / "c")
    cfg = json.loads((bad / "config.json").read_text())
    cfg["camera_head"]["trunk_depth"] += 1
    _write_config(bad, cfg)
    with pytest.raises(ckpt.CheckpointError, match=r"missing[\s\S]*camera_head/trunk_2/"):
        httm_jax.load_pretrained(bad)


def test_load_detects_corrupt_data(converted, tmp_path):
    bad = _copy(converted, tmp_path / "c")
    leaf = next(p for p in sorted((bad / "params").iterdir()) if p.is_dir() and "camera_token" in p.name)
    import shutil

    shutil.rmtree(leaf)
    with pytest.raises(ckpt.CheckpointError, match=str(bad)):
        httm_jax.load_pretrained(bad)
