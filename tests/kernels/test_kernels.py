"""Pallas aggregation kernels (interpret mode on CPU) against a float64 numpy reference.

Tolerances: fp32 inputs are summed in fp32 (the kernel's bf16x3 split is exact per product, so only the
summation order differs from the reference): 1e-5 absolute on O(1) data. bf16 inputs are exact in fp32,
so the same tolerance holds against the reference computed on the bf16 values.
"""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from httm_jax.kernels import aggregation as agg

ATOL = 1e-5


def reference(x, assign, member, num_clusters):
    """float64 numpy: means [G, K, E], counts [G, K], dev [G, N] over `member` slots."""
    x = np.asarray(x, np.float64)
    g, n, e = x.shape
    means = np.zeros((g, num_clusters, e))
    counts = np.zeros((g, num_clusters))
    gi = np.repeat(np.arange(g), n).reshape(g, n)
    np.add.at(means, (gi[member], assign[member]), x[member])
    np.add.at(counts, (gi[member], assign[member]), 1.0)
    means = means / np.maximum(counts, 1.0)[..., None]
    own = means[gi, assign]
    dev = np.linalg.norm(x - own, axis=-1)
    dev = np.where(member & (counts[gi, assign] > 1), dev, 0.0)
    return means, counts, dev


def make_case(seed, g, n, e, k, *, n_real=None, dtype=np.float32):
    """Random blocks: x [G, N, E], assign [G, N] in [0, K), valid [G, N] (a ragged tail when n_real)."""
    rng = np.random.RandomState(seed)
    x = rng.randn(g, n, e).astype(np.float32)
    if dtype is not np.float32:
        x = np.asarray(jnp.asarray(x, dtype).astype(jnp.float32))  # the exact values the kernel sees
    assign = rng.randint(0, k, (g, n)).astype(np.int32)
    if n_real is None:
        valid = rng.rand(g, n) > 0.15
    else:
        valid = np.arange(n)[None, :] < np.asarray(n_real)[:, None]
    return x, assign, valid


def _pass1(x, assign, valid, k, **kw):
    """Pass 1 as the ops run it: cluster means and counts, then the deviations."""
    means, counts = agg.cluster_means(x, assign, valid, k, interpret=True, **kw)
    return means, counts, agg.deviations(x, assign, valid, means, counts, interpret=True)


def _run_pass1(x, assign, valid, k, dtype=jnp.float32, **kw):
    out = _pass1(jnp.asarray(x, dtype), jnp.asarray(assign), jnp.asarray(valid), k, **kw)
    return [np.asarray(o) for o in out]


@pytest.mark.parametrize(
    "g,n,e,k",
    [
        (3, 200, 64, 37),    # ragged: N and K not multiples of the tiles
        (2, 64, 64, 64),     # exactly one tile each way
        (2, 384, 64, 130),   # non-power-of-two N, several token and cluster tiles
        (2, 48, 24, 5),      # E not a power of two (padded to 32), N < one tile
    ],
)
def test_pass1_matches_reference(g, n, e, k):
    x, assign, valid = make_case(g * n + k, g, n, e, k)
    means, counts, dev = _run_pass1(x, assign, valid, k)
    r_means, r_counts, r_dev = reference(x, assign, valid, k)
    assert means.shape == (g, k, e) and counts.shape == (g, k) and dev.shape == (g, n)
    assert means.dtype == np.float32 and counts.dtype == np.float32 and dev.dtype == np.float32
    np.testing.assert_array_equal(counts, r_counts)
    np.testing.assert_allclose(means, r_means, atol=ATOL, rtol=0)
    np.testing.assert_allclose(dev, r_dev, atol=ATOL, rtol=1e-5)


def test_paper_block_size_3840():
    # n_b = 128 * 30: tiled by 64-token tiles (60 of them), K = 0.1 * n_b + 128 anchors.
    x, assign, valid = make_case(1, 1, 3840, 64, 512, n_real=[3700], dtype=jnp.bfloat16)
    means, counts, dev = _run_pass1(x, assign, valid, 512, dtype=jnp.bfloat16)
    r_means, r_counts, r_dev = reference(x, assign, valid, 512)
    np.testing.assert_array_equal(counts, r_counts)
    np.testing.assert_allclose(means, r_means, atol=ATOL, rtol=0)
    np.testing.assert_allclose(dev, r_dev, atol=ATOL, rtol=1e-5)
    assert np.all(dev[0, 3700:] == 0)


def test_ragged_blocks_padding_never_contributes():
    # Padded slots carry huge values: any leak into a mean or a deviation would show.
    g, n, e, k = 4, 160, 64, 20
    x, assign, valid = make_case(7, g, n, e, k, n_real=[160, 100, 37, 1])
    x = np.where(valid[..., None], x, 1e6).astype(np.float32)
    means, counts, dev = _run_pass1(x, assign, valid, k)
    r_means, r_counts, r_dev = reference(x, assign, valid, k)
    np.testing.assert_array_equal(counts, r_counts)
    np.testing.assert_allclose(means, r_means, atol=ATOL, rtol=0)
    np.testing.assert_allclose(dev, r_dev, atol=ATOL, rtol=1e-5)
    assert np.all(dev[~valid] == 0)
    assert np.abs(means).max() < 10


@pytest.mark.parametrize("f32_dot", ["bf16x3", "ieee"])
def test_fp32_dot_modes_agree(f32_dot):
    # Values spanning 8 decades: the bf16x3 split must keep all 24 bits of every fp32 value.
    g, n, e, k = 2, 128, 32, 9
    x, assign, valid = make_case(3, g, n, e, k)
    x = (x * 10.0 ** np.random.RandomState(4).uniform(-4, 4, (g, n, 1))).astype(np.float32)
    means, counts, _ = _run_pass1(x, assign, valid, k, f32_dot=f32_dot)
    r_means, r_counts, _ = reference(x, assign, valid, k)
    np.testing.assert_array_equal(counts, r_counts)
    np.testing.assert_allclose(means, r_means, rtol=1e-5, atol=1e-6 * np.abs(r_means).max())


def test_bf16_inputs_accumulate_in_fp32():
    # 600 members of one cluster: a bf16 accumulator would lose bits; fp32 accumulation of the exact
    # bf16 values matches the float64 reference to fp32 rounding.
    g, n, e, k = 2, 640, 64, 3
    x, assign, valid = make_case(5, g, n, e, k, dtype=jnp.bfloat16)
    assign[:, :600] = 0
    x = np.asarray(jnp.asarray(x + 3.0, jnp.bfloat16).astype(jnp.float32))
    means, counts, dev = _run_pass1(x, assign, valid, k, dtype=jnp.bfloat16)
    r_means, r_counts, r_dev = reference(x, assign, valid, k)
    np.testing.assert_array_equal(counts, r_counts)
    np.testing.assert_allclose(means, r_means, atol=ATOL, rtol=0)
    np.testing.assert_allclose(dev, r_dev, atol=1e-4, rtol=1e-5)


def test_singletons_and_empty_clusters():
    g, n, e, k = 1, 64, 16, 40
    rng = np.random.RandomState(0)
    x = rng.randn(g, n, e).astype(np.float32)
    assign = np.zeros((g, n), np.int32)
    assign[0, :8] = np.arange(8) + 1       # clusters 1..8: singletons
    assign[0, 8:] = 20                     # cluster 20: 56 members; all other clusters empty
    valid = np.ones((g, n), bool)
    means, counts, dev = _run_pass1(x, assign, valid, k)
    assert np.all(dev[0, :8] == 0)                           # alone in their cluster
    assert np.all(dev[0, 8:] > 0)
    np.testing.assert_array_equal(means[0, 1:9], x[0, :8])    # a singleton's mean is itself, exactly
    empty = np.setdiff1d(np.arange(k), np.r_[1:9, 20])
    assert np.all(counts[0, empty] == 0) and np.all(means[0, empty] == 0)


def test_pass2_outliers_no_outlier_head_and_all_outlier_head():
    # G = heads * blocks = 3 * 2; head 0 has no outliers, head 1 all of them, head 2 a random subset
    # that empties whole clusters.
    heads, blocks, n, e, k = 3, 2, 96, 64, 12
    g = heads * blocks
    x, assign, valid = make_case(11, g, n, e, k, n_real=[96, 80] * heads)
    outlier = np.zeros((g, n), bool)
    outlier[2:4] = True                                           # head 1: everything
    rng = np.random.RandomState(2)
    outlier[4:6] = rng.rand(2, n) < 0.3
    outlier[4:6] |= np.isin(assign[4:6], [0, 5, 7])               # clusters emptied by the outliers
    means, counts = agg.centroids_without_outliers(jnp.asarray(x), jnp.asarray(assign), jnp.asarray(valid),
                                                   jnp.asarray(outlier), k, interpret=True)
    means, counts = np.asarray(means), np.asarray(counts)
    r_means, r_counts, _ = reference(x, assign, valid & ~outlier, k)
    np.testing.assert_array_equal(counts, r_counts)
    np.testing.assert_allclose(means, r_means, atol=ATOL, rtol=0)
    # head 0 == pass 1 (no outlier); head 1 all empty; head 2's emptied clusters have mean 0, count 0.
    p1_means, p1_counts, _ = _run_pass1(x, assign, valid, k)
    np.testing.assert_array_equal(means[0:2], p1_means[0:2])
    np.testing.assert_array_equal(counts[0:2], p1_counts[0:2])
    assert np.all(counts[2:4] == 0) and np.all(means[2:4] == 0)
    assert np.all(counts[4:6][:, [0, 5, 7]] == 0) and np.all(means[4:6][:, [0, 5, 7]] == 0)


def test_deterministic_and_jittable():
    g, n, e, k = 2, 100, 64, 11
    x, assign, valid = make_case(13, g, n, e, k)
    f = jax.jit(lambda x, a, v: _pass1(x, a, v, k))
    args = (jnp.asarray(x), jnp.asarray(assign), jnp.asarray(valid))
    first = [np.asarray(o) for o in f(*args)]
    second = [np.asarray(o) for o in f(*args)]
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)


def test_bad_inputs_raise_clear_errors():
    x = jnp.zeros((2, 8, 16))
    a = jnp.zeros((2, 8), jnp.int32)
    v = jnp.ones((2, 8), bool)
    with pytest.raises(ValueError, match="x must be"):
        agg.cluster_means(x[0], a, v, 4)
    with pytest.raises(ValueError, match="assign must be"):
        agg.deviations(x, a[:, :4], v, jnp.zeros((2, 4, 16)), jnp.zeros((2, 4)))
    with pytest.raises(ValueError, match="num_clusters"):
        agg.cluster_means(x, a, v, 0)
    with pytest.raises(ValueError, match="block_k"):
        agg.cluster_means(x, a, v, 4, block_k=48)
    with pytest.raises(ValueError, match="f32_dot"):
        agg.cluster_means(x, a, v, 4, f32_dot="tf32")
    with pytest.raises(ValueError, match="outlier must be"):
        agg.centroids_without_outliers(x, a, v, v[:, :3], 4)


def test_interpret_defaults_to_true_off_gpu():
    assert jax.default_backend() == "cpu"
    assert agg.default_interpret() is True


# ----------------------------------------------------------------------------------------------------
# Against the XLA path (httm_jax.ops.aggregate), the reference the kernels must agree with.

from httm_jax.ops import aggregate as xla_agg  # noqa: E402


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
@pytest.mark.parametrize("g,n,e,k", [(4, 200, 64, 37), (2, 384, 64, 130), (3, 90, 64, 64)])
def test_kernels_match_xla_path(dtype, g, n, e, k):
    x, assign, valid = make_case(g + n + k, g, n, e, k, n_real=np.r_[n, n - 13, n // 3, n][:g], dtype=dtype)
    xs, a, v = jnp.asarray(x, dtype), jnp.asarray(assign), jnp.asarray(valid)
    rng = np.random.RandomState(1)
    outlier = jnp.asarray(rng.rand(g, n) < 0.2)
    r_means, r_counts = xla_agg.cluster_means(xs, a, v, k)
    r_dev = xla_agg.deviations(xs, a, v, r_means, r_counts)
    r2_means, r2_counts = xla_agg.centroids_without_outliers(xs, a, v, outlier, k)
    means, counts, dev = _pass1(xs, a, v, k)
    m2, c2 = agg.centroids_without_outliers(xs, a, v, outlier, k, interpret=True)
    np.testing.assert_array_equal(np.asarray(counts), np.asarray(r_counts))
    np.testing.assert_array_equal(np.asarray(c2), np.asarray(r2_counts))
    np.testing.assert_allclose(np.asarray(means), np.asarray(r_means), atol=ATOL, rtol=0)
    np.testing.assert_allclose(np.asarray(m2), np.asarray(r2_means), atol=ATOL, rtol=0)
    np.testing.assert_allclose(np.asarray(dev), np.asarray(r_dev), atol=ATOL, rtol=1e-5)
    # the kernel's deviation entry on the XLA means equals the XLA deviations
    dev_x = agg.deviations(xs, a, v, r_means, r_counts, interpret=True)
    np.testing.assert_allclose(np.asarray(dev_x), np.asarray(r_dev), atol=1e-6, rtol=1e-6)


def test_dispatch_selects_the_kernels():
    impl = xla_agg.aggregation_impl("pallas")
    assert impl.name == "pallas" and impl.cluster_means is agg.cluster_means
    assert xla_agg.aggregation_impl("auto").name == "xla"  # CPU backend


def test_httm_attention_pallas_equals_xla():
    # The whole global-attention path (matching, aggregation, outlier selection, attention, unmerge) with
    # the kernels in interpret mode: same outliers, outputs equal to fp32 rounding.
    from httm_jax.ops import HTTMConfig
    from httm_jax.ops.httm import httm_attention

    rng = np.random.RandomState(0)
    b, h, s, p, e = 1, 2, 4, 5 + 40, 64
    q, k, v = (jnp.asarray(rng.randn(b, h, s * p, e), jnp.float32) for _ in range(3))
    outs = {}
    for name in ("xla", "pallas"):
        cfg = HTTMConfig(spatial_block=16, temporal_block=3, aggregation=name)
        f = jax.jit(lambda q, k, v, cfg=cfg: httm_attention(q, k, v, num_frames=s, config=cfg,
                                                             return_stats=True))
        outs[name] = f(q, k, v)
    (o_x, st_x), (o_p, st_p) = outs["xla"], outs["pallas"]
    np.testing.assert_array_equal(np.asarray(st_p["outliers"]), np.asarray(st_x["outliers"]))
    assert int(np.asarray(st_x["outliers"]).sum()) > 0
    np.testing.assert_allclose(np.asarray(o_p), np.asarray(o_x), atol=1e-5, rtol=0)
