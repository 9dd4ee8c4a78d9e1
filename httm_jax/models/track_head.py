"""VGGT's track head in Flax Linen: a DPT feature extractor + the iterative track predictor.

Checkpoint naming (`track_head.*`): `feature_extractor` (a feature-only DPTHead, down ratio 2, no
pos-embed) and `tracker` (see track_modules.TrackerPredictor).
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from httm_jax.models._validate import int_tuple
from httm_jax.ops.config import check_int
from httm_jax.models.dpt_head import DPTHead, DPTHeadConfig
from httm_jax.models.track_modules import TrackerPredictor


def _positive_int(name: str, value, lo: int = 1) -> None:
    check_int(f"TrackHeadConfig.{name}", value, lo)


@dataclasses.dataclass(frozen=True)
class TrackHeadConfig:
    """Constructor arguments of VGGT's TrackHead; the defaults give VGGT-1B.

    dim_in: channels of the aggregator tokens (2 * embed_dim). features: width of the feature maps (the
    predictor's latent size). iters: refinement iterations. stride: feature-map stride of the predictor
    (the DPT extractor halves the image, so 2). corr_levels / corr_radius: correlation pyramid depth and
    window radius. hidden_size / tracker_depth / num_heads: the update transformer (time and space depth are
    equal). out_channels / intermediate_layer_idx: the DPT extractor's levels. num_virtual_tracks, max_scale
    (flow normaliser) and predict_conf are fixed in VGGT.
    """

    dim_in: int = 2048
    patch_size: int = 14
    features: int = 128
    iters: int = 4
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384
    tracker_depth: int = 6
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    intermediate_layer_idx: tuple[int, int, int, int] = (4, 11, 17, 23)
    num_heads: int = 8
    num_virtual_tracks: int = 64
    max_scale: int = 518
    predict_conf: bool = True

    def __post_init__(self):
        for name in ("out_channels", "intermediate_layer_idx"):
            object.__setattr__(self, name, int_tuple("TrackHeadConfig", name, getattr(self, name)))
        for name in ("dim_in", "patch_size", "features", "iters", "stride", "corr_levels", "hidden_size",
                     "tracker_depth", "num_heads", "num_virtual_tracks", "max_scale"):
            _positive_int(name, getattr(self, name))
        _positive_int("corr_radius", self.corr_radius, lo=0)
        if self.features % 2:
            raise ValueError(f"TrackHeadConfig.features={self.features} must be even (the flow embedding "
                             "uses features // 2 per axis)")
        if self.hidden_size % self.num_heads:
            raise ValueError(f"TrackHeadConfig.hidden_size={self.hidden_size} must be divisible by "
                             f"num_heads={self.num_heads}")
        if (3 * self.features + 4) % 4:
            raise ValueError(f"TrackHeadConfig.features={self.features}: the 2-D position embedding of width "
                             "3 * features + 4 needs features divisible by 4")

    @classmethod
    def from_dict(cls, d: Mapping) -> "TrackHeadConfig":
        """Build from a mapping such as golden config.json's `track_head` (unknown keys are an error)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown TrackHeadConfig keys {unknown}; known: {sorted(names)}")
        return cls(**dict(d))

    def feature_extractor_config(self) -> DPTHeadConfig:
        """The DPT head in feature-only mode (down ratio 2, no pos-embed) that feeds the predictor."""
        return DPTHeadConfig(
            dim_in=self.dim_in, patch_size=self.patch_size, features=self.features,
            out_channels=self.out_channels, intermediate_layer_idx=self.intermediate_layer_idx,
            pos_embed=False, feature_only=True, down_ratio=2,
        )


class TrackHead(nn.Module):
    """Tracks query points of frame 0 through all frames.

    __call__(tokens_by_layer, images, patch_start_idx, query_points, iters=None):
      tokens_by_layer: {layer index: [B, S, P, dim_in]} aggregator outputs (the DPT layers are read).
      images: [B, S, H, W, 3] channels-last in [0, 1] (only the shape is used).
      patch_start_idx: static int, special tokens per frame.
      query_points: [B, N, 2] pixel coordinates (x, y) in frame 0.
      iters: refinement iterations (static; default config.iters).
    Returns (coord_preds: list of `iters` arrays [B, S, N, 2] in pixels, the last being VGGT's `track`;
    vis [B, S, N] and conf [B, S, N] in (0, 1), conf None if predict_conf is False).
    """

    config: TrackHeadConfig = TrackHeadConfig()

    def setup(self):
        cfg = self.config
        self.feature_extractor = DPTHead(cfg.feature_extractor_config())
        self.tracker = TrackerPredictor(
            latent_dim=cfg.features, hidden_size=cfg.hidden_size, depth=cfg.tracker_depth,
            num_heads=cfg.num_heads, stride=cfg.stride, corr_levels=cfg.corr_levels,
            corr_radius=cfg.corr_radius, num_virtual_tracks=cfg.num_virtual_tracks,
            max_scale=cfg.max_scale, predict_conf=cfg.predict_conf,
        )

    def __call__(self, tokens_by_layer: Mapping[int, jax.Array], images: jax.Array, patch_start_idx: int,
                 query_points: jax.Array, iters: int | None = None):
        self.check_inputs(images, query_points)
        fmaps = self.feature_extractor(tokens_by_layer, images, patch_start_idx)  # [B, S, H/2, W/2, C]
        return self.track(query_points, fmaps, iters)

    def check_inputs(self, images: jax.Array, query_points: jax.Array) -> None:
        """ValueError unless images is [B, S, H, W, 3] and query_points [B, N >= 1, 2]."""
        if images.ndim != 5 or images.shape[-1] != 3:
            raise ValueError(f"images must be [B, S, H, W, 3] (channels-last), got shape {tuple(images.shape)}")
        b = images.shape[0]
        qshape = tuple(query_points.shape)
        if len(qshape) != 3 or qshape[-1] != 2 or qshape[0] != b:
            hint = " (add the batch axis: query_points[None])" if len(qshape) == 2 and qshape[-1] == 2 else ""
            raise ValueError(f"query_points must be [B, N, 2] pixel coordinates (x, y) with B={b} as in images, "
                             f"got shape {qshape}{hint}")
        if qshape[1] < 1:
            raise ValueError("query_points holds no points (N = 0): pass at least one [x, y]")

    def track(self, query_points: jax.Array, fmaps: jax.Array, iters: int | None = None):
        """The tracker on the feature maps fmaps [B, S, H/2, W/2, C] (see the class doc for the outputs)."""
        cfg = self.config
        iters = cfg.iters if iters is None else iters
        check_int("iters", iters, 1)
        query_points = jnp.asarray(query_points, jnp.result_type(fmaps.dtype, jnp.float32))
        preds, vis, conf = self.tracker(query_points, fmaps, int(iters))
        return [preds[i] for i in range(int(iters))], vis, conf
