"""dense_attention (chunked == whole), ragged_attention, and FastVGGT invariants + validation.

Tolerance: 1e-6 absolute between fp32 attention paths that differ only in chunking (same per-row math).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.ops import FastVGGTConfig, dense_attention, fastvggt_attention, merge_attention, ragged_attention
from httm_jax.ops.attention import attend


def rand(shape, seed):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape).astype(np.float32))


def np_attention(q, k, v, bias=None):
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    s = q @ np.swapaxes(k, -1, -2) / np.sqrt(q.shape[-1])
    if bias is not None:
        s = s + np.asarray(bias, np.float64)[..., None, :]
    p = np.exp(s - s.max(-1, keepdims=True))
    return (p / p.sum(-1, keepdims=True)) @ v


def test_dense_attention_chunking_and_bias():
    q, k, v = rand((2, 3, 100, 8), 0), rand((2, 3, 70, 8), 1), rand((2, 3, 70, 8), 2)
    bias = rand((2, 3, 70), 3)
    ref = np_attention(q, k, v, bias)
    np.testing.assert_allclose(dense_attention(q, k, v, bias=bias), ref, atol=1e-6)
    # query chunks of all heads, and one (batch, head) per step when the logits budget is tiny
    np.testing.assert_allclose(dense_attention(q, k, v, bias=bias[:, :, None], query_chunk=32), ref, atol=1e-6)
    # large logits: one (batch, head) per step, query chunks of the ragged kernel
    q, k, v = rand((1, 2, 1100, 8), 11), rand((1, 2, 520, 8), 12), rand((1, 2, 520, 8), 13)
    bias = rand((1, 2, 520), 14)
    assert q.shape[2] * k.shape[2] * 2 * 4 > 4 * 2**20
    np.testing.assert_allclose(jax.jit(lambda *a: dense_attention(*a[:3], bias=a[3]))(q, k, v, bias),
                               np_attention(q, k, v, bias), atol=1e-6)
    with pytest.raises(ValueError, match="dense_attention"):
        dense_attention(q[0], k, v)


def test_balanced_chunk_splits_evenly_within_budget():
    from httm_jax.ops.attention import balanced_chunk

    # no exact divisor near the budget: even chunks under it, padding < one row per chunk
    c = balanced_chunk(2081, 2081, 2 * 2**20, 128)
    assert c * 2081 * 4 <= 2 * 2**20 and -(-2081 // c) * c - 2081 < -(-2081 // c)
    # VGGT at 518x392: 1041 / 2082 tokens -> 347-row chunks that divide them (no padded copy of q; 2.9 MB of
    # logits at 2082 keys, within 1.5x of the 2 MiB budget), not 3 x 1024 rows or 9 x 232 padded ones
    assert balanced_chunk(1041, 1041, 2 * 2**20, 256) == 347
    assert balanced_chunk(2082, 2082, 2 * 2**20, 256) == 347
    assert balanced_chunk(2082, 2082, 1 * 2**20, 8) == -(-2082 // 17)  # 347 rows > 1.5x a 1 MiB budget: even split
    assert balanced_chunk(100, 33000, 2 * 2**20, 128) == 100  # min_rows wins over a tiny budget
    # 60 frames' global attention: min_rows (64) sets the chunk, and a divisor near it (90) is taken, not 976
    # padded chunks of 64 (a padded copy of q, and a stacked output that the final slice copies again)
    assert balanced_chunk(62460, 62460, 2 * 2**20, 64) == 90
    assert balanced_chunk(1, 10, 1, 1) == 1


def test_ragged_attention_uses_each_heads_rows():
    q, k, v = rand((2, 3, 50, 8), 4), rand((2, 3, 40, 8), 5), rand((2, 3, 40, 8), 6)
    bias = rand((2, 3, 40), 7)
    counts = jnp.asarray([[50, 7, 0], [1, 33, 49]], jnp.int32)
    out = jax.jit(lambda *a: ragged_attention(*a[:4], bias=a[4], chunk=16))(q, counts, k, v, bias)
    ref = np_attention(q, k, v, bias)
    used = np.arange(50)[None, None, :] < np.asarray(counts)[..., None]
    np.testing.assert_allclose(np.where(used[..., None], out, 0), np.where(used[..., None], ref, 0), atol=1e-6)


def test_attend_bf16_accumulates_in_f32():
    q, k, v = (rand((1, 2, 64, 16), s).astype(jnp.bfloat16) * 8 for s in (8, 9, 10))
    out = attend(q, k, v)
    assert out.dtype == jnp.bfloat16 and bool(jnp.isfinite(out).all())
    np.testing.assert_allclose(np.asarray(out, np.float32), np_attention(q, k, v), atol=0.1)


# -------------------------------------------------------------------------------------------------- FastVGGT

S, PH, PW = 3, 4, 6
P = 5 + PH * PW


def fv_inputs(seed=0, B=2, H=2, E=8, C=12):
    q, k, v = (rand((B, H, S * P, E), seed + i) for i in range(3))
    return q, k, v, rand((B, S * P, C), seed + 3)


def fv_run(cfg, *args, stats=False):
    return jax.jit(lambda q, k, v, x: fastvggt_attention(q, k, v, x, num_frames=S, patch_hw=(PH, PW), config=cfg,
                                                         return_stats=stats))(*args)


def test_fastvggt_no_merging_equals_dense():
    q, k, v, x = fv_inputs()
    np.testing.assert_allclose(fv_run(FastVGGTConfig(merge_ratio=0.0), q, k, v, x), dense_attention(q, k, v),
                               atol=2e-6)


def test_fastvggt_shares_one_assignment_across_heads_and_is_deterministic():
    q, k, v, x = fv_inputs(1)
    cfg = FastVGGTConfig()
    out, st = fv_run(cfg, q, k, v, x, stats=True)
    again = fv_run(cfg, q, k, v, x)
    np.testing.assert_array_equal(out, again)
    # identical heads in, identical heads out; every token whose x equals another's shares its output
    qh, kh, vh = (jnp.repeat(t[:, :1], 2, axis=1) for t in (q, k, v))
    o = fv_run(cfg, qh, kh, vh, x)
    np.testing.assert_array_equal(o[:, 0], o[:, 1])
    kept = int(st["kept"][0])
    assert S * 5 + (P - 5) <= kept < S * P                      # specials + frame 0 at least
    assert bool(jnp.isfinite(st["merge_quality"]).all())
    # the merged tokens share outputs: fewer distinct rows than tokens
    rows = np.unique(np.asarray(out[0, 0]).round(6), axis=0)
    # (a protected dst position copies its raw row, so a dst row that no src joined is copied by no one)
    assert rows.shape[0] <= kept and rows.shape[0] < S * P


def test_fastvggt_merge_attention_dispatch_and_validation():
    q, k, v, x = fv_inputs(2)
    cfg = FastVGGTConfig()
    got = jax.jit(lambda q, k, v, x: merge_attention(q, k, v, x, merge=cfg, num_frames=S, patch_hw=(PH, PW)))(
        q, k, v, x)
    np.testing.assert_array_equal(got, fv_run(cfg, q, k, v, x))
    with pytest.raises(ValueError, match="normalised input"):
        merge_attention(q, k, v, None, merge=cfg, num_frames=S, patch_hw=(PH, PW))
    with pytest.raises(ValueError, match="num_frames"):
        fastvggt_attention(q, k, v, x, num_frames=S, patch_hw=(PH, PW + 1), config=cfg)
    with pytest.raises(ValueError, match="patch_hw"):
        fastvggt_attention(q, k, v, x, num_frames=S, patch_hw=None, config=cfg)


@pytest.mark.parametrize("kw,match", [
    (dict(merge_ratio=1.0), "merge_ratio"),
    (dict(protected_ratio=-0.5), "protected_ratio"),
    (dict(cell=(2, 0)), "cell"),
    (dict(cell=[2, 2]), "cell"),
    (dict(num_special_tokens=-2), "num_special_tokens"),
])
def test_fastvggt_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        FastVGGTConfig(**kw)
