"""One entry for a global-attention block: dense, HTTM or FastVGGT, chosen by the (static) merge config."""

from __future__ import annotations

from httm_jax.ops.attention import dense_attention
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
from httm_jax.ops.fastvggt import fastvggt_attention
from httm_jax.ops.httm import httm_attention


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
                              patch_hw=patch_hw)  # issue 17 hook: patch_hw for spatial_tile
    if isinstance(merge, FastVGGTConfig):
        return fastvggt_attention(q, k, v, x, num_frames=num_frames, patch_hw=patch_hw, config=merge,
                                  return_stats=return_stats)
    raise ValueError(f"merge={merge!r} is not supported: pass None (dense), an HTTMConfig or a FastVGGTConfig")
