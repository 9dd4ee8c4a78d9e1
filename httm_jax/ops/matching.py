"""HTTM step 2: block-wise, head-wise bipartite matching (BlockwiseToMe), HTTM_SPEC.md.

In a block of n real tokens, k = max(1, round((1 - merge_ratio) * n)) dst tokens sit at evenly strided
positions floor(i * n / k) of the block's real slots (or at k random positions, seeded per block); with
first-frame anchoring every frame-0 token of the block is a dst as well. Every other real token (src) joins
the dst of highest cosine similarity; padded slots never join (the aggregation masks them).

The dst layout is static numpy (`DstPlan`); `match_blocks` is the jitted part: normalised dot products of
every slot against the block's dst, then an argmax. Rounding is half-up (floor(x + 0.5)).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Bytes of one similarity tile [chunk, n, d] f32 that `match_blocks` materialises at a time.
DEFAULT_SIM_BYTES = 64 * 2**20


class DstPlan(NamedTuple):
    """Static dst layout of nb blocks of n slots (numpy).

    dst_pos [nb, d]: slot of cluster c's dst in its block (0 where padded); the first k clusters are the
        strided (or random) dst in slot order, the rest are the extra frame-0 anchors.
    dst_valid [nb, d]: cluster c of the block exists (d = the largest cluster count of these blocks).
    dst_id [nb, n]: cluster id of a dst slot, -1 for src and padded slots.
    num_clusters [nb]: clusters of each block (= dst_valid.sum(1)).
    """

    dst_pos: np.ndarray
    dst_valid: np.ndarray
    dst_id: np.ndarray
    num_clusters: np.ndarray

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
    for a in (dst_pos, dst_valid, dst_id):
        a.setflags(write=False)
    return DstPlan(dst_pos, dst_valid, dst_id, dst_valid.sum(1))


def _normalise(x):
    x = x.astype(jnp.float32)
    return x * jax.lax.rsqrt(jnp.maximum(jnp.sum(x * x, axis=-1, keepdims=True), 1e-24))


def _match_one(xn, dst_pos, dst_valid, dst_id):
    """One group: xn [n, E] normalised; dst_pos/dst_valid [d]; dst_id [n] -> assign [n], score [n]."""
    dst = xn[dst_pos]                                                      # [d, E]
    sim = jnp.einsum("ne,ed->nd", xn, dst.T)                               # [n, d]
    sim = jnp.where(dst_valid[None, :], sim, -jnp.inf)
    best = jnp.max(sim, axis=-1)
    idx = jnp.argmax(sim, axis=-1).astype(jnp.int32)
    is_dst = dst_id >= 0
    assign = jnp.where(is_dst, dst_id, idx)
    score = jnp.where(is_dst, 1.0, best)
    return assign, score


def match_blocks(x, plan: DstPlan, valid=None, *, sim_bytes: int = DEFAULT_SIM_BYTES):
    """Head-wise block matching.

    x [..., nb, n, E] (any float dtype; cosine in f32), plan: the blocks' DstPlan ([nb, ...] numpy),
    valid: optional [nb, n] bool (padded slots; they get assign 0 and score 0).
    Returns assign [..., nb, n] int32 (cluster id in [0, plan.max_clusters)) and score [..., nb, n] f32, the
    cosine of each src to its dst (1 for a dst). The leading dims and blocks are flattened into G groups and
    mapped in chunks so that one similarity tile stays under `sim_bytes`.
    """
    *lead, nb, n, e = x.shape
    d = plan.max_clusters
    g = int(np.prod(lead, dtype=np.int64)) * nb
    xn = _normalise(x).reshape(g, n, e)
    blk = jnp.asarray(np.tile(np.arange(nb, dtype=np.int32), g // nb))
    pos_t, val_t, id_t = (jnp.asarray(a) for a in (plan.dst_pos, plan.dst_valid, plan.dst_id))

    def body(args):
        xc, bc = args
        return _match_one(xc, pos_t[bc], val_t[bc], id_t[bc])

    chunk = int(max(1, min(g, sim_bytes // max(1, n * d * 4))))
    if chunk >= g:
        assign, score = jax.vmap(lambda xc, bc: body((xc, bc)))(xn, blk)
    else:
        assign, score = jax.lax.map(body, (xn, blk), batch_size=chunk)
    assign = assign.reshape(*lead, nb, n)
    score = score.reshape(*lead, nb, n)
    if valid is not None:
        valid = jnp.asarray(valid)
        assign = jnp.where(valid, assign, 0)
        score = jnp.where(valid, score, 0.0)
    return assign, score
