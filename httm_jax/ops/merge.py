"""One entry for a global-attention block: dense, HTTM or FastVGGT, on one device or frame-sharded.

`merge_attention` chooses the op by the (static) merge config; `GlobalAttention` is the strategy a model is
built with (merge config + optional frame axis), handed down to `httm_jax.models.layers.Attention` as its
`attention_fn`, the way Flax attention modules take an attention function.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Union

from httm_jax.ops.attention import dense_attention
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
from httm_jax.ops.fastvggt import fastvggt_attention
from httm_jax.ops.httm import httm_attention
from httm_jax.ops.sharded import FrameSharding, check_exchange, frame_sharded_attention

MergeConfig = Union[HTTMConfig, FastVGGTConfig, None]


def merge_attention(q, k, v, x=None, *, merge=None, num_frames: int, patch_hw=None, return_stats: bool = False):
    """Global attention with optional token merging.

    q, k, v [B, H, L, E] after q/k norm and RoPE; x [B, L, C]: the block's normalised input (FastVGGT's
    similarity; unused otherwise); num_frames S with L = S * P; patch_hw: (rows, cols) of a frame's patch
    grid (FastVGGT; HTTM with spatial_tile). merge: None -> dense attention; HTTMConfig -> `httm_attention`; FastVGGTConfig ->
    `fastvggt_attention`. Returns [B, H, L, E] (and a stats dict with return_stats; {} for dense).
    """
    if merge is None:
        out = dense_attention(q, k, v)
        return (out, {}) if return_stats else out
    if isinstance(merge, HTTMConfig):
        return httm_attention(q, k, v, num_frames=num_frames, config=merge, return_stats=return_stats,
                              patch_hw=patch_hw)  # patch_hw: for spatial_tile
    if isinstance(merge, FastVGGTConfig):
        return fastvggt_attention(q, k, v, x, num_frames=num_frames, patch_hw=patch_hw, config=merge,
                                  return_stats=return_stats)
    raise ValueError(f"merge={merge!r} is not supported: pass None (dense), an HTTMConfig or a FastVGGTConfig")



@dataclasses.dataclass(frozen=True)
class GlobalAttention:
    """The global-attention strategy of a model: what it runs (merge: None dense, HTTMConfig, FastVGGTConfig)
    and where (frame_axis: None on the default device, or the context-mesh axis the frames are split over,
    `httm_jax.ops.sharded.frame_sharded_attention`). Frozen and hashable: static under jit.

    Called like `merge_attention`: fn(q, k, v, x, *, num_frames, patch_hw, return_stats=False), q, k, v
    [B, H, L, E], x [B, L, C] -> [B, H, L, E] (and a stats dict with return_stats).
    """

    merge: MergeConfig = None
    frame_axis: Optional[str] = None
    frame_exchange: str = "all_gather"  # frame-sharded: "all_gather" or "ring" (httm_jax.ops.sharded)

    def __post_init__(self):
        if self.merge is not None and not isinstance(self.merge, (HTTMConfig, FastVGGTConfig)):
            raise ValueError(f"merge must be None, an HTTMConfig or a FastVGGTConfig, got {type(self.merge).__name__}")
        if self.frame_axis is not None:
            FrameSharding(self.frame_axis)  # validates the axis name
        check_exchange(self.frame_exchange, self.merge)

    def without_merge(self) -> "GlobalAttention":
        """Dense attention with the same placement (the global blocks that do not merge)."""
        return dataclasses.replace(self, merge=None)

    def __call__(self, q, k, v, x=None, *, num_frames: int, patch_hw=None, return_stats: bool = False):
        if self.frame_axis is None:
            return merge_attention(q, k, v, x, merge=self.merge, num_frames=num_frames, patch_hw=patch_hw,
                                   return_stats=return_stats)
        if return_stats:
            raise ValueError("merge stats (return_stats=True) are not collected under frame sharding: "
                             "run the single-device model for stats, or drop return_stats")
        return frame_sharded_attention(q, k, v, x, merge=self.merge, num_frames=num_frames, patch_hw=patch_hw,
                                       axis=self.frame_axis, exchange=self.frame_exchange)
