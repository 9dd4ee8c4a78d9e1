"""Frame-sharded global attention: the shard_map kernels behind `GlobalAttention(frame_axis=...)`.

The frames (axis S of images [B, S, H, W, 3]) are split into D contiguous shards of S/D frames (device d
holds frames d*S/D .. (d+1)*S/D - 1); with L = S * P frame-major tokens, a contiguous L shard is a frame
shard. Global attention, whose keys span the whole sequence, moves data inside `jax.shard_map` with
`jax.lax.all_gather` along the frame axis; queries and outputs never leave their device:

  * dense: every device all-gathers the full k and v ([B, H, L, E] each) and attends its own queries;
  * HTTM: merging blocks live inside temporal groups of n_t frames. With the groups aligned to the shards
    every device matches and merges its own tokens, and only the merged keys/values (about 30% of the
    patch tokens, plus the special tokens, plus device 0's frame-0 anchors) are all-gathered. The outlier
    threshold is one quantile over all heads and tokens of the layer (no per-head cap): each device offers
    its largest deviations (an all-gather of at most budget floats per device, or a psum of the radix
    histograms); `httm_jax.ops.aggregate.select_outliers(..., axis=)` is the single-device selection with
    the cross-device reduction, and it equals the single-device one.
  * FastVGGT: its matching is global (every candidate is compared with the dst tokens of the whole sequence,
    its top-r rank is global, and a cluster can hold tokens of any device). It runs the global-view op and
    leaves the partitioning to XLA.
The bytes each moves: `httm_jax.parallel.comm.communication_bytes` (checked against the compiled HLO by
tests/parallel/test_sharding.py).

exchange "ring" (dense and HTTM) never holds every device's keys and values at once: each device attends
its queries to its own (merged) key / value block, then passes the block to the next device on the ring
(`jax.lax.ppermute`) and attends to the one it receives, D steps in all, combining the blocks' partial
softmaxes online into one f32 accumulator updated in place (`ring_exchange`). Two blocks are live instead of
the D of the all-gather; the bytes each device receives are the same. Every block runs the XLA attention
with its softmax left open (`attention.dense_partial`, `attention.packed_partial`), on GPU too (cuDNN and the
Pallas packed kernel do not return the softmax statistics the combination needs).

Frame 0 (the reference frame: its own camera/register tokens, first-frame anchoring) lives on device 0.
The special tokens are chosen in the global view before attention, so frame 0 keeps its own tokens.
Other shards see frame 0 only through the gathered keys/values: under HTTM with anchoring, every frame-0
token is its own cluster (merged with nothing) on device 0 and arrives unchanged in the gathered merged
keys/values. Anchoring applies only in device 0's first temporal group (the other devices merge without
it, inside a lax.cond on the device index), exactly as on one device; the shards' merged key sets then
differ in length, so they are padded to the longest and the padding is masked out of the softmax.

Temporal groups (HTTM) are formed per shard. The result equals the single-device model when S/D is a
multiple of n_t (same groups); when n_t >= S/D every shard is one group, which equals the single-device
model with temporal_block = S/D (`shard_local_config` returns that equivalent config; n_t is clipped to the
sequence on one device the same way). Otherwise groups would straddle shards and a ValueError names the
temporal blocks that fit (`aligned_temporal_block`). dst_mode "random" is refused (its seeds are global
block numbers). S must be a multiple of D: a ValueError says so (frames are not padded, since padded
frames would take part in global attention).

`FrameSharding` is the shard rule the model takes (`VGGTConfig.frame_axis`): per-frame work (the DPT heads)
runs on every shard inside shard_map with `per_frame`; the mesh is the context mesh (`jax.set_mesh`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from httm_jax.ops import aggregate as agg
from httm_jax.ops import httm as ht
from httm_jax.ops.attention import dense_attention, dense_partial, empty_partial, finish_partial, packed_partial
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
from httm_jax.ops.fastvggt import fastvggt_attention

Array = jax.Array
DEFAULT_AXIS = "frames"
EXCHANGES = ("all_gather", "ring")  # how frame-sharded global attention brings every key to every query


def check_exchange(exchange: str, merge: Any = None) -> str:
    """`exchange` when it is one of EXCHANGES and fits `merge`, else a ValueError naming the choices."""
    if exchange not in EXCHANGES:
        raise ValueError(f"frame_exchange={exchange!r} is unknown: choose one of {', '.join(EXCHANGES)}")
    if exchange == "ring" and isinstance(merge, FastVGGTConfig):
        raise ValueError("frame_exchange='ring' runs dense and HTTM global attention; FastVGGT's matching is "
                         "global and is partitioned by XLA: use frame_exchange='all_gather' with FastVGGT")
    return exchange


def check_frames(frames: int, num_devices: int) -> int:
    """Frames per shard S / D; ValueError when S is not a multiple of D."""
    if frames % num_devices:
        lo, hi = frames - frames % num_devices, frames + num_devices - frames % num_devices
        raise ValueError(
            f"{frames} frames cannot be split evenly over {num_devices} devices: frame sharding needs S to be a "
            f"multiple of the device count (use {lo} or {hi} frames, or a mesh whose size divides {frames}; "
            "frames are not padded because padded frames would take part in global attention)")
    return frames // num_devices


def _mesh_axis_size(axis: str) -> int:
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty or axis not in mesh.axis_names:
        raise ValueError(
            f"frame_axis={axis!r} is set but the context mesh {tuple(mesh.axis_names) if not mesh.empty else '()'} "
            f"has no axis {axis!r}: run under `with jax.set_mesh(frame_mesh(axis={axis!r})):` or call "
            "httm_jax.parallel.sharding.sharded_apply")
    return mesh.shape[axis]



# ------------------------------------------------------------------------------- HTTM shard rule
def shard_local_config(merge: Any, frames: int, num_devices: int) -> Any:
    """The single-device merge config equivalent to running `merge` frame-sharded (see the module doc).

    HTTM groups are formed per shard of S/D frames. When n_t >= S/D each shard is one group: the equivalent
    single-device config has temporal_block = S/D. When S/D is a multiple of n_t the config is unchanged.
    Otherwise (n_t < S/D, not a divisor) the shards' last groups are shorter than n_t and no single-device
    config with uniform groups matches: a ValueError says how to fix n_t. None / FastVGGT pass through.
    """
    if not isinstance(merge, HTTMConfig):
        return merge
    local = check_frames(frames, num_devices)
    if merge.dst_mode == "random" and num_devices > 1:
        raise ValueError("HTTM dst_mode='random' seeds every merging block by its global block number, which a "
                         "shard does not know: frame-sharded HTTM supports dst_mode='strided' only")
    n_t = merge.temporal_block
    if n_t >= local:
        return dataclasses.replace(merge, temporal_block=local) if n_t > local else merge
    if local % n_t:
        divisors = [d for d in range(1, local + 1) if local % d == 0]
        raise ValueError(
            f"HTTM temporal_block={n_t} does not divide the {local} frames of a shard ({frames} frames over "
            f"{num_devices} devices): groups would straddle shards. Choose a temporal_block that divides {local} "
            f"(one of {divisors}; aligned_temporal_block({n_t}, {frames}, {num_devices}) = "
            f"{aligned_temporal_block(n_t, frames, num_devices)}) or >= {local} (one group per shard)")
    return merge


def aligned_temporal_block(n_t: int, frames: int, num_devices: int) -> int:
    """The temporal_block nearest below n_t that keeps HTTM groups inside shards: S/D when n_t >= S/D, else
    the largest divisor of S/D that is <= n_t (e.g. n_t 30, 1000 frames over 8 devices -> 25)."""
    local = check_frames(frames, num_devices)
    if n_t >= local:
        return local
    return max(d for d in range(1, n_t + 1) if local % d == 0)


# ------------------------------------------------------------------------------- attention hook
def _spec(axis: str) -> P:
    return P(None, None, axis, None)  # [B, H, L, E] with L split


def frame_sharded_attention(q: Array, k: Array, v: Array, x: Array, *, merge: Any, num_frames: int,
                            patch_hw: Optional[tuple[int, int]], axis: str, exchange: str = "all_gather") -> Array:
    """Global attention with the frames sharded over mesh axis `axis` of the context mesh.

    q, k, v [B, H, L, E] (L = S * P, frame-major, so contiguous L shards are frame shards); x [B, L, C] the
    block's normalised input. Returns [B, H, L, E] sharded like q. Run by `httm_jax.ops.merge.GlobalAttention` when its
    `frame_axis` is set; must run under a mesh context (`jax.set_mesh`) that has `axis`. exchange: "all_gather"
    (every device gathers the (merged) keys / values of all) or "ring" (blocks passed around the devices with
    an online softmax; dense and HTTM), see the module docstring.
    """
    check_exchange(exchange, merge)
    d = _mesh_axis_size(axis)
    b, h, l, e = q.shape
    check_frames(num_frames, d)
    if l % num_frames:
        raise ValueError(f"global attention got L={l} tokens for {num_frames} frames: L must be S * P")
    if isinstance(merge, FastVGGTConfig):
        # Global matching: run the global-view op and let XLA partition it (it gathers what it needs).
        return fastvggt_attention(q, k, v, x, num_frames=num_frames, patch_hw=patch_hw, config=merge)
    # check_vma=False: the attention ops (lax.cond inside packed / chunked attention) are not typed for
    # varying manual axes; every collective here is explicit, so nothing relies on that typing.
    if merge is None:
        local = functools.partial(_dense_local, axis=axis, exchange=exchange, num_devices=d)
        return jax.shard_map(local, in_specs=(_spec(axis),) * 3, out_specs=_spec(axis),
                             axis_names=frozenset({axis}), check_vma=False)(q, k, v)
    if isinstance(merge, HTTMConfig):
        shard_local_config(merge, num_frames, d)  # validates the group alignment
        local = functools.partial(_httm_local, axis=axis, merge=merge, frames=num_frames // d,
                                  patch_hw=patch_hw, num_devices=d, exchange=exchange)
        return jax.shard_map(local, in_specs=(_spec(axis),) * 3, out_specs=_spec(axis),
                             axis_names=frozenset({axis}), check_vma=False)(q, k, v)
    raise ValueError(f"merge must be None, an HTTMConfig or a FastVGGTConfig, got {type(merge).__name__}")


def ring_exchange(accumulate: Callable[[Any, tuple], tuple], block: Any, init: tuple, *, axis: str,
                  num_devices: int, dtype: Any) -> Array:
    """Attention of this device's queries on the key / value blocks of all `num_devices` devices of `axis`,
    one block at a time (inside shard_map).

    accumulate(block, part) -> part: the running partial `part` (acc, m, l: the unnormalised attention on the
    blocks so far, `attention.attend_partial`'s form) combined with the attention on `block`, in place
    (`attention.dense_partial` / `packed_partial` with `into=`), so one f32 accumulator is live; init: the
    partial of no block (`attention.empty_partial`); block: this device's pytree of arrays (k, v, and a
    per-key bias if any), passed to the next device (`ppermute`, i -> i + 1) D - 1 times. Each step attends
    the block that is there while the next one is in flight (both read the same block), so two blocks are
    live at a time. Returns acc / l in `dtype`."""
    perm = [(i, (i + 1) % num_devices) for i in range(num_devices)]

    def step(carry, _):
        part, blk = carry
        nxt = jax.tree_util.tree_map(lambda t: jax.lax.ppermute(t, axis, perm), blk)
        return (accumulate(blk, part), nxt), None

    (part, last), _ = jax.lax.scan(step, (init, block), None, length=num_devices - 1)
    return finish_partial(accumulate(last, part), dtype)


def _dense_local(q: Array, k: Array, v: Array, *, axis: str, exchange: str = "all_gather",
                 num_devices: int = 1) -> Array:
    """Per device: local q [B, H, L/D, E] against the all-gathered k, v [B, H, L, E], or (ring) against each
    device's k, v [B, H, L/D, E] in turn."""
    if exchange == "ring":
        b, h, l, e = q.shape
        return ring_exchange(lambda kv, part: dense_partial(q, *kv, into=part), (k, v), empty_partial((b, h, l), e),
                             axis=axis, num_devices=num_devices, dtype=q.dtype)
    k = jax.lax.all_gather(k, axis, axis=2, tiled=True)
    v = jax.lax.all_gather(v, axis, axis=2, tiled=True)
    return dense_attention(q, k, v)


def _shard_configs(merge: HTTMConfig, num_devices: int) -> tuple[HTTMConfig, HTTMConfig]:
    """(config of device 0, config of the other devices): anchoring only where frame 0 lives."""
    return merge, dataclasses.replace(merge, first_frame_anchor=False)


def _pad_axis(x: Array, size: int, axis: int, value: float = 0.0) -> Array:
    extra = size - x.shape[axis]
    if extra == 0:
        return x
    widths = [(0, 0)] * x.ndim
    widths[axis] = (0, extra)
    return jnp.pad(x, widths, constant_values=value)


def _httm_local(q: Array, k: Array, v: Array, *, axis: str, merge: HTTMConfig, frames: int,
                patch_hw: Any, num_devices: int, exchange: str = "all_gather") -> Array:
    """Per device (inside shard_map): HTTM on this shard's `frames` frames, q, k, v [B, H, L/D, E].

    1. match (reorder + head-wise block matching) locally, with anchoring only on device 0 (lax.cond);
    2. outlier selection with the GLOBAL budget (`agg.select_outliers` over the mesh axis);
    3. aggregation locally; the merged key/value sets are padded to the largest shard's (device 0 holds
       the extra frame-0 anchors) and the padded keys are masked with a -inf bias;
    4. all-gather of the merged k, v (and of the log cluster sizes with proportional attention);
    5. attention of this device's query set on every merged key, unmerge locally.
    exchange "ring": 4-5 become `ring_exchange` over the merged k, v (and the padded bias) of each device.
    """
    d = num_devices
    b, h, l_loc, e = q.shape
    p_tok = l_loc // frames
    nsp = merge.num_special_tokens
    cfg0, cfg1 = _shard_configs(merge, d)
    anchored = d > 1 and merge.first_frame_anchor
    plans = [ht.httm_plan(frames, p_tok, h, c) for c in ((cfg0, cfg1) if anchored else (cfg0, cfg0))]
    first = jax.lax.axis_index(axis) == 0
    n_patch = frames * d * (p_tok - nsp)
    budget = agg.outlier_budget(merge.q_outlier_ratio, h, n_patch)

    def branch(fn):
        if anchored:
            return jax.lax.cond(first, lambda: fn(cfg0), lambda: fn(cfg1))
        return fn(cfg0)

    def match(cfg):
        m = ht.httm_match(q, k, num_frames=frames, config=cfg)
        return m, ht.httm_deviations(m, num_frames=frames, config=cfg)

    matched, dev = branch(match)
    out = agg.select_outliers(dev, budget, merge.quantile, axis=axis)       # this device's outliers
    ns = plans[0].num_special
    kq = max(pl.num_q_clusters for pl in plans)
    kk = max(pl.num_k_clusters for pl in plans)
    ragged = anchored and plans[0].num_k_clusters != plans[1].num_k_clusters
    need_bias = merge.proportional_attention or ragged
    local_budget = out.index.shape[1]
    tile = ht.attention_tile(ns + kq + -(-local_budget // h), d * (ns + kk))
    tiles = ht.num_tiles(h, ns + kq, local_budget, tile)                       # the larger branch's

    def aggregate(cfg):
        mg = ht.httm_aggregate(q, k, v, matched, num_frames=frames, config=cfg, outliers=out, tile=tile)
        bias = mg.bias
        if need_bias:
            bias = jnp.zeros(mg.k_set.shape[:3], jnp.float32) if bias is None else bias
            bias = _pad_axis(bias, ns + kk, 2, -jnp.inf)
        return (_pad_axis(mg.q_set, tiles * tile, 1), mg.q_count, _pad_axis(mg.k_set, ns + kk, 2),
                _pad_axis(mg.v_set, ns + kk, 2), bias, mg.row, _pad_axis(mg.tile_head, tiles, 1), mg.used_tiles)

    q_set, q_count, k_set, v_set, bias, row, tile_head, used_tiles = branch(aggregate)
    if exchange == "ring":
        def accumulate(blk, part):
            return packed_partial(q_set, tile_head, used_tiles, blk[0], blk[1], bias=blk[2] if need_bias else None,
                                  into=part)

        block = (k_set, v_set, bias) if need_bias else (k_set, v_set)
        init = empty_partial(q_set.shape[:2], q_set.shape[2])
        o = ring_exchange(accumulate, block, init, axis=axis, num_devices=d, dtype=q_set.dtype)
        return ht.unmerge(o, row)
    k_all = jax.lax.all_gather(k_set, axis, axis=2, tiled=True)               # [B, H, D * (Ns + Kk), E]
    v_all = jax.lax.all_gather(v_set, axis, axis=2, tiled=True)
    bias_all = None
    if merge.proportional_attention:
        bias_all = jax.lax.all_gather(bias, axis, axis=2, tiled=True)
    elif ragged:  # only the padding mask: static, nothing to gather
        valid = np.zeros((d, ns + kk), bool)
        valid[0, :ns + plans[0].num_k_clusters] = True
        valid[1:, :ns + plans[1].num_k_clusters] = True
        bias_all = jnp.broadcast_to(jnp.where(jnp.asarray(valid.reshape(-1)), 0.0, -jnp.inf), (b, h, valid.size))
    merged = ht.Merged(q_set, q_count, k_all, v_all, bias_all, row, {}, tile_head, used_tiles)
    return ht.httm_attend(merged, num_frames=frames, config=merge)




# ------------------------------------------------------------------------------- per-frame work
def varying_like(x: Array, like: Array) -> Array:
    """x, typed to vary over every manual mesh axis that `like` varies over (identity outside shard_map).

    Inside `jax.shard_map` (with its type check on) a value built from constants (jnp.zeros) is typed as the
    same on every device, while one computed from a frame shard varies over the frame axis; a loop carry
    must keep one type, so a buffer that a scan fills from the shard's frames starts as `varying_like(zeros,
    shard)`. No data moves (`jax.lax.pcast(..., to="varying")` only retypes).
    """
    axes = tuple(sorted(varying_axes(like) - varying_axes(x)))
    return jax.lax.pcast(x, axes, to="varying") if axes else x


def varying_axes(x: Array) -> frozenset:
    """The manual mesh axes that x's type says it varies over (empty outside shard_map). jax names the field
    of the abstract value `mat.varying` (0.10) or `vma` (earlier): both are read."""
    aval = jax.typeof(x)
    mat = getattr(aval, "mat", None)
    return frozenset(mat.varying if mat is not None else getattr(aval, "vma", ()))


@dataclasses.dataclass(frozen=True)
class FrameSharding:
    """The frame-sharding rule of a model: frames (axis 1 of [B, S, ...]) split over mesh axis `axis` of the
    context mesh (`jax.set_mesh(frame_mesh(...))`). Hashable, static under jit."""

    axis: str = DEFAULT_AXIS

    def __post_init__(self):
        if not (isinstance(self.axis, str) and self.axis):
            raise ValueError(f"frame_axis={self.axis!r} is invalid: it must be None or a mesh axis name")

    def per_frame(self, fn: Callable[..., Any], params: Any, *frame_args: Any) -> Any:
        """fn(params, *frame_args) on every shard's S/D frames inside shard_map (no communication).

        params replicated; every leaf of frame_args and of the result is [B, S, ...] with S split over `axis`
        (fn must treat frames independently, as the DPT heads do).
        """
        frames = P(None, self.axis)
        return jax.shard_map(fn, in_specs=(P(),) + (frames,) * len(frame_args), out_specs=frames,
                             axis_names=frozenset({self.axis}))(params, *frame_args)
