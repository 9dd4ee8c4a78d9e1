"""Dense attention that never materialises an L x L matrix at benchmark sizes."""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Query chunk used off GPU: logits of one chunk are [B, H, chunk, L].
DEFAULT_QUERY_CHUNK = 1024


def _sdpa(q, k, v, bias=None):
    """q [B, H, Lq, E], k/v [B, H, Lk, E], bias broadcastable to [B, H, Lq, Lk] -> [B, H, Lq, E]."""
    # jax.nn.dot_product_attention takes [B, L, H, E].
    out = jax.nn.dot_product_attention(
        q.swapaxes(1, 2), k.swapaxes(1, 2), v.swapaxes(1, 2), bias=bias,
        implementation=_implementation(q),
    )
    return out.swapaxes(1, 2)


def _implementation(q):
    if jax.default_backend() == "gpu" and q.dtype in (jnp.bfloat16, jnp.float16):
        return "cudnn"
    return None


def dense_attention(q, k, v, *, bias=None, query_chunk: int | None = DEFAULT_QUERY_CHUNK):
    """Softmax attention, scale 1/sqrt(E).

    q [B, H, Lq, E], k, v [B, H, Lk, E]; bias: optional additive logits bias [B, H, 1, Lk] (per key).
    Off GPU (or in fp32) the queries run in chunks of `query_chunk` under `lax.map`, so peak logits are
    [B, H, chunk, Lk]; on GPU in bf16/fp16 cuDNN flash attention takes the whole sequence.
    Returns [B, H, Lq, E] in q's dtype.
    """
    lq = q.shape[2]
    if _implementation(q) == "cudnn" or query_chunk is None or lq <= query_chunk:
        return _sdpa(q, k, v, bias)
    n = -(-lq // query_chunk)
    pad = n * query_chunk - lq
    qp = jnp.pad(q, ((0, 0), (0, 0), (0, pad), (0, 0)))
    qc = qp.reshape(q.shape[0], q.shape[1], n, query_chunk, q.shape[3]).transpose(2, 0, 1, 3, 4)
    out = jax.lax.map(lambda qi: _sdpa(qi, k, v, bias), qc)  # [n, B, H, chunk, E]
    out = out.transpose(1, 2, 0, 3, 4).reshape(q.shape[0], q.shape[1], n * query_chunk, -1)
    return out[:, :, :lq]
