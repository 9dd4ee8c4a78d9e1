"""The Pallas flash-attention kernel over HTTM's packed query buffer (httm_jax.kernels.packed_attention):
interpreted on CPU against the XLA packed path (httm_jax.ops.attention.packed_attention) and a per-head
numpy reference, the whole HTTM call with either path, and its lowering for an H100 at the paper's
1000-frame shape (S=1000, P=1041, H=16, E=64): padded query rows <= 5% of the used ones.
"""

import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.aot import lowering
from httm_jax.kernels import packed_attention as pk
from httm_jax.ops import HTTMConfig
from httm_jax.ops import attention as at
from httm_jax.ops import httm as ht


def _packed_case(seed, counts, e=16, lk=50):
    """A packed buffer for per-head row counts [B, H] (tile BLOCK_Q) and random keys/values/bias."""
    rng = np.random.default_rng(seed)
    counts = np.asarray(counts)
    b, h = counts.shape
    t = pk.BLOCK_Q
    tiles = ht.num_tiles(h, 0, int(counts.sum(-1).max()), t)
    q = np.zeros((b, tiles * t, e), np.float32)
    heads = np.full((b, tiles), h - 1, np.int32)
    used = np.zeros(b, np.int32)
    where = {}
    for bi in range(b):
        start = 0
        for hi in range(h):
            n = int(counts[bi, hi])
            q[bi, start:start + n] = rng.standard_normal((n, e))
            nt = -(-n // t)
            heads[bi, start // t:start // t + nt] = hi
            where[bi, hi] = (start, n)
            start += nt * t
        used[bi] = start // t
    k, v = (rng.standard_normal((b, h, lk, e)).astype(np.float32) for _ in range(2))
    bias = rng.standard_normal((b, h, lk)).astype(np.float32)
    bias[:, :, -3:] = -np.inf                                      # masked keys
    return q, heads, used, k, v, bias, where


def _reference(q, k, v, bias, where):
    out = np.zeros(q.shape, np.float64)
    for (bi, hi), (start, n) in where.items():
        s = q[bi, start:start + n].astype(np.float64) @ k[bi, hi].T / math.sqrt(q.shape[-1]) + bias[bi, hi]
        p = np.exp(s - s.max(-1, keepdims=True))
        out[bi, start:start + n] = (p / p.sum(-1, keepdims=True)) @ v[bi, hi]
    return out


@pytest.mark.parametrize("counts", [[[70, 3, 130]], [[0, 0, 200], [64, 65, 1]]])
def test_pallas_packed_attention_matches_xla_and_reference(counts):
    q, heads, used, k, v, bias, where = _packed_case(0, counts)
    args = tuple(jnp.asarray(a) for a in (q, heads, used, k, v))
    got = jax.jit(lambda *a: pk.packed_attention(*a, bias=jnp.asarray(bias), interpret=True))(*args)
    xla = jax.jit(lambda *a: at.packed_attention(*a, bias=jnp.asarray(bias)))(*args)
    ref = _reference(q, k, v, bias, where)
    for (bi, hi), (start, n) in where.items():
        np.testing.assert_allclose(np.asarray(got)[bi, start:start + n], ref[bi, start:start + n], atol=2e-5)
        np.testing.assert_allclose(np.asarray(xla)[bi, start:start + n], ref[bi, start:start + n], atol=2e-5)
    unused = np.arange(q.shape[1]) >= used[:, None] * pk.BLOCK_Q
    assert (np.asarray(got)[unused] == 0).all()


def test_httm_gpu_path_equals_cpu_path():
    """The whole call: the packed buffer laid out for the GPU tile, attended by the Pallas kernel
    (interpreted), equals the CPU layout attended by XLA; one head holds most outliers."""
    S, P, H, E = 4, 21, 3, 16
    cfg = HTTMConfig(spatial_block=4, temporal_block=2, q_merge_ratio=0.6, kv_merge_ratio=0.5,
                     q_outlier_ratio=0.2, proportional_attention=True, aggregation="xla")
    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.standard_normal((2, H, S * P, E)), jnp.float32) for _ in range(3))
    q = q * jnp.asarray([0.3, 1.0, 3.0])[None, :, None, None]

    def run(tile, impl):
        m = ht.httm_match(q, k, num_frames=S, config=cfg)
        mg = ht.httm_aggregate(q, k, v, m, num_frames=S, config=cfg, tile=tile)
        return ht.httm_attend(mg, num_frames=S, config=cfg, impl=impl)

    cpu = jax.jit(lambda: run(None, "xla"))()
    gpu = jax.jit(lambda: run(pk.BLOCK_Q, "pallas"))()
    np.testing.assert_allclose(np.asarray(gpu), np.asarray(cpu), atol=2e-6)


def test_pallas_rejects_a_wrong_tile():
    q = jnp.zeros((1, 96, 16))
    with pytest.raises(ValueError, match="BLOCK_Q"):
        pk.packed_attention(q, jnp.zeros((1, 1), jnp.int32), jnp.ones((1,), jnp.int32), jnp.zeros((1, 1, 8, 16)),
                            jnp.zeros((1, 1, 8, 16)), interpret=True)


needs_lowering = pytest.mark.skipif(
    lowering.lowering_compiles_triton() and not __import__("jax._src.lib", fromlist=["triton"]).triton
    .has_compilation_handler("cuda"), reason="this jaxlib compiles Triton while lowering: needs the CUDA plugin")


@needs_lowering
def test_httm_attention_lowers_for_h100_with_the_packed_kernel():
    """A small whole call lowered for an H100: the attention is the packed Pallas kernel (no cuDNN call),
    its query operand the packed buffer of the plan's size."""
    S, P, H, E = 4, 21, 2, 64
    cfg = HTTMConfig(spatial_block=4, temporal_block=2, q_merge_ratio=0.6, kv_merge_ratio=0.5)
    aval = jax.ShapeDtypeStruct((1, H, S * P, E), jnp.bfloat16)
    text = lowering.lower_for_gpu(lambda q, k, v: ht.httm_attention(q, k, v, num_frames=S, config=cfg),
                                  aval, aval, aval).as_text()
    plan = ht.httm_plan(S, P, H, cfg)
    rows = ht.num_tiles(H, plan.num_special + plan.num_q_clusters, plan.budget, pk.BLOCK_Q) * pk.BLOCK_Q
    assert lowering.triton_call_count(text) >= 1 and "cudnn" not in text
    assert f"tensor<1x{rows}x64xbf16>" in text


@needs_lowering
def test_packed_attention_at_1000_frames_pads_under_5_percent():
    """S=1000, P=1041, H=16, E=64, paper defaults: the lowered kernel's grid covers the packed buffer,
    whose rows exceed the used rows (every head's specials + centroids, plus the global budget, however
    it falls over the heads) by <= 5% (in fact < 0.1%)."""
    S, P, H, E = 1000, 1041, 16, 64
    plan = ht.httm_plan(S, P, H, HTTMConfig())
    shared = plan.num_special + plan.num_q_clusters
    tiles = ht.num_tiles(H, shared, plan.budget, pk.BLOCK_Q)
    used = H * shared + plan.budget
    lk = plan.num_special + plan.num_k_clusters
    avals = (jax.ShapeDtypeStruct((1, tiles * pk.BLOCK_Q, E), jnp.bfloat16),
             jax.ShapeDtypeStruct((1, tiles), jnp.int32), jax.ShapeDtypeStruct((1,), jnp.int32),
             jax.ShapeDtypeStruct((1, H, lk, E), jnp.bfloat16), jax.ShapeDtypeStruct((1, H, lk, E), jnp.bfloat16))
    text = lowering.lower_for_gpu(lambda *a: pk.packed_attention(*a), *avals).as_text()
    grids = [tuple(int(g) for g in m) for m in
             re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+) : i32, grid_z = (\d+) : i32", text)]
    assert grids == [(1, tiles, 1)], grids
    assert (tiles * pk.BLOCK_Q - used) <= 0.05 * used
    assert (tiles * pk.BLOCK_Q - used) <= H * (pk.BLOCK_Q - 1) + pk.BLOCK_Q
