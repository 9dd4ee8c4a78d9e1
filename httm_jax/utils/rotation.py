"""Quaternion <-> rotation matrix in jnp (jit-able, any leading batch shape); mat_to_quat also in numpy
(`xp=np`: the host's float64, for exports that must not round to float32).

Quaternions are scalar-last, (x, y, z, w), as in VGGT's pose encoding.
"""

from __future__ import annotations

import jax.numpy as jnp


def quat_to_mat(quat: jnp.ndarray) -> jnp.ndarray:
    """[..., 4] quaternions (x, y, z, w; need not be unit) -> [..., 3, 3] rotation matrices.

    The quaternion is normalised implicitly (the formula divides by its squared norm).
    """
    quat = jnp.asarray(quat)
    if quat.shape[-1] != 4:
        raise ValueError(f"quaternions must have a last axis of 4 (x, y, z, w), got shape {quat.shape}")
    x, y, z, w = (quat[..., i] for i in range(4))
    s = 2.0 / jnp.sum(quat * quat, axis=-1)
    rows = [
        1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w),
        s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w),
        s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y),
    ]
    return jnp.stack(rows, axis=-1).reshape(quat.shape[:-1] + (3, 3))


def _sqrt_pos(x: jnp.ndarray, xp=jnp) -> jnp.ndarray:
    """sqrt(max(x, 0)) with a zero gradient where x <= 0."""
    safe = xp.where(x > 0, x, 1.0)
    return xp.where(x > 0, xp.sqrt(safe), 0.0)


def mat_to_quat(mat: jnp.ndarray, *, xp=jnp) -> jnp.ndarray:
    """[..., 3, 3] rotation matrices -> [..., 4] unit quaternions (x, y, z, w) with w >= 0.

    Four algebraically equal candidates are formed (one from each of 4|w|^2, 4|x|^2, 4|y|^2, 4|z|^2) and the
    best-conditioned one, with the largest magnitude component, is taken: stable for every rotation.
    xp: the array module (jnp, or np to compute in the input's own precision on the host).
    """
    mat = xp.asarray(mat)
    if mat.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be [..., 3, 3], got shape {mat.shape}")
    m = mat.reshape(mat.shape[:-2] + (9,))
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = (m[..., i] for i in range(9))
    # 2 * |component| for (w, x, y, z).
    two_abs = _sqrt_pos(xp.stack([
        1.0 + m00 + m11 + m22,
        1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22,
        1.0 - m00 - m11 + m22,
    ], axis=-1), xp)
    # Row c holds 2*|q_c| * (w, x, y, z) up to sign, i.e. the quaternion scaled by 2*q_c.
    cand = xp.stack([
        xp.stack([two_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], axis=-1),
        xp.stack([m21 - m12, two_abs[..., 1] ** 2, m10 + m01, m02 + m20], axis=-1),
        xp.stack([m02 - m20, m10 + m01, two_abs[..., 2] ** 2, m12 + m21], axis=-1),
        xp.stack([m10 - m01, m20 + m02, m21 + m12, two_abs[..., 3] ** 2], axis=-1),
    ], axis=-2)
    cand = cand / (2.0 * xp.maximum(two_abs, 0.1))[..., None]
    best = xp.argmax(two_abs, axis=-1)
    wxyz = xp.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    xyzw = xp.concatenate([wxyz[..., 1:], wxyz[..., :1]], axis=-1)
    return standardize_quaternion(xyzw, xp=xp)


def standardize_quaternion(quat: jnp.ndarray, *, xp=jnp) -> jnp.ndarray:
    """Flip [..., 4] (x, y, z, w) quaternions so that w >= 0 (q and -q are the same rotation)."""
    return xp.where(quat[..., 3:4] < 0, -quat, quat)
