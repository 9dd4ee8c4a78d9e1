"""Pure functions of the track predictor: bilinear sampling, sin-cos embeddings, correlation pyramid.

Conventions: feature maps are channels-last [..., H, W, C]; points are pixel coordinates (x, y) of the map
they sample, with pixel centres at integers (the `align_corners=True` convention: x = 0 is the centre of the
left-most column, x = W - 1 the centre of the right-most one).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

PADDING_MODES = ("zeros", "border")


def _source_index(coord: jax.Array, size: int) -> jax.Array:
    """Pixel coordinate -> source index as grid_sample(align_corners=True) computes it.

    The coordinate goes to [-1, 1] and back (that round trip is what the reference does, so the rounding
    matches it); a map of size 1 puts every point on its only pixel.
    """
    if size == 1:
        return jnp.zeros_like(coord)
    g = coord * (2.0 / (size - 1)) - 1.0
    return (g + 1.0) * ((size - 1) / 2.0)


def bilinear_sample(fmap: jax.Array, xy: jax.Array, padding: str = "zeros") -> jax.Array:
    """Bilinear interpolation of one map at a set of points.

    fmap: [H, W, C]; xy: [..., 2] pixel coordinates (x, y), align_corners=True convention.
    padding: "zeros" (taps outside the map read 0) or "border" (points are clamped into the map first).
    Returns [..., C] in fmap's dtype.
    """
    if padding not in PADDING_MODES:
        raise ValueError(f"padding must be one of {PADDING_MODES}, got {padding!r}")
    h, w, c = fmap.shape
    ix = _source_index(xy[..., 0], w)
    iy = _source_index(xy[..., 1], h)
    if padding == "border":
        ix = jnp.clip(ix, 0.0, float(w - 1))
        iy = jnp.clip(iy, 0.0, float(h - 1))
    x0 = jnp.floor(ix)
    y0 = jnp.floor(iy)
    x1 = x0 + 1.0
    y1 = y0 + 1.0
    fx = ix - x0  # weight of the east column
    fy = iy - y0  # weight of the south row
    gx = 1.0 - fx
    gy = 1.0 - fy
    flat = fmap.reshape(h * w, c)

    def tap(xc, yc, weight):
        inside = (xc >= 0) & (xc <= w - 1) & (yc >= 0) & (yc <= h - 1)
        xi = jnp.clip(xc, 0, w - 1).astype(jnp.int32)
        yi = jnp.clip(yc, 0, h - 1).astype(jnp.int32)
        vals = jnp.take(flat, (yi * w + xi).reshape(-1), axis=0).reshape(*xc.shape, c)
        return vals * jnp.where(inside, weight, 0.0)[..., None].astype(fmap.dtype)

    # Corner weights and summation order as in torch's CPU kernel: nw, ne, sw, se.
    out = tap(x0, y0, gy * gx)
    out = out + tap(x1, y0, gy * fx)
    out = out + tap(x0, y1, fy * gx)
    out = out + tap(x1, y1, fy * fx)
    return out


def sample_points(fmaps: jax.Array, xy: jax.Array, padding: str = "border") -> jax.Array:
    """Per-batch-element sampling: fmaps [B, H, W, C], xy [B, ..., 2] -> [B, ..., C]."""
    return jax.vmap(lambda f, p: bilinear_sample(f, p, padding))(fmaps, xy)


def _sincos_1d(dim: int, pos: np.ndarray) -> np.ndarray:
    """pos [...] -> [..., dim]: [sin(pos * w_k), cos(pos * w_k)], w_k = 10000^(-k / (dim/2)), in float64."""
    if dim % 2:
        raise ValueError(f"sin-cos embedding needs an even size, got {dim}")
    omega = 1.0 / 10000.0 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    out = pos[..., None].astype(np.float64) * omega
    return np.concatenate([np.sin(out), np.cos(out)], axis=-1)


def sincos_pos_grid(dim: int, height: int, width: int) -> np.ndarray:
    """2-D sin-cos position table [height, width, dim] (float32): first half encodes x (column), second y."""
    if dim % 4:
        raise ValueError(f"2-D sin-cos embedding needs a size divisible by 4, got {dim}")
    ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    emb = np.concatenate([_sincos_1d(dim // 2, xs), _sincos_1d(dim // 2, ys)], axis=-1)
    return emb.astype(np.float32)


def flow_embedding(xy: jax.Array, dim: int) -> jax.Array:
    """Sin-cos embedding of 2-D offsets: xy [..., 2] -> [..., 2 * dim].

    Per axis: interleaved [sin(v f_0), cos(v f_0), sin(v f_1), ...] with f_k = 2k * 1000 / dim (the
    reference's frequencies, linear in k); x's `dim` values come first, then y's.
    """
    if dim % 2:
        raise ValueError(f"flow embedding needs an even size, got {dim}")
    freqs = np.arange(0, dim, 2, dtype=np.float32) * np.float32(1000.0 / dim)  # [dim/2]

    def axis(v):
        a = v[..., None] * freqs
        return jnp.stack([jnp.sin(a), jnp.cos(a)], axis=-1).reshape(*v.shape, dim)

    return jnp.concatenate([axis(xy[..., 0]), axis(xy[..., 1])], axis=-1)


def avg_pool2(fmaps: jax.Array) -> jax.Array:
    """2x2 average pooling, stride 2, odd edges dropped: [..., H, W, C] -> [..., H//2, W//2, C]."""
    *lead, h, w, c = fmaps.shape
    h2, w2 = h // 2, w // 2
    x = fmaps[..., : 2 * h2, : 2 * w2, :].reshape(*lead, h2, 2, w2, 2, c)
    return x.sum(axis=(-4, -2)) / 4.0


def build_pyramid(fmaps: jax.Array, levels: int) -> list[jax.Array]:
    """[B, S, H, W, C] -> `levels` maps, level i at 1/2^i resolution (level 0 is the input)."""
    pyramid = [fmaps]
    for _ in range(levels - 1):
        pyramid.append(avg_pool2(pyramid[-1]))
    return pyramid


def corr_offsets(radius: int) -> np.ndarray:
    """Integer window offsets [(2r+1)^2, 2] as (dx, dy), dx-major (the reference's flattening order)."""
    d = np.arange(-radius, radius + 1, dtype=np.float32)
    dx, dy = np.meshgrid(d, d, indexing="ij")
    return np.stack([dx.reshape(-1), dy.reshape(-1)], axis=-1)


def sample_correlation(targets: jax.Array, fmap: jax.Array, centroids: jax.Array, radius: int) -> jax.Array:
    """Correlation of each track feature with its frame's map, read on a window around its position.

    targets [B, S, N, C]; fmap [B, S, h, w, C] (one pyramid level); centroids [B, S, N, 2] in this level's
    pixels. Returns [B, S, N, (2r+1)^2]: <target, fmap(p)> / sqrt(C) bilinearly sampled (zero padding) at
    p = centroid + offset. Bilinear sampling is linear, so it commutes with the dot product: for fine levels
    (window * C < h * w) the features are sampled first and then dotted (no [N, h, w] volume); for coarse
    levels the full correlation volume is cheaper and is sampled instead. Both are the same function.
    """
    b, s, n, c = targets.shape
    h, w = fmap.shape[2:4]
    offsets = jnp.asarray(corr_offsets(radius))  # [K, 2]
    k = offsets.shape[0]
    pts = centroids[..., None, :] + offsets  # [B, S, N, K, 2]
    norm = math.sqrt(c)
    if k * c < h * w:
        sample = jax.vmap(jax.vmap(lambda f, p: bilinear_sample(f, p, "zeros")))
        feats = sample(fmap, pts)  # [B, S, N, K, C]
        return jnp.einsum("bsnc,bsnkc->bsnk", targets, feats) / norm
    vol = jnp.einsum("bsnc,bshwc->bsnhw", targets, fmap) / norm
    sample = jax.vmap(jax.vmap(jax.vmap(lambda v, p: bilinear_sample(v[..., None], p, "zeros")[..., 0])))
    return sample(vol, pts)
