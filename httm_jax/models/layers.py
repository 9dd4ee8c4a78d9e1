"""Transformer building blocks of VGGT in Flax Linen: LayerScale, Mlp, Attention, Block, stacked blocks.

Submodule and parameter names mirror the PyTorch checkpoint (`norm1`, `attn/qkv`, `attn/q_norm`, `ls1/gamma`,
`mlp/fc1`, ...) so that `httm_jax.weights.keys` maps keys by rule.

Precision: `dtype` is the compute dtype of matmuls and attention (float32 or bfloat16); LayerNorms, RoPE,
LayerScale and the residual stream always run in float32, parameters are stored in float32.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import flax.linen as nn

from httm_jax.models.rope import apply_rope_2d, rope_tables
from httm_jax.ops.attention import dense_attention
from httm_jax.utils.chunks import chunk_start, num_chunks

Array = jax.Array


def layer_norm(name: str, eps: float, *, use_affine: bool = True) -> nn.LayerNorm:
    """LayerNorm computed in float32 with the two-pass variance (as torch does). Must run inside compact."""
    return nn.LayerNorm(
        epsilon=eps,
        use_scale=use_affine,
        use_bias=use_affine,
        dtype=jnp.float32,
        param_dtype=jnp.float32,
        use_fast_variance=False,
        name=name,
    )


class LayerScale(nn.Module):
    """x * gamma, gamma a learned per-channel vector ([C]); computed in float32."""

    init_values: float = 1e-5

    @nn.compact
    def __call__(self, x: Array) -> Array:
        gamma = self.param("gamma", nn.initializers.constant(self.init_values), (x.shape[-1],), jnp.float32)
        return x.astype(jnp.float32) * gamma


class Mlp(nn.Module):
    """fc1 -> exact (erf) GELU -> fc2. x [..., C_in] -> [..., out_features or C_in]."""

    hidden_features: int
    out_features: Optional[int] = None
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: Array) -> Array:
        out = self.out_features or x.shape[-1]
        x = nn.Dense(self.hidden_features, dtype=self.dtype, param_dtype=jnp.float32, name="fc1")(x)
        x = jax.nn.gelu(x, approximate=False)
        return nn.Dense(out, dtype=self.dtype, param_dtype=jnp.float32, name="fc2")(x)


class Attention(nn.Module):
    """Multi-head self-attention with optional per-head q/k LayerNorm and 2D RoPE.

    x [B, L, C] -> [B, L, C]. qkv is one Dense(C, 3C) whose outputs are ordered [q|k|v][head][dim];
    q_norm/k_norm are LayerNorm(head_dim) shared by all heads; RoPE (when `pos` is given) is applied after
    the norms; the kernel runs on [B, H, L, E] tensors with scale 1/sqrt(E).

    The attention kernel is handed down (`attention_fn`, as Flax attention modules take one) and called in
    ONE place (`attend`): None runs dense attention; otherwise `attention_fn(q, k, v, x, num_frames=S,
    patch_hw=(h, w), return_stats=...)`, e.g. a `httm_jax.ops.merge.GlobalAttention` (dense, HTTM or
    FastVGGT, on one device or frame-sharded), which sees q, k, v, the block's normalised input x, the
    frame count and the patch grid. With `collect_stats`, the call sows its per-call stats as intermediates
    `merge_stats`. `qkv_only=True` returns (q, k, v) [B, H, L, E] as the kernel would see them (for
    merge-quality studies).
    """

    num_heads: int
    qk_norm: bool = False
    qk_norm_eps: float = 1e-5
    rope_freq: float = 100.0
    dtype: Any = jnp.float32
    attention_fn: Optional[Callable[..., Any]] = None
    collect_stats: bool = False

    @nn.compact
    def __call__(self, x: Array, pos: Optional[Array] = None, *, num_frames: int = 1,
                 patch_hw: Optional[tuple[int, int]] = None, qkv_only: bool = False) -> Array:
        b, l, c = x.shape
        h = self.num_heads
        e = c // h
        qkv = nn.Dense(3 * c, dtype=self.dtype, param_dtype=jnp.float32, name="qkv")(x)
        qkv = qkv.reshape(b, l, 3, h, e).transpose(2, 0, 3, 1, 4)  # [3, B, H, L, E]
        q, k, v = qkv[0], qkv[1], qkv[2]
        if self.qk_norm:
            q = layer_norm("q_norm", self.qk_norm_eps)(q)
            k = layer_norm("k_norm", self.qk_norm_eps)(k)
        if pos is not None:
            cos, sin = rope_tables(pos, e, self.rope_freq)
            q = apply_rope_2d(q.astype(jnp.float32), cos, sin)
            k = apply_rope_2d(k.astype(jnp.float32), cos, sin)
        q, k, v = (t.astype(self.dtype) for t in (q, k, v))
        if qkv_only:
            return q, k, v
        out = self.attend(q, k, v, x, num_frames=num_frames, patch_hw=patch_hw)  # [B, H, L, E]
        out = out.transpose(0, 2, 1, 3).reshape(b, l, c)
        return nn.Dense(c, dtype=self.dtype, param_dtype=jnp.float32, name="proj")(out)

    def attend(self, q: Array, k: Array, v: Array, x: Array, *, num_frames: int,
               patch_hw: Optional[tuple[int, int]]) -> Array:
        """q, k, v [B, H, L, E]; x [B, L, C] the normalised block input -> [B, H, L, E]."""
        if self.attention_fn is None:
            return dense_attention(q, k, v)
        if not self.collect_stats:
            return self.attention_fn(q, k, v, x, num_frames=num_frames, patch_hw=patch_hw)
        out, stats = self.attention_fn(q, k, v, x, num_frames=num_frames, patch_hw=patch_hw, return_stats=True)
        self.sow("intermediates", "merge_stats", {k_: jnp.asarray(v_) for k_, v_ in stats.items()})
        return out


class Block(nn.Module):
    """Pre-norm transformer block: x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x))).

    x [B, L, C] float32 -> [B, L, C] float32; pos [L, 2] int (row, col) for RoPE or None.
    init_values None/0 drops the LayerScales (as torch does). norm_eps 1e-5 (VGGT) or 1e-6 (DINOv2).
    """

    num_heads: int
    mlp_ratio: float = 4.0
    qk_norm: bool = False
    init_values: Optional[float] = None
    norm_eps: float = 1e-5
    rope_freq: float = 100.0
    dtype: Any = jnp.float32
    attention_fn: Optional[Callable[..., Any]] = None  # see Attention
    collect_stats: bool = False
    mlp_chunk_tokens: Optional[int] = None  # run the MLP on this many tokens at a time (see token_chunked)

    @nn.compact
    def __call__(self, x: Array, pos: Optional[Array] = None, *, num_frames: int = 1,
                 patch_hw: Optional[tuple[int, int]] = None, qkv_only: bool = False) -> Array:
        """qkv_only: return the attention's (q, k, v) [B, H, L, E] (see Attention) instead of the output."""
        c = x.shape[-1]
        x = x.astype(jnp.float32)
        y = layer_norm("norm1", self.norm_eps)(x)
        y = Attention(self.num_heads, qk_norm=self.qk_norm, rope_freq=self.rope_freq, dtype=self.dtype,
                      attention_fn=self.attention_fn, collect_stats=self.collect_stats,
                      name="attn")(y, pos, num_frames=num_frames, patch_hw=patch_hw, qkv_only=qkv_only)
        if qkv_only:
            return y
        x = x + self._scale("ls1", y)
        y = layer_norm("norm2", self.norm_eps)(x)
        y = token_chunked(Mlp(int(c * self.mlp_ratio), dtype=self.dtype, name="mlp"), y, self.mlp_chunk_tokens,
                          c, self.dtype, frames=num_frames)
        return x + self._scale("ls2", y)

    def _scale(self, name: str, y: Array) -> Array:
        if self.init_values:
            return LayerScale(self.init_values, name=name)(y)
        return y.astype(jnp.float32)


def token_chunked(module: nn.Module, x: Array, chunk: Optional[int], out_features: int, dtype: Any,
                  frames: int = 1) -> Array:
    """module(x) for a per-token module (an Mlp), about `chunk` tokens at a time. x [..., T, C] -> [..., T,
    out_features] in `dtype` (the module's output channels and dtype).

    The tokens are viewed as R rows of T' tokens, [R, T', C]: R = the leading dims' product times `frames`
    (the token axis holds `frames` frames of T' = T / frames tokens each, as a global block's [B, S * P, C]).
    Step i takes the same w = max(1, chunk // R) columns of every row, chunked by utils.chunks' rule (the
    ragged last step overlaps the previous one: identical values, the module is per token; nothing is
    padded). The rows (frames) are never sliced: frames sharded over devices stay
    where they are, each device running its own rows of the chunk. Only one chunk's hidden activations are
    live ([R, w, 4C] for the MLP instead of [R * T', 4C]: 17 MB a frame in fp32 at 518x392), at least one
    token of every row. chunk None or >= R * T': one call."""
    *lead, t, c = x.shape
    if chunk is None or chunk >= math.prod(lead) * t:
        return module(x)
    if t % frames:
        raise ValueError(f"token_chunked got {t} tokens for frames={frames}: the token axis must hold whole "
                         "frames of equal length")
    rows, cols = math.prod(lead) * frames, t // frames
    grid = x.reshape(rows, cols, c)
    width = max(1, min(cols, chunk // rows))
    steps = num_chunks(cols, width)

    def body(mdl, out, i):
        start = chunk_start(i, cols, width)
        part = mdl(jax.lax.dynamic_slice_in_dim(grid, start, width, axis=1))
        return jax.lax.dynamic_update_slice_in_dim(out, part.astype(out.dtype), start, axis=1), None

    scan = nn.scan(body, variable_broadcast="params", split_rngs={"params": False}, in_axes=0, length=steps)
    out, _ = scan(module, jnp.zeros((rows, cols, out_features), dtype), jnp.arange(steps))
    return out.reshape(*lead, t, out_features)


def stacked_param(module: nn.Module, name: str, block: nn.Module, depth: int, *example_args) -> Any:
    """Declare `depth` stacked copies of `block`'s params as one param tree `name` of `module`.

    Leaves carry a leading axis of size depth (block i at index i), the layout of `nn.scan`, so torch key
    `name.i.<leaf>` maps onto it by rule. `block` must be unbound (`parent=None`); `example_args` are any
    inputs with the right channel sizes (e.g. a [1, 1, C] zero array). Must run inside a compact method.
    """

    def init(rng):
        rngs = jax.random.split(rng, depth)
        return jax.vmap(lambda r: block.init(r, *example_args)["params"])(rngs)

    return module.param(name, init)


def run_stacked(block: nn.Module, params: Any, x: Array, *args, **kwargs) -> Array:
    """Apply the stacked blocks `params` (leading axis = blocks) in order with `lax.scan`. x [B, L, C].

    Each step reads its block's weights through a dynamic slice, which XLA CPU copies before the dots: fine
    where the tokens outweigh the weights (a frame's patches), not for a few tokens (the camera trunk keeps
    separate blocks for that reason)."""

    def step(h, p):
        return block.apply({"params": p}, h, *args, **kwargs), None

    return jax.lax.scan(step, x, params)[0]


def slice_stack(params: Any, start: int, stop: int) -> Any:
    """Blocks start..stop-1 of a stacked param tree (static slice of every leaf's leading axis)."""
    return jax.tree_util.tree_map(lambda a: a[start:stop], params)


__all__: Sequence[str] = (
    "LayerScale", "Mlp", "Attention", "Block", "layer_norm", "token_chunked", "stacked_param", "run_stacked",
    "slice_stack",
)
