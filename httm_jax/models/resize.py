"""Bilinear resizing with align_corners=True semantics, one axis at a time.

`jax.image.resize` only offers half-pixel sampling; VGGT's DPT heads sample with the corner pixels of input and
output aligned: output index i reads input coordinate i * (n_in - 1) / (n_out - 1). Each axis is a two-tap
interpolation with static taps: out[i] = x[lo[i]] * (1 - f[i]) + x[hi[i]] * f[i] (two gathers of whole rows and
a fused multiply-add). `align_corners_matrix` gives the same weights as a dense [n_out, n_in] matrix; applying
that with einsum costs n_in / 2 times the multiply-adds, which made the DPT heads' resizes (224x296 -> 392x518,
128 channels) cost as much as a 3x3 convolution on XLA CPU.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np


@functools.lru_cache(maxsize=256)
def align_corners_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Interpolation taps of one axis, align_corners=True: (lo int32 [n_out], hi int32 [n_out], frac f32 [n_out]).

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
    taps = (lo.astype(np.int32), hi.astype(np.int32), frac)
    for a in taps:
        a.setflags(write=False)
    return taps


@functools.lru_cache(maxsize=256)
def align_corners_matrix(n_in: int, n_out: int) -> np.ndarray:
    """The taps of `align_corners_taps` as a dense float32 [n_out, n_in] matrix (rows sum to 1)."""
    lo, hi, frac = align_corners_taps(n_in, n_out)
    mat = np.zeros((n_out, n_in), np.float32)
    rows = np.arange(n_out)
    np.add.at(mat, (rows, lo), np.float32(1.0) - frac)
    np.add.at(mat, (rows, hi), frac)
    mat.setflags(write=False)
    return mat


def _lerp_axis(x: jnp.ndarray, n_out: int, axis: int) -> jnp.ndarray:
    """Two-tap align_corners interpolation of `axis` of x to n_out samples (static taps)."""
    lo, hi, frac = align_corners_taps(x.shape[axis], n_out)
    shape = [1] * x.ndim
    shape[axis] = n_out
    f = jnp.asarray(frac.reshape(shape), x.dtype)
    a = jnp.take(x, jnp.asarray(lo), axis=axis, indices_are_sorted=True, unique_indices=False)
    b = jnp.take(x, jnp.asarray(hi), axis=axis, indices_are_sorted=True, unique_indices=False)
    return a * (1 - f) + b * f


def resize_bilinear_align_corners(x: jnp.ndarray, size: tuple[int, int]) -> jnp.ndarray:
    """Bilinear resize of [N, H, W, C] to [N, size[0], size[1], C], align_corners=True (torch semantics).

    Axes of unchanged length are left untouched. The axis whose interpolation reads less runs first (the
    order is chosen from the static shapes).
    """
    if x.ndim != 4:
        raise ValueError(f"expected a [N, H, W, C] array, got shape {x.shape}")
    _, h, w, _ = x.shape
    oh, ow = int(size[0]), int(size[1])

    def along_h(y):
        return y if oh == h else _lerp_axis(y, oh, 1)

    def along_w(y):
        return y if ow == w else _lerp_axis(y, ow, 2)

    # elements written by each order (per image, per channel)
    h_first = oh * w + oh * ow
    w_first = h * ow + oh * ow
    return along_w(along_h(x)) if h_first <= w_first else along_h(along_w(x))
