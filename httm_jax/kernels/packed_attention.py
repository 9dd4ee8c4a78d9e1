"""Pallas (Triton backend) flash attention over HTTM's packed query buffer (docs/HTTM.md step 5, on GPU).

The query rows of one HTTM call differ per head (outliers have no per-head cap), so httm_jax.ops.httm packs
them into one buffer per batch element: head h's segment [specials; centroids; its outliers] padded to a
multiple of BLOCK_Q rows, each tile of BLOCK_Q rows tagged with its head (`tile_head`). This kernel runs one
program per tile, grid (B, tiles): the program loads its head from `tile_head` (a scalar load, no jnp.take)
and sweeps that head's keys/values in blocks of BLOCK_K rows with an online softmax (f32 logits,
statistics and accumulator; scale 1/sqrt(E); optional per-key bias, -inf for padded keys). Tiles past
`used_tiles` write zeros and do no attention, so the work is in proportion to the rows the heads use; the
padding is at most H * (BLOCK_Q - 1) + BLOCK_Q rows of the static buffer whatever the split over heads.

`packed_attention(q, tile_head, used_tiles, k, v, bias=None, interpret=None)` has the signature and the
semantics of `httm_jax.ops.attention.packed_attention` (the XLA path used off GPU, the reference of the
tests). interpret: None runs natively when the program targets a GPU (httm_jax.utils.backend.targets_gpu)
and in Pallas' interpreter elsewhere.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from httm_jax.utils.backend import targets_gpu

__all__ = ["BLOCK_Q", "BLOCK_K", "packed_attention"]

BLOCK_Q = 64   # query rows per program (the tile of the packed buffer on GPU)
BLOCK_K = 64   # key rows per inner step


def _kernel(heads_ref, used_ref, q_ref, k_ref, v_ref, bias_ref, o_ref, *, num_heads, key_blocks, block_k,
            scale):
    b = pl.program_id(0)
    t = pl.program_id(1)
    used = used_ref[b]

    @pl.when(t >= used)
    def _():
        o_ref[...] = jnp.zeros(o_ref.shape, o_ref.dtype)

    @pl.when(t < used)
    def _():
        bh = b * num_heads + heads_ref[b, t]
        q = q_ref[...]                                                       # [BQ, E]
        rows = q.shape[0]

        def body(j, carry):
            m, s, acc = carry
            keys = pl.ds(j * block_k, block_k)
            kt = k_ref[bh, keys, :]                                          # [BK, E]
            vt = v_ref[bh, keys, :]
            logits = jnp.dot(q, kt.T, preferred_element_type=jnp.float32) * scale
            logits = logits + bias_ref[bh, keys][None, :]
            m_new = jnp.maximum(m, jnp.max(logits, axis=1))
            m_safe = jnp.where(m_new == -jnp.inf, 0.0, m_new)
            p = jnp.exp(logits - m_safe[:, None])
            alpha = jnp.exp(jnp.where(m == -jnp.inf, -jnp.inf, m - m_safe))
            s = s * alpha + jnp.sum(p, axis=1)
            acc = acc * alpha[:, None] + jnp.dot(p.astype(vt.dtype), vt, preferred_element_type=jnp.float32)
            return m_new, s, acc

        init = (jnp.full((rows,), -jnp.inf, jnp.float32), jnp.zeros((rows,), jnp.float32),
                jnp.zeros((rows, q.shape[1]), jnp.float32))
        _, s, acc = jax.lax.fori_loop(0, key_blocks, body, init)
        o_ref[...] = (acc / jnp.maximum(s, 1e-30)[:, None]).astype(o_ref.dtype)


# (num_warps, num_stages) per query dtype: an fp32 tile at 4 warps needs more than the 255 registers a thread
# of an H100 (its fp32 dots are IEEE FMAs at precision HIGHEST) and spills; 8 warps in one stage hold it in
# ~212 (tests/aot/test_h100_compile.py compiles both for sm_90a).
_LAUNCH = {jnp.dtype(jnp.float32): (8, 1)}
_DEFAULT_LAUNCH = (4, 2)


def packed_attention(q, tile_head, used_tiles, k, v, *, bias=None, interpret=None, num_warps: int | None = None,
                     num_stages: int | None = None):
    """Flash attention of packed query tiles, each on its own head's keys.

    q [B, tiles * BLOCK_Q, E]; tile_head [B, tiles] int32; used_tiles [B] int32; k, v [B, H, Lk, E];
    bias: optional per-key bias [B, H, Lk]. num_warps / num_stages: Triton launch (None: 4 warps in 2
    stages for half precision, 8 in 1 for fp32). Returns [B, tiles * BLOCK_Q, E] in q's dtype (0 in unused
    tiles). E must be a power of two >= 16 (VGGT: 64); Lk is padded to a multiple of BLOCK_K (masked).
    """
    b, r, e = q.shape
    h, lk = k.shape[1], k.shape[2]
    tiles = tile_head.shape[1]
    if r != tiles * BLOCK_Q:
        raise ValueError(f"packed_attention (Pallas) needs q rows = tiles * BLOCK_Q = {tiles} * {BLOCK_Q}, got "
                         f"{r}: build the buffer with tile=BLOCK_Q (httm_jax.ops.httm.attention_tile on GPU)")
    if e < 16 or e & (e - 1):
        raise ValueError(f"packed_attention (Pallas) needs a power-of-two head dim >= 16, got E={e}")
    if k.shape != v.shape or k.shape[0] != b or k.shape[3] != e:
        raise ValueError(f"k, v must be [B, H, Lk, E] with B={b}, E={e}; got {k.shape}, {v.shape}")
    interpret = not targets_gpu() if interpret is None else bool(interpret)
    warps, stages = _LAUNCH.get(jnp.dtype(q.dtype), _DEFAULT_LAUNCH)
    num_warps = warps if num_warps is None else num_warps
    num_stages = stages if num_stages is None else num_stages
    key_blocks = -(-lk // BLOCK_K)
    pad = key_blocks * BLOCK_K - lk
    bias = jnp.zeros((b, h, lk), jnp.float32) if bias is None else bias.astype(jnp.float32)
    bias = jnp.pad(bias, ((0, 0), (0, 0), (0, pad)), constant_values=-jnp.inf)
    k = jnp.pad(k, ((0, 0), (0, 0), (0, pad), (0, 0))).astype(q.dtype).reshape(b * h, -1, e)
    v = jnp.pad(v, ((0, 0), (0, 0), (0, pad), (0, 0))).astype(q.dtype).reshape(b * h, -1, e)
    bias = bias.reshape(b * h, -1)
    kernel = functools.partial(_kernel, num_heads=h, key_blocks=key_blocks, block_k=BLOCK_K,
                               scale=1.0 / math.sqrt(e))
    whole = lambda *shape: pl.BlockSpec(shape, lambda i, j: (0,) * len(shape))  # noqa: E731
    return pl.pallas_call(
        kernel,
        grid=(b, tiles),
        in_specs=[whole(b, tiles), whole(b),
                  pl.BlockSpec((None, BLOCK_Q, e), lambda i, j: (i, j, 0)),
                  whole(*k.shape), whole(*v.shape), whole(*bias.shape)],
        out_specs=pl.BlockSpec((None, BLOCK_Q, e), lambda i, j: (i, j, 0)),
        out_shape=jax.ShapeDtypeStruct((b, r, e), q.dtype),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
    )(tile_head.astype(jnp.int32), used_tiles.astype(jnp.int32), q, k, v, bias)
