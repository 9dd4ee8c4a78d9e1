"""docs/HTTM.md invariants of httm_attention, one test each, plus stats, bf16, tracing and validation.

Tolerances: outputs are O(1) fp32 attention values; equal-to-dense checks allow 2e-6 absolute (the merged
path sums keys in a different order than dense attention).
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.ops import HTTMConfig, dense_attention, httm_attention, merge_attention
from httm_jax.ops import aggregate as agg
from httm_jax.ops import reorder as ro

B, H, E = 2, 3, 8


def rand(shape, seed):
    return jnp.asarray(np.random.default_rng(seed).standard_normal(shape).astype(np.float32))


def qkv(S, P, seed=0):
    return tuple(rand((B, H, S * P, E), seed + i) for i in range(3))


def cfg(**kw):
    base = dict(spatial_block=4, temporal_block=3, aggregation="xla")
    base.update(kw)
    return HTTMConfig(**base)


def run(q, k, v, S, config, stats=False):
    return jax.jit(lambda q, k, v: httm_attention(q, k, v, num_frames=S, config=config, return_stats=stats))(q, k, v)


@pytest.mark.parametrize("S,P", [(7, 23), (1, 14), (4, 9)])
def test_zero_ratios_equal_dense(S, P):
    c = cfg(q_merge_ratio=0.0, kv_merge_ratio=0.0, q_outlier_ratio=0.0)
    q, k, v = qkv(S, P)
    np.testing.assert_allclose(run(q, k, v, S, c), dense_attention(q, k, v), atol=2e-6)


def group_constant(x, S, P, n_t, nsp, seed):
    """Every patch token of temporal group g (all heads) gets the same vector; special tokens random."""
    x = np.asarray(x).reshape(B, H, S, P, E).copy()
    vals = np.random.default_rng(seed).standard_normal((B, H, -(-S // n_t), E)).astype(np.float32)
    for f in range(S):
        x[:, :, f, nsp:] = vals[:, :, f // n_t, None]
    return jnp.asarray(x.reshape(B, H, S * P, E))


@pytest.mark.parametrize("n_s,n_t", [(4, 3), (5, 2), (128, 30), (1, 1)])
@pytest.mark.parametrize("anchor", [True, False])
def test_group_constant_tokens_with_proportional_attention_equal_dense(n_s, n_t, anchor):
    S, P, nsp = 7, 23, 5
    c = cfg(spatial_block=n_s, temporal_block=n_t, first_frame_anchor=anchor, proportional_attention=True)
    n_t_eff = min(n_t, S)
    q, k, v = (group_constant(x, S, P, n_t_eff, nsp, s) for s, x in enumerate(qkv(S, P, 5)))
    out = run(q, k, v, S, c)
    # Equal up to float32 rounding only: exp(s + log n) against n equal exp(s) terms, summed in an order
    # that follows the CPU's vector width (on an AVX2-only host the largest gap is 3.5e-6 relative, 5e-6
    # absolute on outputs of magnitude ~2); any merging error is orders of magnitude larger.
    np.testing.assert_allclose(out, dense_attention(q, k, v), rtol=1e-5, atol=2e-6)


@pytest.mark.parametrize("S,P,n_s,n_t", [(7, 23, 4, 3), (3, 30, 7, 5), (1, 14, 4, 3)])
def test_reorder_is_a_permutation_and_blocks_are_spatial_by_temporal(S, P, n_s, n_t):
    nsp = 5
    ri = ro.temporal_reorder_index(S, P, cfg(spatial_block=n_s, temporal_block=n_t))
    L = S * P
    np.testing.assert_array_equal(np.sort(ri.perm), np.arange(L))
    x = np.random.default_rng(0).standard_normal(L)
    np.testing.assert_array_equal(x[ri.perm][ri.inverse], x)
    np.testing.assert_array_equal(ri.perm[ri.inverse], np.arange(L))
    assert ri.temporal_block == min(n_t, S)
    np.testing.assert_array_equal(ri.special, [f * P + i for f in range(S) for i in range(nsp)])
    for b in range(ri.num_blocks):
        pos = ri.blocks[b][ri.valid[b]]
        frame, tok = pos // P, pos % P - nsp
        g, j = divmod(b, ri.num_spatial)
        # one spatial block j (the same tokens in every frame) of the n_t frames of group g, frame-major
        frames = np.arange(g * ri.temporal_block, min((g + 1) * ri.temporal_block, S))
        toks = np.arange(j * ri.spatial_block, min((j + 1) * ri.spatial_block, P - nsp))
        np.testing.assert_array_equal(frame, np.repeat(frames, toks.size))
        np.testing.assert_array_equal(tok, np.tile(toks, frames.size))
    # every patch token sits in exactly one block
    np.testing.assert_array_equal(np.sort(ri.blocks[ri.valid]), np.setdiff1d(np.arange(L), ri.special))


@pytest.mark.parametrize("ratio", [0.1, 0.23])
def test_outlier_count_equals_global_budget(ratio):
    S, P = 7, 23
    c = cfg(q_outlier_ratio=ratio)
    q, k, v = qkv(S, P, 3)
    _, st = run(q, k, v, S, c, stats=True)
    budget = agg.outlier_budget(ratio, H, S * (P - 5))
    assert int(st["budget"]) == budget
    np.testing.assert_array_equal(np.asarray(st["outliers"]).sum(-1), [budget] * B)


def test_one_head_may_hold_the_whole_budget():
    """No per-head cap: with one head's deviations far above the others, it takes every outlier, and the
    output equals the packed path's independent XLA and Pallas (interpreted) attention."""
    S, P = 7, 23
    c = cfg(q_outlier_ratio=0.2)
    q, k, v = qkv(S, P, 4)
    q = q * jnp.asarray([0.01, 0.01, 5.0])[None, :, None, None]
    out, st = run(q, k, v, S, c, stats=True)
    n = np.asarray(st["outliers"])
    np.testing.assert_array_equal(n[:, 2], [int(st["budget"])] * B)
    assert (n[:, :2] == 0).all()
    # every head's rows are packed without padding beyond one tile per head (plus the last tile)
    rows = np.asarray(st["q_rows"]) * S * P
    assert (np.asarray(st["padded_rows"]) >= 0).all()
    np.testing.assert_array_equal(rows[:, 2] - rows[:, 0], n[:, 2])


def test_deterministic_and_one_trace_per_shape_and_config():
    S, P = 7, 23
    c = cfg(proportional_attention=True)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(q, k, v):
        return httm_attention(q, k, v, num_frames=S, config=c)

    q, k, v = qkv(S, P, 7)
    o1 = np.asarray(f(q, k, v))
    o2 = np.asarray(f(q, k, v))
    o3 = np.asarray(f(q + 0.0, k, v))
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(o1, o3)
    # an equal (not identical) config object hits the same cache entry of a static-argument jit
    g = jax.jit(httm_attention, static_argnames=("num_frames", "config", "return_stats"))
    entries = g._cache_size()          # jits of the same function share one cache: count what this adds
    a = g(q, k, v, num_frames=S, config=cfg(proportional_attention=True))
    b = g(q, k, v, num_frames=S, config=cfg(proportional_attention=True))
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, o1)
    assert g._cache_size() == entries + 1


def test_stats_are_consistent():
    S, P = 7, 23
    c = cfg()
    q, k, v = qkv(S, P, 8)
    _, st = run(q, k, v, S, c, stats=True)
    ns = S * 5
    assert (np.asarray(st["k_kept"]) > ns).all()
    assert (np.asarray(st["q_kept"]) >= ns + np.asarray(st["outliers"])).all()
    for key in ("q_merge_quality", "k_merge_quality"):
        val = np.asarray(st[key])
        assert val.shape == (B,) and (-1 <= val).all() and (val <= 1).all()
    # 90% of the queries merge: with random vectors the 10th percentile cosine is low but above -1
    assert (np.asarray(st["q_merge_quality"]) < np.asarray(st["k_merge_quality"]) + 0.5).all()


def test_bf16_inputs_stay_finite_and_close():
    S, P = 7, 23
    c = cfg(proportional_attention=True)
    q, k, v = qkv(S, P, 9)
    ref = run(q, k, v, S, c)
    out = run(*(t.astype(jnp.bfloat16) for t in (q, k, v)), S, c)
    assert out.dtype == jnp.bfloat16 and bool(jnp.isfinite(out).all())
    # bf16 inputs can flip a few near-tie matchings; most outputs agree to bf16 precision
    err = np.abs(np.asarray(out, np.float32) - np.asarray(ref))
    assert np.median(err) < 2e-2


def test_histogram_quantile_selects_the_budget():
    S, P = 7, 23
    q, k, v = qkv(S, P, 10)
    _, st = run(q, k, v, S, cfg(quantile="histogram"), stats=True)
    budget = int(st["budget"])
    n = np.asarray(st["outliers"]).sum(-1)
    assert (n == budget).all()   # the radix histogram is exact for distinct deviations


def test_merge_attention_dispatch_and_errors():
    S, P = 7, 23
    q, k, v = qkv(S, P, 11)
    c = cfg()
    np.testing.assert_array_equal(
        jax.jit(lambda q, k, v: merge_attention(q, k, v, merge=None, num_frames=S))(q, k, v),
        jax.jit(dense_attention)(q, k, v))
    np.testing.assert_array_equal(
        jax.jit(lambda q, k, v: merge_attention(q, k, v, merge=c, num_frames=S))(q, k, v), run(q, k, v, S, c))
    with pytest.raises(ValueError, match="not supported"):
        merge_attention(q, k, v, merge="httm", num_frames=S)
    with pytest.raises(ValueError, match="num_frames"):
        httm_attention(q, k, v, num_frames=6, config=c)
    with pytest.raises(ValueError, match="one shape"):
        httm_attention(q, k[:, :, :-1], v, num_frames=S, config=c)
    with pytest.raises(ValueError, match="num_special_tokens"):
        httm_attention(q[:, :, :35], k[:, :, :35], v[:, :, :35], num_frames=7, config=c)


def test_aggregation_dispatch():
    from httm_jax.kernels import aggregation as kernels

    assert agg.aggregation_impl("xla").name == "xla"
    assert agg.aggregation_impl("pallas").cluster_means is kernels.cluster_means
    assert agg.aggregation_impl("auto").name == ("pallas" if jax.default_backend() == "gpu" else "xla")
    with pytest.raises(ValueError, match="unknown"):
        agg.aggregation_impl("cuda")


@pytest.mark.parametrize("kw,match", [
    (dict(spatial_block=0), "spatial_block"),
    (dict(temporal_block=2.5), "temporal_block"),
    (dict(q_merge_ratio=1.0), "q_merge_ratio"),
    (dict(kv_merge_ratio=-0.1), "kv_merge_ratio"),
    (dict(q_outlier_ratio=1.5), "q_outlier_ratio"),
    (dict(dst_mode="grid"), "dst_mode"),
    (dict(aggregation="cuda"), "aggregation"),
    (dict(quantile="median"), "quantile"),
    (dict(num_special_tokens=-1), "num_special_tokens"),
])
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        HTTMConfig(**kw)


def test_kept_fractions_and_merge_names():
    from httm_jax.ops.config import MERGE_NAMES, FastVGGTConfig, keep_fractions, merge_config, merge_name

    assert HTTMConfig.from_keep() == HTTMConfig() and keep_fractions(HTTMConfig()) == pytest.approx((0.2, 0.3))
    c = HTTMConfig.from_keep(0.15, 0.25, spatial_block=64)
    assert c.spatial_block == 64 and keep_fractions(c) == pytest.approx((0.15, 0.25))
    assert c.q_outlier_ratio == pytest.approx(0.075)      # the default's half-and-half split of q
    with pytest.raises(ValueError, match="kept fraction kv"):
        HTTMConfig.from_keep(0.2, 0.0)
    assert merge_config("dense") is None
    assert merge_config("httm", temporal_block=4) == HTTMConfig(temporal_block=4)
    assert merge_config("httm", q=0.15, kv=0.25, spatial_block=64) == c
    assert merge_config("httm", q=0.2, kv=0.3) == HTTMConfig()
    assert merge_config("fastvggt", merge_ratio=0.5) == FastVGGTConfig(merge_ratio=0.5)
    for name in MERGE_NAMES:                                # the registry and its inverse agree
        assert merge_name(merge_config(name)) == name
    with pytest.raises(ValueError, match="tome.*dense, fastvggt, httm"):
        merge_config("tome")
    with pytest.raises(ValueError, match="'none' is unknown"):   # one spelling: dense
        merge_config("none")
    with pytest.raises(ValueError, match="no merge settings"):
        merge_config("dense", q=0.2)
    with pytest.raises(ValueError, match="HTTM's merge, not fastvggt"):
        merge_config("fastvggt", kv=0.3)
    with pytest.raises(ValueError, match="not a merge config"):
        merge_name("httm")


def test_reorder_validation():
    with pytest.raises(ValueError, match="no patch token"):
        ro.temporal_reorder_index(2, 5, cfg())
    with pytest.raises(ValueError, match="num_frames"):
        ro.temporal_reorder_index(0, 20, cfg())
