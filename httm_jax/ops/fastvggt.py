"""FastVGGT's token merging (the baseline) as its repository runs it, in the same interface as HTTM
(docs/HTTM.md "Baselines", docs/VGGT_PORT.md). Written from a reading of the repository (mystorm16/FastVGGT,
merging/merge.py and the attention layer that calls it); none of its code.

One assignment shared by all heads, from the cosine similarity of the block's normalised input x [B, L, C]
over the whole sequence (global matching):
- dst (kept, receive merges): every token of frame 0, the special tokens of every frame, and in every other
  frame one random token per cell of `cell` = (rows, cols) patches, laid out as the repository does: the
  pattern of the (rows // cr * cr) x (cols // cc * cc) cell grid is written contiguously, row-major, from
  the frame's first patch token (with VGGT's 28 x 37 patches: a 28 x 36 pattern in rows of 37 tokens, so
  the cells are not the geometric 2 x 2 regions and the last 28 tokens of a frame are never dst).
  `random_dst=False` is the repository's deterministic `no_rand` variant: no dst outside frame 0 and the
  special tokens;
- protected: int(protected_ratio * L) positions, stride L // count, each its own row holding its raw token,
  dst positions included (such a position is then both a dst row, which receives merges, and a protected
  row); the unmerge gives every protected position its protected row's output;
- every other token is a candidate src: the r = min(#candidates, int(merge_ratio * L)) candidates most
  similar to their best dst merge into it (mean of the cluster, dst included); the rest stay as own rows.
The similarity is computed in bf16 (normalised in f32, bf16 operands, scores rounded to bf16, first
maximum on ties) as in the repository. The per-cell random draw uses numpy with `seed` (the repository
seeds torch with 33: the pattern is of the same law, not the same draw; `fastvggt_plan(..., pick=)` takes
an explicit draw, e.g. the repository's, for tests).
q, k and v are merged with the same clusters, attention runs on the merged rows, and every token copies its
row's output (unmerge; equivalent to unmerging after the output projection, which is per token).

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
from httm_jax.utils.backend import step_read

# Bytes of one similarity tile [chunk, D] f32 (its candidate rows are read straight from x).
SIM_BYTES = 16 * 2**20
# f32 bytes of one token chunk [h, chunk, E] of the streamed cluster sums, and of the sums [h, M, E] of one
# group of heads (at least one head).
MEAN_CHUNK_BYTES = 16 * 2**20
MEAN_ACC_BYTES = 64 * 2**20


class FastVGGTPlan(NamedTuple):
    """Static layout (numpy). Rows of the merged sequence: [dst (D); protected (Pp); unmerged src (U)].
    dst_idx [D], prot_idx [Pp] (every protected position, dst ones included), cand_idx [Nc]: original
    positions; base_assign [L]: the cluster row of every dst (its dst row) and protected src (its
    protected row), -1 for candidates; out_row [L]: the row whose output a dst or protected position
    copies (a protected position: its protected row), -1 for candidates; r: candidates that merge."""

    num_tokens: int
    dst_idx: np.ndarray
    prot_idx: np.ndarray
    cand_idx: np.ndarray
    base_assign: np.ndarray
    out_row: np.ndarray
    r: int

    @property
    def num_rows(self) -> int:
        return self.dst_idx.size + self.prot_idx.size + self.cand_idx.size - self.r


def cell_layout(num_frames: int, ph: int, pw: int, cell, nsp: int, pick) -> np.ndarray:
    """Positions of the per-cell dst of frames 1..S-1 in the repository's contiguous layout.

    pick [S - 1, ph // cr, pw // cc] int: the chosen token of every cell (row-major in the cell). The
    cell grid's pattern [(ph // cr) * cr, (pw // cc) * cc] is flattened row-major and written from the
    frame's first patch token on. Returns the sorted original positions [(S - 1) * cells]."""
    cr, cc = cell
    hc, wc = ph // cr, pw // cc
    rows = np.arange(hc)[None, :, None] * cr + pick // cc
    cols = np.arange(wc)[None, None, :] * cc + pick % cc
    flat = rows * (wc * cc) + cols                                           # index in the pattern
    frame = np.arange(1, num_frames)[:, None, None] * (nsp + ph * pw) + nsp
    return np.sort((frame + flat).reshape(-1))


@functools.lru_cache(maxsize=32)
def _plan(num_frames: int, ph: int, pw: int, config: FastVGGTConfig, pick_bytes: bytes | None) -> FastVGGTPlan:
    nsp = config.num_special_tokens
    p_ = nsp + ph * pw
    l_ = num_frames * p_
    if int(config.merge_ratio * l_) <= 0:  # the repository merges nothing then (no protected rows either)
        every = np.arange(l_)
        empty = np.zeros(0, np.int64)
        ident = every.astype(np.int32)
        for a in (every, empty, ident):
            a.setflags(write=False)
        return FastVGGTPlan(l_, every, empty, empty, ident, ident, 0)
    is_dst = np.zeros(l_, bool)
    is_dst[:p_] = True
    frame = np.arange(num_frames)[:, None] * p_
    is_dst[(frame + np.arange(nsp)[None, :]).reshape(-1)] = True
    cr, cc = config.cell
    hc, wc = ph // cr, pw // cc
    if num_frames > 1 and hc and wc and config.random_dst:
        if pick_bytes is None:
            pick = np.random.default_rng(config.seed).integers(0, cr * cc, size=(num_frames - 1, hc, wc))
        else:
            pick = np.frombuffer(pick_bytes, np.int64).reshape(num_frames - 1, hc, wc)
        is_dst[cell_layout(num_frames, ph, pw, config.cell, nsp, pick)] = True
    protected = np.zeros(l_, bool)
    n_prot = int(l_ * config.protected_ratio)
    if n_prot > 0:
        step = max(1, l_ // n_prot)
        protected[np.arange(0, l_, step)[:n_prot]] = True
    dst_idx = np.flatnonzero(is_dst)
    prot_idx = np.flatnonzero(protected)
    cand_idx = np.flatnonzero(~protected & ~is_dst)
    r = min(cand_idx.size, int(config.merge_ratio * l_))
    prot_row = dst_idx.size + np.arange(prot_idx.size)
    base = np.full(l_, -1, np.int32)
    base[prot_idx] = prot_row                 # protected src: its own row ...
    base[dst_idx] = np.arange(dst_idx.size)   # ... a protected dst still heads its dst cluster
    out_row = base.copy()
    out_row[prot_idx] = prot_row              # the unmerge points every protected position at its raw row
    for a in (dst_idx, prot_idx, cand_idx, base, out_row):
        a.setflags(write=False)
    return FastVGGTPlan(l_, dst_idx, prot_idx, cand_idx, base, out_row, r)


def fastvggt_plan(num_frames: int, patch_hw: tuple[int, int], config: FastVGGTConfig,
                  pick=None) -> FastVGGTPlan:
    """The static (numpy) dst / protected / candidate layout; cached. pick: an explicit per-cell draw
    [S - 1, rows // cr, cols // cc] (default: numpy with config.seed)."""
    ph, pw = (int(v) for v in patch_hw)
    pick_bytes = None if pick is None else np.ascontiguousarray(pick, np.int64).tobytes()
    return _plan(int(num_frames), ph, pw, config, pick_bytes)


def _check(q, k, v, x, num_frames, patch_hw, config, pick=None):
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
    return fastvggt_plan(num_frames, patch_hw, config, pick)


class FastMatched(NamedTuple):
    """assign [B, L] int32: the cluster row of every token (a protected dst: its dst cluster); score
    [B, Nc] f32: best dst cosine of each candidate (bf16-rounded); merged [B, Nc] bool: the candidate
    merged; row [B, L] int32: the merged row whose output every token copies (protected: its raw row)."""

    assign: jnp.ndarray
    score: jnp.ndarray
    merged: jnp.ndarray
    row: jnp.ndarray


def fastvggt_match(x, *, num_frames: int, patch_hw, config: FastVGGTConfig, pick=None) -> FastMatched:
    """Global matching on x [B, L, C]: every candidate's most similar dst (bf16 scores, as the repository),
    then the r most similar merge. pick: see `fastvggt_plan`."""
    b, l_, c = x.shape
    plan = fastvggt_plan(num_frames, patch_hw, config, pick)
    dst_t = _normalise(x[:, plan.dst_idx]).swapaxes(1, 2)                   # [B, C, D] bf16
    nd, nc = plan.dst_idx.size, plan.cand_idx.size
    fixed = jnp.broadcast_to(jnp.asarray(plan.base_assign), (b, l_))
    fixed_row = jnp.broadcast_to(jnp.asarray(plan.out_row), (b, l_))
    if nc == 0:
        return FastMatched(fixed, jnp.zeros((b, 0), jnp.float32), jnp.zeros((b, 0), bool), fixed_row)
    chunk = int(max(1, min(nc, SIM_BYTES // max(1, 4 * nd))))
    n = -(-nc // chunk)
    # candidate positions of every step (the padded tail repeats position 0; its results are cut off)
    table = np.zeros(n * chunk, np.int32)
    table[:nc] = plan.cand_idx
    table = jnp.asarray(table.reshape(n, chunk))
    flat = x.reshape(b * l_, c)

    def body(i):
        bi, ci = i // n, i % n
        pos = bi * l_ + table[ci]
        rows = step_read(lambda: jnp.take(flat, pos, axis=0), i, b * n, (chunk, c), x.dtype)
        sim = jnp.dot(_normalise(rows), dst_t[bi], preferred_element_type=jnp.float32)  # [chunk, D]
        return first_argmax(sim.astype(jnp.bfloat16).astype(jnp.float32))   # scores rounded to bf16

    best, idx = jax.lax.map(body, jnp.arange(b * n, dtype=jnp.int32))        # [B * n, chunk]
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
    assign = fixed.at[:, plan.cand_idx].set(cand_row)
    row = fixed_row.at[:, plan.cand_idx].set(cand_row)
    return FastMatched(assign, best, merged, row)


def _normalise(x):
    """Rows of x [..., C] divided by their norm (f32), rounded to bf16: the similarity's operands."""
    xf = x.astype(jnp.float32)
    return (xf * jax.lax.rsqrt(jnp.maximum(jnp.sum(xf * xf, -1, keepdims=True), 1e-24))).astype(jnp.bfloat16)


def _divisor(n: int, limit: int) -> int:
    d = max(1, min(n, limit))
    while n % d:
        d -= 1
    return d


def _merged_rows(t, assign, m: int, start: int, prot: np.ndarray):
    """Rows of t [B, H, L, E] for assign [B, L] -> [B, H, M, E] in t's dtype: cluster means (f32 sums in
    token order, like one scatter-add over L), rows start .. start + len(prot) the raw tokens at prot.

    Streamed: heads in groups whose f32 sums [h, M, E] fit MEAN_ACC_BYTES, tokens in chunks of about
    MEAN_CHUNK_BYTES of f32 [h, chunk, E], each read straight from t; every group's rows are written
    into the output in t's dtype, so neither an f32 copy of t nor f32 sums of every head are ever live."""
    bsz, h, l_, e = t.shape
    hc = _divisor(h, MEAN_ACC_BYTES // max(1, 4 * m * e))
    chunk = _divisor(l_, MEAN_CHUNK_BYTES // max(1, 4 * hc * e))
    steps, groups = l_ // chunk, h // hc
    flat = t.reshape(bsz * h * l_, e)
    prot = jnp.asarray(prot, jnp.int32)

    def group(gi, out):
        b, h0 = gi // groups, (gi % groups) * hc
        cnt = jax.ops.segment_sum(jnp.ones((l_,), jnp.float32), assign[b], m)

        def body(j, acc):
            i = gi * steps + j
            part = step_read(lambda: jax.lax.dynamic_slice(t, (b, h0, j * chunk, 0), (1, hc, chunk, e)), i,
                             bsz * groups * steps, (1, hc, chunk, e), t.dtype)[0]
            idx = jax.lax.dynamic_slice(assign, (b, j * chunk), (1, chunk))[0]
            return acc.at[:, idx].add(part.astype(jnp.float32))

        acc = jax.lax.fori_loop(0, steps, body, jnp.zeros((hc, m, e), jnp.float32))
        means = acc / jnp.maximum(cnt, 1.0)[None, :, None]
        if prot.size:
            rows = ((b * h + h0 + jnp.arange(hc, dtype=jnp.int32))[:, None] * l_ + prot[None, :]).reshape(-1)
            raw = step_read(lambda: jnp.take(flat, rows, axis=0), gi, bsz * groups, (rows.size, e), t.dtype)
            means = means.at[:, start:start + prot.size].set(raw.reshape(hc, prot.size, e).astype(jnp.float32))
        return jax.lax.dynamic_update_slice(out, means.astype(t.dtype)[None], (b, h0, 0, 0))

    return jax.lax.fori_loop(0, bsz * groups, group, jnp.zeros((bsz, h, m, e), t.dtype))


def fastvggt_aggregate(q, k, v, matched: FastMatched, *, num_frames: int, patch_hw, config: FastVGGTConfig,
                       pick=None):
    """Rows of q, k, v [B, H, L, E] -> three [B, H, M, E] arrays in q's dtype: cluster means over the
    shared clusters, and every protected row its raw token (`_merged_rows`, streamed)."""
    plan = fastvggt_plan(num_frames, patch_hw, config, pick)
    return tuple(_merged_rows(t.astype(q.dtype), matched.assign, plan.num_rows, plan.dst_idx.size,
                              plan.prot_idx) for t in (q, k, v))


def fastvggt_attend(qm, km, vm, matched: FastMatched):
    """Attention on the merged rows, then every token copies its row's output -> [B, H, L, E]."""
    o = dense_attention(qm, km, vm)
    return jnp.take_along_axis(o, matched.row[:, None, :, None], axis=2)


def fastvggt_attention(q, k, v, x, *, num_frames: int, patch_hw, config: FastVGGTConfig = FastVGGTConfig(),
                       return_stats: bool = False, pick=None):
    """FastVGGT global attention. q, k, v [B, H, L, E] after RoPE; x [B, L, C] the block's normalised input;
    patch_hw = (rows, cols) of a frame's patch grid (P = num_special_tokens + rows * cols).
    Returns [B, H, L, E] (and with return_stats: kept [B] rows, merge_quality [B] = 10th percentile of the
    cosine of the merged candidates to their dst, rows [B] = kept / L). pick: an explicit per-cell dst draw
    (`fastvggt_plan`; numpy, static). jit with num_frames, patch_hw, config static."""
    plan = _check(q, k, v, x, num_frames, patch_hw, config, pick)
    mt = fastvggt_match(x, num_frames=num_frames, patch_hw=patch_hw, config=config, pick=pick)
    qm, km, vm = fastvggt_aggregate(q, k, v, mt, num_frames=num_frames, patch_hw=patch_hw, config=config,
                                    pick=pick)
    out = fastvggt_attend(qm, km, vm, mt)
    if not return_stats:
        return out
    b = q.shape[0]
    quality = jnp.nanpercentile(jnp.where(mt.merged, mt.score, jnp.nan), 10.0, axis=-1) if mt.score.size \
        else jnp.full((b,), jnp.nan)
    return out, {"kept": jnp.full((b,), plan.num_rows, jnp.int32), "merge_quality": quality,
                 "rows": jnp.full((b,), plan.num_rows / plan.num_tokens, jnp.float32)}
