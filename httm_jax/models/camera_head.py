"""VGGT's camera head (Flax Linen): iterative refinement of a 9-d pose encoding from the camera tokens.

Params under `camera_head`: `token_norm`, `trunk_norm`, `empty_pose_tokens` [1, 1, 9], `embed_pose`,
`poseLN_modulation_1` (torch Sequential(SiLU, Linear): the Linear is element 1), `trunk_0` .. `trunk_{depth-1}`
(one Block each, torch `trunk.i`; not stacked: see CameraHead) and `pose_branch` (Mlp fc1/fc2).
Encoding: [tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]; T and quaternion are linear, the FoVs go through ReLU.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import flax.linen as nn

from httm_jax.models.layers import Block, Mlp, layer_norm
from httm_jax.ops.config import check_int

Array = jax.Array
POSE_DIM = 9


@dataclasses.dataclass(frozen=True)
class CameraHeadConfig:
    """Sizes of the camera head (defaults: VGGT-1B). dim_in is 2 * the aggregator's embed_dim."""

    dim_in: int = 2048
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4

    def __post_init__(self):
        for name in ("dim_in", "trunk_depth", "num_heads", "num_iterations"):
            check_int(f"camera_head.{name}", getattr(self, name), 1)
        if self.dim_in % self.num_heads:
            raise ValueError(f"camera_head.dim_in={self.dim_in} must be divisible by camera_head.num_heads="
                             f"{self.num_heads}")


def activate_pose(enc: Array) -> Array:
    """Raw encoding [..., 9] -> activated: translation and quaternion linear, field of view ReLU."""
    return jnp.concatenate([enc[..., :7], jax.nn.relu(enc[..., 7:])], axis=-1)


class CameraHead(nn.Module):
    """tokens [B, S, P, dim_in] (the aggregator's last layer) -> list of num_iterations poses [B, S, 9].

    Each iteration embeds the running raw encoding (the learned empty pose on the first), modulates the
    normalised camera tokens adaLN-style (shift, scale, gate), runs the trunk (attention over the S
    frames, no qk-norm, no RoPE) and adds the predicted delta; the activated encoding is emitted.

    The trunk's blocks are separate params (`trunk_i`), not one stacked tree run by a scan like the
    aggregator's: the trunk sees S tokens, so it is bound by reading its weights (200 MB a 1B block, read
    num_iterations times), and XLA CPU copies any slice of a stacked weight before a dot (several times the
    cost of the dot itself for a [2, 2048] x [2048, 8192] product).
    """

    config: CameraHeadConfig
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, tokens: Array) -> list[Array]:
        c = self.config
        b, s = tokens.shape[:2]
        dim = c.dim_in
        cam = layer_norm("token_norm", 1e-5)(tokens[:, :, 0].astype(jnp.float32))  # [B, S, C]
        empty = self.param("empty_pose_tokens", nn.initializers.zeros, (1, 1, POSE_DIM), jnp.float32)
        embed = nn.Dense(dim, dtype=self.dtype, param_dtype=jnp.float32, name="embed_pose")
        modulation = nn.Dense(3 * dim, dtype=self.dtype, param_dtype=jnp.float32, name="poseLN_modulation_1")
        adaln = layer_norm("adaln_norm", 1e-6, use_affine=False)
        trunk_norm = layer_norm("trunk_norm", 1e-5)
        branch = Mlp(dim // 2, POSE_DIM, dtype=self.dtype, name="pose_branch")
        trunk = [Block(c.num_heads, mlp_ratio=c.mlp_ratio, qk_norm=False, init_values=c.init_values, norm_eps=1e-5,
                       dtype=self.dtype, name=f"trunk_{i}") for i in range(c.trunk_depth)]

        normed = adaln(cam)
        pred = None
        out = []
        for _ in range(c.num_iterations):
            source = jnp.broadcast_to(empty, (b, s, POSE_DIM)) if pred is None else pred
            shift, scale, gate = jnp.split(modulation(jax.nn.silu(embed(source))).astype(jnp.float32), 3, -1)
            x = gate * (normed * (1.0 + scale) + shift) + cam
            for block in trunk:  # trunk_depth blocks (4), each read once per iteration
                x = block(x)
            delta = branch(trunk_norm(x)).astype(jnp.float32)
            pred = delta if pred is None else pred + delta
            out.append(activate_pose(pred))
        return out
