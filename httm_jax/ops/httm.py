"""HTTM: head-wise temporal token merging around one global-attention call (docs/HTTM.md, steps 1-6).

`httm_attention(q, k, v, num_frames=S, config=HTTMConfig())` with q, k, v [B, H, L, E] after RoPE returns
[B, H, L, E] like dense attention. It is the composition of three stages, also public so that benchmarks can
time them as separately jitted functions:

    httm_match(q, k)            reorder (slices + transposes) and head-wise block matching of q and of k
    httm_aggregate(q, k, v, m)  cluster means, deviations, global outlier selection, centroids without the
                                outliers, the compact query set [specials; centroids; outliers] and key/value
                                set [specials; centroids] (+ log cluster size bias), the unmerge row index
    httm_attend(merged)         attention of the query set on the key set, then unmerge (one gather, which
                                also undoes the reordering)

`httm_deviations(matched)` is the first half of `httm_aggregate` (query deviations), and `httm_aggregate`
accepts an outlier selection made elsewhere (`outliers=`): frame-sharded execution (httm_jax.sharding)
selects the outliers over all devices between the two.

Static layout (numpy, cached per (S, P, config)): `httm_plan`. Blocks are processed per `BlockClass` (at most
four classes of equal block shape), so ragged blocks cost no padded slots; the cluster count of a class is
padded to its largest block (only first-frame anchors differ) and compacted before attention.
Off GPU each head attends with only its used query rows (`ragged_attention`: the heads hold different numbers
of outliers); on GPU the padded sets go to cuDNN flash attention.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from httm_jax.ops import aggregate as agg
from httm_jax.ops import reorder as ro
from httm_jax.ops.backend import targets_gpu
from httm_jax.ops.attention import dense_attention, ragged_attention
from httm_jax.ops.config import HTTMConfig
from httm_jax.ops.matching import DstPlan, match_class, select_dst
from httm_jax.ops.matching import top_r_assign, top_r_dst_plan  # issue 17 hook: top-r


class HTTMPlan(NamedTuple):
    """Static layout of one (S, P, config). Per class c (tuples indexed like `classes`):
    q_dst / k_dst: DstPlan of the class's blocks; q_compact / k_compact [nb_c * d_c]: index of each
    (block, cluster) in the compact centroid list (-1 for padded clusters); q_keep / k_keep: flat indices of
    the real clusters (gather order = compact order); slot_offset: start of the class in the slot axis
    (classes back to back, each block frame-major). slot_pos [num_patch]: original position of every slot."""

    ri: ro.TemporalReorder
    classes: tuple
    q_dst: tuple
    k_dst: tuple
    q_compact: tuple
    k_compact: tuple
    q_keep: tuple
    k_keep: tuple
    slot_offset: tuple
    slot_pos: np.ndarray
    num_special: int      # Ns = S * num_special_tokens
    num_q_clusters: int   # Kq (all classes)
    num_k_clusters: int   # Kk
    budget: int           # global outlier budget per batch element
    capacity: int         # per-head outlier slots
    # issue 17 hook (top-r): per class a matching.TopRPlan, or None (the paper's matching)
    q_top_r: tuple = ()
    k_top_r: tuple = ()


def _class_frame0(ri, cls):
    slot = np.arange(cls.size)
    first = np.zeros(cls.num_blocks, bool)
    if cls.frame_start == 0:
        first[:cls.spatial] = True  # blocks of temporal group 0 come first (g-major)
    return first[:, None] & (slot[None, :] < cls.width)


def _compact(plan: DstPlan, offset: int):
    flat = plan.dst_valid.reshape(-1)
    idx = np.full(flat.size, -1, np.int32)
    idx[flat] = offset + np.arange(int(flat.sum()), dtype=np.int32)
    keep = np.flatnonzero(flat).astype(np.int32)
    return idx, keep


@functools.lru_cache(maxsize=64)
def _plan(num_frames: int, tokens_per_frame: int, heads: int, config: HTTMConfig) -> HTTMPlan:
    ri = ro.temporal_reorder_index(num_frames, tokens_per_frame, config)
    classes = ro.block_classes(ri)
    q_dst, k_dst, q_cmp, k_cmp, q_keep, k_keep, offs, pos = [], [], [], [], [], [], [], []
    q_top, k_top = [], []  # issue 17 hook (top-r)
    kq = kk = off = 0
    for cls in classes:
        valid = np.ones((cls.num_blocks, cls.size), bool)
        f0 = _class_frame0(ri, cls)
        common = dict(anchor=config.first_frame_anchor, mode=config.dst_mode, seed=config.seed)
        pq = select_dst(valid, f0, cls.block_ids, merge_ratio=config.q_merge_ratio, stream=0, **common)
        pk = select_dst(valid, f0, cls.block_ids, merge_ratio=config.kv_merge_ratio, stream=1, **common)
        # --- issue 17 hook (top-r): the cluster layout becomes the top-r one (same kept count) ---
        tq = tk = None
        if config.dst_ratio < 1.0:
            tq = top_r_dst_plan(valid, f0, cls.block_ids, merge_ratio=config.q_merge_ratio,
                                dst_ratio=config.dst_ratio, stream=0, **common)
            tk = top_r_dst_plan(valid, f0, cls.block_ids, merge_ratio=config.kv_merge_ratio,
                                dst_ratio=config.dst_ratio, stream=1, **common)
            pq, pk = tq.clusters, tk.clusters
        q_top.append(tq), k_top.append(tk)
        # --- end hook ---
        cq, keq = _compact(pq, kq)
        ck, kek = _compact(pk, kk)
        kq += keq.size
        kk += kek.size
        q_dst.append(pq), k_dst.append(pk), q_cmp.append(cq), k_cmp.append(ck)
        q_keep.append(keq), k_keep.append(kek), offs.append(off)
        off += cls.num_blocks * cls.size
        pos.append(ro.class_positions(ri, cls).reshape(-1))
    slot_pos = np.concatenate(pos).astype(np.int32)
    budget = agg.outlier_budget(config.q_outlier_ratio, heads, ri.num_patch)
    capacity = agg.outlier_capacity(budget, heads, config.outlier_capacity, ri.num_patch)
    return HTTMPlan(ri, classes, tuple(q_dst), tuple(k_dst), tuple(q_cmp), tuple(k_cmp), tuple(q_keep),
                    tuple(k_keep), tuple(offs), slot_pos, num_frames * config.num_special_tokens, kq, kk,
                    budget, capacity, tuple(q_top), tuple(k_top))


def httm_plan(num_frames: int, tokens_per_frame: int, heads: int, config: HTTMConfig) -> HTTMPlan:
    """The static (numpy) layout of HTTM for one shape and config; cached."""
    return _plan(int(num_frames), int(tokens_per_frame), int(heads), config)


def _check(q, k, v, num_frames, config):
    if not isinstance(config, HTTMConfig):
        raise ValueError(f"config must be an HTTMConfig, got {type(config).__name__}")
    if config.spatial_tile is not None:  # issue 17 hook (2D tiles): only httm_attention applies the tiles
        raise ValueError("spatial_tile is applied by httm_attention (it needs patch_hw); the stages take the "
                         "row-major config it derives (httm.tile_inner_config) on the tile-ordered sequence")
    if q.ndim != 4 or q.shape != k.shape or q.shape != v.shape:
        raise ValueError(f"httm_attention needs q, k, v of one shape [B, H, L, E]; got {q.shape}, {k.shape}, "
                         f"{v.shape}")
    l_ = q.shape[2]
    if not isinstance(num_frames, (int, np.integer)) or num_frames < 1 or l_ % num_frames:
        raise ValueError(f"num_frames={num_frames!r} must be a positive integer dividing the sequence length "
                         f"L={l_} (L = frames * tokens per frame)")
    p_ = l_ // num_frames
    if p_ <= config.num_special_tokens:
        raise ValueError(f"tokens per frame {p_} (L / num_frames) must exceed num_special_tokens="
                         f"{config.num_special_tokens}")
    return httm_plan(num_frames, p_, q.shape[1], config)


# ---------------------------------------------------------------------------------------------------- stages


class Matched(NamedTuple):
    """Output of `httm_match`, one entry per block class: q/k in block layout [B, H, nb, n, E], the
    cluster of every slot [B, H, nb, n] int32 and its cosine to its dst [B, H, nb, n] f32."""

    q_blocks: tuple
    k_blocks: tuple
    q_assign: tuple
    k_assign: tuple
    q_score: tuple
    k_score: tuple


class Merged(NamedTuple):
    """Output of `httm_aggregate`: q_set [B, H, Ns + Kq + C, E] ([specials; centroids; outliers], the kept
    outliers first among the C capacity rows), q_count [B, H] used rows, k_set / v_set [B, H, Ns + Kk, E],
    bias [B, H, Ns + Kk] f32 or None, row [B, H, L] int32: the q_set row whose output each original token
    copies; stats: dict of per-head counts."""

    q_set: jnp.ndarray
    q_count: jnp.ndarray
    k_set: jnp.ndarray
    v_set: jnp.ndarray
    bias: object
    row: jnp.ndarray
    stats: dict


def httm_match(q, k, *, num_frames: int, config: HTTMConfig) -> Matched:
    """Steps 1-2: reorder q, k [B, H, L, E] into block classes and match each head's blocks.

    The matching reads its blocks straight from q and k (`match_class`); q_blocks / k_blocks are the
    reordered copies for callers that want them (inside `httm_attention` nothing reads them, so XLA drops
    them)."""
    plan = _check(q, k, k, num_frames, config)
    qb, kb, aq, ak, sq, sk = [], [], [], [], [], []
    for c, cls in enumerate(plan.classes):
        a, s = _match(q, plan.ri, cls, plan.q_dst[c], plan.q_top_r[c])
        aq.append(a), sq.append(s), qb.append(ro.to_blocks(q, plan.ri, cls))
        a, s = _match(k, plan.ri, cls, plan.k_dst[c], plan.k_top_r[c])
        ak.append(a), sk.append(s), kb.append(ro.to_blocks(k, plan.ri, cls))
    return Matched(tuple(qb), tuple(kb), tuple(aq), tuple(ak), tuple(sq), tuple(sk))


def _match(x, ri, cls, dst: DstPlan, top_r):
    """Matching of one class of x [B, H, L, E] (original order): the paper's block matching against `dst`, or
    (top-r, HTTMConfig.dst_ratio < 1) matching against `top_r.match` with the least similar src unmerged."""
    if top_r is None:
        return match_class(x, ri, cls, dst)
    return top_r_assign(*match_class(x, ri, cls, top_r.match), top_r)


def _box(cls, rows: int, e: int):
    """Streaming steps over one class's [rows, G, J] blocks (reorder.chunk_box)."""
    return ro.chunk_box(rows, cls.groups, cls.spatial, cls.size * e * 4)


def _grid(a, cls):
    """[B, H, nb, n, ...] or [B, H, nb * n] (a class's slots) -> [B * H, G, J, n, ...] for reorder.take_box."""
    rest = a.shape[4:] if a.ndim >= 4 else ()
    return a.reshape(a.shape[0] * a.shape[1], cls.groups, cls.spatial, cls.size, *rest)


def _reader(x, ri, cls, box):
    """read(i) -> step i's blocks [box.blocks, n, E] of x [B, H, L, E] (original order)."""
    xr = x.reshape(-1, *x.shape[2:])
    return lambda i: ro.read_box(xr, ri, cls, box, i)


def _class_deviations(read, assign, box, num_clusters: int, impl):
    """Deviation of every slot of one class, streamed: read(i) -> blocks, assign [R, G, J, n]
    -> [R, nb, n] f32."""
    def step(i):
        x = read(i)
        a = ro.take_box(assign, box, i)
        valid = jnp.ones(a.shape, bool)
        means, counts = impl.cluster_means(x, a, valid, num_clusters)
        return impl.deviations(x, a, valid, means, counts)

    return ro.map_box(step, box)


def _deviations(plan: HTTMPlan, readers, q_assign, b: int, h: int, impl):
    devs = []
    for c, cls in enumerate(plan.classes):
        read, box = readers[c]
        dev = _class_deviations(read, _grid(q_assign[c], cls), box, plan.q_dst[c].max_clusters, impl)
        devs.append(dev.reshape(b, h, -1))
    return jnp.concatenate(devs, axis=-1) if len(devs) > 1 else devs[0]


def httm_deviations(matched: Matched, *, num_frames: int, config: HTTMConfig):
    """Step 4, first half: deviation ||q - centroid|| of every (head, patch slot) -> [B, H, num_patch] f32
    (slots in class order, the slot axis of `agg.select_outliers`). Streamed over matched.q_blocks."""
    qb0 = matched.q_blocks[0]
    b, h, e = qb0.shape[0], qb0.shape[1], qb0.shape[-1]
    plan = httm_plan(num_frames, _tokens_per_frame(matched, num_frames, config), h, config)
    impl = agg.aggregation_impl(config.aggregation)
    readers = []
    for c, cls in enumerate(plan.classes):
        box = _box(cls, b * h, e)
        grid = _grid(matched.q_blocks[c], cls)
        readers.append((functools.partial(lambda g, bx, i: ro.take_box(g, bx, i), grid, box), box))
    return _deviations(plan, readers, matched.q_assign, b, h, impl)


def _tokens_per_frame(matched: Matched, num_frames: int, config: HTTMConfig) -> int:
    slots = sum(int(np.prod(x.shape[2:4])) for x in matched.q_blocks)        # patch slots of all classes
    return slots // num_frames + config.num_special_tokens


def httm_aggregate(q, k, v, matched: Matched, *, num_frames: int, config: HTTMConfig,
                   outliers: agg.Outliers | None = None) -> Merged:
    """Steps 3-4 and the unmerge index: see `Merged`. `outliers`: a selection made elsewhere (slots of this
    call's slot axis, any capacity C; default `agg.select_outliers` of `httm_deviations`)."""
    plan = _check(q, k, v, num_frames, config)
    impl = agg.aggregation_impl(config.aggregation)
    b, h, l_, e = q.shape
    dtype = q.dtype
    ri = plan.ri

    # one streaming box per class; every step reads its blocks straight from q, k, v
    boxes = [_box(cls, b * h, e) for cls in plan.classes]
    q_readers = [(_reader(q, ri, cls, box), box) for cls, box in zip(plan.classes, boxes)]

    # global outlier selection over the query deviations
    if outliers is None:
        dev = _deviations(plan, q_readers, matched.q_assign, b, h, impl)        # [B, H, num_patch]
        outliers = agg.select_outliers(dev, plan.budget, plan.capacity, config.quantile)
    out = outliers
    n_slots = ri.num_patch
    bi = jnp.arange(b)[:, None, None]
    hi = jnp.arange(h)[None, :, None]
    drop = jnp.where(out.keep, out.slots, n_slots)                           # dropped when not kept
    rank = jnp.full((b, h, n_slots), -1, jnp.int32).at[bi, hi, drop].set(
        jnp.broadcast_to(jnp.arange(drop.shape[-1], dtype=jnp.int32), drop.shape), mode="drop")
    is_out = rank >= 0

    # centroids without outliers; key/value clusters (v uses k's clusters), streamed per class
    qm, qc = [], []
    km, kc, vm = [], [], []
    q_row_parts = []
    for c, cls in enumerate(plan.classes):
        nb, n = cls.num_blocks, cls.size
        dq, dk = plan.q_dst[c].max_clusters, plan.k_dst[c].max_clusters
        read_q, box = q_readers[c]
        read_k, read_v = _reader(k, ri, cls, box), _reader(v, ri, cls, box)
        off = plan.slot_offset[c]
        o_grid = _grid(is_out[..., off:off + nb * n], cls)
        aq_grid, ak_grid = _grid(matched.q_assign[c], cls), _grid(matched.k_assign[c], cls)

        def step(i, read_q=read_q, read_k=read_k, read_v=read_v, box=box, o_grid=o_grid, aq_grid=aq_grid,
                 ak_grid=ak_grid, dq=dq, dk=dk):
            a = ro.take_box(aq_grid, box, i)
            valid = jnp.ones(a.shape, bool)
            means, counts = impl.centroids_without_outliers(read_q(i), a, valid, ro.take_box(o_grid, box, i), dq)
            ak = ro.take_box(ak_grid, box, i)
            kmean, kcount = impl.cluster_means(read_k(i), ak, valid, dk)
            vmean, _ = impl.cluster_means(read_v(i), ak, valid, dk)
            return means.astype(dtype), counts, kmean.astype(dtype), kcount, vmean.astype(dtype)

        means, counts, kmean, kcount, vmean = ro.map_box(step, box)          # [R, nb, d, ...]
        keep = plan.q_keep[c]
        qm.append(means.reshape(b, h, nb * dq, e)[:, :, keep])
        qc.append(counts.reshape(b, h, nb * dq)[:, :, keep])
        keep = plan.k_keep[c]
        km.append(kmean.reshape(b, h, nb * dk, e)[:, :, keep])
        kc.append(kcount.reshape(b, h, nb * dk)[:, :, keep])
        vm.append(vmean.reshape(b, h, nb * dk, e)[:, :, keep])
        # compact row of each slot's cluster: table [nb, dq] gathered by (block, assign)
        table = jnp.asarray(plan.q_compact[c].reshape(nb, dq))
        blk = jnp.arange(nb)[:, None]
        q_row_parts.append(table[blk, matched.q_assign[c]])                  # [B, H, nb, n]

    ns, kq = plan.num_special, plan.num_q_clusters
    q_sp = ro.specials(q, ri)
    k_sp = ro.specials(k, ri)
    v_sp = ro.specials(v, ri)
    pos = jnp.asarray(plan.slot_pos)[out.slots]                              # [B, H, C] original positions
    q_out = jnp.take_along_axis(q, pos[..., None], axis=2)
    cat = lambda xs: jnp.concatenate(xs, axis=2) if len(xs) > 1 else xs[0]  # noqa: E731
    q_set = jnp.concatenate([q_sp, cat(qm).astype(dtype), q_out], axis=2)
    k_set = jnp.concatenate([k_sp, cat(km).astype(dtype)], axis=2)
    v_set = jnp.concatenate([v_sp, cat(vm).astype(dtype)], axis=2)
    k_counts = cat(kc)
    bias = None
    if config.proportional_attention:
        bias = jnp.concatenate([jnp.zeros((b, h, ns), jnp.float32), jnp.log(jnp.maximum(k_counts, 1.0))], -1)
    n_out = jnp.sum(out.keep, axis=-1, dtype=jnp.int32)
    q_count = ns + kq + n_out

    # unmerge index: special -> own row; outlier -> its outlier row; else its cluster's row
    slot_row = []
    for c, cls in enumerate(plan.classes):
        nb, n = cls.num_blocks, cls.size
        off = plan.slot_offset[c]
        r = rank[..., off:off + nb * n].reshape(b, h, nb, n)
        slot_row.append(jnp.where(r >= 0, ns + kq + r, ns + q_row_parts[c])[..., None])
    sp_row = jnp.broadcast_to(jnp.arange(ns, dtype=jnp.int32)[:, None], (b, h, ns, 1))
    row = ro.from_blocks(slot_row, sp_row, ri)[..., 0]

    q_counts = cat(qc)
    stats = {
        "q_kept": ns + jnp.sum(q_counts > 0, axis=-1, dtype=jnp.int32) + n_out,
        "k_kept": jnp.full((b, h), ns + plan.num_k_clusters, jnp.int32),
        "outliers": n_out,
        "overflow": out.overflow,
        "outlier_threshold": out.tau,
    }
    return Merged(q_set, q_count, k_set, v_set, bias, row.astype(jnp.int32), stats)


def _use_ragged(dtype) -> bool:
    del dtype
    return not targets_gpu()


def httm_attend(merged: Merged, *, num_frames: int, config: HTTMConfig, ragged: bool | None = None):
    """Steps 5-6: attention of the query set on the merged keys/values, then unmerge -> [B, H, L, E].

    ragged (default: off GPU): each head runs only its used query rows (`ragged_attention`); else the
    padded query sets go to `dense_attention` (cuDNN flash attention on GPU in bf16/fp16)."""
    del num_frames, config  # the layout is carried by `merged`
    q_set, k_set, v_set = merged.q_set, merged.k_set, merged.v_set
    if ragged is None:
        ragged = _use_ragged(q_set.dtype)
    if ragged:
        o = ragged_attention(q_set, merged.q_count, k_set, v_set, bias=merged.bias)
    else:
        bias = None if merged.bias is None else merged.bias[:, :, None, :]
        o = dense_attention(q_set, k_set, v_set, bias=bias)
    return jnp.take_along_axis(o, merged.row[..., None], axis=2)


def tile_inner_config(config: HTTMConfig) -> HTTMConfig:
    """issue 17 (2D tiles): the row-major config the stages run on the tile-ordered sequence."""
    return dataclasses.replace(config, spatial_block=config.effective_spatial_block, spatial_tile=None)


def httm_attention(q, k, v, *, num_frames: int, config: HTTMConfig = HTTMConfig(), return_stats: bool = False,
                   patch_hw=None):
    """HTTM global attention. q, k, v [B, H, L, E] after RoPE, L = num_frames * tokens per frame (special
    tokens first in every frame). Returns [B, H, L, E] in q's dtype, and with return_stats a dict:
    q_kept / k_kept / outliers / overflow [B, H] int32, outlier_threshold [B], q_merge_quality /
    k_merge_quality [B] (10th percentile of the cosine between merged src tokens and their dst; NaN when
    nothing merges), budget and capacity (ints). jit it with num_frames, config and return_stats static.
    patch_hw: (rows, cols) of a frame's patch grid; needed only with config.spatial_tile."""
    # --- issue 17 hook (2D tiles): tile-order the patches, run row-major blocks of rows*cols tokens, and
    # undo the order inside the unmerge gather (its row index is permuted, not the [B, H, L, E] output) ---
    inv = None
    if isinstance(config, HTTMConfig) and config.spatial_tile is not None and q.ndim == 4:
        nsp = config.num_special_tokens
        if not isinstance(num_frames, (int, np.integer)) or num_frames < 1 or q.shape[2] % num_frames:
            _check(q, k, v, num_frames, tile_inner_config(config))  # raises the shape error
        hw = ro.check_tile_grid(patch_hw, q.shape[2] // num_frames - nsp)
        order = ro.tile_order(*hw, config.spatial_tile)
        q, k, v = (ro.permute_patches(x, order, num_frames, nsp) for x in (q, k, v))
        inv = ro.sequence_inverse(order, num_frames, nsp)
        config = tile_inner_config(config)
    # --- end hook ---
    plan = _check(q, k, v, num_frames, config)
    m = httm_match(q, k, num_frames=num_frames, config=config)
    merged = httm_aggregate(q, k, v, m, num_frames=num_frames, config=config)
    if inv is not None:  # issue 17 hook (2D tiles)
        merged = merged._replace(row=merged.row[..., jnp.asarray(inv)])
    out = httm_attend(merged, num_frames=num_frames, config=config)
    if not return_stats:
        return out
    stats = dict(merged.stats)
    stats["q_merge_quality"] = _merge_quality(m.q_score, plan.q_dst, q.shape[:2])
    stats["k_merge_quality"] = _merge_quality(m.k_score, plan.k_dst, q.shape[:2])
    stats["budget"] = plan.budget
    stats["capacity"] = plan.capacity
    return out, stats


def _merge_quality(scores, dsts, bh):
    """10th percentile over heads and src slots of the src-to-dst cosine, per batch element [B]."""
    b, h = bh
    vals = []
    for s, d in zip(scores, dsts):
        src = jnp.asarray(d.dst_id < 0)                                      # [nb, n]
        vals.append(jnp.where(src, s, jnp.nan).reshape(b, -1))
    allv = jnp.concatenate(vals, axis=-1) if len(vals) > 1 else vals[0]
    return jnp.nanpercentile(allv, 10.0, axis=-1)
