"""HTTM step 2: block-wise, head-wise bipartite matching (BlockwiseToMe), docs/HTTM.md.

In a block of n real tokens, k = max(1, round((1 - merge_ratio) * n)) dst tokens sit at evenly strided
positions floor(i * n / k) of the block's real slots (or at k random positions, seeded per block); with
first-frame anchoring every frame-0 token of the block is a dst as well. Every other real token (src) joins
the dst of highest cosine similarity; padded slots never join (the aggregation masks them).

The dst layout is static numpy (`DstPlan`); `match_blocks` is the jitted part: dot products of every src
slot with the block's normalised dst in cache-sized tiles, then a first-occurrence argmax (ties go to the
lower cluster id). Rounding is half-up (floor(x + 0.5)).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from httm_jax.ops import reorder as ro

# Bytes of one similarity tile [rows, d] f32 of `match_blocks` (large enough to keep both cores of a small
# CPU busy in one matmul).
DEFAULT_TILE_BYTES = 12 * 2**20


class DstPlan(NamedTuple):
    """Static dst layout of nb blocks of n slots (numpy).

    dst_pos [nb, d]: slot of cluster c's dst in its block (0 where padded); the first k clusters are the
        strided (or random) dst in slot order, the rest are the extra frame-0 anchors.
    dst_valid [nb, d]: cluster c of the block exists (d = the largest cluster count of these blocks).
    dst_id [nb, n]: cluster id of a dst slot, -1 for src and padded slots.
    num_clusters [nb]: clusters of each block (= dst_valid.sum(1)).
    src_pos [nb, m]: slots of the block's src tokens (padded with 0; m = the largest src count).
    src_index [nb, n]: position of a src slot in src_pos (0 for dst and padded slots).
    """

    dst_pos: np.ndarray
    dst_valid: np.ndarray
    dst_id: np.ndarray
    num_clusters: np.ndarray
    src_pos: np.ndarray
    src_index: np.ndarray

    @property
    def max_clusters(self) -> int:
        return self.dst_pos.shape[1]


def round_half_up(x: float) -> int:
    return int(math.floor(x + 0.5))


def num_dst(n: int, merge_ratio: float) -> int:
    """k = round((1 - merge_ratio) * n), at least 1 for a non-empty block."""
    if n <= 0:
        return 0
    return max(1, min(n, round_half_up((1.0 - merge_ratio) * n)))


def strided_positions(n: int, k: int) -> np.ndarray:
    """k evenly strided positions among n slots: floor(i * n / k), i = 0..k-1 (distinct, first = 0)."""
    return (np.arange(k, dtype=np.int64) * n) // max(k, 1)


def select_dst(valid: np.ndarray, frame0: np.ndarray, block_ids: np.ndarray, *, merge_ratio: float,
               anchor: bool, mode: str = "strided", seed: int = 0, stream: int = 0) -> DstPlan:
    """The dst layout of blocks whose real slots are the first valid.sum(1) slots (numpy, static).

    valid, frame0 [nb, n] bool; block_ids [nb]: global block numbers (seed the random mode per block, so a
    block gets the same dst whichever layout it is processed in); stream separates q (0) from k (1).
    """
    valid = np.asarray(valid, bool)
    frame0 = np.asarray(frame0, bool) & valid
    nb, n = valid.shape
    sizes = valid.sum(1)
    lists = []
    for b in range(nb):  # static, once per shape: a loop over blocks (not tokens) in numpy
        nr = int(sizes[b])
        k = num_dst(nr, merge_ratio)
        if mode == "strided":
            base = strided_positions(nr, k)
        elif mode == "random":
            rng = np.random.default_rng((int(seed), int(stream), int(block_ids[b])))
            base = np.sort(rng.choice(nr, size=k, replace=False)) if k else np.zeros(0, np.int64)
        else:
            raise ValueError(f"dst_mode={mode!r} is unknown: choose strided or random")
        extra = np.zeros(0, np.int64)
        if anchor:
            f0 = np.flatnonzero(frame0[b])
            extra = f0[~np.isin(f0, base)]
        lists.append(np.concatenate([base, extra]).astype(np.int64))
    d = max([len(x) for x in lists] + [1])
    dst_pos = np.zeros((nb, d), np.int32)
    dst_valid = np.zeros((nb, d), bool)
    dst_id = np.full((nb, n), -1, np.int32)
    for b, pos in enumerate(lists):
        dst_pos[b, :len(pos)] = pos
        dst_valid[b, :len(pos)] = True
        dst_id[b, pos] = np.arange(len(pos), dtype=np.int32)
    is_src = valid & (dst_id < 0)
    m = max(int(is_src.sum(1).max(initial=0)), 1)
    src_pos = np.zeros((nb, m), np.int32)
    src_index = np.zeros((nb, n), np.int32)
    for b in range(nb):
        sp = np.flatnonzero(is_src[b])
        src_pos[b, :sp.size] = sp
        src_index[b, sp] = np.arange(sp.size, dtype=np.int32)
    for a in (dst_pos, dst_valid, dst_id, src_pos, src_index):
        a.setflags(write=False)
    return DstPlan(dst_pos, dst_valid, dst_id, dst_valid.sum(1), src_pos, src_index)


def _normalise(x):
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), 1e-24))


def _row_tile(n: int, d: int, tile_bytes: int) -> int:
    """Rows per similarity tile: about tile_bytes of f32 [rows, d], splitting n evenly."""
    t_max = max(8, tile_bytes // (4 * max(d, 1)))
    pieces = -(-n // t_max)
    rows = -(-n // pieces)
    return int(-(-rows // 8) * 8) if rows > 8 else int(rows)


def first_argmax(s, axis=-1):
    """(max, index of its first occurrence) along `axis`; two plain reductions (max of s, then max of a
    reversed iota where s equals it), which XLA vectorises better than a variadic argmax reduction."""
    d = s.shape[axis]
    m = jnp.max(s, axis=axis, keepdims=True)
    shape = [1] * s.ndim
    shape[axis] = d
    rev = (d - jnp.arange(d, dtype=jnp.float32)).reshape(shape)
    idx = d - jnp.max(jnp.where(s >= m, rev, 0.0), axis=axis)
    return jnp.squeeze(m, axis), jnp.minimum(idx.astype(jnp.int32), d - 1)  # (a NaN row never exceeds d - 1)


def _tables(plan: DstPlan, rows: int):
    """Per-block static tables of `plan` for `_match_chunk` (numpy): dst_pos [nb, d], neg [nb, d] (-inf
    for padded clusters), src_pos [nb, nt * rows] (padded to whole tiles), src_index [nb, n], dst_id [nb, n]."""
    m = plan.src_pos.shape[1]
    nt = -(-m // rows)
    src_pos = np.zeros((plan.src_pos.shape[0], nt * rows), np.int32)
    src_pos[:, :m] = plan.src_pos
    neg = np.where(plan.dst_valid, 0.0, -np.inf).astype(np.float32)
    return plan.dst_pos, neg, src_pos, plan.src_index, plan.dst_id


def _match_chunk(x, dst_pos, neg, src_pos, src_index, dst_id, rows: int):
    """Matching of c blocks: x [c, n, E] and the blocks' `_tables` rows ([c, ...]) -> assign [c, n] int32,
    score [c, n] f32. The src rows are compared with the normalised dst in tiles of `rows` rows under one
    `lax.map` (a 2-D matmul, then max / first-argmax)."""
    c, n, e = x.shape
    cdt = x.dtype if x.dtype in (jnp.bfloat16, jnp.float16) else jnp.float32
    dst = _normalise(jnp.take_along_axis(x, dst_pos[..., None], axis=1))
    dst_t = dst.swapaxes(1, 2).astype(cdt)                                               # [c, E, d]
    nt = src_pos.shape[1] // rows
    xs = jnp.take_along_axis(x, src_pos[..., None], axis=1).reshape(c * nt, rows, e)
    grp = jnp.arange(c * nt, dtype=jnp.int32) // nt

    def body(args):
        xc, gi = args
        sim = jnp.dot(xc.astype(cdt), dst_t[gi], preferred_element_type=jnp.float32) + neg[gi]
        best, idx = first_argmax(sim)                                                    # sim [rows, d]
        xf = xc.astype(jnp.float32)
        inv = jax.lax.rsqrt(jnp.maximum(jnp.sum(xf * xf, axis=-1), 1e-24))
        return best * inv, idx

    best, idx = jax.lax.map(body, (xs, grp))                                             # [c * nt, rows]
    best = jnp.take_along_axis(best.reshape(c, nt * rows), src_index, axis=1)
    idx = jnp.take_along_axis(idx.reshape(c, nt * rows), src_index, axis=1)
    is_dst = dst_id >= 0
    return jnp.where(is_dst, dst_id, idx), jnp.where(is_dst, 1.0, best)


def _streamed(read, tables, box, rows: int):
    """`_match_chunk` over the steps of `box` (reorder.Box); read(i) -> the step's blocks [c, n, E];
    tables: `_tables` reshaped to [1, G, J, ...]. Returns assign, score [R, G * J, n]."""
    tabs = [jnp.asarray(t) for t in tables]

    def step(i):
        return _match_chunk(read(i), *[ro.take_box(t, box, i) for t in tabs], rows=rows)

    return ro.map_box(step, box)


def match_blocks(x, plan: DstPlan, valid=None, *, tile_bytes: int = DEFAULT_TILE_BYTES,
                 chunk_bytes: int | None = None):
    """Head-wise block matching.

    x [..., nb, n, E], plan: the blocks' DstPlan ([nb, ...] numpy),
    valid: optional [nb, n] bool (padded slots; they get assign 0 and score 0).
    Returns assign [..., nb, n] int32 (cluster id in [0, plan.max_clusters)) and score [..., nb, n] f32, the
    cosine of each src to its dst (1 for a dst). The leading dims (R rows) x blocks are streamed under a
    `lax.map` in steps of about `chunk_bytes` of f32 block data (`reorder.chunk_box`); inside a step only
    the src rows are compared with the (normalised) dst, in row tiles of about `tile_bytes` ([rows, d]
    f32): a plain 2-D matmul, then max / first-argmax; the src norm only rescales the best score (it does not
    change the argmax). fp32 inputs: fp32 dot products; bf16/fp16 inputs: the dots take half-precision
    operands (the dst normalised in fp32, then rounded) and accumulate in fp32, like FastVGGT's bf16
    similarity.
    """
    *lead, nb, n, e = x.shape
    reps = int(np.prod(lead, dtype=np.int64))
    rows = _row_tile(plan.src_pos.shape[1], plan.max_clusters, tile_bytes)
    tables = [t.reshape(1, 1, nb, *t.shape[1:]) for t in _tables(plan, rows)]
    box = ro.chunk_box(reps, 1, nb, n * e * 4, chunk_bytes)
    xg = x.reshape(reps, 1, nb, n, e)
    assign, score = _streamed(lambda i: ro.take_box(xg, box, i), tables, box, rows)
    assign = assign.reshape(*lead, nb, n)
    score = score.reshape(*lead, nb, n)
    if valid is not None:
        valid = jnp.asarray(valid)
        assign = jnp.where(valid, assign, 0)
        score = jnp.where(valid, score, 0.0)
    return assign, score


def match_class(x, ri, cls, plan: DstPlan, *, tile_bytes: int = DEFAULT_TILE_BYTES,
                chunk_bytes: int | None = None):
    """`match_blocks` of the blocks of one reorder.BlockClass read straight from the sequence.

    x [..., L, E] in the original order (ri: its reorder.TemporalReorder), plan: the class's DstPlan.
    Returns assign, score [..., cls.num_blocks, cls.size] == match_blocks(reorder.to_blocks(x, ri, cls),
    plan), without the reordered copy of x: every step reads its blocks with one dynamic slice.
    """
    *lead, l_, e = x.shape
    reps = int(np.prod(lead, dtype=np.int64))
    n = cls.size
    rows = _row_tile(plan.src_pos.shape[1], plan.max_clusters, tile_bytes)
    tables = [t.reshape(1, cls.groups, cls.spatial, *t.shape[1:]) for t in _tables(plan, rows)]
    box = ro.chunk_box(reps, cls.groups, cls.spatial, n * e * 4, chunk_bytes)
    xr = x.reshape(reps, l_, e)
    assign, score = _streamed(lambda i: ro.read_box(xr, ri, cls, box, i), tables, box, rows)
    return assign.reshape(*lead, cls.num_blocks, n), score.reshape(*lead, cls.num_blocks, n)


# ------------------------------------------------------------------ ToMe-style top-r (a candidate beyond the paper)


class TopRPlan(NamedTuple):
    """Static layout of top-r matching for nb blocks (numpy).

    match: the DstPlan the similarity is computed against (c dst per block plus the frame-0 anchors).
    clusters: the cluster layout the aggregation uses: match's dst clusters first, then `unmerged[b]`
        singleton clusters (dst_valid True, dst_pos 0: they are filled by `top_r_assign`, never matched).
    unmerged [nb]: src tokens of each block that stay unmerged (the least similar to their dst).
    """

    match: DstPlan
    clusters: DstPlan
    unmerged: np.ndarray


def top_r_dst_plan(valid: np.ndarray, frame0: np.ndarray, block_ids: np.ndarray, *, merge_ratio: float,
                   dst_ratio: float, anchor: bool, mode: str = "strided", seed: int = 0,
                   stream: int = 0) -> TopRPlan:
    """Top-r layout of blocks of equal real size n (valid, frame0 [nb, n] bool; see `select_dst`).

    The paper keeps K_b clusters per block (`select_dst` with merge_ratio: k strided dst + the frame-0
    anchors). Here only c = max(1, round(dst_ratio * k)) strided dst (+ anchors) are candidates, the
    r = n - K_b src most similar to their dst merge and the other K_b - c' src (c' = c + anchors) stay
    unmerged: the kept count per block equals the paper's.
    """
    valid = np.asarray(valid, bool)
    sizes = valid.sum(1)
    if sizes.size and (sizes != sizes[0]).any():
        raise ValueError("top_r_dst_plan needs blocks of one real size (one block class)")
    n = int(sizes[0]) if sizes.size else 0
    common = dict(anchor=anchor, mode=mode, seed=seed, stream=stream)
    full = select_dst(valid, frame0, block_ids, merge_ratio=merge_ratio, **common)
    k = num_dst(n, merge_ratio)
    c = max(1, min(k, round_half_up(dst_ratio * k))) if n else 0
    match = select_dst(valid, frame0, block_ids, merge_ratio=1.0 - c / max(n, 1), **common)
    n_src = (valid & (match.dst_id < 0)).sum(1)
    unmerged = np.clip(full.num_clusters - match.num_clusters, 0, n_src).astype(np.int32)
    total = match.num_clusters + unmerged
    d = max(int(total.max(initial=0)), 1)
    dst_pos = np.zeros((valid.shape[0], d), np.int32)
    dst_pos[:, :match.max_clusters] = match.dst_pos
    dst_valid = np.arange(d)[None, :] < total[:, None]
    for a in (dst_pos, dst_valid, unmerged):
        a.setflags(write=False)
    clusters = DstPlan(dst_pos, dst_valid, match.dst_id, dst_valid.sum(1), match.src_pos, match.src_index)
    return TopRPlan(match, clusters, unmerged)


def top_r_assign(assign, score, plan: TopRPlan):
    """Top-r post-step of `match_blocks(x, plan.match)`: assign, score [..., nb, n] -> the same with the
    `plan.unmerged[b]` least similar src of every block (lowest score; ties: lower slot first) moved to
    their own clusters (ids match.num_clusters[b] + rank, score 1 like a dst). Two argsorts per block."""
    is_src = jnp.asarray(plan.match.dst_id < 0)                                          # [nb, n]
    key = jnp.where(is_src, score, jnp.inf)
    order = jnp.argsort(key, axis=-1, stable=True)
    rank = jnp.argsort(order, axis=-1, stable=True).astype(jnp.int32)                    # rank among src
    unmerge = is_src & (rank < jnp.asarray(plan.unmerged)[:, None])
    base = jnp.asarray(plan.match.num_clusters.astype(np.int32))[:, None]
    return jnp.where(unmerge, base + rank, assign), jnp.where(unmerge, 1.0, score)
