"""2D rotary position embedding (RoPE) of VGGT's frame and global attention.

Each patch token has a position (row + 1, col + 1) in its frame's patch grid; the camera and register
tokens sit at (0, 0). The head dimension E is split in halves: the first half is rotated by the row, the
second by the column. Inside a half of size F the rotate-half convention pairs feature d with d + F/2 and
feature pair i turns by angle pos * base^(-2i/F). No frame index enters: the same patch position gets the
same rotation in every frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def grid_positions(h: int, w: int, num_special: int) -> np.ndarray:
    """Positions of one frame's tokens: [num_special + h*w, 2] int32 (row, col).

    Special tokens first at (0, 0), then the patches in row-major order at (row + 1, col + 1).
    """
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    patches = np.stack([rows.reshape(-1), cols.reshape(-1)], axis=-1) + 1
    special = np.zeros((num_special, 2), dtype=np.int64)
    return np.concatenate([special, patches], axis=0).astype(np.int32)


def rope_tables(pos: Array, head_dim: int, base: float = 100.0) -> tuple[Array, Array]:
    """cos, sin tables [L, E] (float32) for positions pos [L, 2] (row, col) and head dim E (E % 4 == 0)."""
    if head_dim % 4:
        raise ValueError(f"2D RoPE needs a head dim divisible by 4, got {head_dim}")
    f = head_dim // 2
    inv_freq = 1.0 / jnp.power(jnp.float32(base), jnp.arange(0, f, 2, dtype=jnp.float32) / f)  # [F/2]
    pos = jnp.asarray(pos).astype(jnp.float32)
    ang = pos[:, :, None] * inv_freq  # [L, 2, F/2]
    ang = jnp.concatenate([ang, ang], axis=-1).reshape(pos.shape[0], head_dim)  # [L, E]
    return jnp.cos(ang), jnp.sin(ang)


def apply_rope_2d(x: Array, cos: Array, sin: Array) -> Array:
    """Rotate x [..., L, E] by the tables cos, sin [L, E] (from `rope_tables`); returns x's shape and dtype."""
    e = x.shape[-1]
    xs = x.reshape(*x.shape[:-1], 2, 2, e // 4)  # [..., L, axis(row/col), half, F/2]
    rot = jnp.stack([-xs[..., 1, :], xs[..., 0, :]], axis=-2).reshape(x.shape)
    return (x * cos + rot * sin).astype(x.dtype)
