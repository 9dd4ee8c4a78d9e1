"""DINOv2 ViT (VGGT's patch embedding: ViT-L/14 with 4 register tokens) in Flax Linen.

Param names mirror the checkpoint under `aggregator.patch_embed`: `patch_embed/proj` (the 14x14 stride-14
conv), `cls_token`, `register_tokens`, `mask_token` (unused at inference, kept so every key maps),
`pos_embed`, `blocks` (stacked, leading axis = depth) and `norm`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import jax
import jax.numpy as jnp
import flax.linen as nn

from httm_jax.models.layers import Block, layer_norm, run_stacked, stacked_param
from httm_jax.ops.config import check_int

Array = jax.Array
DINO_NORM_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class DinoConfig:
    """Sizes of the DINOv2 patch embedding (defaults: ViT-L/14 with 4 registers, as in VGGT-1B).

    interpolate_antialias / interpolate_offset: how the pos-embed grid is resized to other patch grids;
    only the antialiased bicubic resize (VGGT's setting) is implemented.
    """

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0
    init_values: float = 1.0

    def __post_init__(self):
        for name in ("embed_dim", "depth", "num_heads"):
            check_int(f"dino.{name}", getattr(self, name), 1)
        if self.embed_dim % self.num_heads:
            raise ValueError(f"dino.embed_dim={self.embed_dim} must be divisible by dino.num_heads="
                             f"{self.num_heads}")
        if not isinstance(self.num_register_tokens, int) or self.num_register_tokens < 0:
            raise ValueError(f"dino.num_register_tokens={self.num_register_tokens!r} must be an integer >= 0")
        if not self.interpolate_antialias:
            raise ValueError("dino.interpolate_antialias=False is not supported: only the antialiased bicubic "
                             "pos-embed resize (VGGT's setting) is implemented")
        if not 0.0 <= self.interpolate_offset < 1.0:
            raise ValueError(f"dino.interpolate_offset={self.interpolate_offset!r} must lie in [0, 1)")


def resize_pos_embed(grid: Array, h: int, w: int, offset: float = 0.0) -> Array:
    """Antialiased bicubic resize (a = -0.5, half-pixel centres, fp32) of a pos grid [M, M, C] -> [h, w, C].

    Matches torch's `interpolate(mode="bicubic", antialias=True)`; with `offset` the sampling scale is
    (h + offset) / M as torch's scale-factor path.
    """
    m = grid.shape[0]
    scale = jnp.array([(h + offset) / m, (w + offset) / m], dtype=jnp.float32)
    return jax.image.scale_and_translate(
        grid.astype(jnp.float32), (h, w, grid.shape[-1]), (0, 1), scale, jnp.zeros(2, jnp.float32),
        method="cubic", antialias=True,
    )


class PatchEmbed(nn.Module):
    """Non-overlapping patch conv: x [N, H, W, 3] -> [N, (H/p)*(W/p), C] (row-major patches)."""

    embed_dim: int
    patch_size: int = 14
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        p = self.patch_size
        y = nn.Conv(self.embed_dim, (p, p), strides=(p, p), padding="VALID", dtype=self.dtype,
                    param_dtype=jnp.float32, name="proj")(x)
        n, h, w, c = y.shape
        return y.reshape(n, h * w, c)


class DinoViT(nn.Module):
    """DINOv2 ViT. x [N, H, W, 3] (already mean/std normalised) -> normalised patch tokens [N, h*w, C].

    Tokens are [cls, registers, patches]; the pos-embed (a 37x37 grid for img_size 518) is added to cls and
    patches before the registers are inserted, resized for any other patch grid. The final LayerNorm's
    output keeps only the patch tokens (cls and registers are dropped, as VGGT does).
    """

    config: DinoConfig
    img_size: int = 518
    patch_size: int = 14
    dtype: Any = jnp.float32
    mlp_chunk_tokens: Optional[int] = None  # the blocks' MLPs run on this many tokens at a time (layers.Block)

    def block(self) -> Block:
        c = self.config
        return Block(c.num_heads, mlp_ratio=c.mlp_ratio, qk_norm=False, init_values=c.init_values,
                     norm_eps=DINO_NORM_EPS, dtype=self.dtype, mlp_chunk_tokens=self.mlp_chunk_tokens, parent=None)

    @nn.compact
    def __call__(self, x: Array) -> Array:
        c = self.config
        dim, reg = c.embed_dim, c.num_register_tokens
        n, height, width, _ = x.shape
        h, w = height // self.patch_size, width // self.patch_size
        m = self.img_size // self.patch_size
        init = nn.initializers.normal(1e-6)
        cls_token = self.param("cls_token", init, (1, 1, dim), jnp.float32)
        pos_embed = self.param("pos_embed", nn.initializers.normal(0.02), (1, 1 + m * m, dim), jnp.float32)
        self.param("mask_token", nn.initializers.zeros, (1, dim), jnp.float32)  # masking is training-only

        tokens = PatchEmbed(dim, self.patch_size, dtype=self.dtype, name="patch_embed")(x).astype(jnp.float32)
        patch_pos = pos_embed[0, 1:]
        if (h, w) != (m, m):
            patch_pos = resize_pos_embed(patch_pos.reshape(m, m, dim), h, w, c.interpolate_offset)
            patch_pos = patch_pos.reshape(h * w, dim)
        tokens = tokens + patch_pos[None]
        parts = [jnp.broadcast_to(cls_token + pos_embed[:, :1], (n, 1, dim))]
        if reg:
            reg_tokens = self.param("register_tokens", init, (1, reg, dim), jnp.float32)
            parts.append(jnp.broadcast_to(reg_tokens, (n, reg, dim)))
        tokens = jnp.concatenate(parts + [tokens], axis=1)  # [N, 1 + reg + h*w, C]

        block = self.block()
        blocks = stacked_param(self, "blocks", block, c.depth, jnp.zeros((1, 1, dim), jnp.float32))
        tokens = run_stacked(block, blocks, tokens)
        tokens = layer_norm("norm", DINO_NORM_EPS)(tokens)
        return tokens[:, 1 + reg:]

