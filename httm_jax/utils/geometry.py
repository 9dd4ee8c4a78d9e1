"""Camera geometry in jnp (jit-able, any leading batch shape).

Conventions (as in VGGT): extrinsics are camera-from-world [R | t] in OpenCV axes (x right, y down, z
forward), x_cam = R @ x_world + t; intrinsics are in pixels with zero skew; pixel (u, v) = (column, row)
index, so the pixel grid is u = 0..W-1, v = 0..H-1 (no half-pixel offset).
"""

from __future__ import annotations

import jax.numpy as jnp


def _check_extrinsics(extrinsics: jnp.ndarray) -> None:
    if extrinsics.shape[-2:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must be [..., 3, 4] or [..., 4, 4], got shape {extrinsics.shape}")


def closed_form_inverse_se3(se3: jnp.ndarray) -> jnp.ndarray:
    """Invert rigid transforms: [..., 3, 4] or [..., 4, 4] [R | t] -> [..., 4, 4] [R^T | -R^T t]."""
    se3 = jnp.asarray(se3)
    _check_extrinsics(se3)
    rot = se3[..., :3, :3]
    t = se3[..., :3, 3:]
    rot_t = jnp.swapaxes(rot, -1, -2)
    top = jnp.concatenate([rot_t, -rot_t @ t], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=top.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def to_homogeneous(extrinsics: jnp.ndarray) -> jnp.ndarray:
    """[..., 3, 4] -> [..., 4, 4] by appending the row (0, 0, 0, 1); [..., 4, 4] is returned as is."""
    extrinsics = jnp.asarray(extrinsics)
    _check_extrinsics(extrinsics)
    if extrinsics.shape[-2] == 4:
        return extrinsics
    bottom = jnp.broadcast_to(
        jnp.array([0.0, 0.0, 0.0, 1.0], dtype=extrinsics.dtype), extrinsics.shape[:-2] + (1, 4))
    return jnp.concatenate([extrinsics, bottom], axis=-2)


def camera_centers(extrinsics: jnp.ndarray) -> jnp.ndarray:
    """Camera centres in world coordinates: [..., 3, 4] camera-from-world -> [..., 3] (= -R^T t)."""
    extrinsics = jnp.asarray(extrinsics)
    _check_extrinsics(extrinsics)
    rot = extrinsics[..., :3, :3]
    t = extrinsics[..., :3, 3]
    return -jnp.einsum("...ji,...j->...i", rot, t)


def _squeeze_depth(depth: jnp.ndarray) -> jnp.ndarray:
    depth = jnp.asarray(depth)
    if depth.ndim >= 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim < 2:
        raise ValueError(f"depth must be [..., H, W] or [..., H, W, 1], got shape {depth.shape}")
    return depth


def depth_to_cam_coords_points(depth: jnp.ndarray, intrinsics: jnp.ndarray) -> jnp.ndarray:
    """Depth maps -> points in camera coordinates.

    Args:
      depth: [..., H, W] (or [..., H, W, 1]) z-depth.
      intrinsics: [..., 3, 3] matching the leading shape of depth.
    Returns:
      [..., H, W, 3] with x = (u - cx) z / fx, y = (v - cy) z / fy, z.
    """
    depth = _squeeze_depth(depth)
    intrinsics = jnp.asarray(intrinsics)
    if intrinsics.shape[-2:] != (3, 3):
        raise ValueError(f"intrinsics must be [..., 3, 3], got shape {intrinsics.shape}")
    h, w = depth.shape[-2:]
    fx = intrinsics[..., 0, 0][..., None, None]
    fy = intrinsics[..., 1, 1][..., None, None]
    cx = intrinsics[..., 0, 2][..., None, None]
    cy = intrinsics[..., 1, 2][..., None, None]
    u = jnp.arange(w, dtype=depth.dtype)[None, :]
    v = jnp.arange(h, dtype=depth.dtype)[:, None]
    x = (u - cx) * depth / fx
    y = (v - cy) * depth / fy
    return jnp.stack([x, y, jnp.broadcast_to(depth, x.shape)], axis=-1)


def cam_to_world(points_cam: jnp.ndarray, extrinsics: jnp.ndarray) -> jnp.ndarray:
    """[..., H, W, 3] camera-frame points -> world frame, with [..., 3, 4] camera-from-world extrinsics."""
    extrinsics = jnp.asarray(extrinsics)
    _check_extrinsics(extrinsics)
    rot = extrinsics[..., :3, :3]
    t = extrinsics[..., :3, 3]
    # x_world = R^T (x_cam - t)
    diff = points_cam - t[..., None, None, :]
    return jnp.einsum("...ji,...hwj->...hwi", rot, diff)


def unproject_depth_map_to_point_map(
    depth: jnp.ndarray, extrinsics: jnp.ndarray, intrinsics: jnp.ndarray
) -> jnp.ndarray:
    """Depth maps + cameras -> world points.

    Args:
      depth: [..., H, W, 1] or [..., H, W] (e.g. [S, H, W, 1] or [B, S, H, W, 1]).
      extrinsics: [..., 3, 4] camera-from-world (OpenCV), leading shape as depth's.
      intrinsics: [..., 3, 3].
    Returns:
      [..., H, W, 3] world coordinates of every pixel.
    """
    depth = _squeeze_depth(depth)
    extrinsics = jnp.asarray(extrinsics)
    intrinsics = jnp.asarray(intrinsics)
    lead = depth.shape[:-2]
    if extrinsics.shape[:-2] != lead or intrinsics.shape[:-2] != lead:
        raise ValueError(
            f"leading shapes differ: depth {depth.shape} (frames {lead}), extrinsics {extrinsics.shape}, "
            f"intrinsics {intrinsics.shape}; pass one camera per depth map"
        )
    return cam_to_world(depth_to_cam_coords_points(depth, intrinsics), extrinsics)


def project_world_points(
    points_world: jnp.ndarray, extrinsics: jnp.ndarray, intrinsics: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Project world points into cameras.

    Args:
      points_world: [N, 3].
      extrinsics: [C, 3, 4]; intrinsics: [C, 3, 3].
    Returns:
      (pixels [C, N, 2] as (u, v), depth [C, N] in each camera).
    """
    points_world = jnp.asarray(points_world)
    extrinsics = jnp.asarray(extrinsics)
    intrinsics = jnp.asarray(intrinsics)
    cam = jnp.einsum("cij,nj->cni", extrinsics[..., :3, :3], points_world) + extrinsics[:, None, :3, 3]
    z = cam[..., 2]
    uvw = jnp.einsum("cij,cnj->cni", intrinsics, cam)
    return uvw[..., :2] / uvw[..., 2:3], z
