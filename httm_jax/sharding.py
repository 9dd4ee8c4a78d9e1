"""Frame-sharded execution of VGGT over a 1-D device mesh (JAX SPMD; no communication layer of our own).

The frames (axis S of images [B, S, H, W, 3]) are split into D contiguous shards of S/D frames (device d
holds frames d*S/D .. (d+1)*S/D - 1). Everything per frame (the DINO patch embed, the frame-attention
blocks, every MLP, the DPT heads) runs on its own shard with no communication; the camera head's trunk
attends over the S camera tokens (XLA gathers those [S, 2C] tokens: tiny). Global attention, whose keys
span the whole sequence, moves data inside `jax.shard_map` with `jax.lax.all_gather` along the frame axis;
queries and outputs never leave their device:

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
    leaves the partitioning to XLA; `communication_bytes(..., "fastvggt", ...)` states what must move.
See `communication_bytes` for the bytes of each (checked against the compiled HLO by the tests).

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

Use:
    mesh = frame_mesh()                                  # all devices, axis "frames"
    out = sharded_apply(model, params, images, mesh)     # outputs stay frame-sharded
`sharded_apply` runs the DPT heads per shard inside shard_map. The plain global-view jit also works and
gives the same outputs, but XLA then all-gathers the DPT heads' input tokens whenever their frame-chunk scan
takes more than one step (measured: 4 layers x [S, P, 2C] per device), so prefer sharded_apply:
    cfg = sharded_config(model.config)                   # frame_axis="frames"
    with jax.set_mesh(mesh):
        out = jax.jit(VGGT(cfg).apply)(params, shard_frames(images, mesh))
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
from typing import Any, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from httm_jax.ops.attention import dense_attention
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig

Array = jax.Array
DEFAULT_AXIS = "frames"
METHODS = ("dense", "httm", "fastvggt")


# ----------------------------------------------------------------------------------------------- mesh
def frame_mesh(num_devices: Optional[int] = None, axis: str = DEFAULT_AXIS,
               devices: Optional[Sequence[Any]] = None) -> Mesh:
    """1-D mesh of `num_devices` devices (default: all of `devices` or of jax.devices()) named `axis`.

    The axis is Auto (XLA propagates the frame sharding through the per-frame layers).
    """
    devs = list(jax.devices() if devices is None else devices)
    n = len(devs) if num_devices is None else num_devices
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= len(devs):
        raise ValueError(f"num_devices={num_devices!r} is invalid: choose 1..{len(devs)} (devices available: "
                         f"{len(devs)}; on CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N before jax "
                         "starts to get N fake devices)")
    return Mesh(np.asarray(devs[:n]), (axis,), axis_types=(AxisType.Auto,))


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
            "httm_jax.sharding.sharded_apply")
    return mesh.shape[axis]


def shard_frames(x: Array, mesh: Mesh, axis: str = DEFAULT_AXIS, frame_dim: int = 1) -> Array:
    """Place x with dimension `frame_dim` (S of [B, S, ...]) split over `axis`; other dims replicated."""
    spec = [None] * x.ndim
    spec[frame_dim] = axis
    check_frames(x.shape[frame_dim], mesh.shape[axis])
    return jax.device_put(x, NamedSharding(mesh, P(*spec)))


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
                            patch_hw: Optional[tuple[int, int]], axis: str) -> Array:
    """Global attention with the frames sharded over mesh axis `axis` of the context mesh.

    q, k, v [B, H, L, E] (L = S * P, frame-major, so contiguous L shards are frame shards); x [B, L, C] the
    block's normalised input. Returns [B, H, L, E] sharded like q. Called by `Attention.attend` when its
    `frame_axis` is set; must run under a mesh context (`jax.set_mesh`) that has `axis`.
    """
    d = _mesh_axis_size(axis)
    b, h, l, e = q.shape
    check_frames(num_frames, d)
    if l % num_frames:
        raise ValueError(f"global attention got L={l} tokens for {num_frames} frames: L must be S * P")
    if isinstance(merge, FastVGGTConfig):
        # Global matching: run the global-view op and let XLA partition it (it gathers what it needs).
        from httm_jax.ops.merge import merge_attention  # noqa: PLC0415

        return merge_attention(q, k, v, x, merge=merge, num_frames=num_frames, patch_hw=patch_hw)
    # check_vma=False: the attention ops (lax.cond inside packed / chunked attention) are not typed for
    # varying manual axes; every collective here is explicit, so nothing relies on that typing.
    if merge is None:
        local = functools.partial(_dense_local, axis=axis)
        return jax.shard_map(local, in_specs=(_spec(axis),) * 3, out_specs=_spec(axis),
                             axis_names=frozenset({axis}), check_vma=False)(q, k, v)
    if isinstance(merge, HTTMConfig):
        shard_local_config(merge, num_frames, d)  # validates the group alignment
        local = functools.partial(_httm_local, axis=axis, merge=merge, frames=num_frames // d,
                                  patch_hw=patch_hw, num_devices=d)
        return jax.shard_map(local, in_specs=(_spec(axis),) * 3, out_specs=_spec(axis),
                             axis_names=frozenset({axis}), check_vma=False)(q, k, v)
    raise ValueError(f"merge must be None, an HTTMConfig or a FastVGGTConfig, got {type(merge).__name__}")


def _dense_local(q: Array, k: Array, v: Array, *, axis: str) -> Array:
    """Per device: local q [B, H, L/D, E] against the all-gathered k, v [B, H, L, E]."""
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
                patch_hw: Any, num_devices: int) -> Array:
    """Per device (inside shard_map): HTTM on this shard's `frames` frames, q, k, v [B, H, L/D, E].

    1. match (reorder + head-wise block matching) locally, with anchoring only on device 0 (lax.cond);
    2. outlier selection with the GLOBAL budget (`agg.select_outliers` over the mesh axis);
    3. aggregation locally; the merged key/value sets are padded to the largest shard's (device 0 holds
       the extra frame-0 anchors) and the padded keys are masked with a -inf bias;
    4. all-gather of the merged k, v (and of the log cluster sizes with proportional attention);
    5. attention of this device's query set on every merged key, unmerge locally.
    """
    from httm_jax.ops import aggregate as agg  # noqa: PLC0415
    from httm_jax.ops import httm as ht  # noqa: PLC0415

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


# ------------------------------------------------------------------------------- sharded model
def sharded_config(config: Any, axis: str = DEFAULT_AXIS) -> Any:
    """`config` (a VGGTConfig) with global attention frame-sharded over mesh axis `axis`."""
    return dataclasses.replace(config, frame_axis=axis)


def sharded_forward_fn(config: Any, mesh: Mesh, axis: str = DEFAULT_AXIS):
    """The jitted forward(params, images) that `sharded_apply` runs (cached per config and mesh).

    config: a VGGTConfig (frame_axis is set to `axis`). Call it (or `.lower(...)` it to inspect the HLO)
    under `with jax.set_mesh(mesh):` with images [B, S, H, W, 3] placed by `shard_frames`.
    """
    return _forward_fn(sharded_config(config, axis), mesh, axis)


@functools.lru_cache(maxsize=32)
def _forward_fn(config: Any, mesh: Mesh, axis: str):
    from httm_jax.models.aggregator import Aggregator  # noqa: PLC0415
    from httm_jax.models.camera_head import CameraHead  # noqa: PLC0415
    from httm_jax.models.dpt_head import DPTHead  # noqa: PLC0415

    cfg = config
    psi = 1 + cfg.num_register_tokens
    frames_spec = P(None, axis)

    def per_shard(fn, params, tokens, images, n_out):
        """fn(params, tokens, images) on every shard's S/D frames (DPT heads: per frame, no communication)."""
        out_specs = frames_spec if n_out == 1 else (frames_spec,) * n_out
        return jax.shard_map(fn, in_specs=(P(), frames_spec, frames_spec), out_specs=out_specs,
                             axis_names=frozenset({axis}))(params, tokens, images)

    def one(p, images, queries):  # images [1, S, H, W, 3] (S sharded over axis), queries [1, N, 2] or None
        tokens = Aggregator(cfg, cfg.output_layers()).apply({"params": p["aggregator"]}, images)
        preds = {}
        if cfg.enable_camera:  # the trunk attends over the S frames: global view, XLA partitions it
            poses = CameraHead(cfg.camera_head).apply({"params": p["camera_head"]}, tokens[cfg.depth - 1])
            preds["pose_enc"], preds["pose_enc_list"] = poses[-1], poses
        for on, name, head_cfg, keys in (
                (cfg.enable_depth, "depth_head", cfg.depth_head_config(), ("depth", "depth_conf")),
                (cfg.enable_point, "point_head", cfg.point_head_config(), ("world_points", "world_points_conf"))):
            if on:
                def head(hp, toks, ims, head_cfg=head_cfg):  # per shard: S/D frames, chunked locally
                    return DPTHead(head_cfg).apply({"params": hp}, toks, ims, psi, frames_chunk=cfg.dpt_frames_chunk)

                read = {i: tokens[i] for i in head_cfg.intermediate_layer_idx}
                preds[keys[0]], preds[keys[1]] = per_shard(head, p[name], read, images, 2)
        if cfg.enable_track and queries is not None:
            from httm_jax.models.track_head import TrackHead  # noqa: PLC0415

            track = TrackHead(cfg.track_head)

            def features(tp, toks, ims):  # the track head's DPT feature extractor, per shard
                return track.apply({"params": tp}, toks, ims, psi,
                                   method=lambda m, t, i, s: m.feature_extractor(t, i, s))

            read = {i: tokens[i] for i in cfg.track_head.intermediate_layer_idx}
            fmaps = per_shard(features, p["track_head"], read, images, 1)
            qp = jnp.asarray(queries, jnp.result_type(fmaps.dtype, jnp.float32))
            # the tracker attends over time and samples frame 0's features: global view, XLA partitions it
            coords, vis, conf = track.apply({"params": p["track_head"]}, qp, fmaps, int(cfg.track_head.iters),
                                            method=lambda m, q, f, it: m.tracker(q, f, it))
            preds["track"], preds["vis"], preds["conf"] = coords[cfg.track_head.iters - 1], vis, conf
        return preds

    def forward(params, images, queries=None):
        p = params["params"]
        if images.shape[0] == 1:
            preds = one(p, images, queries)
        else:  # one batch element at a time keeps B*S reshapes frame-sharded
            def step(xs):
                im, qu = xs
                out = one(p, im[None], None if qu is None else qu[None])
                return jax.tree_util.tree_map(lambda t: t[0], out)

            preds = jax.lax.map(step, (images, queries))
        preds["images"] = images
        return preds

    return jax.jit(forward)


def sharded_apply(model: Any, params: Any, images: Any, mesh: Optional[Mesh] = None,
                  query_points: Any = None, *, axis: Optional[str] = None) -> dict:
    """VGGT forward pass with the frames sharded over a 1-D mesh: the outputs of
    `model.apply(params, images, query_points)` (up to float reassociation), kept frame-sharded.

    model: a VGGT; params: its {"params": ...}; images [B, S, H, W, 3] or [S, H, W, 3] in [0, 1], S a multiple
    of the mesh size; query_points [B, N, 2] or [N, 2] (track head) or None. mesh: default `frame_mesh()`;
    axis: default the mesh's only axis. The aggregator runs in the global view with global attention
    frame-sharded (`frame_sharded_attention`); the DPT heads (depth, points, the track head's feature
    extractor) run per shard inside shard_map; the camera head and the tracker (attention over the frames)
    are left to XLA. Batch elements (B > 1) run one after the other.
    """
    from httm_jax.models.vggt import check_inputs  # noqa: PLC0415

    mesh = frame_mesh() if mesh is None else mesh
    if axis is None:
        if len(mesh.axis_names) != 1:
            raise ValueError(f"mesh has axes {mesh.axis_names}: pass axis= naming the frame axis")
        axis = mesh.axis_names[0]
    cfg = model.config
    images, query_points = check_inputs(images, query_points, cfg.patch_size)
    shard_local_config(cfg.merge, images.shape[1], mesh.shape[axis])
    fn = sharded_forward_fn(cfg, mesh, axis)
    with jax.set_mesh(mesh):
        return fn(params, shard_frames(images, mesh, axis), query_points)


# ------------------------------------------------------------------------------- communication
def _itemsize(dtype: Any) -> int:
    return int(np.dtype(jnp.dtype(dtype)).itemsize)


_COLLECTIVES = ("all-gather", "all-reduce", "reduce-scatter", "all-to-all", "collective-permute")
_SHAPE = re.compile(r"\b(pred|s8|u8|s16|u16|f16|bf16|s32|u32|f32|s64|u64|f64)\[([0-9,]*)\]")
_BYTES = {"pred": 1, "s8": 1, "u8": 1, "s16": 2, "u16": 2, "f16": 2, "bf16": 2, "s32": 4, "u32": 4, "f32": 4,
          "s64": 8, "u64": 8, "f64": 8}


def hlo_collectives(hlo_text: str) -> list[dict]:
    """Collective ops of an (optimised) HLO module text: [{kind, bytes (result size), shape, op_name}].

    Async pairs count once (the `-done` result); `-start` ops are skipped. An op inside a loop body is
    listed once (multiply by the trip count yourself).
    """
    out = []
    for line in hlo_text.splitlines():
        m = re.search(r"=\s*(.+?)\s+(" + "|".join(_COLLECTIVES) + r")(-done)?\(", line)
        if not m or "-start(" in line:
            continue
        shapes = _SHAPE.findall(m.group(1))
        nbytes = sum(_BYTES[t] * math.prod(int(d) for d in dims.split(",") if d) for t, dims in shapes)
        name = re.search(r'op_name="([^"]*)"', line)
        out.append({"kind": m.group(2), "bytes": nbytes, "shape": m.group(1).strip(),
                    "op_name": name.group(1) if name else ""})
    return out


def received_bytes(collectives: Sequence[Mapping[str, Any]], num_devices: int) -> int:
    """Bytes each device receives for these collectives on a 1-D mesh of num_devices (ring algorithms):
    all-gather (D-1)/D of its result, all-reduce 2(D-1)/D, reduce-scatter (D-1) x its result, all-to-all
    (D-1)/D, collective-permute its result."""
    d = num_devices
    factor = {"all-gather": (d - 1) / d, "all-reduce": 2 * (d - 1) / d, "reduce-scatter": d - 1,
              "all-to-all": (d - 1) / d, "collective-permute": 1.0}
    return int(round(sum(c["bytes"] * factor[c["kind"]] for c in collectives)))


def communication_bytes(config: Any, frames: int, h: int, w: int, method: str, num_devices: int, *,
                        batch: int = 1, dtype: Any = None) -> dict:
    """Analytic bytes moved by ONE frame-sharded global-attention layer.

    config: a VGGTConfig (or anything with num_heads, embed_dim, num_register_tokens, compute_dtype, merge);
    its merge is used for "httm" / "fastvggt" when it is of that kind, else the paper defaults. frames S,
    patch grid h x w (image size / patch size), method "dense" | "httm" | "fastvggt", num_devices D,
    dtype: of q/k/v (default config.compute_dtype).
    Returns a dict with
      collectives: [(what, kind, bytes)]: each collective's result size on one device (the size the HLO
        shows; an all-gather's result is the gathered array);
      all_gather_bytes / all_reduce_bytes: those summed by kind;
      per_device_bytes: bytes one device receives (ring algorithms: all-gather (D-1)/D of its result,
        all-reduce 2(D-1)/D), total_bytes: summed over the D devices;
      tokens: L = S * P, tokens_moved: tokens whose keys/values (or features) are gathered.
    dense and httm are what `frame_sharded_attention` runs (checked against the compiled HLO by the tests);
    fastvggt is a static-shape scheme (what XLA's automatic partitioning of the global op also amounts to):
    its matching is global, so the dst features x (for the matching) and every candidate's best score (for
    the global top-r rank) are all-gathered; a dst cluster takes members from any device, so the per-cluster
    partial sums of q, k, v (f32, as the op accumulates) are all-reduced, after which every device holds every
    merged q, k, v; the protected / unmerged rows' k, v are all-gathered. `lower_bound_per_device_bytes` is
    the least any scheme moves (dst features, scores and every merged row's k, v, all-gathered once).
    """
    if method not in METHODS:
        raise ValueError(f"method={method!r} is unknown: choose one of {', '.join(METHODS)}")
    d = num_devices
    local = check_frames(frames, d)
    nh, c = config.num_heads, config.embed_dim
    e = c // nh
    special = 1 + config.num_register_tokens
    p_tok = special + h * w
    l_tok = frames * p_tok
    item = _itemsize(dtype if dtype is not None else config.compute_dtype)
    col: list[tuple[str, str, int]] = []
    if method == "dense":
        col.append(("k, v", "all-gather", 2 * batch * nh * l_tok * e * item))
        moved = l_tok
    elif method == "httm":
        merge = config.merge if isinstance(config.merge, HTTMConfig) else HTTMConfig(num_special_tokens=special)
        lay = httm_shard_layout(merge, local, h, w, special, d, nh)
        slots = d * lay["kv_slots"]
        col.append(("merged k, v", "all-gather", 2 * batch * nh * slots * e * item))
        if merge.proportional_attention:
            col.append(("log cluster sizes", "all-gather", batch * nh * slots * 4))
        if lay["tau_candidates"]:
            col.append(("outlier threshold candidates", "all-gather", batch * d * lay["tau_candidates"] * 4))
        if lay["budget"] > 0 and merge.quantile == "histogram":  # radix digits (16, 15) + the count
            col.append(("outlier threshold histograms", "all-reduce", batch * ((1 << 16) + (1 << 15) + 1) * 4))
        moved = slots
    else:
        merge = config.merge if isinstance(config.merge, FastVGGTConfig) else FastVGGTConfig(
            num_special_tokens=special)
        lay = fastvggt_layout(merge, frames, h, w)
        col.append(("dst features x", "all-gather", batch * lay["dst"] * c * item))
        col.append(("candidate best scores", "all-gather", batch * lay["candidates"] * 4))
        col.append(("dst-cluster sums of q, k, v and sizes", "all-reduce", batch * lay["dst"] * (3 * c + 1) * 4))
        col.append(("unmerged rows k, v", "all-gather", 2 * batch * lay["own_rows"] * c * item))
        moved = lay["dst"] + lay["own_rows"]
    ring = {"all-gather": (d - 1) / d, "all-reduce": 2 * (d - 1) / d}
    received = sum(ring[kind] * nbytes for _, kind, nbytes in col)
    extra = {}
    if method == "fastvggt":
        # the least any scheme moves: the dst features, the scores, and every merged row's k, v
        least = batch * (lay["dst"] * c * item + lay["candidates"] * 4 + 2 * lay["rows"] * c * item)
        extra["lower_bound_per_device_bytes"] = int(round(ring["all-gather"] * least))
    return {"method": method, "frames": frames, "num_devices": d, "tokens": l_tok, "tokens_moved": int(moved),
            **extra, "collectives": col, "itemsize": item,
            "all_gather_bytes": int(sum(b for _, k, b in col if k == "all-gather")),
            "all_reduce_bytes": int(sum(b for _, k, b in col if k == "all-reduce")),
            "per_device_bytes": int(round(received)), "total_bytes": int(round(received * d))}


def httm_shard_layout(merge: HTTMConfig, local_frames: int, h: int, w: int, special: int, num_devices: int,
                      heads: int) -> dict:
    """Static sizes of one shard's HTTM merge (from the same plans `_httm_local` uses).

    kv_slots: merged keys per device after padding (specials + the largest shard's clusters);
    kv_real: real merged keys over all devices; q_rows: rows of a device's packed query buffer (all heads);
    tau_candidates: deviations each device offers for the global outlier threshold (exact quantile).
    """
    from httm_jax.ops import aggregate as agg  # noqa: PLC0415
    from httm_jax.ops import httm as ht  # noqa: PLC0415

    if special != merge.num_special_tokens:
        raise ValueError(f"the model has {special} special tokens per frame but HTTMConfig.num_special_tokens="
                         f"{merge.num_special_tokens}: set it to {special}")
    p_tok = special + h * w
    cfg0, cfg1 = _shard_configs(merge, num_devices)
    anchored = num_devices > 1 and merge.first_frame_anchor
    plans = [ht.httm_plan(local_frames, p_tok, heads, c) for c in ((cfg0, cfg1) if anchored else (cfg0, cfg0))]
    ns = plans[0].num_special
    kk = max(pl.num_k_clusters for pl in plans)
    n_patch = local_frames * num_devices * h * w
    m = local_frames * h * w
    budget = agg.outlier_budget(merge.q_outlier_ratio, heads, n_patch)
    local_budget = min(budget, heads * m)
    shared = ns + max(pl.num_q_clusters for pl in plans)
    tile = ht.attention_tile(shared + -(-local_budget // heads), num_devices * (ns + kk))
    return {"kv_slots": ns + kk,
            "kv_real": num_devices * ns + plans[0].num_k_clusters + (num_devices - 1) * plans[1].num_k_clusters,
            "q_rows": ht.num_tiles(heads, shared, local_budget, tile) * tile,
            "tau_candidates": local_budget if budget > 0 and merge.quantile == "exact" else 0,
            "budget": budget}


def fastvggt_layout(merge: FastVGGTConfig, frames: int, h: int, w: int) -> dict:
    """Token counts of FastVGGT's global merge (from `httm_jax.ops.fastvggt.fastvggt_plan`): dst (all of
    frame 0, the special tokens, one token per patch cell), candidates (compared with every dst), and
    own_rows: the protected tokens plus the candidates that stay unmerged (their own merged rows)."""
    from httm_jax.ops.fastvggt import fastvggt_plan  # noqa: PLC0415

    plan = fastvggt_plan(frames, (h, w), merge)
    cand = int(plan.cand_idx.size)
    return {"dst": int(plan.dst_idx.size), "candidates": cand,
            "own_rows": int(plan.prot_idx.size) + cand - int(plan.r), "rows": int(plan.num_rows)}
