"""VGGT's camera encoding "absT_quaR_FoV" <-> extrinsics and intrinsics, in jnp (jit-able).

Encoding [..., 9] = [tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]:
- (t, q): the camera-from-world transform (OpenCV: x right, y down, z forward), x_cam = R x_world + t,
  R = quat_to_mat(q), quaternion scalar-last;
- fov_h = 2 atan((H/2) / fy), fov_w = 2 atan((W/2) / fx) in radians, for an image of H x W pixels;
  decoding puts the principal point at the image centre (W/2, H/2) with zero skew.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp

from httm_jax.utils.rotation import mat_to_quat, quat_to_mat

POSE_ENCODING_TYPE = "absT_quaR_FoV"


def _check_type(pose_encoding_type: str) -> None:
    if pose_encoding_type != POSE_ENCODING_TYPE:
        raise ValueError(
            f"pose_encoding_type={pose_encoding_type!r} is not supported: only {POSE_ENCODING_TYPE!r} exists"
        )


def _check_hw(image_size_hw) -> tuple[float, float]:
    if image_size_hw is None or len(image_size_hw) != 2:
        raise ValueError(f"image_size_hw must be (height, width) in pixels, got {image_size_hw!r}")
    return float(image_size_hw[0]), float(image_size_hw[1])


def extri_intri_to_pose_encoding(
    extrinsics: jnp.ndarray,
    intrinsics: jnp.ndarray,
    image_size_hw: Sequence[int],
    pose_encoding_type: str = POSE_ENCODING_TYPE,
) -> jnp.ndarray:
    """Cameras -> pose encoding.

    Args:
      extrinsics: [..., 3, 4] camera-from-world [R | t] (OpenCV convention); [..., 4, 4] is accepted too.
      intrinsics: [..., 3, 3] pixel intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
      image_size_hw: (H, W) of the image in pixels.
    Returns:
      [..., 9] float32 encoding (see the module docstring).
    """
    _check_type(pose_encoding_type)
    h, w = _check_hw(image_size_hw)
    extrinsics = jnp.asarray(extrinsics)
    intrinsics = jnp.asarray(intrinsics)
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must be [..., 3, 4] (or [..., 4, 4]), got shape {extrinsics.shape}")
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must be [..., 3, 3], got shape {intrinsics.shape}")
    rot = extrinsics[..., :3, :3]
    t = extrinsics[..., :3, 3]
    quat = mat_to_quat(rot)
    fov_h = 2.0 * jnp.arctan((h / 2.0) / intrinsics[..., 1, 1])
    fov_w = 2.0 * jnp.arctan((w / 2.0) / intrinsics[..., 0, 0])
    enc = jnp.concatenate([t, quat, fov_h[..., None], fov_w[..., None]], axis=-1)
    return enc.astype(jnp.float32)


def pose_encoding_to_extri_intri(
    pose_encoding: jnp.ndarray,
    image_size_hw: Sequence[int] | None = None,
    pose_encoding_type: str = POSE_ENCODING_TYPE,
    build_intrinsics: bool = True,
) -> tuple[jnp.ndarray, jnp.ndarray | None]:
    """Pose encoding -> (extrinsics [..., 3, 4], intrinsics [..., 3, 3] or None).

    Args:
      pose_encoding: [..., 9] (see the module docstring).
      image_size_hw: (H, W) in pixels; needed only when build_intrinsics.
      build_intrinsics: False returns (extrinsics, None).
    """
    _check_type(pose_encoding_type)
    pose_encoding = jnp.asarray(pose_encoding)
    if pose_encoding.shape[-1] != 9:
        raise ValueError(f"pose encoding must have a last axis of 9, got shape {pose_encoding.shape}")
    t = pose_encoding[..., :3]
    rot = quat_to_mat(pose_encoding[..., 3:7])
    extrinsics = jnp.concatenate([rot, t[..., None]], axis=-1)
    if not build_intrinsics:
        return extrinsics, None
    h, w = _check_hw(image_size_hw)
    fy = (h / 2.0) / jnp.tan(pose_encoding[..., 7] / 2.0)
    fx = (w / 2.0) / jnp.tan(pose_encoding[..., 8] / 2.0)
    zero = jnp.zeros_like(fx)
    one = jnp.ones_like(fx)
    intrinsics = jnp.stack([
        fx, zero, zero + w / 2.0,
        zero, fy, zero + h / 2.0,
        zero, zero, one,
    ], axis=-1).reshape(fx.shape + (3, 3))
    return extrinsics, intrinsics
