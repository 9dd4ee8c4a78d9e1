"""FastVGGT's token merging (the baseline), in the same interface as HTTM (docs/HTTM.md, docs/VGGT_PORT.md).

One assignment shared by all heads, from the cosine similarity of the block's normalised input x [B, L, C]
over the whole sequence (global matching):
- dst (kept, receive merges): every token of frame 0, the special tokens of every frame, and in every other
  frame one random token (fixed seed) of every complete cell of `cell` = (rows, cols) patches;
- protected: int(protected_ratio * L) positions, evenly strided (stride L // count) over the whole sequence,
  are never merged (a protected dst stays a dst);
- every other token is a candidate src: the r = min(#candidates, int(merge_ratio * L)) candidates most similar
  to their best dst merge into it (mean of the cluster, dst included); the rest stay as their own tokens.
q, k and v are merged with the same clusters, attention runs on the merged tokens, and every token copies
its cluster's output (unmerge; equivalent to unmerging after the output projection, which is per token).

Stages (public for the benchmark): `fastvggt_match` -> `fastvggt_aggregate` -> `fastvggt_attend`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from httm_jax.ops.attention import dense_attention
from httm_jax.ops.config import FastVGGTConfig
from httm_jax.ops.matching import first_argmax

# Bytes of one similarity tile [chunk, D] f32.
SIM_BYTES = 16 * 2**20


class FastVGGTPlan(NamedTuple):
    """Static layout (numpy). Rows of the merged sequence: [dst (D); protected src (Pp); unmerged src (U)].
    dst_idx [D], prot_idx [Pp], cand_idx [Nc]: original positions; base_assign [L]: row of every dst and
    protected token (-1 for candidates); r: candidates that merge."""

    num_tokens: int
    dst_idx: np.ndarray
    prot_idx: np.ndarray
    cand_idx: np.ndarray
    base_assign: np.ndarray
    r: int

    @property
    def num_rows(self) -> int:
        return self.dst_idx.size + self.prot_idx.size + self.cand_idx.size - self.r


@functools.lru_cache(maxsize=32)
def _plan(num_frames: int, ph: int, pw: int, config: FastVGGTConfig) -> FastVGGTPlan:
    nsp = config.num_special_tokens
    p_ = nsp + ph * pw
    l_ = num_frames * p_
    is_dst = np.zeros(l_, bool)
    is_dst[:p_] = True
    frame = np.arange(num_frames)[:, None] * p_
    is_dst[(frame + np.arange(nsp)[None, :]).reshape(-1)] = True
    cy, cx = config.cell
    hc, wc = ph // cy, pw // cx
    if num_frames > 1 and hc and wc:
        rng = np.random.default_rng(config.seed)
        pick = rng.integers(0, cy * cx, size=(num_frames - 1, hc, wc))
        rows = np.arange(hc)[None, :, None] * cy + pick // cx
        cols = np.arange(wc)[None, None, :] * cx + pick % cx
        pos = (np.arange(1, num_frames)[:, None, None] * p_ + nsp + rows * pw + cols).reshape(-1)
        is_dst[pos] = True
    protected = np.zeros(l_, bool)
    n_prot = int(l_ * config.protected_ratio)
    if n_prot > 0:
        step = max(1, l_ // n_prot)
        protected[np.arange(0, l_, step)[:n_prot]] = True
    dst_idx = np.flatnonzero(is_dst)
    prot_idx = np.flatnonzero(protected & ~is_dst)
    cand_idx = np.flatnonzero(~protected & ~is_dst)
    r = min(cand_idx.size, int(config.merge_ratio * l_))
    base = np.full(l_, -1, np.int32)
    base[dst_idx] = np.arange(dst_idx.size)
    base[prot_idx] = dst_idx.size + np.arange(prot_idx.size)
    for a in (dst_idx, prot_idx, cand_idx, base):
        a.setflags(write=False)
    return FastVGGTPlan(l_, dst_idx, prot_idx, cand_idx, base, r)


def fastvggt_plan(num_frames: int, patch_hw: tuple[int, int], config: FastVGGTConfig) -> FastVGGTPlan:
    """The static (numpy) dst / protected / candidate layout; cached."""
    ph, pw = (int(v) for v in patch_hw)
    return _plan(int(num_frames), ph, pw, config)


def _check(q, k, v, x, num_frames, patch_hw, config):
    if not isinstance(config, FastVGGTConfig):
        raise ValueError(f"config must be a FastVGGTConfig, got {type(config).__name__}")
    if q.ndim != 4 or q.shape != k.shape or q.shape != v.shape:
        raise ValueError(f"fastvggt_attention needs q, k, v of one shape [B, H, L, E]; got {q.shape}, "
                         f"{k.shape}, {v.shape}")
    if patch_hw is None or len(patch_hw) != 2:
        raise ValueError(f"patch_hw={patch_hw!r} must be the (rows, cols) of the patch grid of a frame")
    b, _, l_, _ = q.shape
    p_ = config.num_special_tokens + int(patch_hw[0]) * int(patch_hw[1])
    if not isinstance(num_frames, (int, np.integer)) or num_frames < 1 or num_frames * p_ != l_:
        raise ValueError(f"L={l_} must equal num_frames ({num_frames}) * (num_special_tokens + rows * cols of "
                         f"patch_hw {tuple(patch_hw)}) = {num_frames} * {p_}")
    if x is None or x.ndim != 3 or x.shape[:2] != (b, l_):
        raise ValueError(f"fastvggt needs x, the block's normalised input [B, L, C] = [{b}, {l_}, C]; got "
                         f"{None if x is None else x.shape}")
    return fastvggt_plan(num_frames, patch_hw, config)


class FastMatched(NamedTuple):
    """assign [B, L] int32: merged row of every token; score [B, Nc] f32: best dst cosine of each candidate;
    merged [B, Nc] bool: the candidate merged."""

    assign: jnp.ndarray
    score: jnp.ndarray
    merged: jnp.ndarray


def fastvggt_match(x, *, num_frames: int, patch_hw, config: FastVGGTConfig) -> FastMatched:
    """Global matching on x [B, L, C]: every candidate's most similar dst, then the r most similar merge."""
    b, l_, c = x.shape
    plan = fastvggt_plan(num_frames, patch_hw, config)
    xf = x.astype(jnp.float32)
    xn = xf * jax.lax.rsqrt(jnp.maximum(jnp.sum(xf * xf, -1, keepdims=True), 1e-24))
    # bf16/fp16 inputs: half-precision operands, fp32 accumulation (FastVGGT computes it in bf16)
    xn = xn.astype(x.dtype if x.dtype in (jnp.bfloat16, jnp.float16) else jnp.float32)
    dst_t = xn[:, plan.dst_idx].swapaxes(1, 2)                               # [B, C, D]
    cand = xn[:, plan.cand_idx]                                              # [B, Nc, C]
    nd, nc = plan.dst_idx.size, plan.cand_idx.size
    if nc == 0:
        return FastMatched(jnp.broadcast_to(jnp.asarray(plan.base_assign), (b, l_)),
                           jnp.zeros((b, 0), jnp.float32), jnp.zeros((b, 0), bool))
    chunk = int(max(1, min(nc, SIM_BYTES // max(1, 4 * nd))))
    n = -(-nc // chunk)
    cand = jnp.pad(cand, ((0, 0), (0, n * chunk - nc), (0, 0))).reshape(b * n, chunk, c)
    bidx = jnp.repeat(jnp.arange(b, dtype=jnp.int32), n)

    def body(args):
        ci, bi = args
        sim = jnp.dot(ci, dst_t[bi], preferred_element_type=jnp.float32)    # [chunk, D], a 2-D matmul
        return first_argmax(sim)

    best, idx = jax.lax.map(body, (cand, bidx))                              # [B * n, chunk]
    best = best.reshape(b, -1)[:, :nc]
    idx = idx.reshape(b, -1)[:, :nc]
    if plan.r < nc:
        order = jnp.argsort(-best, axis=-1, stable=True)                     # most similar first
        rank = jnp.argsort(order, axis=-1).astype(jnp.int32)
        merged = rank < plan.r
        own = nd + plan.prot_idx.size + rank - plan.r
        cand_row = jnp.where(merged, idx, own)
    else:
        merged = jnp.ones((b, nc), bool)
        cand_row = idx
    assign = jnp.broadcast_to(jnp.asarray(plan.base_assign), (b, l_))
    assign = assign.at[:, plan.cand_idx].set(cand_row)
    return FastMatched(assign, best, merged)


def _cluster_mean(t, assign, m):
    """t [B, H, L, E], assign [B, L] -> means [B, H, M, E] f32 (segment sum along L, all heads at once)."""
    def one(tb, ab):
        s = jnp.zeros((tb.shape[0], m, tb.shape[2]), jnp.float32).at[:, ab].add(tb.astype(jnp.float32))
        cnt = jax.ops.segment_sum(jnp.ones(ab.shape, jnp.float32), ab, m)
        return s / jnp.maximum(cnt, 1.0)[None, :, None]
    return jax.vmap(one)(t, assign)


def fastvggt_aggregate(q, k, v, matched: FastMatched, *, num_frames: int, patch_hw, config: FastVGGTConfig):
    """Means of q, k, v [B, H, L, E] over the shared clusters -> three [B, H, M, E] arrays in q's dtype."""
    m = fastvggt_plan(num_frames, patch_hw, config).num_rows
    return tuple(_cluster_mean(t, matched.assign, m).astype(q.dtype) for t in (q, k, v))


def fastvggt_attend(qm, km, vm, matched: FastMatched):
    """Attention on the merged tokens, then every token copies its cluster's output -> [B, H, L, E]."""
    o = dense_attention(qm, km, vm)
    return jnp.take_along_axis(o, matched.assign[:, None, :, None], axis=2)


def fastvggt_attention(q, k, v, x, *, num_frames: int, patch_hw, config: FastVGGTConfig = FastVGGTConfig(),
                       return_stats: bool = False):
    """FastVGGT global attention. q, k, v [B, H, L, E] after RoPE; x [B, L, C] the block's normalised input;
    patch_hw = (rows, cols) of a frame's patch grid (P = num_special_tokens + rows * cols).
    Returns [B, H, L, E] (and with return_stats: kept [B] rows, merge_quality [B] = 10th percentile of the
    cosine of the merged candidates to their dst). jit with num_frames, patch_hw, config static."""
    plan = _check(q, k, v, x, num_frames, patch_hw, config)
    mt = fastvggt_match(x, num_frames=num_frames, patch_hw=patch_hw, config=config)
    qm, km, vm = fastvggt_aggregate(q, k, v, mt, num_frames=num_frames, patch_hw=patch_hw, config=config)
    out = fastvggt_attend(qm, km, vm, mt)
    if not return_stats:
        return out
    b = q.shape[0]
    quality = jnp.nanpercentile(jnp.where(mt.merged, mt.score, jnp.nan), 10.0, axis=-1) if mt.score.size \
        else jnp.full((b,), jnp.nan)
    return out, {"kept": jnp.full((b,), plan.num_rows, jnp.int32), "merge_quality": quality}
