"""Softmax attention that never materialises an L x L matrix at benchmark sizes.

- `dense_attention` [B, H, L, E]: cuDNN flash attention on GPU in bf16/fp16; elsewhere one (batch, head)
  at a time in query chunks whose f32 logits stay under 16 MiB, ~2 MiB on CPU (cache-sized tiles; f32
  logits and softmax, any dtype).
- `ragged_attention`: the per-head query sets of HTTM have different lengths (centroids + a head's share
  of the outliers); every head runs only the query chunks it uses, so padded capacity rows cost nothing.
  Kept for `dense_attention`'s per-head steps.
- `packed_attention`: HTTM's packed query buffer (every head's rows padded to a tile, each tile tagged with
  its head); only the tiles in use run. The XLA path of httm_jax.ops.httm off GPU (on GPU the Pallas
  kernel httm_jax.kernels.packed_attention does the same work).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from httm_jax.utils.backend import step_read, targets_gpu

# Kept for callers that pass an explicit chunk; `dense_attention` sizes chunks itself by default.
DEFAULT_QUERY_CHUNK = 1024
# Logits tile of one ragged step (one head): small chunks waste few rows at a head's end.
RAGGED_LOGITS_BYTES = 16 * 2**20
# Below this many bytes of logits (all heads) dense_attention runs in one batched step.
SMALL_LOGITS_BYTES = 4 * 2**20
# Off GPU, dense_attention's per-head steps keep their logits tile near this size, with at least
# CPU_MIN_QUERY_ROWS rows (or the 16 MiB chunk, if that has fewer): a tile that stays in a core's L2 cache
# runs the logits -> softmax -> PV passes faster than a 16 MiB one on XLA CPU (VGGT's 1041-token frame and
# 2082-token global attention); longer sequences keep the 16 MiB chunk rows, split evenly.
CPU_LOGITS_BYTES = 2 * 2**20
CPU_MIN_QUERY_ROWS = 256


def _implementation(q):
    if targets_gpu() and q.dtype in (jnp.bfloat16, jnp.float16):
        return "cudnn"
    return None


def _fold_scale(q):
    """(q for the QK product, scale left for the logits): 1/sqrt(E) folded into the queries (a [..., Lq, E]
    pass instead of a [..., Lq, Lk] one) where that is exact, i.e. q is float32 or the scale is a power of two
    (E = 4^n, e.g. VGGT's 64); otherwise the logits are scaled, so half-precision queries are not rounded
    twice."""
    scale = 1.0 / math.sqrt(q.shape[-1])
    if q.dtype == jnp.float32 or math.frexp(scale)[0] == 0.5:
        return q * jnp.asarray(scale, q.dtype), 1.0
    return q, scale


def attend_partial(q, k, v, bias=None):
    """Softmax attention of q on one block of keys, left unnormalised so that blocks combine (`combine_partial`,
    the online softmax): (acc [..., Lq, E], m [..., Lq, 1], l [..., Lq, 1]), all f32, with acc / l the attention
    on this block alone, m the row max of the logits (0 where a row has no finite logit: every key masked)
    and l the row sum of exp(logits - m). Scale 1/sqrt(E); q [..., Lq, E], k/v [..., Lk, E], bias
    broadcastable to [..., Lq, Lk]."""
    qf, logit_scale = _fold_scale(q)
    s = jnp.einsum("...qe,...ke->...qk", qf, k, preferred_element_type=jnp.float32)
    if logit_scale != 1.0:
        s = s * logit_scale
    if bias is not None:
        s = s + bias.astype(jnp.float32)
    m = jnp.max(s, axis=-1, keepdims=True)
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    p = jnp.exp(s - m)
    denom = jnp.sum(p, axis=-1, keepdims=True)
    pv = p if v.dtype == jnp.float32 else p.astype(v.dtype)
    return jnp.einsum("...qk,...ke->...qe", pv, v, preferred_element_type=jnp.float32), m, denom


def combine_partial(a, b):
    """The partial (acc, m, l) of two key blocks together from each one's (`attend_partial`): both rescaled
    to the larger row max."""
    (acc_a, m_a, l_a), (acc_b, m_b, l_b) = a, b
    m = jnp.maximum(m_a, m_b)
    sa, sb = jnp.exp(m_a - m), jnp.exp(m_b - m)
    return acc_a * sa + acc_b * sb, m, l_a * sa + l_b * sb


def finish_partial(partial, dtype):
    """The attention output acc / l of a partial (`attend_partial`, `combine_partial`) in `dtype`."""
    acc, _, denom = partial
    return (acc / jnp.maximum(denom, 1e-30)).astype(dtype)


def attend(q, k, v, bias=None):
    """Plain softmax attention, scale 1/sqrt(E), f32 logits/softmax/accumulation.

    q [..., Lq, E], k/v [..., Lk, E], bias broadcastable to [..., Lq, Lk] -> [..., Lq, E] in q's dtype.
    Passes over the [Lq, Lk] logits: the QK product, the row max, exp (+ the row sum), the PV product; the
    scale rides on q and a bias is added only when one is given (XLA CPU runs each as its own pass).
    """
    return finish_partial(attend_partial(q, k, v, bias), q.dtype)


def _cudnn(q, k, v, bias):
    """cuDNN flash attention of q [B, H, Lq, E] on k, v [B, H, Lk, E] (bf16/fp16), scale 1/sqrt(E).

    cuDNN takes a bias only of the full [B, H, Lq, Lk] shape; a per-key bias [B, H, 1, Lk] (HTTM's
    log cluster sizes) instead rides in two extra feature columns: q gets ones, k gets the bias times
    sqrt(E) split into a bf16 head and its remainder (so the sum is exact to ~2^-16 relative), and the
    head dim is zero-padded to a multiple of 8 (v too: cuDNN wants equal q/v head dims)."""
    e = q.shape[-1]
    scale = 1.0 / math.sqrt(e)
    if bias is not None and bias.shape[-2] == 1 and q.shape[2] > 1:
        b_, h_, lq, _ = q.shape
        lk = k.shape[2]
        key_bias = jnp.broadcast_to(bias, (b_, h_, 1, lk))[:, :, 0].astype(jnp.float32) / scale
        hi = key_bias.astype(k.dtype)
        lo = jnp.where(jnp.isfinite(key_bias), key_bias - hi.astype(jnp.float32), 0.0).astype(k.dtype)
        pad = -(-(e + 2) // 8) * 8 - e - 2
        zeros = lambda x: jnp.zeros((*x.shape[:3], pad), x.dtype)  # noqa: E731
        q = jnp.concatenate([q, jnp.ones((b_, h_, lq, 2), q.dtype), zeros(q)], axis=-1)
        k = jnp.concatenate([k, hi[..., None], lo[..., None], zeros(k)], axis=-1)
        v = jnp.pad(v, ((0, 0), (0, 0), (0, 0), (0, 2 + pad)))
        bias = None
    out = jax.nn.dot_product_attention(
        q.swapaxes(1, 2), k.swapaxes(1, 2), v.swapaxes(1, 2), bias=bias, scale=scale, implementation="cudnn")
    return out.swapaxes(1, 2)[..., :e]


def auto_chunk(rows_per_step_factor: int, lk: int, max_logits_bytes: int) -> int:
    """Largest power-of-two query chunk (8..4096) with factor * chunk * lk * 4 bytes <= the budget."""
    c = max(1, max_logits_bytes // max(1, 4 * rows_per_step_factor * lk))
    c = 1 << (int(c).bit_length() - 1)
    return int(min(4096, max(8, c)))


def balanced_chunk(lq: int, lk: int, max_logits_bytes: int, min_rows: int = 8) -> int:
    """Query rows per step: `rows` = the budget's rows (chunk * lk * 4 bytes <= max_logits_bytes, at least
    min_rows). Where a chunk within 1.5x of `rows` either way divides lq exactly (VGGT: 347 rows for its 1041 /
    2082-token frame / global attention, 90 for 60 frames' global attention), the largest such one: no padded
    copy of q at all; otherwise the fewest steps of <= rows rows with lq split evenly over them (padding < one
    row per step, not up to a whole chunk)."""
    rows = max(min_rows, max_logits_bytes // max(1, 4 * lk))
    n = -(-lq // rows)
    if n > 1:
        for c in range(min(lq, int(1.5 * rows)), max(1, -(-rows * 2 // 3)) - 1, -1):
            if lq % c == 0:
                return c
    return -(-lq // n)


def dense_attention(q, k, v, *, bias=None, query_chunk: int | None = None):
    """Softmax attention, scale 1/sqrt(E).

    q [B, H, Lq, E], k, v [B, H, Lk, E]; bias: optional additive logits bias broadcastable to
    [B, H, 1, Lk] (per key). On GPU in bf16/fp16: cuDNN flash attention on the whole sequence. Otherwise,
    by default, small problems (logits of all heads <= 4 MiB) run in one step and larger ones one
    (batch, head) at a time in query chunks (`ragged_attention`) of ~2 MiB of logits on CPU (cache-sized,
    `balanced_chunk`) and <= 16 MiB elsewhere; with an explicit
    `query_chunk` the queries of all heads run in chunks of that many rows under `lax.map`.
    Returns [B, H, Lq, E] in q's dtype.
    """
    if q.ndim != 4 or k.shape[:2] != q.shape[:2] or k.shape != v.shape or k.shape[-1] != q.shape[-1]:
        raise ValueError(f"dense_attention needs q [B, H, Lq, E] and k, v [B, H, Lk, E]; got "
                         f"{q.shape}, {k.shape}, {v.shape}")
    if bias is not None:
        bias = jnp.asarray(bias)
        if bias.ndim == 3:
            bias = bias[:, :, None, :]
    if _implementation(q) == "cudnn":
        return _cudnn(q, k, v, bias)
    b, h, lq, e = q.shape
    lk = k.shape[2]
    if query_chunk is None:
        if b * h * lq * lk * 4 <= SMALL_LOGITS_BYTES:
            return attend(q, k, v, bias)
        # one (batch, head) at a time: XLA CPU runs 2-D matmuls much faster than batched ones
        if targets_gpu():
            return _per_head(q, k, v, bias, auto_chunk(1, lk, RAGGED_LOGITS_BYTES))
        min_rows = min(CPU_MIN_QUERY_ROWS, auto_chunk(1, lk, RAGGED_LOGITS_BYTES))
        return _per_head(q, k, v, bias, balanced_chunk(lq, lk, CPU_LOGITS_BYTES, min_rows))
    if lq <= query_chunk:
        return attend(q, k, v, bias)
    n = -(-lq // query_chunk)
    pad = n * query_chunk - lq
    qp = jnp.pad(q, ((0, 0), (0, 0), (0, pad), (0, 0)))
    qc = qp.reshape(b, h, n, query_chunk, e).transpose(2, 0, 1, 3, 4)
    out = jax.lax.map(lambda qi: attend(qi, k, v, bias), qc)                 # [n, B, H, chunk, E]
    out = out.transpose(1, 2, 0, 3, 4).reshape(b, h, n * query_chunk, e)
    return out[:, :, :lq]


def _per_head(q, k, v, bias, chunk):
    """dense attention with steps of `chunk` query rows of a single (batch, head): q [B, H, Lq, E].

    `lax.map` over the B*H heads, each a `lax.map` over its query chunks (the outputs are stacked, so no
    output buffer is zeroed and, where chunk divides Lq, no padded copy of q is made). Each head's q, k, v
    are read in its step (`head_reader`: no half-precision copy of the whole q, k, v on CPU)."""
    b, h, lq, e = q.shape
    lk = k.shape[2]
    n = -(-lq // chunk)
    if n * chunk != lq:
        q = jnp.pad(q, ((0, 0), (0, 0), (0, n * chunk - lq), (0, 0)))
    if bias is not None:
        bias = jnp.broadcast_to(bias, (b, h, 1, lk)).reshape(b * h, 1, lk)
    read = head_reader(b * h)

    def per_head(i):
        qh, kh, vh = read(q, i), read(k, i), read(v, i)
        bh = None if bias is None else bias[i]
        return jax.lax.map(lambda qi: attend(qi, kh, vh, bh), qh.reshape(n, chunk, e))

    out = jax.lax.map(per_head, jnp.arange(b * h, dtype=jnp.int32))
    return out.reshape(b, h, n * chunk, e)[:, :, :lq]


def empty_partial(rows_shape: tuple, e: int):
    """The partial of no keys for queries of shape rows_shape + (E,): (acc 0 [..., E], m -inf [..., 1], l 0
    [..., 1]), all f32. `combine_partial` with it returns the other partial exactly; it finishes to 0."""
    return (jnp.zeros((*rows_shape, e), jnp.float32), jnp.full((*rows_shape, 1), -jnp.inf, jnp.float32),
            jnp.zeros((*rows_shape, 1), jnp.float32))


def _accumulate(part, steps, rows):
    """The running partial `part` (acc [..., R, E], m, l [..., R, 1], f32) with one key block attended into
    it, `steps` query tiles one after the other (a `fori_loop`; `steps` may be traced), each tile's rows
    combined in place (`combine_partial` on a slice of the loop carry, written back with
    `dynamic_update_slice`: no second accumulator).

    rows(t) -> (start, q [T, E], k, v [Lk, E], bias [1, Lk] or None, keep [T, 1] bool or None): tile t's
    query rows, at index `start` of part's leading axes (one entry per axis but the last), with its head's
    keys; rows where keep is true are left as they are (already combined by an overlapping tile)."""

    def step(t, part):
        start, qi, kh, vh, bh, keep = rows(t)
        new = attend_partial(qi, kh, vh, bh)
        new = tuple(n.reshape((1,) * (p.ndim - n.ndim) + n.shape) for p, n in zip(part, new))
        at = (*start, 0)
        old = tuple(jax.lax.dynamic_slice(p, at, n.shape) for p, n in zip(part, new))
        upd = combine_partial(old, new)
        if keep is not None:
            upd = tuple(jnp.where(keep, o, u) for o, u in zip(old, upd))
        return tuple(jax.lax.dynamic_update_slice(p, u, at) for p, u in zip(part, upd))

    return jax.lax.fori_loop(0, steps, step, tuple(part))


def dense_partial(q, k, v, *, bias=None, into=None):
    """`attend_partial` of q [B, H, Lq, E] on one key block k, v [B, H, Lk, E] (bias: per key, broadcastable
    to [B, H, 1, Lk]) combined into `into`, the partial of the earlier blocks ((acc [B, H, Lq, E], m, l
    [B, H, Lq, 1]) f32; None: no earlier block, `empty_partial`), at dense attention's memory: small problems
    in one step, larger ones one (batch, head) at a time in query chunks of <= 16 MiB of f32 logits, each
    chunk's rows of the partial updated in place (`_accumulate`). The last chunk of a head ends at Lq (it
    overlaps the one before where the chunk does not divide Lq) and leaves the overlapped rows alone, so q is
    never padded. Returns the combined partial."""
    if bias is not None:
        bias = jnp.asarray(bias)
        if bias.ndim == 3:
            bias = bias[:, :, None, :]
    b, h, lq, e = q.shape
    lk = k.shape[2]
    if into is None:
        into = empty_partial((b, h, lq), e)
    if b * h * lq * lk * 4 <= SMALL_LOGITS_BYTES:
        return combine_partial(into, attend_partial(q, k, v, bias))
    chunk = min(lq, auto_chunk(1, lk, RAGGED_LOGITS_BYTES))
    n = -(-lq // chunk)
    if bias is not None:
        bias = jnp.broadcast_to(bias, (b, h, 1, lk)).reshape(b * h, 1, lk)
    read = head_reader(b * h)

    def rows(t):
        i, j = t // n, t % n
        start = jnp.minimum(j * chunk, lq - chunk)
        qi = jax.lax.dynamic_slice_in_dim(read(q, i), start, chunk, axis=0)
        keep = (start + jnp.arange(chunk) < j * chunk)[:, None] if lq % chunk else None
        return (i, start), qi, read(k, i), read(v, i), None if bias is None else bias[i], keep

    flat = tuple(t.reshape(b * h, lq, t.shape[-1]) for t in into)
    return tuple(t.reshape(b, h, lq, t.shape[-1]) for t in _accumulate(flat, b * h * n, rows))


def head_reader(steps: int):
    """read(x, i) -> head i of x [B, H, L, E] (i indexes the B*H heads, batch-major) as [L, E], read in step
    i of a `steps`-step loop over the heads (`backend.step_read`: on CPU a half-precision slice of a loop-
    invariant operand is otherwise preceded by a hoisted f32 copy of the whole of it)."""

    def read(x, i):
        flat = x.reshape(-1, *x.shape[2:])
        return step_read(lambda: jax.lax.dynamic_index_in_dim(flat, i, keepdims=False), i, steps,
                         flat.shape[1:], flat.dtype)

    return read


def ragged_attention(q, counts, k, v, *, bias=None, chunk: int | None = None,
                     max_logits_bytes: int = RAGGED_LOGITS_BYTES):
    """Attention of per-head query sets of different lengths.

    q [B, H, R, E]: head h of batch b uses its first counts[b, h] rows (int32 [B, H]); k, v [B, H, Lk, E];
    bias: optional per-key bias [B, H, Lk]. The (batch, head) pairs run one after the other under `lax.map`
    and each runs only ceil(counts / chunk) chunks of `chunk` query rows (a `fori_loop` with a traced trip
    count), so padded rows cost nothing. Returns [B, H, R, E]; rows >= counts hold unspecified values.
    """
    b, h, r, e = q.shape
    lk = k.shape[2]
    if chunk is None:
        chunk = auto_chunk(1, lk, max_logits_bytes)
    chunk = int(max(1, min(chunk, r)))
    rp = -(-r // chunk) * chunk
    if rp != r:
        q = jnp.pad(q, ((0, 0), (0, 0), (0, rp - r), (0, 0)))
    counts = jnp.minimum(counts.astype(jnp.int32), r)
    nch = ((counts + chunk - 1) // chunk).reshape(-1)
    bias = None if bias is None else bias.reshape(b * h, lk)
    read = head_reader(b * h)

    def per_head(i):
        qh, kh, vh = read(q, i), read(k, i), read(v, i)
        bh, n = (None if bias is None else bias[i]), nch[i]

        def step(i, out):
            qi = jax.lax.dynamic_slice_in_dim(qh, i * chunk, chunk, axis=0)
            o = attend(qi, kh, vh, None if bh is None else bh[None, :])
            return jax.lax.dynamic_update_slice_in_dim(out, o, i * chunk, axis=0)

        return jax.lax.fori_loop(0, n, step, jnp.zeros((rp, e), q.dtype))

    out = jax.lax.map(per_head, jnp.arange(b * h, dtype=jnp.int32))
    return out.reshape(b, h, rp, e)[:, :, :r]


def packed_attention(q, tile_head, used_tiles, k, v, *, bias=None):
    """Attention of packed query tiles, each against the keys of its own head (HTTM's query buffer).

    q [B, R, E] with R = tiles * T; tile_head [B, tiles] int32: the head of every tile; used_tiles [B]
    int32: tiles in use (the rest are padding); k, v [B, H, Lk, E]; bias: optional per-key bias
    [B, H, Lk]. Each batch element runs its used tiles one after the other (a `fori_loop` with a traced
    trip count), so the work is the used tiles only. Returns [B, R, E] in q's dtype (rows of unused
    tiles are 0).
    """
    b, r, e = q.shape
    tiles = tile_head.shape[1]
    if tile_head.shape[0] != b or r % tiles or k.shape != v.shape or k.shape[0] != b or k.shape[3] != e:
        raise ValueError(f"packed_attention needs q [B, tiles * T, E], tile_head [B, tiles], k, v [B, H, Lk, E];"
                         f" got {q.shape}, {tile_head.shape}, {k.shape}, {v.shape}")
    tile = r // tiles

    def per_batch(args):
        qb, heads, n, kb, vb, bb = args

        def step(t, out):
            head = heads[t]
            qi = jax.lax.dynamic_slice_in_dim(qb, t * tile, tile, axis=0)
            o = attend(qi, kb[head], vb[head], None if bb is None else bb[head][None, :])
            return jax.lax.dynamic_update_slice_in_dim(out, o, t * tile, axis=0)

        return jax.lax.fori_loop(0, n, step, jnp.zeros((r, e), q.dtype))

    return jax.lax.map(per_batch, (q, tile_head, used_tiles, k, v, bias))


def packed_partial(q, tile_head, used_tiles, k, v, *, bias=None, into=None):
    """`packed_attention` on one key block with its softmax left open (`attend_partial`), combined into `into`,
    the partial of the earlier blocks, tile by tile in place (`_accumulate`): q [B, R, E] packed tiles,
    tile_head [B, tiles], used_tiles [B], k, v [B, H, Lk, E], bias [B, H, Lk] or None, into (acc [B, R, E],
    m, l [B, R, 1]) f32 or None (no earlier block: `empty_partial`) -> the combined partial. Only the used
    tiles run; rows of unused tiles keep `into`'s (the empty partial finishes to 0)."""
    b, r, e = q.shape
    tiles = tile_head.shape[1]
    if tile_head.shape[0] != b or r % tiles or k.shape != v.shape or k.shape[0] != b or k.shape[3] != e:
        raise ValueError(f"packed_partial needs q [B, tiles * T, E], tile_head [B, tiles], k, v [B, H, Lk, E];"
                         f" got {q.shape}, {tile_head.shape}, {k.shape}, {v.shape}")
    tile = r // tiles
    part = empty_partial((b, r), e) if into is None else into

    def per_batch(i, part):
        def rows(t):
            head = tile_head[i, t]
            qi = jax.lax.dynamic_slice(q, (i, t * tile, 0), (1, tile, e))[0]
            bh = None if bias is None else bias[i, head][None, :]
            return (i, t * tile), qi, k[i, head], v[i, head], bh, None

        return _accumulate(part, used_tiles[i], rows)

    # the batch in a fori_loop too (not lax.map): one carried partial, updated in place
    return jax.lax.fori_loop(0, b, per_batch, tuple(part))
