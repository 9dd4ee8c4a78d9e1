"""VGGT (Visual Geometry Grounded Transformer) in Flax Linen: config, model, abstract params.

    model = VGGT(VGGTConfig())                      # VGGT-1B architecture
    params = model.init(jax.random.PRNGKey(0), images)
    out = jax.jit(model.apply)(params, images)      # images [B, S, H, W, 3] or [S, H, W, 3] in [0, 1]

Unbatched images [S, H, W, 3] (and query points [N, 2]) get a batch axis of 1, as the reference does:
every output then carries B = 1.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Optional, Union

import jax
import jax.numpy as jnp
import flax.linen as nn

from httm_jax.models.aggregator import Aggregator
from httm_jax.models.camera_head import CameraHead, CameraHeadConfig
from httm_jax.models.dino import DinoConfig
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig, check_int, with_keep_fractions
from httm_jax.ops.merge import GlobalAttention
from httm_jax.ops.sharded import FrameSharding

from httm_jax.models.dpt_head import DPTHead, DPTHeadConfig

from httm_jax.models.track_head import TrackHead, TrackHeadConfig

Array = jax.Array
MergeConfig = Union[HTTMConfig, FastVGGTConfig, None]
_DTYPES = ("float32", "bfloat16")
# tokens a block's MLP runs on at a time by default: no output changes (the MLP is per token), and the
# [tokens, 4C] hidden of a long sequence is never whole (32768 tokens: 31 frames of 518x392)
MLP_CHUNK_TOKENS = 32768
_MERGE_TYPES = {"HTTMConfig": HTTMConfig, "FastVGGTConfig": FastVGGTConfig}
_NESTED = {"dino": DinoConfig, "camera_head": CameraHeadConfig, "dpt": DPTHeadConfig,
           "track_head": TrackHeadConfig}


@dataclasses.dataclass(frozen=True)
class VGGTConfig:
    """Architecture, switches and precision of VGGT. Defaults: VGGT-1B (the released checkpoint).

    Architecture fields use the names of the golden config.json (`httm_jax.weights.config.read_config` reads it).
    `dpt` holds the sizes shared by the depth and point heads (dim_in, features, out_channels,
    intermediate_layer_idx); their output recipes are fixed as in VGGT (`depth_head_config` /
    `point_head_config`), so dpt's output_dim / activation / feature_only / down_ratio / pos_embed are
    not read.
    enable_*: which heads exist (their params and outputs). dtype "float32" or "bfloat16" (the official
    bf16 recipe: matmuls and attention in bf16, LayerNorms / residual stream / heads in fp32).
    dpt_frames_chunk: frames per DPT chunk. kept_layers_dtype: storage of the aggregator layers the heads
    read ("float32", or "bfloat16": half the memory of the largest per-frame buffer, the heads still compute
    in fp32 from the rounded tokens; see benchmarks/memory_plan.py). offload_kept_layers: keep that buffer in
    host memory (`jax.memory.Space.Host`, pinned host on GPU); the heads copy what they read to the device
    (the camera tokens, the DPT heads one chunk of frames a step; the CPU backend ignores the placement: same
    program). mlp_chunk_tokens: the aggregator blocks' MLPs (DINOv2's too) run on that many tokens at a time
    (default MLP_CHUNK_TOKENS, 32768; None: all at once). The outputs are the same bits either way (the MLP is
    per token); the whole [tokens, 4C] hidden would be a large per-frame temporary of long sequences. merge:
    None (dense), HTTMConfig or FastVGGTConfig, applied to the global blocks listed in merge_layers (None: all of them); merge_schedule:
    per-layer (q, kv) kept fractions of an HTTM merge (`layer_merge`; None: `merge` everywhere). frame_axis:
    None, or the name of the context-mesh axis the frames are sharded over: global attention then runs
    frame-sharded and the DPT heads per shard (`frame_sharding()`; see httm_jax.ops.sharded and
    httm_jax.parallel.sharding.sharded_apply). frame_exchange: how frame-sharded global attention reaches every key,
    "all_gather" (each device gathers all (merged) keys / values) or "ring" (blocks passed between the devices
    with an online softmax: two blocks live, not all; dense and HTTM; httm_jax.ops.sharded).
    """

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100
    init_values: float = 0.01
    dino: DinoConfig = dataclasses.field(default_factory=DinoConfig)
    camera_head: CameraHeadConfig = dataclasses.field(default_factory=CameraHeadConfig)
    dpt: DPTHeadConfig = dataclasses.field(default_factory=lambda: DPTHeadConfig(dim_in=2048))
    track_head: TrackHeadConfig = dataclasses.field(default_factory=TrackHeadConfig)
    enable_camera: bool = True
    enable_depth: bool = True
    enable_point: bool = True
    enable_track: bool = True
    dtype: str = "float32"
    dpt_frames_chunk: int = 8
    kept_layers_dtype: str = "float32"
    offload_kept_layers: bool = False
    mlp_chunk_tokens: Optional[int] = MLP_CHUNK_TOKENS
    merge: MergeConfig = None
    merge_layers: Optional[tuple[int, ...]] = None
    frame_axis: Optional[str] = None
    merge_schedule: Optional[tuple[tuple[float, float], ...]] = None
    frame_exchange: str = "all_gather"

    def __post_init__(self):
        for name, lo in (("img_size", 1), ("patch_size", 1), ("embed_dim", 1), ("depth", 1), ("num_heads", 1),
                         ("num_register_tokens", 0), ("dpt_frames_chunk", 1)):
            check_int(name, getattr(self, name), lo)
        if self.img_size % self.patch_size:
            raise ValueError(f"img_size={self.img_size} must be a multiple of patch_size={self.patch_size} "
                             "(the pos-embed grid is img_size / patch_size on each side)")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim={self.embed_dim} must be divisible by num_heads={self.num_heads}")
        head_dim = self.embed_dim // self.num_heads
        if self.rope_freq > 0 and head_dim % 4:
            raise ValueError(f"2D RoPE needs a head dim divisible by 4; embed_dim / num_heads = {head_dim}")
        if self.kept_layers_dtype not in _DTYPES:
            raise ValueError(f"kept_layers_dtype={self.kept_layers_dtype!r} is unknown: choose one of "
                             f"{', '.join(_DTYPES)}")
        if self.mlp_chunk_tokens is not None:
            check_int("mlp_chunk_tokens", self.mlp_chunk_tokens, 1)
        if not isinstance(self.offload_kept_layers, bool):
            raise ValueError(f"offload_kept_layers must be True or False, got {self.offload_kept_layers!r}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"dtype={self.dtype!r} is unknown: choose one of {', '.join(_DTYPES)}")
        for name, cls in _NESTED.items():
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"{name} must be a {cls.__name__}, got {type(getattr(self, name)).__name__}")
        if self.dino.embed_dim != self.embed_dim:
            raise ValueError(f"dino.embed_dim={self.dino.embed_dim} must equal embed_dim={self.embed_dim}: the "
                             "aggregator consumes the DINO patch tokens directly")
        if self.dino.num_register_tokens != self.num_register_tokens:
            raise ValueError(f"dino.num_register_tokens={self.dino.num_register_tokens} must equal "
                             f"num_register_tokens={self.num_register_tokens}")
        for name in ("dpt", "track_head"):
            if getattr(self, name).patch_size != self.patch_size:
                raise ValueError(f"{name}.patch_size={getattr(self, name).patch_size} must equal "
                                 f"patch_size={self.patch_size}")
        two_c = 2 * self.embed_dim
        heads = (("camera_head", self.enable_camera, self.camera_head.dim_in),
                 ("dpt", self.enable_depth or self.enable_point, self.dpt.dim_in),
                 ("track_head", self.enable_track, self.track_head.dim_in))
        for name, on, dim_in in heads:
            if on and dim_in != two_c:
                raise ValueError(f"{name}.dim_in={dim_in} must be 2 * embed_dim = {two_c}")
        for name, on, idx in (("dpt", self.enable_depth or self.enable_point, self.dpt.intermediate_layer_idx),
                              ("track_head", self.enable_track, self.track_head.intermediate_layer_idx)):
            bad = [i for i in idx if not (isinstance(i, int) and 0 <= i < self.depth)]
            if on and bad:
                raise ValueError(f"{name}.intermediate_layer_idx has layers {bad} outside 0..{self.depth - 1}")
        self.global_attention()  # validates merge and frame_axis
        if self.merge_layers is not None:
            if not isinstance(self.merge_layers, tuple):
                raise ValueError(f"merge_layers must be a tuple of global block indices or None, got "
                                 f"{self.merge_layers!r}")
            bad = [i for i in self.merge_layers if not (isinstance(i, int) and 0 <= i < self.depth)]
            if bad:
                raise ValueError(f"merge_layers has layers {bad} outside 0..{self.depth - 1}")
        if self.merge_schedule is not None:
            sch = self.merge_schedule
            if not isinstance(self.merge, HTTMConfig):
                raise ValueError("merge_schedule sets HTTM's per-layer (q, kv) kept fractions: it needs "
                                 "merge=HTTMConfig(...)")
            if not (isinstance(sch, tuple) and len(sch) == self.depth
                    and all(isinstance(p, tuple) and len(p) == 2 for p in sch)):
                raise ValueError(f"merge_schedule must be a tuple of {self.depth} (q, kv) pairs (one per global "
                                 f"layer; merge_layers still chooses which merge), got {sch!r}")
            for p in sch:
                with_keep_fractions(self.merge, *p)  # validates the fractions

    # ---------------------------------------------------------------- derived
    def layer_merge(self, i: int, merge: MergeConfig = None):
        """The merge config of global layer i: None (dense: no merge, or i not in merge_layers), the merge, or
        with merge_schedule the merge set to that layer's (q, kv) kept fractions. `merge`: the merge to place
        (default `self.merge`; the aggregator passes the one of the attention strategy it was handed)."""
        merge = self.merge if merge is None else merge
        if merge is None or (self.merge_layers is not None and i not in self.merge_layers):
            return None
        if self.merge_schedule is None:
            return merge
        if not isinstance(merge, HTTMConfig):
            raise ValueError("merge_schedule sets HTTM's per-layer (q, kv) kept fractions: the merge must be an "
                             f"HTTMConfig, got {type(merge).__name__}")
        return with_keep_fractions(merge, *self.merge_schedule[i])

    @property
    def compute_dtype(self):
        """The dtype of the matmuls and attention: jnp.bfloat16 with dtype "bfloat16", else jnp.float32."""
        return jnp.bfloat16 if self.dtype == "bfloat16" else jnp.float32

    def depth_head_config(self) -> DPTHeadConfig:
        """Depth head: 2 channels (depth, conf), exp / 1 + exp."""
        return dataclasses.replace(self.dpt, patch_size=self.patch_size, output_dim=2, activation="exp",
                                   conf_activation="expp1", feature_only=False, down_ratio=1, pos_embed=True)

    def point_head_config(self) -> DPTHeadConfig:
        """Point head: 4 channels (xyz, conf), sign * expm1(|x|) / 1 + exp."""
        return dataclasses.replace(self.dpt, patch_size=self.patch_size, output_dim=4, activation="inv_log",
                                   conf_activation="expp1", feature_only=False, down_ratio=1, pos_embed=True)

    def global_attention(self) -> GlobalAttention:
        """The attention strategy of the merging global blocks (merge, on one device or frame-sharded)."""
        return GlobalAttention(self.merge, self.frame_axis, self.frame_exchange)

    def frame_sharding(self) -> Optional[FrameSharding]:
        """The frame-sharding rule (None on one device)."""
        return None if self.frame_axis is None else FrameSharding(self.frame_axis)

    def output_layers(self) -> tuple[int, ...]:
        """Aggregator layers the enabled heads read (the camera head reads the last one)."""
        layers: set[int] = set()
        if self.enable_camera:
            layers.add(self.depth - 1)
        if self.enable_depth or self.enable_point:
            layers.update(self.dpt.intermediate_layer_idx)
        if self.enable_track:
            layers.update(self.track_head.intermediate_layer_idx)
        return tuple(sorted(layers))

    # ---------------------------------------------------------------- (de)serialisation
    def to_dict(self) -> dict:
        """JSON-able dict (tuples as lists; merge as {"type": "HTTMConfig" | "FastVGGTConfig", ...})."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "merge":
                v = None if v is None else {"type": type(v).__name__, **_jsonable(dataclasses.asdict(v))}
            elif dataclasses.is_dataclass(v):
                v = _jsonable(dataclasses.asdict(v))
            else:
                v = _jsonable(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "VGGTConfig":
        """Inverse of `to_dict`; unknown keys raise a ValueError naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown VGGTConfig keys {unknown}; known keys: {sorted(names)}")
        kw = dict(d)
        # the fields the user wrote first: derived ones (camera_head.dim_in = 2 * embed_dim, ...) would
        # otherwise be blamed for a bad top-level value
        for name, lo in (("img_size", 1), ("patch_size", 1), ("embed_dim", 1), ("depth", 1), ("num_heads", 1),
                         ("num_register_tokens", 0), ("dpt_frames_chunk", 1)):
            if name in kw:
                check_int(name, kw[name], lo)
        for name, sub in _NESTED.items():
            if name in kw and isinstance(kw[name], Mapping):
                kw[name] = _build(sub, kw[name], prefix=name)
        if kw.get("merge") is not None and isinstance(kw["merge"], Mapping):
            m = dict(kw["merge"])
            kind = m.pop("type", None)
            if kind not in _MERGE_TYPES:
                raise ValueError(f"merge.type={kind!r} is unknown: choose one of {', '.join(_MERGE_TYPES)}")
            kw["merge"] = _build(_MERGE_TYPES[kind], m, prefix="merge")
        if kw.get("merge_layers") is not None:
            kw["merge_layers"] = tuple(kw["merge_layers"])
        if kw.get("merge_schedule") is not None:
            kw["merge_schedule"] = _tuplify(kw["merge_schedule"])
        return cls(**kw)

    @classmethod
    def from_reference_dict(cls, d: Mapping[str, Any], **overrides) -> "VGGTConfig":
        """Config from reference constructor arguments: the golden tiny/config.json, or the config.json that
        the official model's hub mixin writes (VGGT's init arguments: img_size, patch_size, embed_dim,
        enable_camera / enable_point / enable_depth / enable_track).

        Missing nested sections keep their defaults, except that the heads' dim_in (2 * embed_dim) and
        patch_size follow the top level when a section omits them (the reference derives them so);
        `overrides` set any other field (e.g. enable_track=False). Unknown keys raise a ValueError naming them.
        """
        d = dict(d)
        embed = d.get("embed_dim", cls.embed_dim)
        for name in ("camera_head", "dpt", "track_head"):
            sec = dict(d.get(name, {}))
            sec.setdefault("dim_in", 2 * embed)
            if name != "camera_head":
                sec.setdefault("patch_size", d.get("patch_size", cls.patch_size))
            d[name] = sec
        d.update(overrides)
        return cls.from_dict(d)


def _jsonable(v: Any) -> Any:
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    return v


def _build(cls: type, d: Mapping[str, Any], prefix: str) -> Any:
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"unknown {prefix} keys {unknown}; known keys: {sorted(names)}")
    kw = {k: (tuple(_tuplify(x) for x in v) if isinstance(v, list) else v) for k, v in d.items()}
    return cls(**kw)


def _tuplify(v: Any) -> Any:
    return tuple(_tuplify(x) for x in v) if isinstance(v, list) else v


# -------------------------------------------------------------------- input checks
def _check_image_values(images: Any, check_traced: bool = False) -> Array:
    """Integer / bool images are refused (0..255 would pass as 255x too bright); concrete (not traced) float
    images are checked for NaN / Inf and the [0, 1] range (httm_jax.utils.preprocess.check_image_array).

    Traced images (under jax.jit) have no values to look at: only their dtype and shape are checked, unless
    check_traced, which adds a checkify check of the same rules (see jit_checked)."""
    dt = jnp.dtype(getattr(images, "dtype", jnp.float32))
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"images have dtype {dt}: the model takes float RGB in [0, 1]; convert integer images "
                         "with httm_jax.utils.preprocess.check_image_array (uint8 / 255, uint16 / 65535)")
    if isinstance(images, jax.core.Tracer):
        if check_traced:
            from jax.experimental import checkify

            x = images.astype(jnp.float32)
            bad = jnp.sum(~jnp.isfinite(x))
            lo, hi = jnp.min(jnp.where(jnp.isfinite(x), x, 0.0)), jnp.max(jnp.where(jnp.isfinite(x), x, 0.0))
            checkify.check(bad == 0, "images hold {n} NaN/Inf values: every output would be NaN; fix or drop "
                           "those frames", n=bad)
            checkify.check((lo >= 0.0) & (hi <= 1.0), "images range {lo}..{hi} lies outside [0, 1] (0..255? divide "
                           "by 255): VGGT takes RGB in [0, 1]", lo=lo, hi=hi)
        return images
    from httm_jax.utils.preprocess import check_image_array

    return jnp.asarray(check_image_array(images))


def check_inputs(images: Any, query_points: Any, patch_size: int, check_traced: bool = False
                 ) -> tuple[Array, Optional[Array]]:
    """Validate and batch the inputs: images -> [B, S, H, W, 3] float32; query points -> [B, N, 2] or None.
    check_traced: also check traced image values (a checkify check; see jit_checked)."""
    shape = tuple(getattr(images, "shape", ()))
    if len(shape) not in (4, 5):
        raise ValueError(f"images must be [B, S, H, W, 3] or [S, H, W, 3] (channels-last, values in [0, 1]); "
                         f"got shape {shape}")
    if shape[-1] != 3:
        hint = ""
        if len(shape) >= 3 and shape[-3] == 3:
            hint = " (this looks like torch layout [..., 3, H, W]: move channels last with jnp.moveaxis(x, -3, -1))"
        raise ValueError(f"images must have 3 RGB channels in the last axis; got shape {shape}{hint}")
    images = _check_image_values(images, check_traced)
    if images.ndim == 4:
        images = images[None]
    b, s, h, w, _ = images.shape
    if b == 0 or s == 0:
        raise ValueError(f"images hold an empty sequence (shape {shape}): pass at least one frame")
    if h == 0 or w == 0 or h % patch_size or w % patch_size:
        raise ValueError(f"image height and width must be positive multiples of the patch size {patch_size}; got "
                         f"{h}x{w}: resize or crop (e.g. httm_jax.utils.preprocess.load_and_preprocess_images)")
    images = images.astype(jnp.float32)
    if query_points is None:
        return images, None
    qshape = tuple(getattr(query_points, "shape", ()))
    if len(qshape) not in (2, 3) or qshape[-1] != 2:
        raise ValueError(f"query_points must be [B, N, 2] or [N, 2] pixel coordinates (x, y); got shape {qshape}")
    query_points = jnp.asarray(query_points, jnp.float32)
    if query_points.ndim == 2:
        query_points = query_points[None]
    if query_points.shape[0] != b:
        raise ValueError(f"query_points batch {query_points.shape[0]} does not match the images batch {b}")
    if query_points.shape[1] == 0:
        raise ValueError("query_points holds no points: pass at least one (x, y) or None")
    return images, query_points


# -------------------------------------------------------------------- model
class VGGT(nn.Module):
    """images [B, S, H, W, 3] (or [S, H, W, 3]) in [0, 1], optional query_points [B, N, 2] (or [N, 2]) in
    pixels (x, y) -> dict of predictions:

      pose_enc [B, S, 9] and pose_enc_list (one per camera iteration)      (enable_camera)
      depth [B, S, H, W, 1], depth_conf [B, S, H, W]                       (enable_depth)
      world_points [B, S, H, W, 3], world_points_conf [B, S, H, W]          (enable_point)
      track [B, S, N, 2], vis [B, S, N], conf [B, S, N]                     (enable_track and query points)
      images [B, S, H, W, 3] (the batched input, as the reference returns it; return_images=False leaves it out)

    The forward pass is its steps, each callable alone with `model.apply(params, ..., method=...)` (only the
    params of the step's submodule are read; httm_jax.run.StagedForward compiles them one by one):
    `aggregate` (images -> the kept layers), `camera` (camera tokens -> pose encodings), `depth` / `points`
    (layers + images -> map and confidence) and `track`.
    """

    config: VGGTConfig = dataclasses.field(default_factory=VGGTConfig)

    def setup(self):
        cfg = self.config
        self.aggregator = Aggregator(cfg, cfg.output_layers(), global_attention=cfg.global_attention(),
                                     kept_buffer=True)
        if cfg.enable_camera:
            self.camera_head = CameraHead(cfg.camera_head)
        if cfg.enable_depth:
            self.depth_head = DPTHead(cfg.depth_head_config())
        if cfg.enable_point:
            self.point_head = DPTHead(cfg.point_head_config())
        if cfg.enable_track:
            self.track_head = TrackHead(cfg.track_head)

    def __call__(self, images: Array, query_points: Optional[Array] = None, *, return_stats: bool = False,
                 return_aggregator: bool = False, check_traced: bool = False,
                 return_images: bool = True) -> dict[str, Any]:
        """return_stats: add `merge_stats` (per merging global layer, stacked: see Aggregator);
        return_aggregator: add `aggregator` = {layer: [B, S, P, 2C]} (the layers the heads read);
        return_images=False: leave out the `images` echo, an output buffer of its own under jit (2.4 MB a frame
        at 518x392; the caller has the images). Donating the images (`jax.jit(..., donate_argnums=1)`) lets
        XLA reuse their buffer for an output of the same shape: `world_points` without the echo.

        Input checks: eagerly (`model.apply(params, images)`) the images' dtype, shape, NaN / Inf and [0, 1]
        range are checked. Under `jax.jit(model.apply)` the values are traced: only dtype and shape are
        checked, so float images in 0..255, with NaN or negative values run and return garbage. To have them
        checked under jit use `jit_checked(model)` (a checkify check: one min / max / isfinite reduction of
        the images), or pass check_traced=True inside your own `checkify.checkify`. Query point values are
        never checked under jit. The CLI and httm_jax.run check the concrete images on the host before
        the compiled call (pipeline.check_batch)."""
        cfg = self.config
        images, query_points = check_inputs(images, query_points, cfg.patch_size, check_traced)
        tokens, merge_stats = self.aggregate(images, return_stats=True) if return_stats else (
            self.aggregate(images), None)
        preds: dict[str, Any] = {}
        if cfg.enable_camera:
            poses = self.camera(self.camera_tokens(tokens))
            preds["pose_enc"] = poses[-1]
            preds["pose_enc_list"] = poses
        if cfg.enable_depth:
            preds["depth"], preds["depth_conf"] = self.depth(tokens, images)
        if cfg.enable_point:
            preds["world_points"], preds["world_points_conf"] = self.points(tokens, images)
        if cfg.enable_track and (query_points is not None or self.is_initializing()):
            # init without query points still creates the track head's params (from one dummy point)
            queries = jnp.zeros((images.shape[0], 1, 2), jnp.float32) if query_points is None else query_points
            tracks, vis, conf = self.track(tokens, images, queries)
            if query_points is not None:
                preds["track"], preds["vis"], preds["conf"] = tracks[-1], vis, conf
        if return_images:
            preds["images"] = images
        if return_stats:
            preds["merge_stats"] = merge_stats
        if return_aggregator:
            preds["aggregator"] = tokens.as_dict()  # device copies if offloaded
        return preds

    # ---------------------------------------------------------------- steps
    def aggregate(self, images: Array, return_stats: bool = False) -> Any:
        """images [B, S, H, W, 3] float in [0, 1] (batched, checked: see check_inputs) -> the kept layers, a
        `KeptLayers` {layer: [B, S, P, 2C]} over the aggregator's buffer (in host memory with
        offload_kept_layers: each read is a device copy of what it read); return_stats: (that, merge stats)."""
        return self.aggregator(images, collect_stats=return_stats)

    def camera_tokens(self, tokens: Any) -> Array:
        """The camera head's input from the kept layers: token 0 of the last layer, [B, S, 1, 2C] (one slice of
        the buffer; reads no params, so it also runs outside `apply`)."""
        return tokens.tokens(self.config.depth - 1, 0, 1)

    def camera(self, camera_tokens: Array) -> list[Array]:
        """[B, S, 1, 2C] -> pose encodings [B, S, 9], one per trunk iteration (the last is `pose_enc`). The trunk
        attends over the S frames: global view (XLA partitions it if sharded)."""
        return self.camera_head(camera_tokens)

    def depth(self, tokens: Any, images: Array) -> tuple[Array, Array]:
        """Kept layers {layer: [B, S, P, 2C]} + images [B, S, H, W, 3] -> depth [B, S, H, W, 1], depth_conf
        [B, S, H, W], `config.dpt_frames_chunk` frames at a time."""
        return self._dpt(self.depth_head, tokens, images)

    def points(self, tokens: Any, images: Array) -> tuple[Array, Array]:
        """As `depth`: world_points [B, S, H, W, 3], world_points_conf [B, S, H, W]."""
        return self._dpt(self.point_head, tokens, images)

    def track(self, tokens: Any, images: Array, query_points: Array):
        """Kept layers + images + query_points [B, N, 2] -> (tracks: list of [B, S, N, 2], vis, conf [B, S, N])."""
        cfg = self.config
        layers = {i: tokens[i] for i in cfg.track_head.intermediate_layer_idx}
        self.track_head.check_inputs(images, query_points)
        psi = 1 + cfg.num_register_tokens
        fmaps = self.per_frame(self.track_head, layers, images, lambda m, t, i: m.feature_extractor(t, i, psi))
        # the tracker attends over time and samples frame 0's features: global view
        return self.track_head.track(query_points, fmaps)

    def _dpt(self, head: nn.Module, tokens: Any, images: Array) -> tuple[Array, Array]:
        cfg = self.config
        # unsharded: the head reads its chunks straight from the kept layers; under frame sharding it gets its
        # layers, split over the shards
        direct = cfg.frame_sharding() is None or self.is_initializing()
        layers = tokens if direct else {i: tokens[i] for i in head.config.intermediate_layer_idx}
        psi = 1 + cfg.num_register_tokens
        return self.per_frame(head, layers, images, lambda m, t, i: m(t, i, psi, frames_chunk=cfg.dpt_frames_chunk))

    def per_frame(self, head: nn.Module, tokens: Any, images: Array, call: Any) -> Any:
        """call(head, tokens, images) for a per-frame head (tokens {layer: [B, S, P, 2C]}, images
        [B, S, H, W, 3]; every output [B, S, ...]). Under frame sharding it runs on every shard's frames
        inside shard_map (`FrameSharding.per_frame`: no communication); otherwise, and at init, directly."""
        sharding = self.config.frame_sharding()
        if sharding is None or self.is_initializing():
            return call(head, tokens, images)
        unbound = head.clone(parent=None, name=None)
        return sharding.per_frame(lambda p, t, i: unbound.apply({"params": p}, t, i, method=call),
                                  self.variables["params"][head.name], tokens, images)


def jit_checked(model: "VGGT", **apply_kwargs: Any):
    """jax.jit(model.apply) that also checks the image values under jit (checkify, see VGGT.__call__):
    f(params, images, ...) -> outputs, raising ValueError (checkify.JaxRuntimeError) on NaN / Inf or values
    outside [0, 1]. The check costs one reduction over the images; the outputs are those of model.apply."""
    import functools

    from jax.experimental import checkify

    fn = jax.jit(checkify.checkify(functools.partial(model.apply, check_traced=True, **apply_kwargs),
                                   errors=checkify.user_checks))

    def run(params, images, *args, **kwargs):
        err, out = fn(params, images, *args, **kwargs)
        err.throw()
        return out

    return run


def abstract_params(config: VGGTConfig) -> dict:
    """{"params": tree of jax.ShapeDtypeStruct} of VGGT(config), via jax.eval_shape (nothing allocated)."""
    side = config.img_size
    images = jax.ShapeDtypeStruct((1, 2, side, side, 3), jnp.float32)
    model = VGGT(config)
    return jax.eval_shape(lambda rng, x: model.init(rng, x), jax.random.PRNGKey(0), images)


def random_params(config: VGGTConfig, seed: int = 0) -> dict:
    """Random weights of VGGT(config) without compiling `model.init` (numpy, float32; seconds for VGGT-1B).

    Speed does not depend on the weights' values, but merging and the heads need activations of a realistic
    scale: kernels N(0, 1/fan_in), norm scales 1, biases 0, LayerScale gammas 0.1, tokens and embeddings
    N(0, 0.02). Returns {"params": ...} with jax arrays, the tree of `abstract_params(config)`.
    """
    import numpy as np

    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed={seed!r} must be an integer >= 0 (a PRNG seed)")
    rng = np.random.default_rng(seed)

    def leaf(path, x):
        name = str(getattr(path[-1], "key", path[-1]))
        shape = tuple(x.shape)
        if name == "scale":
            v = np.ones(shape, np.float32)
        elif name in ("bias", "in_proj_bias"):
            v = np.zeros(shape, np.float32)
        elif name == "gamma":
            v = np.full(shape, 0.1, np.float32)
        elif name == "kernel" and len(shape) >= 2:  # Dense [.., in, out], Conv [kh, kw, in, out]
            fan_in = int(np.prod(shape[-4:-1])) if len(shape) == 4 else shape[-2]
            v = rng.standard_normal(shape, dtype=np.float32) * np.float32(fan_in ** -0.5)
        elif name in ("weight", "in_proj_weight") and len(shape) >= 2:  # torch layout [out | in, ...]
            v = rng.standard_normal(shape, dtype=np.float32) * np.float32(int(np.prod(shape[1:])) ** -0.5)
        else:
            v = rng.standard_normal(shape, dtype=np.float32) * np.float32(0.02)
        return jnp.asarray(v)

    return jax.tree_util.tree_map_with_path(leaf, abstract_params(config))
