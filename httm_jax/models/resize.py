"""Bilinear resizing with align_corners=True semantics, as separable interpolation matrices.

`jax.image.resize` only offers half-pixel sampling; VGGT's DPT heads sample with the corner pixels of input and
output aligned: output index i reads input coordinate i * (n_in - 1) / (n_out - 1). Each axis becomes a small
constant [n_out, n_in] matrix with at most two non-zeros per row, applied with einsum (no gathers).
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=256)
def align_corners_matrix(n_in: int, n_out: int) -> np.ndarray:
    """Linear interpolation weights of one axis, align_corners=True: float32 [n_out, n_in].

    Sample coordinates follow torch's fp32 arithmetic (scale = (n_in-1)/(n_out-1), src = scale * i, lower
    neighbour = floor(src), upper neighbour clamped to n_in - 1), so the weights match it bit for bit.
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"cannot resize an axis of {n_in} samples to {n_out}: both sizes must be >= 1")
    scale = np.float32(n_in - 1) / np.float32(n_out - 1) if n_out > 1 else np.float32(0.0)
    src = scale * np.arange(n_out, dtype=np.float32)
    lo = np.minimum(src.astype(np.int64), n_in - 1)
    frac = (src - lo.astype(np.float32)).astype(np.float32)
    hi = np.minimum(lo + 1, n_in - 1)
    mat = np.zeros((n_out, n_in), np.float32)
    rows = np.arange(n_out)
    np.add.at(mat, (rows, lo), np.float32(1.0) - frac)
    np.add.at(mat, (rows, hi), frac)
    mat.setflags(write=False)
    return mat


def resize_bilinear_align_corners(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """Bilinear resize of [N, H, W, C] to [N, size[0], size[1], C], align_corners=True (torch semantics).

    Axes of unchanged length are left untouched (the matrix would be the identity). The cheaper of the two
    axis orders is chosen from the static shapes.
    """
    if x.ndim != 4:
        raise ValueError(f"expected a [N, H, W, C] array, got shape {x.shape}")
    _, h, w, _ = x.shape
    oh, ow = int(size[0]), int(size[1])
    mh = None if oh == h else jnp.asarray(align_corners_matrix(h, oh), dtype=x.dtype)
    mw = None if ow == w else jnp.asarray(align_corners_matrix(w, ow), dtype=x.dtype)

    def along_h(y):
        return y if mh is None else jnp.einsum("ph,nhwc->npwc", mh, y)

    def along_w(y):
        return y if mw is None else jnp.einsum("qw,nhwc->nhqc", mw, y)

    # multiply-adds of each order (per image, per channel)
    h_first = oh * h * w + ow * w * oh
    w_first = ow * w * h + oh * h * ow
    return along_w(along_h(x)) if h_first <= w_first else along_h(along_w(x))
