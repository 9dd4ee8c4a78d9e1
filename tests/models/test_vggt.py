"""End-to-end VGGT parity against the official PyTorch outputs (tiny random model), inputs, configs, modes.

Tolerances (fp32, highest matmul precision; only float32 summation order differs from torch):
  poses: max |jax - torch| <= 1e-5 * max |torch|   (observed ~1e-6)
  dense maps (depth, points, confidences): <= 1e-4 * max |torch| (the golden README's bound; observed ~1e-6)
  tracks, vis, conf: <= 1e-4 * max |torch| (observed 1.4e-6 on tracks in pixels, 2.8e-5 on vis: the
    correlation lookups amplify the ~1e-6 token differences)
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params, check_inputs
from httm_jax.weights.config import read_config
from httm_jax.ops.attention import dense_attention
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
from httm_jax.weights.keys import from_torch_state_dict

RTOL_POSE = 1e-5
RTOL_DENSE = 1e-4


def rel_err(got, want):
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, (got.shape, want.shape)
    return float(np.abs(got - want).max() / np.abs(want).max())


def tiny_config(fixtures_dir, **overrides):
    return read_config(fixtures_dir / "tiny" / "config.json", **overrides)


def tiny_params(fixtures_dir, cfg):
    sd = load_file(str(fixtures_dir / "tiny" / "weights.safetensors"))
    heads = {"camera_head": cfg.enable_camera, "depth_head": cfg.enable_depth, "point_head": cfg.enable_point,
             "track_head": cfg.enable_track}
    sd = {k: v for k, v in sd.items() if heads.get(k.split(".")[0], True)}
    return from_torch_state_dict(sd, cfg)


@pytest.fixture(scope="module")
def tiny(fixtures_dir):
    cfg = tiny_config(fixtures_dir)
    params = tiny_params(fixtures_dir, cfg)
    return cfg, params, jax.jit(VGGT(cfg).apply)


def test_crop_case_matches_golden(tiny, fixtures_dir):
    cfg, params, apply = tiny
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    images = np.moveaxis(case["images"], 2, -1)  # [1, 4, 140, 182, 3]
    out = apply(params, images, case["query_points"])
    assert len(out["pose_enc_list"]) == cfg.camera_head.num_iterations == 4
    for i, pose in enumerate(out["pose_enc_list"]):
        assert rel_err(pose, case[f"pose_enc_iter{i}"]) < RTOL_POSE, i
    assert rel_err(out["pose_enc"], case["pose_enc"]) < RTOL_POSE
    for key in ("depth", "depth_conf", "world_points", "world_points_conf", "track", "vis", "conf"):
        assert rel_err(out[key], case[key]) < RTOL_DENSE, key
    assert out["track"].shape == (1, 4, 6, 2) and out["vis"].shape == out["conf"].shape == (1, 4, 6)
    assert out["depth"].shape == (1, 4, 140, 182, 1) and out["world_points"].shape == (1, 4, 140, 182, 3)
    np.testing.assert_array_equal(out["images"], images)


def test_square_case_unbatched_input(tiny, fixtures_dir):
    """[S, H, W, 3] input gets B = 1 (as the reference): outputs are [1, S, ...]."""
    cfg, params, _ = tiny
    cfg = dataclasses.replace(cfg, enable_point=False, enable_track=False)  # the golden has depth only
    params = {"params": {k: v for k, v in params["params"].items() if k not in ("point_head", "track_head")}}
    case = np.load(fixtures_dir / "tiny" / "case_square.npz")
    images = np.moveaxis(case["images"][0], 1, -1)  # [2, 518, 518, 3]
    out = jax.jit(VGGT(cfg).apply)(params, images)
    assert out["images"].shape == (1, 2, 518, 518, 3)
    assert out["pose_enc"].shape == (1, 2, 9)
    assert "world_points" not in out and "track" not in out
    assert rel_err(out["depth"], case["depth"]) < RTOL_DENSE
    assert rel_err(out["depth_conf"], case["depth_conf"]) < RTOL_DENSE


@pytest.mark.parametrize("shape, match", [
    ((1, 2, 140, 180, 3), "multiples of the patch size 14"),
    ((1, 2, 130, 182, 3), "multiples of the patch size 14"),
    ((2, 140, 182), r"\[B, S, H, W, 3\] or \[S, H, W, 3\]"),
    ((1, 1, 2, 140, 182, 3), r"\[B, S, H, W, 3\] or \[S, H, W, 3\]"),
    ((1, 2, 140, 182, 4), "3 RGB channels"),
    ((1, 2, 3, 140, 182), "torch layout"),
    ((1, 0, 140, 182, 3), "empty sequence"),
    ((0, 140, 182, 3), "empty sequence"),
])
def test_bad_images(tiny, shape, match):
    cfg, params, _ = tiny
    with pytest.raises(ValueError, match=match):
        VGGT(cfg).apply(params, jnp.zeros(shape))


def test_bad_query_points():
    images = jnp.zeros((2, 3, 28, 28, 3))
    with pytest.raises(ValueError, match=r"\[B, N, 2\] or \[N, 2\]"):
        check_inputs(images, jnp.zeros((5, 3)), 14)
    with pytest.raises(ValueError, match="does not match the images batch"):
        check_inputs(images, jnp.zeros((3, 5, 2)), 14)
    with pytest.raises(ValueError, match="no points"):
        check_inputs(images, jnp.zeros((2, 0, 2)), 14)
    img, q = check_inputs(images[0], jnp.zeros((5, 2)), 14)
    assert img.shape == (1, 3, 28, 28, 3) and q.shape == (1, 5, 2)


def test_config_from_reference_config_json(fixtures_dir):
    cfg = tiny_config(fixtures_dir)
    raw = json.loads((fixtures_dir / "tiny" / "config.json").read_text())
    assert (cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.img_size) == (64, 6, 4, 518)
    assert cfg.dino.depth == raw["dino"]["depth"] == 2
    assert cfg.camera_head.trunk_depth == 2 and cfg.camera_head.dim_in == 128
    assert cfg.dpt.out_channels == (16, 32, 64, 64) and cfg.dpt.intermediate_layer_idx == (0, 2, 3, 5)
    assert cfg.depth_head_config().output_dim == 2 and cfg.point_head_config().activation == "inv_log"
    assert cfg.output_layers() == (0, 2, 3, 5)


def test_config_round_trip():
    cfg = VGGTConfig(dtype="bfloat16", merge=HTTMConfig(q_merge_ratio=0.5), merge_layers=(3, 7),
                     enable_track=False, dpt_frames_chunk=4)
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["merge"]["type"] == "HTTMConfig"
    back = VGGTConfig.from_dict(d)
    assert back == cfg and hash(back) == hash(cfg)
    fast = dataclasses.replace(cfg, merge=FastVGGTConfig(cell=(2, 3)), merge_layers=None)
    assert VGGTConfig.from_dict(json.loads(json.dumps(fast.to_dict()))) == fast
    assert VGGTConfig.from_dict(VGGTConfig().to_dict()) == VGGTConfig()


@pytest.mark.parametrize("kwargs, match", [
    (dict(dtype="float16"), "dtype='float16' is unknown"),
    (dict(embed_dim=1000), "divisible by num_heads"),
    (dict(img_size=520), "multiple of patch_size"),
    (dict(merge_layers=(24,)), "outside 0..23"),
    (dict(merge_layers=[1, 2]), "tuple"),
    (dict(merge="httm"), "merge must be None"),
    (dict(embed_dim=768, num_heads=12), "dino.embed_dim=1024 must equal embed_dim=768"),
    (dict(dpt_frames_chunk=0), "dpt_frames_chunk=0"),
])
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        VGGTConfig(**kwargs)


def test_config_unknown_keys():
    with pytest.raises(ValueError, match="unknown VGGTConfig keys"):
        VGGTConfig.from_dict({"embed_dims": 3})
    with pytest.raises(ValueError, match="unknown dino keys"):
        VGGTConfig.from_dict({"dino": {"width": 3}})
    with pytest.raises(ValueError, match="merge.type"):
        VGGTConfig.from_dict({"merge": {"type": "ToMe"}})


def test_bfloat16_mode(tiny, fixtures_dir):
    """bf16 recipe: matmuls/attention in bf16, outputs fp32, close to the fp32 golden."""
    cfg, params, _ = tiny
    bf = dataclasses.replace(cfg, dtype="bfloat16", enable_depth=False, enable_point=False)
    sub = {"params": {k: v for k, v in params["params"].items() if k in ("aggregator", "camera_head")}}
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    images = np.moveaxis(case["images"], 2, -1)
    jaxpr = jax.make_jaxpr(VGGT(bf).apply)(sub, images)
    assert "bf16" in str(jaxpr)
    out = jax.jit(VGGT(bf).apply)(sub, images)
    assert out["pose_enc"].dtype == jnp.float32
    # bf16 has an 8-bit mantissa (~4e-3 relative per rounding); 6 layers + 4 camera iterations stay < 5%.
    assert rel_err(out["pose_enc"], case["pose_enc"]) < 5e-2


def test_merge_routing(tiny, fixtures_dir, monkeypatch):
    """A merge config reaches merge_attention in the chosen global blocks only, with frame count and grid."""
    calls = []

    def fake_merge_attention(q, k, v, x, *, merge, num_frames, patch_hw, return_stats=False):
        calls.append((q.shape, x.shape, merge, num_frames, patch_hw))
        return dense_attention(q, k, v)

    import httm_jax.ops.merge as merge_mod  # noqa: PLC0415

    monkeypatch.setattr(merge_mod, "merge_attention", fake_merge_attention)

    cfg, params, _ = tiny
    merge = HTTMConfig()
    merged = dataclasses.replace(cfg, enable_depth=False, enable_point=False, enable_track=False, merge=merge,
                                 merge_layers=(1, 2))
    sub = {"params": {k: v for k, v in params["params"].items() if k in ("aggregator", "camera_head")}}
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    out = jax.jit(VGGT(merged).apply)(sub, np.moveaxis(case["images"], 2, -1))
    p = 5 + 10 * 13
    # traced once per run of layers: dense (0), merged (1, 2), dense (3); the merge reaches layers 1-2 only
    assert [c for c in calls if c[2] is not None] == [((1, 4, 4 * p, 16), (1, 4 * p, 64), merge, 4, (10, 13))]
    assert len(calls) == 3, calls
    # the fake merge is dense attention, so the golden (dense) poses must come out
    assert rel_err(out["pose_enc"], case["pose_enc"]) < RTOL_POSE
    assert jax.tree_util.tree_structure(abstract_params(merged)) == jax.tree_util.tree_structure(sub)


@pytest.mark.slow
@pytest.mark.parametrize("merge", [None, HTTMConfig()], ids=["dense", "httm"])
def test_default_mlp_chunks_change_no_output_bit(tiny, merge):
    """VGGTConfig's default mlp_chunk_tokens (MLP_CHUNK_TOKENS) gives every output bit of mlp_chunk_tokens=None
    (the MLP is per token: each chunk computes the same products). The sequence is longer than one chunk
    (607 frames of 54 tokens: 32778 tokens), so the chunked MLP does run (its [chunk, 4C] hidden is in the
    program and the whole [tokens, 4C] one is not)."""
    from httm_jax.models.vggt import MLP_CHUNK_TOKENS

    cfg, params, _ = tiny
    assert VGGTConfig().mlp_chunk_tokens == cfg.mlp_chunk_tokens == MLP_CHUNK_TOKENS == 32768
    cfg = dataclasses.replace(cfg, enable_track=False, merge=merge)
    p = {"params": {k: v for k, v in params["params"].items() if k != "track_head"}}
    frames = 607                                                   # 98x98: 7 x 7 patches + 5 special tokens
    assert frames * (5 + 7 * 7) > MLP_CHUNK_TOKENS
    images = jax.random.uniform(jax.random.PRNGKey(5), (1, frames, 98, 98, 3))
    hidden = int(cfg.embed_dim * cfg.mlp_ratio)
    outs = {}
    for chunk in (MLP_CHUNK_TOKENS, None):
        run = jax.jit(VGGT(dataclasses.replace(cfg, mlp_chunk_tokens=chunk)).apply).lower(p, images)
        text = run.as_text()
        width = MLP_CHUNK_TOKENS // frames         # models.layers.token_chunked: columns of every frame a step
        assert (f"tensor<{frames}x{width}x{hidden}x" in text) == (chunk is not None)
        assert (f"tensor<1x{frames * 54}x{hidden}x" in text) == (chunk is None)   # a global block's whole hidden
        outs[chunk] = jax.tree_util.tree_map(np.asarray, run.compile()(p, images))
    got, want = outs[MLP_CHUNK_TOKENS], outs[None]
    assert sorted(got) == sorted(want) and {"depth", "world_points", "pose_enc"} <= set(got)
    for key in want:
        for a, b in zip(jax.tree_util.tree_leaves(got[key]), jax.tree_util.tree_leaves(want[key])):
            assert np.array_equal(a, b), key
