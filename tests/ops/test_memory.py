"""Memory: the temporaries of one merged global-attention call stay within its q/k/v (XLA's buffer assignment,
nothing allocated), the streamed matching equals the block-layout matching, and the bf16 kept-layers option
(VGGTConfig.kept_layers_dtype) of the aggregator."""

import dataclasses
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.ops import HTTMConfig, attention, dense_attention, httm_attention
from httm_jax.ops import matching as mt
from httm_jax.ops import reorder as ro

FIXTURE = pathlib.Path(__file__).resolve().parents[1] / "fixtures" / "tiny"


def _temp(fn, *shapes):
    return jax.jit(fn).lower(*shapes).compile().memory_analysis().temp_size_in_bytes


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_merged_attention_temporaries_within_qkv(dtype, monkeypatch):
    """60 frames of 1041 tokens, 4 heads: one httm call's scratch is at most its q/k/v (the issue's target;
    fastvggt's at most 1.25x, see below; httm was 4.9x in bf16 before the streamed matching/aggregation and 1.2x with
    a hoisted uint16 copy of q and k, fastvggt 3.9x); the dense CPU path's at most 0.55x. The streamed steps
    are shrunk to 2 MiB so that their fixed scratch stays small next to these small q/k/v, as the defaults
    are next to q/k/v of hundreds of frames (measured there, H=16: benchmarks/results/
    memory_plan_cpu_attention.json)."""
    from httm_jax.ops import FastVGGTConfig, fastvggt_attention
    from httm_jax.ops import fastvggt as fv

    monkeypatch.setattr(ro, "CHUNK_BYTES_CPU", 2 * 2**20)
    monkeypatch.setattr(attention, "RAGGED_LOGITS_BYTES", 2 * 2**20)  # the dense path's logits tile, alike
    monkeypatch.setattr(fv, "SIM_BYTES", 2 * 2**20)
    monkeypatch.setattr(fv, "MEAN_CHUNK_BYTES", 2 * 2**20)
    s, p, h, e = 60, 1041, 4, 64
    sd = jax.ShapeDtypeStruct((1, h, s * p, e), dtype)
    xs = jax.ShapeDtypeStruct((1, s * p, h * e), jnp.float32)
    qkv = 3 * sd.size * sd.dtype.itemsize
    t = _temp(lambda q, k, v: httm_attention(q, k, v, num_frames=s, config=HTTMConfig()), sd, sd, sd)
    assert t <= 1.0 * qkv, ("httm", t / qkv)
    t = _temp(lambda q, k, v, x: fastvggt_attention(q, k, v, x, num_frames=s, patch_hw=(28, 37),
                                                    config=FastVGGTConfig()), sd, sd, sd, xs)
    # fastvggt: 1.11x here in bf16; its dense call on the merged rows (ops/attention.py) keeps uint16 copies of
    # the merged q/k/v and a fixed logits tile, large next to these small q/k/v (0.71-0.73x at 100-1000
    # frames, H=16)
    assert t <= 1.25 * qkv, ("fastvggt", t / qkv)
    t = _temp(lambda q, k, v: dense_attention(q, k, v), sd, sd, sd)
    # dense: 1.15x in bf16 while it sliced uint16 copies of q/k/v and padded q to 64-row chunks (62464 rows);
    # now one head's q, k, v and output (0.5x with these 4 heads, 0.13x with 16: memory_plan --attention-only)
    assert t <= 0.55 * qkv, ("dense", t / qkv)


@pytest.mark.parametrize("chunk", [None, 1])
def test_match_class_equals_block_layout(chunk):
    """match_class (reads the blocks from the sequence, streamed in boxes) == match_blocks(to_blocks(x))
    (same assignments; scores to 1 ulp), for every block class of a ragged shape; chunk=1 byte forces one
    block per step."""
    cfg = HTTMConfig(spatial_block=4, temporal_block=3, num_special_tokens=2)
    s, p = 7, 13
    ri = ro.temporal_reorder_index(s, p, cfg)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 3, s * p, 8), jnp.float32)
    for cls in ro.block_classes(ri):
        valid = np.ones((cls.num_blocks, cls.size), bool)
        f0 = np.zeros_like(valid)
        plan = mt.select_dst(valid, f0, cls.block_ids, merge_ratio=0.6, anchor=False)
        ref = jax.jit(lambda a: mt.match_blocks(ro.to_blocks(a, ri, cls), plan, chunk_bytes=10**9))(x)
        got = jax.jit(lambda a: mt.match_class(a, ri, cls, plan, chunk_bytes=chunk))(x)
        np.testing.assert_array_equal(np.asarray(ref[0]), np.asarray(got[0]))     # assignments: exact
        # scores: XLA vectorises other step shapes differently (1 ulp of fp32)
        np.testing.assert_allclose(np.asarray(ref[1]), np.asarray(got[1]), rtol=1e-6, atol=1e-7)


def test_box_roundtrip():
    """read_box + stack_box over every step give to_blocks (the streamed layout), any box shape."""
    cfg = HTTMConfig(spatial_block=3, temporal_block=2, num_special_tokens=1)
    s, p = 6, 10
    ri = ro.temporal_reorder_index(s, p, cfg)
    x = jnp.arange(4 * s * p, dtype=jnp.int32).reshape(4, s * p, 1).astype(jnp.bfloat16)
    for cls in ro.block_classes(ri):
        for nbytes in (1, cls.size * 4, cls.size * 4 * cls.spatial, 10**9):
            box = ro.chunk_box(4, cls.groups, cls.spatial, cls.size * 4, nbytes)
            got = ro.map_box(lambda i: ro.read_box(x, ri, cls, box, i), box)
            np.testing.assert_array_equal(np.asarray(got, np.float32),
                                          np.asarray(ro.to_blocks(x, ri, cls), np.float32))


def _tiny():
    from safetensors.numpy import load_file

    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.weights.config import read_config
    from httm_jax.weights.keys import from_torch_state_dict

    cfg = read_config(FIXTURE / "config.json", enable_track=False)
    sd = {k: v for k, v in load_file(str(FIXTURE / "weights.safetensors")).items()
          if not k.startswith("track_head.")}
    return cfg, from_torch_state_dict(sd, cfg)


@pytest.mark.slow
def test_kept_layers_bf16_option():
    """kept_layers_dtype: "float32" (default) is the model as before; "bfloat16" stays within 2e-2 relative
    of it on the tiny golden weights (the heads read tokens rounded to bf16: ~3 significant digits)."""
    from httm_jax.models.vggt import VGGT

    cfg, params = _tiny()
    assert cfg.kept_layers_dtype == "float32"
    # 3 frames of 140x182 (10x13 patches): the option is about the dtype of the kept layers, not the image
    # size, and the depth / point heads cost 13x less here than at 518x518
    images = jax.random.uniform(jax.random.PRNGKey(1), (1, 3, 140, 182, 3))
    ref = jax.jit(lambda p, x: VGGT(cfg).apply(p, x))(params, images)
    half = jax.jit(lambda p, x: VGGT(dataclasses.replace(cfg, kept_layers_dtype="bfloat16")).apply(p, x))(
        params, images)
    for key in ("depth", "world_points", "pose_enc"):
        if key not in ref:
            continue
        a, b = np.asarray(ref[key]), np.asarray(half[key])
        err = np.abs(a - b).max() / max(np.abs(a).max(), 1e-6)
        assert err < 2e-2, (key, err)
    with pytest.raises(ValueError, match="kept_layers_dtype"):
        dataclasses.replace(cfg, kept_layers_dtype="float16")


def test_token_chunked_takes_columns_of_whole_frames():
    """token_chunked on [B, S * P, C] with frames=S steps over the tokens of every frame together (w = chunk //
    S of each, the last step overlapping), equal to the whole call; the frame axis is never sliced (so a
    frame-sharded input stays sharded; tests/parallel/test_multi_gpu_compile.py compiles it for 8 H100s)."""
    import flax.linen as nn

    from httm_jax.models.layers import token_chunked

    class Chunked(nn.Module):
        chunk: int | None
        frames: int = 1

        @nn.compact
        def __call__(self, x):
            return token_chunked(nn.Dense(6, name="mlp"), x, self.chunk, 6, jnp.float32, frames=self.frames)

    x = jax.random.normal(jax.random.PRNGKey(0), (1, 3 * 5, 4))       # 3 frames of 5 tokens
    params = Chunked(None).init(jax.random.PRNGKey(1), x)
    whole = Chunked(None).apply(params, x)
    for chunk in (7, 3, 14):                                         # 2 columns a step (ragged), 1, 4
        for frames in (1, 3):
            got = Chunked(chunk, frames).apply(params, x)
            np.testing.assert_allclose(np.asarray(got), np.asarray(whole), rtol=1e-6, atol=1e-6,
                                       err_msg=f"chunk={chunk} frames={frames}")
    text = jax.jit(lambda p, x: Chunked(7, 3).apply(p, x)).lower(params, x).as_text()
    assert "tensor<3x2x6xf32>" in text and "tensor<7x6xf32>" not in text  # [frames, 2 tokens, out]
    with pytest.raises(ValueError, match="whole frames"):
        Chunked(7, 4).apply(params, x)


@pytest.mark.slow
def test_mlp_chunk_tokens_option_same_outputs():
    """VGGTConfig(mlp_chunk_tokens=N): the aggregator blocks' MLPs on about N tokens at a time (37 over 3
    frames: 12 tokens of every frame a step, ragged, the last step overlapping) give the model's outputs
    exactly (per-token MLP, same products), with one scan per block MLP in the program; bad values are
    refused."""
    from httm_jax.models.vggt import MLP_CHUNK_TOKENS, VGGT

    cfg, params = _tiny()
    assert cfg.mlp_chunk_tokens == MLP_CHUNK_TOKENS      # the default: more than these 120 tokens, one call
    images = jax.random.uniform(jax.random.PRNGKey(3), (1, 3, 70, 98, 3))
    hidden = int(cfg.embed_dim * cfg.mlp_ratio)
    whole = f"tensor<1x120x{hidden}x"  # a global block's hidden over its 3 x 40 tokens
    outs = {}
    for chunk in (None, 37):
        lowered = jax.jit(lambda p, x, c=chunk: VGGT(dataclasses.replace(cfg, mlp_chunk_tokens=c, enable_track=False))
                          .apply(p, x)).lower(params, images)
        text = lowered.as_text()
        assert (whole in text) == (chunk is None), chunk
        assert (f"tensor<3x12x{hidden}x" in text) == (chunk == 37)  # one chunk's hidden only: 12 tokens x 3 frames
        assert (f"tensor<3x40x{hidden}x" in text) == (chunk is None)  # DINOv2's blocks chunk too
        outs[chunk] = lowered.compile()(params, images)
    for key in ("depth", "world_points", "pose_enc"):
        np.testing.assert_array_equal(np.asarray(outs[37][key]), np.asarray(outs[None][key]), err_msg=key)
    for bad in (0, 2.5, "64"):
        with pytest.raises(ValueError, match="mlp_chunk_tokens"):
            dataclasses.replace(cfg, mlp_chunk_tokens=bad)


@pytest.mark.slow
def test_heads_never_read_a_whole_kept_layer():
    """The kept layers reach the heads as the depth loop's buffer (every layer read but the last, one slot
    each) and the last layer's concatenation; the camera head reads the camera tokens and the chunked DPT heads
    their chunks straight from them: no other value of the program has a whole layer's shape (such a copy
    would be 4 layers x 34 MB a frame at 518x392 in fp32, the largest avoidable per-frame buffer of the whole
    model)."""
    from httm_jax.models.vggt import VGGT

    cfg, params = _tiny()
    cfg = dataclasses.replace(cfg, dpt_frames_chunk=1, enable_track=False)
    images = jax.ShapeDtypeStruct((1, 3, 70, 98, 3), jnp.float32)
    jaxpr = jax.make_jaxpr(lambda p, x: VGGT(cfg).apply(p, x))(params, images).jaxpr
    layer = (1, 3, 1 + cfg.num_register_tokens + 5 * 7, 2 * cfg.embed_dim)
    n_kept = len(set(cfg.output_layers()))
    made = [e.primitive.name for e in jaxpr.eqns for v in e.outvars if tuple(v.aval.shape) == layer]
    assert made == ["concatenate"], made
    shapes = [tuple(v.aval.shape) for e in jaxpr.eqns for v in e.outvars]
    assert (n_kept - 1,) + layer in shapes  # the buffer (a scan's output)
    assert not [s for s in shapes if len(s) == 5 and s[1:] == layer and s[0] != n_kept - 1]


def test_offload_kept_layers_option_same_outputs_on_cpu():
    """offload_kept_layers=True (the kept layers in host memory) gives the model's outputs exactly on CPU
    (the CPU backend keeps one memory space: the placement is dropped), aggregator layers included."""
    from httm_jax.models.vggt import VGGT

    cfg, params = _tiny()
    assert cfg.offload_kept_layers is False
    cfg = dataclasses.replace(cfg, dpt_frames_chunk=1)  # the DPT heads read one frame of the layers a step
    images = jax.random.uniform(jax.random.PRNGKey(2), (1, 2, 70, 98, 3))  # small: two compiles
    run = lambda c: jax.jit(lambda p, x: VGGT(c).apply(p, x, return_aggregator=True))(params, images)
    ref, off = run(cfg), run(dataclasses.replace(cfg, offload_kept_layers=True))
    assert set(ref) == set(off)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(off)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="offload_kept_layers"):
        dataclasses.replace(cfg, offload_kept_layers="yes")
