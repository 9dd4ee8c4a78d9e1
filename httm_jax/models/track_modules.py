"""Flax Linen port of VGGT's track predictor (CoTracker-style iterative refinement).

Submodule and parameter names mirror the checkpoint (`track_head.tracker.*`): `corr_mlp` (fc1/fc2),
`query_ref_token`, `updateformer` (`virual_tracks` [sic], `input_norm`, `input_transform`, `output_norm`,
`flow_head`, `time_blocks_N`, `space_virtual_blocks_N`, `space_point2virtual_blocks_N`,
`space_virtual2point_blocks_N`), `fmap_norm`, `ffeat_norm`, `ffeat_updater_0`, `vis_predictor_0`,
`conf_predictor_0`. torch's nn.MultiheadAttention is `MultiheadAttention` with `in_proj_weight` kept in torch
layout [3D, D] (rows [q; k; v]), `in_proj_bias` and an `out_proj` Dense.

Layouts: feature maps [B, S, h, w, C] channels-last; tracks [B, S, N, 2] in feature-map pixels (x, y)
inside the predictor, image pixels at its boundary.
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from httm_jax.models.track_utils import (
    build_pyramid,
    flow_embedding,
    sample_correlation,
    sample_points,
    sincos_pos_grid,
)
from httm_jax.ops.attention import dense_attention

# torch defaults: LayerNorm eps 1e-5, two-pass variance (Flax's fast variance loses digits).
LayerNorm = functools.partial(nn.LayerNorm, epsilon=1e-5, use_fast_variance=False)
_exact_gelu = functools.partial(nn.gelu, approximate=False)


class Mlp(nn.Module):
    """fc1 -> exact GELU -> fc2 on the last axis: [..., Din] -> [..., out_features]."""

    hidden_features: int
    out_features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.Dense(self.hidden_features, name="fc1")(x)
        return nn.Dense(self.out_features, name="fc2")(_exact_gelu(x))


def _torch_linear_init(key, shape, dtype=jnp.float32):
    """Xavier-uniform for a weight stored torch-style [out, in]."""
    fan_out, fan_in = shape
    lim = jnp.sqrt(6.0 / (fan_in + fan_out))
    return jax.random.uniform(key, shape, dtype, -lim, lim)


class MultiheadAttention(nn.Module):
    """torch.nn.MultiheadAttention (batch_first, bias, no mask) on arbitrary leading axes.

    query [..., Lq, D], context [..., Lk, D] -> [..., Lq, D]; heads split D contiguously, scale 1/sqrt(D/H).
    """

    dim: int
    num_heads: int

    @nn.compact
    def __call__(self, query: jax.Array, context: jax.Array) -> jax.Array:
        d, h = self.dim, self.num_heads
        if d % h:
            raise ValueError(f"attention width {d} is not divisible by num_heads={h}")
        w = self.param("in_proj_weight", _torch_linear_init, (3 * d, d))
        b = self.param("in_proj_bias", nn.initializers.zeros, (3 * d,))
        lead = query.shape[:-2]
        lq, lk = query.shape[-2], context.shape[-2]

        def project(x, i, length):  # [..., L, D] -> [M, H, L, E]
            y = x @ w[i * d:(i + 1) * d].T + b[i * d:(i + 1) * d]
            return y.reshape(-1, length, h, d // h).transpose(0, 2, 1, 3)

        q = project(query, 0, lq)
        k = project(context, 1, lk)
        v = project(context, 2, lk)
        out = dense_attention(q, k, v)  # [M, H, Lq, E]
        out = out.transpose(0, 2, 1, 3).reshape(*lead, lq, d)
        return nn.Dense(d, name="out_proj")(out)


class AttnBlock(nn.Module):
    """Self-attention block whose residual starts from the normalised input (the reference's quirk):
    x = norm1(x); x = x + attn(x); x = x + mlp(norm2(x)). Attention runs over axis -2 of [..., L, D]."""

    dim: int
    num_heads: int
    mlp_ratio: float = 4.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = LayerNorm(name="norm1")(x)
        x = x + MultiheadAttention(self.dim, self.num_heads, name="attn")(x, x)
        y = Mlp(int(self.dim * self.mlp_ratio), self.dim, name="mlp")(LayerNorm(name="norm2")(x))
        return x + y


class CrossAttnBlock(nn.Module):
    """Cross-attention block, residual from the normalised query:
    x = norm1(x); c = norm_context(c); x = x + attn(x, c); x = x + mlp(norm2(x)).
    x [..., Lq, D], context [..., Lk, D] -> [..., Lq, D]."""

    dim: int
    num_heads: int
    mlp_ratio: float = 4.0

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array) -> jax.Array:
        x = LayerNorm(name="norm1")(x)
        context = LayerNorm(name="norm_context")(context)
        x = x + MultiheadAttention(self.dim, self.num_heads, name="cross_attn")(x, context)
        y = Mlp(int(self.dim * self.mlp_ratio), self.dim, name="mlp")(LayerNorm(name="norm2")(x))
        return x + y


class EfficientUpdateFormer(nn.Module):
    """Alternating time / space transformer over track tokens, with virtual tracks for space attention.

    Input [B, N, S, Din] -> output [B, N, S, output_dim]. Each of the `depth` layers: self-attention over
    time (S) for every track (virtual ones included), then virtual tracks attend to the points, attend to
    each other, and the points attend to the virtual tracks (all per frame). The reference runs space
    attention every time_depth // space_depth layers; VGGT has equal depths, i.e. every layer.
    """

    depth: int
    hidden_size: int
    num_heads: int
    output_dim: int
    mlp_ratio: float = 4.0
    num_virtual_tracks: int = 64

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, n, s, _ = x.shape
        hs, nh, r = self.hidden_size, self.num_heads, self.mlp_ratio
        tokens = nn.Dense(hs, name="input_transform")(LayerNorm(name="input_norm")(x))
        init_tokens = tokens
        virtual = self.param("virual_tracks", nn.initializers.normal(1.0), (1, self.num_virtual_tracks, 1, hs))
        virtual = jnp.broadcast_to(virtual, (b, self.num_virtual_tracks, s, hs)).astype(tokens.dtype)
        tokens = jnp.concatenate([tokens, virtual], axis=1)  # [B, N + V, S, hs]
        for i in range(self.depth):
            tokens = AttnBlock(hs, nh, r, name=f"time_blocks_{i}")(tokens)  # over S
            space = tokens.swapaxes(1, 2)  # [B, S, N + V, hs]
            points, virt = space[:, :, :n], space[:, :, n:]
            virt = CrossAttnBlock(hs, nh, r, name=f"space_virtual2point_blocks_{i}")(virt, points)
            virt = AttnBlock(hs, nh, r, name=f"space_virtual_blocks_{i}")(virt)
            points = CrossAttnBlock(hs, nh, r, name=f"space_point2virtual_blocks_{i}")(points, virt)
            tokens = jnp.concatenate([points, virt], axis=2).swapaxes(1, 2)
        tokens = tokens[:, :n] + init_tokens
        return nn.Dense(self.output_dim, name="flow_head")(LayerNorm(name="output_norm")(tokens))


def _refine_step(mdl: "TrackerPredictor", carry, pyramid, pos_emb, query):
    """One refinement iteration (the body of the scan over iterations).

    carry: coords [B, S, N, 2] (feature pixels), track feats [B, S, N, C]; pyramid: list of
    [B, S, h_i, w_i, C]; pos_emb [B, N, Dt]; query [B, N, 2]. Emits coords * stride (image pixels).
    """
    coords, feats = carry
    s = coords.shape[1]
    c = mdl.latent_dim
    corr = jnp.concatenate(
        [sample_correlation(feats, lvl, coords / float(2 ** i), mdl.corr_radius) for i, lvl in enumerate(pyramid)],
        axis=-1,
    )  # [B, S, N, levels * (2r+1)^2]
    corr = mdl.corr_mlp(corr)  # [B, S, N, C]
    flows = coords - coords[:, :1]
    scaled = flows / float(mdl.max_scale)
    flow_emb = jnp.concatenate([flow_embedding(flows, c // 2), scaled, scaled], axis=-1)  # [B, S, N, C + 4]
    x = jnp.concatenate([flow_emb, corr, feats], axis=-1) + pos_emb[:, None]  # [B, S, N, Dt]
    ref = mdl.query_ref_token  # [1, 2, Dt]: token 0 for the query frame, token 1 for the others
    ref = jnp.concatenate([ref[:, :1], jnp.broadcast_to(ref[:, 1:2], (1, s - 1, ref.shape[-1]))], axis=1)
    x = x + ref[:, :, None].astype(x.dtype)
    delta = mdl.updateformer(x.swapaxes(1, 2)).swapaxes(1, 2)  # [B, S, N, C + 2]
    feats = _exact_gelu(mdl.ffeat_updater_0(mdl.ffeat_norm(delta[..., 2:]))) + feats
    coords = coords + delta[..., :2]
    coords = coords.at[:, 0].set(query)  # the query frame keeps the query points
    return (coords, feats), coords * float(mdl.stride)


class TrackerPredictor(nn.Module):
    """VGGT's BaseTrackerPredictor: tracks query points through feature maps by iterative refinement.

    __call__(query_points [B, N, 2] image pixels (x, y), fmaps [B, S, h, w, C] with h, w = image / stride,
    iters) -> (coord_preds [iters, B, S, N, 2] image pixels, vis [B, S, N], conf [B, S, N] or None).
    """

    latent_dim: int = 128
    hidden_size: int = 384
    depth: int = 6
    num_heads: int = 8
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    num_virtual_tracks: int = 64
    max_scale: int = 518
    predict_conf: bool = True
    mlp_ratio: float = 4.0

    @property
    def transformer_dim(self) -> int:
        return 3 * self.latent_dim + 4

    def setup(self):
        c = self.latent_dim
        self.corr_mlp = Mlp(self.hidden_size, c)
        self.query_ref_token = self.param("query_ref_token", nn.initializers.normal(1.0), (1, 2, self.transformer_dim))
        self.updateformer = EfficientUpdateFormer(
            depth=self.depth, hidden_size=self.hidden_size, num_heads=self.num_heads, output_dim=c + 2,
            mlp_ratio=self.mlp_ratio, num_virtual_tracks=self.num_virtual_tracks,
        )
        self.fmap_norm = LayerNorm()
        self.ffeat_norm = LayerNorm()  # torch GroupNorm(1, C) on [M, C] rows == LayerNorm over C
        self.ffeat_updater_0 = nn.Dense(c)
        self.vis_predictor_0 = nn.Dense(1)
        if self.predict_conf:
            self.conf_predictor_0 = nn.Dense(1)

    def __call__(self, query_points: jax.Array, fmaps: jax.Array, iters: int = 4):
        b, n, _ = query_points.shape
        _, s, hh, ww, _ = fmaps.shape
        if min(hh, ww) < 2 ** (self.corr_levels - 1):
            raise ValueError(
                f"feature maps of {hh}x{ww} are too small for a {self.corr_levels}-level correlation pyramid "
                f"(each level halves them; the coarsest needs >= 1 pixel): use images of at least "
                f"{2 ** (self.corr_levels - 1) * self.stride} px per side, or fewer corr_levels")
        fmaps = self.fmap_norm(fmaps)
        query = query_points.astype(fmaps.dtype) / float(self.stride)  # [B, N, 2] feature pixels
        coords = jnp.broadcast_to(query[:, None], (b, s, n, 2))
        query_feats = sample_points(fmaps[:, 0], query, "border")  # [B, N, C]
        feats = jnp.broadcast_to(query_feats[:, None], (b, s, n, self.latent_dim))
        pyramid = build_pyramid(fmaps, self.corr_levels)
        grid = jnp.asarray(sincos_pos_grid(self.transformer_dim, hh, ww), fmaps.dtype)
        pos_emb = sample_points(jnp.broadcast_to(grid, (b, *grid.shape)), query, "border")  # [B, N, Dt]

        scan = nn.scan(
            _refine_step,
            variable_broadcast="params",
            split_rngs={"params": False},
            in_axes=(nn.broadcast, nn.broadcast, nn.broadcast),
            length=iters,
        )
        (coords, feats), preds = scan(self, (coords, feats), pyramid, pos_emb, query)

        vis = jax.nn.sigmoid(self.vis_predictor_0(feats)[..., 0])
        conf = jax.nn.sigmoid(self.conf_predictor_0(feats)[..., 0]) if self.predict_conf else None
        return preds, vis, conf
