"""HTTM: head-wise temporal token merging around one global-attention call (docs/HTTM.md, steps 1-6).

`httm_attention(q, k, v, num_frames=S, config=HTTMConfig())` with q, k, v [B, H, L, E] after RoPE returns
[B, H, L, E] like dense attention. It is the composition of three stages, also public so that benchmarks can
time them as separately jitted functions:

    httm_match(q, k)            reorder (slices + transposes) and head-wise block matching of q and of k
    httm_aggregate(q, k, v, m)  cluster means, deviations, global outlier selection, centroids without the
                                outliers, the packed query buffer (every head's [specials; centroids; its
                                outliers], padded to a whole tile) and the key/value set [specials;
                                centroids] (+ log cluster size bias), the unmerge row index
    httm_attend(merged)         attention of every query tile on its head's keys, then unmerge (one gather,
                                which also undoes the reordering)

`httm_deviations(matched)` is the first half of `httm_aggregate` (query deviations), and `httm_aggregate`
accepts an outlier selection made elsewhere (`outliers=`): frame-sharded execution (httm_jax.parallel.sharding)
selects the outliers over all devices between the two.

Static layout (numpy, cached per (S, P, config)): `httm_plan`. Blocks are processed per `BlockClass` (at most
four classes of equal block shape), so ragged blocks cost no padded slots; the cluster count of a class is
padded to its largest block (only first-frame anchors differ) and compacted before attention.

Outliers have no per-head cap (one head may hold the whole budget), so the query rows differ per head. The
query sets are packed into one buffer per batch element: head h's segment holds its Ns + Kq shared rows
and its own outliers, padded to a multiple of the attention tile T; every tile belongs to one head
(`tile_head`). Static size: floor((H * (Ns + Kq) + budget + H * (T - 1)) / T) tiles, so at most
H * (T - 1) + T padded rows whatever the split. Off GPU, `packed_attention` (XLA) runs only the tiles in
use; on GPU the Pallas flash-attention kernel `httm_jax.kernels.packed_attention` runs one program per tile
(unused tiles return at once).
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
from httm_jax.utils.backend import targets_gpu
from httm_jax.ops.attention import auto_chunk, packed_attention, RAGGED_LOGITS_BYTES
from httm_jax.ops.config import HTTMConfig
from httm_jax.ops.matching import DstPlan, match_class, select_dst
from httm_jax.ops.matching import top_r_assign, top_r_dst_plan  # top-r matching (dst_ratio < 1)


class HTTMPlan(NamedTuple):
    """Static layout of one (S, P, config). Per class c (tuples indexed like `classes`):
    q_dst / k_dst: DstPlan of the class's blocks; q_compact / k_compact [nb_c * d_c]: index of each
    (block, cluster) in the compact centroid list (-1 for padded clusters); q_keep / k_keep: flat indices of
    the real clusters (gather order = compact order); slot_offset: start of the class in the slot axis
    (classes back to back, each block frame-major). slot_pos [num_patch]: original position of every slot."""

    reorder: ro.TemporalReorder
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
    budget: int           # global outlier budget per batch element (no per-head cap)
    # top-r (HTTMConfig.dst_ratio < 1): per class a matching.TopRPlan, or None (the paper's matching)
    q_top_r: tuple = ()
    k_top_r: tuple = ()


def _class_frame0(cls):
    slot = np.arange(cls.size)
    first = np.zeros(cls.num_blocks, bool)
    if cls.frame_start == 0:
        first[:cls.spatial] = True  # blocks of temporal group 0 come first (g-major)
    return first[:, None] & (slot[None, :] < cls.width)


def _compact(plan: DstPlan, offset: int):
    """(compact row of every (block, cluster) [nb * d] (-1: padded cluster), flat indices of the real ones)."""
    flat = plan.dst_valid.reshape(-1)
    rows = np.full(flat.size, -1, np.int32)
    rows[flat] = offset + np.arange(int(flat.sum()), dtype=np.int32)
    real = np.flatnonzero(flat).astype(np.int32)
    return rows, real


@functools.lru_cache(maxsize=64)
def _plan(num_frames: int, tokens_per_frame: int, heads: int, config: HTTMConfig) -> HTTMPlan:
    reorder = ro.temporal_reorder_index(num_frames, tokens_per_frame, config)
    classes = ro.block_classes(reorder)
    q_dst, k_dst, q_compact, k_compact, q_keep, k_keep, offsets, positions = [], [], [], [], [], [], [], []
    q_top, k_top = [], []
    q_total = k_total = slot_offset = 0
    for cls in classes:
        valid = np.ones((cls.num_blocks, cls.size), bool)
        frame0 = _class_frame0(cls)
        common = dict(anchor=config.first_frame_anchor, mode=config.dst_mode, seed=config.seed)
        q_plan = select_dst(valid, frame0, cls.block_ids, merge_ratio=config.q_merge_ratio, stream=0, **common)
        k_plan = select_dst(valid, frame0, cls.block_ids, merge_ratio=config.kv_merge_ratio, stream=1, **common)
        q_top_r = k_top_r = None
        if config.dst_ratio < 1.0:  # top-r: the cluster layout becomes the top-r one (same kept count)
            q_top_r = top_r_dst_plan(valid, frame0, cls.block_ids, merge_ratio=config.q_merge_ratio,
                                     dst_ratio=config.dst_ratio, stream=0, **common)
            k_top_r = top_r_dst_plan(valid, frame0, cls.block_ids, merge_ratio=config.kv_merge_ratio,
                                     dst_ratio=config.dst_ratio, stream=1, **common)
            q_plan, k_plan = q_top_r.clusters, k_top_r.clusters
        q_top.append(q_top_r), k_top.append(k_top_r)
        q_rows, q_real = _compact(q_plan, q_total)
        k_rows, k_real = _compact(k_plan, k_total)
        q_total += q_real.size
        k_total += k_real.size
        q_dst.append(q_plan), k_dst.append(k_plan), q_compact.append(q_rows), k_compact.append(k_rows)
        q_keep.append(q_real), k_keep.append(k_real), offsets.append(slot_offset)
        slot_offset += cls.num_blocks * cls.size
        positions.append(ro.class_positions(reorder, cls).reshape(-1))
    slot_pos = np.concatenate(positions).astype(np.int32)
    budget = agg.outlier_budget(config.q_outlier_ratio, heads, reorder.num_patch)
    return HTTMPlan(reorder, classes, tuple(q_dst), tuple(k_dst), tuple(q_compact), tuple(k_compact),
                    tuple(q_keep), tuple(k_keep), tuple(offsets), slot_pos,
                    num_frames * config.num_special_tokens, q_total, k_total, budget, tuple(q_top),
                    tuple(k_top))


def httm_plan(num_frames: int, tokens_per_frame: int, heads: int, config: HTTMConfig) -> HTTMPlan:
    """The static (numpy) layout of HTTM for one shape and config; cached."""
    return _plan(int(num_frames), int(tokens_per_frame), int(heads), config)


def _check(q, k, v, num_frames, config):
    if not isinstance(config, HTTMConfig):
        raise ValueError(f"config must be an HTTMConfig, got {type(config).__name__}")
    if config.spatial_tile is not None:  # 2D tiles: only httm_attention applies them (it needs patch_hw)
        raise ValueError("spatial_tile is applied by httm_attention (it needs patch_hw); the stages take the "
                         "row-major config it derives (httm.tile_inner_config) on the tile-ordered sequence")
    if q.ndim != 4 or q.shape != k.shape or q.shape != v.shape:
        raise ValueError(f"httm_attention needs q, k, v of one shape [B, H, L, E]; got {q.shape}, {k.shape}, "
                         f"{v.shape}")
    length = q.shape[2]
    if not isinstance(num_frames, (int, np.integer)) or num_frames < 1 or length % num_frames:
        raise ValueError(f"num_frames={num_frames!r} must be a positive integer dividing the sequence length "
                         f"L={length} (L = frames * tokens per frame)")
    per_frame = length // num_frames
    if per_frame <= config.num_special_tokens:
        raise ValueError(f"tokens per frame {per_frame} (L / num_frames) must exceed num_special_tokens="
                         f"{config.num_special_tokens}")
    return httm_plan(num_frames, per_frame, q.shape[1], config)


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
    """Output of `httm_aggregate`.

    q_set [B, R, E]: the packed query rows, R = tiles * T; head h's segment starts at a multiple of T and
    holds [specials (Ns); centroids (Kq); its outliers], then zero padding to the next tile.
    tile_head [B, tiles] int32: the head of every tile (tiles past `used_tiles` are padding);
    used_tiles [B] int32; q_count [B, H] int32: query rows each head uses (Ns + Kq + its outliers);
    k_set / v_set [B, H, Ns + Kk, E]; bias [B, H, Ns + Kk] f32 or None; row [B, H, L] int32: the q_set
    row whose output each original token copies; stats: dict of per-head counts."""

    q_set: jnp.ndarray
    q_count: jnp.ndarray
    k_set: jnp.ndarray
    v_set: jnp.ndarray
    bias: object
    row: jnp.ndarray
    stats: dict
    tile_head: jnp.ndarray
    used_tiles: jnp.ndarray


def httm_match(q, k, *, num_frames: int, config: HTTMConfig) -> Matched:
    """Steps 1-2: reorder q, k [B, H, L, E] into block classes and match each head's blocks.

    The matching reads its blocks straight from q and k (`match_class`); q_blocks / k_blocks are the
    reordered copies for callers that want them (inside `httm_attention` nothing reads them, so XLA drops
    them)."""
    plan = _check(q, k, k, num_frames, config)
    qb, kb, aq, ak, sq, sk = [], [], [], [], [], []
    for c, cls in enumerate(plan.classes):
        a, s = _match(q, plan.reorder, cls, plan.q_dst[c], plan.q_top_r[c])
        aq.append(a), sq.append(s), qb.append(ro.to_blocks(q, plan.reorder, cls))
        a, s = _match(k, plan.reorder, cls, plan.k_dst[c], plan.k_top_r[c])
        ak.append(a), sk.append(s), kb.append(ro.to_blocks(k, plan.reorder, cls))
    return Matched(tuple(qb), tuple(kb), tuple(aq), tuple(ak), tuple(sq), tuple(sk))


def _match(x, reorder, cls, dst: DstPlan, top_r):
    """Matching of one class of x [B, H, L, E] (original order): the paper's block matching against `dst`, or
    (top-r, HTTMConfig.dst_ratio < 1) matching against `top_r.match` with the least similar src unmerged."""
    if top_r is None:
        return match_class(x, reorder, cls, dst)
    return top_r_assign(*match_class(x, reorder, cls, top_r.match), top_r)


def _box(cls, rows: int, e: int):
    """Streaming steps over one class's [rows, G, J] blocks (reorder.chunk_box)."""
    return ro.chunk_box(rows, cls.groups, cls.spatial, cls.size * e * 4)


def _grid(a, cls):
    """[B, H, nb, n, ...] or [B, H, nb * n] (a class's slots) -> [B * H, G, J, n, ...] for reorder.take_box."""
    rest = a.shape[4:] if a.ndim >= 4 else ()
    return a.reshape(a.shape[0] * a.shape[1], cls.groups, cls.spatial, cls.size, *rest)


def _reader(x, reorder, cls, box):
    """read(i) -> step i's blocks [box.blocks, n, E] of x [B, H, L, E] (original order)."""
    xr = x.reshape(-1, *x.shape[2:])
    return lambda i: ro.read_box(xr, reorder, cls, box, i)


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


def attention_tile(rows_per_head: int, key_rows: int, gpu: bool | None = None) -> int:
    """Query rows T of one attention tile (a power of two): on GPU the Pallas kernel's block
    (`packed_attention.BLOCK_Q`); off GPU the CPU chunk of <= 16 MiB of f32 logits, at most half a head's
    mean query rows (a head pads less than one tile)."""
    if targets_gpu() if gpu is None else gpu:
        from httm_jax.kernels.packed_attention import BLOCK_Q  # noqa: PLC0415
        return BLOCK_Q
    half = max(8, rows_per_head // 2)
    return min(auto_chunk(1, key_rows, RAGGED_LOGITS_BYTES), 1 << (half.bit_length() - 1))


def num_tiles(heads: int, shared_rows: int, outlier_rows: int, tile: int) -> int:
    """Static tile count of the packed query buffer: every split of `outlier_rows` outliers over `heads`
    segments of `shared_rows` + own outliers, each padded to a multiple of `tile`, fits."""
    return max(1, (heads * shared_rows + outlier_rows + heads * (tile - 1)) // tile)


def pack_queries(shared, q, outliers: agg.Outliers, slot_pos, tile: int):
    """The packed query buffer of `Merged`.

    shared [B, H, Rs, E]: every head's first Rs rows (specials and centroids); q [B, H, L, E]: the
    outliers' own query vectors; outliers: the selection (index [B, C], count [B, H]); slot_pos [M] int32:
    original position of every slot; tile: T. Returns (q_set [B, tiles * T, E], tile_head [B, tiles],
    used_tiles [B], segment start [B, H]) with tiles = `num_tiles(H, Rs, C, T)`.
    """
    b, h, shared_rows, e = shared.shape
    length = q.shape[2]
    slots = slot_pos.shape[0]
    capacity = outliers.index.shape[1]
    tiles = num_tiles(h, shared_rows, capacity, tile)
    seg_len = shared_rows + outliers.count                                      # [B, H]
    seg_tiles = (seg_len + tile - 1) // tile
    seg_start = (jnp.cumsum(seg_tiles, axis=-1) - seg_tiles) * tile             # [B, H] multiples of T
    out_start = jnp.cumsum(outliers.count, axis=-1) - outliers.count            # first outlier of a head
    tile_start = jnp.arange(tiles, dtype=jnp.int32) * tile
    tile_head = jax.vmap(lambda st: jnp.searchsorted(st, tile_start, side="right") - 1)(seg_start)
    tile_head = tile_head.astype(jnp.int32)
    used = jnp.sum(seg_tiles, axis=-1, dtype=jnp.int32)
    rows = jnp.arange(tiles * tile, dtype=jnp.int32)
    head = jnp.repeat(tile_head, tile, axis=1)                                  # [B, R]
    take = lambda t, i: jnp.take_along_axis(t, i, axis=1)                        # noqa: E731
    local = rows[None, :] - take(seg_start, head)
    in_shared = local < shared_rows
    in_seg = local < take(seg_len, head)
    which = jnp.clip(take(out_start, head) + local - shared_rows, 0, max(capacity - 1, 0))
    if capacity:
        flat = take(outliers.index, which)                                      # head * M + slot
        pos = jnp.asarray(slot_pos)[jnp.minimum(flat % slots, slots - 1)]
    else:
        pos = jnp.zeros_like(rows)[None].repeat(b, 0)
    own = take(q.reshape(b, h * length, e), (head * length + pos)[..., None])
    common = take(shared.reshape(b, h * shared_rows, e),
                  (head * shared_rows + jnp.clip(local, 0, shared_rows - 1))[..., None])
    q_set = jnp.where(in_shared[..., None], common, jnp.where(in_seg[..., None], own, 0).astype(q.dtype))
    return q_set.astype(q.dtype), tile_head, used, seg_start


def httm_aggregate(q, k, v, matched: Matched, *, num_frames: int, config: HTTMConfig,
                   outliers: agg.Outliers | None = None, tile: int | None = None) -> Merged:
    """Steps 3-4 and the unmerge index: see `Merged`. q, k, v [B, H, L, E]. `outliers`: a selection made
    elsewhere over this call's slot axis (default `agg.select_outliers` of `httm_deviations` with the
    plan's global budget); tile: query rows per attention tile (default `attention_tile`)."""
    plan = _check(q, k, v, num_frames, config)
    impl = agg.aggregation_impl(config.aggregation)
    b, h, _, e = q.shape
    dtype = q.dtype
    reorder = plan.reorder

    if outliers is None:
        readers = [(_reader(q, reorder, cls, _box(cls, b * h, e)), _box(cls, b * h, e)) for cls in plan.classes]
        dev = _deviations(plan, readers, matched.q_assign, b, h, impl)          # [B, H, num_patch]
        outliers = agg.select_outliers(dev, plan.budget, config.quantile)
    is_out = outliers.mask                                                    # [B, H, num_patch]
    rank = jnp.cumsum(is_out, axis=-1, dtype=jnp.int32) - 1                   # outlier's row among a head's

    # centroids without outliers; key/value clusters (v uses k's clusters), streamed per class: every step
    # reads its blocks straight from q, k, v (no reordered copy, see reorder.read_box)
    boxes = [_box(cls, b * h, e) for cls in plan.classes]
    q_readers = [(_reader(q, reorder, cls, box), box) for cls, box in zip(plan.classes, boxes)]
    q_means, q_sizes, k_means, k_sizes, v_means, q_cluster_row = [], [], [], [], [], []
    for c, cls in enumerate(plan.classes):
        blocks, size = cls.num_blocks, cls.size
        q_clusters, k_clusters = plan.q_dst[c].max_clusters, plan.k_dst[c].max_clusters
        read_q, box = q_readers[c]
        read_k, read_v = _reader(k, reorder, cls, box), _reader(v, reorder, cls, box)
        offset = plan.slot_offset[c]
        outlier_grid = _grid(is_out[..., offset:offset + blocks * size], cls)
        q_assign_grid, k_assign_grid = _grid(matched.q_assign[c], cls), _grid(matched.k_assign[c], cls)

        def step(i, read_q=read_q, read_k=read_k, read_v=read_v, box=box, outlier_grid=outlier_grid,
                 q_assign_grid=q_assign_grid, k_assign_grid=k_assign_grid, q_clusters=q_clusters,
                 k_clusters=k_clusters):
            assign = ro.take_box(q_assign_grid, box, i)
            valid = jnp.ones(assign.shape, bool)
            means, counts = impl.centroids_without_outliers(read_q(i), assign, valid,
                                                            ro.take_box(outlier_grid, box, i), q_clusters)
            k_assign = ro.take_box(k_assign_grid, box, i)
            k_mean, k_count = impl.cluster_means(read_k(i), k_assign, valid, k_clusters)
            v_mean, _ = impl.cluster_means(read_v(i), k_assign, valid, k_clusters)
            return means.astype(dtype), counts, k_mean.astype(dtype), k_count, v_mean.astype(dtype)

        means, counts, k_mean, k_count, v_mean = ro.map_box(step, box)       # [R, nb, d, ...]
        real = plan.q_keep[c]
        q_means.append(means.reshape(b, h, blocks * q_clusters, e)[:, :, real])
        q_sizes.append(counts.reshape(b, h, blocks * q_clusters)[:, :, real])
        real = plan.k_keep[c]
        k_means.append(k_mean.reshape(b, h, blocks * k_clusters, e)[:, :, real])
        k_sizes.append(k_count.reshape(b, h, blocks * k_clusters)[:, :, real])
        v_means.append(v_mean.reshape(b, h, blocks * k_clusters, e)[:, :, real])
        # compact row of each slot's cluster: table [nb, dq] gathered by (block, assign)
        table = jnp.asarray(plan.q_compact[c].reshape(blocks, q_clusters))
        block = jnp.arange(blocks)[:, None]
        q_cluster_row.append(table[block, matched.q_assign[c]])               # [B, H, nb, n]

    specials, clusters = plan.num_special, plan.num_q_clusters
    cat = lambda xs: jnp.concatenate(xs, axis=2) if len(xs) > 1 else xs[0]  # noqa: E731
    shared = jnp.concatenate([ro.specials(q, reorder), cat(q_means).astype(dtype)], axis=2)
    k_set = jnp.concatenate([ro.specials(k, reorder), cat(k_means).astype(dtype)], axis=2)
    v_set = jnp.concatenate([ro.specials(v, reorder), cat(v_means).astype(dtype)], axis=2)
    bias = None
    if config.proportional_attention:
        bias = jnp.concatenate([jnp.zeros((b, h, specials), jnp.float32),
                                jnp.log(jnp.maximum(cat(k_sizes), 1.0))], -1)
    shared_rows = specials + clusters
    if tile is None:
        mean_rows = shared_rows + -(-outliers.index.shape[1] // h)
        tile = attention_tile(mean_rows, k_set.shape[2])
    q_set, tile_head, used_tiles, seg_start = pack_queries(shared, q, outliers, plan.slot_pos, tile)

    # unmerge index: special -> own row; outlier -> its outlier row; else its cluster's row (in its segment)
    slot_row = []
    for c, cls in enumerate(plan.classes):
        blocks, size = cls.num_blocks, cls.size
        offset = plan.slot_offset[c]
        own = is_out[..., offset:offset + blocks * size].reshape(b, h, blocks, size)
        own_rank = rank[..., offset:offset + blocks * size].reshape(b, h, blocks, size)
        slot_row.append(jnp.where(own, shared_rows + own_rank, specials + q_cluster_row[c])[..., None])
    special_row = jnp.broadcast_to(jnp.arange(specials, dtype=jnp.int32)[:, None], (b, h, specials, 1))
    row = ro.from_blocks(slot_row, special_row, reorder)[..., 0] + seg_start[..., None]

    n_out = outliers.count
    stats = {
        "q_kept": specials + jnp.sum(cat(q_sizes) > 0, axis=-1, dtype=jnp.int32) + n_out,
        "k_kept": jnp.full((b, h), specials + plan.num_k_clusters, jnp.int32),
        "outliers": n_out,
        "outlier_threshold": outliers.tau,
    }
    return Merged(q_set, shared_rows + n_out, k_set, v_set, bias, row.astype(jnp.int32), stats, tile_head,
                  used_tiles)


def httm_attend(merged: Merged, *, num_frames: int, config: HTTMConfig, impl: str | None = None):
    """Steps 5-6: attention of every packed query tile on its head's merged keys/values, then unmerge
    -> [B, H, L, E].

    impl: "pallas" (the flash-attention kernel `httm_jax.kernels.packed_attention`; the default when the
    program targets a GPU, Pallas' interpreter elsewhere) or "xla" (`packed_attention`: only the tiles in
    use, the default off GPU). Both do work in proportion to the rows each head uses."""
    del num_frames, config  # the layout is carried by `merged`
    if impl is None:
        impl = "pallas" if targets_gpu() else "xla"
    if impl == "pallas":
        from httm_jax.kernels import packed_attention as pk  # noqa: PLC0415
        o = pk.packed_attention(merged.q_set, merged.tile_head, merged.used_tiles, merged.k_set, merged.v_set,
                                bias=merged.bias)
    elif impl == "xla":
        o = packed_attention(merged.q_set, merged.tile_head, merged.used_tiles, merged.k_set, merged.v_set,
                             bias=merged.bias)
    else:
        raise ValueError(f"impl={impl!r} is unknown: choose xla or pallas")
    return unmerge(o, merged.row)


def unmerge(o, row):
    """Step 6: every token takes its row of the packed attention output. o [B, R, E], row [B, H, L] int32
    (the packed row of each head's token) -> [B, H, L, E]."""
    b, h, length = row.shape
    o = jnp.take_along_axis(o, row.reshape(b, h * length)[..., None], axis=1)
    return o.reshape(b, h, length, o.shape[-1])


def tile_inner_config(config: HTTMConfig) -> HTTMConfig:
    """2D tiles: the row-major config the stages run on the tile-ordered sequence."""
    return dataclasses.replace(config, spatial_block=config.effective_spatial_block, spatial_tile=None)


def httm_attention(q, k, v, *, num_frames: int, config: HTTMConfig = HTTMConfig(), return_stats: bool = False,
                   patch_hw=None):
    """HTTM global attention. q, k, v [B, H, L, E] after RoPE, L = num_frames * tokens per frame (special
    tokens first in every frame). Returns [B, H, L, E] in q's dtype, and with return_stats a dict:
    q_kept / k_kept / outliers [B, H] int32, outlier_threshold [B], q_merge_quality / k_merge_quality [B]
    (10th percentile of the cosine between merged src tokens and their dst; NaN when nothing merges),
    q_rows / k_rows [B, H] f32 (query / key rows each head attends with, / L), padded_rows [B] int32 (query
    rows of the packed buffer beyond the used ones) and budget (int). jit it with num_frames, config and
    return_stats static. patch_hw: (rows, cols) of a frame's patch grid; needed only with config.spatial_tile
    (2D tiles: the patches are tile-ordered, row-major blocks of rows*cols tokens run, and the order is undone
    inside the unmerge gather: its row index is permuted, not the [B, H, L, E] output)."""
    inverse = None
    if isinstance(config, HTTMConfig) and config.spatial_tile is not None and q.ndim == 4:
        specials = config.num_special_tokens
        if not isinstance(num_frames, (int, np.integer)) or num_frames < 1 or q.shape[2] % num_frames:
            _check(q, k, v, num_frames, tile_inner_config(config))  # raises the shape error
        grid = ro.check_tile_grid(patch_hw, q.shape[2] // num_frames - specials)
        order = ro.tile_order(*grid, config.spatial_tile)
        q, k, v = (ro.permute_patches(x, order, num_frames, specials) for x in (q, k, v))
        inverse = ro.sequence_inverse(order, num_frames, specials)
        config = tile_inner_config(config)
    plan = _check(q, k, v, num_frames, config)
    matched = httm_match(q, k, num_frames=num_frames, config=config)
    merged = httm_aggregate(q, k, v, matched, num_frames=num_frames, config=config)
    if inverse is not None:
        merged = merged._replace(row=merged.row[..., jnp.asarray(inverse)])
    out = httm_attend(merged, num_frames=num_frames, config=config)
    if not return_stats:
        return out
    length = q.shape[2]
    stats = dict(merged.stats)
    stats["q_merge_quality"] = _merge_quality(matched.q_score, plan.q_dst, q.shape[:2])
    stats["k_merge_quality"] = _merge_quality(matched.k_score, plan.k_dst, q.shape[:2])
    stats["q_rows"] = merged.q_count.astype(jnp.float32) / length
    stats["k_rows"] = jnp.full(q.shape[:2], merged.k_set.shape[2] / length, jnp.float32)
    stats["padded_rows"] = merged.q_set.shape[1] - jnp.sum(merged.q_count, axis=-1, dtype=jnp.int32)
    stats["budget"] = plan.budget
    return out, stats


def _merge_quality(scores, dsts, bh):
    """10th percentile over heads and src slots of the src-to-dst cosine, per batch element [B]."""
    b, _ = bh
    values = []
    for score, dst in zip(scores, dsts):
        src = jnp.asarray(dst.dst_id < 0)                                    # [nb, n]
        values.append(jnp.where(src, score, jnp.nan).reshape(b, -1))
    every = jnp.concatenate(values, axis=-1) if len(values) > 1 else values[0]
    return jnp.nanpercentile(every, 10.0, axis=-1)
