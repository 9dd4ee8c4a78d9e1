"""Rotation, pose encoding and depth unprojection: closed-form answers, round trips, and the torch reference.

The reference comparisons import the official VGGT code from $VGGT_REFERENCE (default /work/ref/vggt) and
need torch; they skip with a reason when either is missing. Tolerances: fp32 arithmetic on O(1) values,
1e-5 absolute (a few ulps accumulated over ~10 operations); quaternion <-> matrix round trips 1e-5.
"""
import importlib.util
import math
import os
import pathlib
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.utils.geometry import (camera_centers, closed_form_inverse_se3, depth_to_cam_coords_points,
                                     project_world_points, unproject_depth_map_to_point_map)
from httm_jax.utils.pose_enc import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri
from httm_jax.utils.rotation import mat_to_quat, quat_to_mat

REF = pathlib.Path(os.environ.get("VGGT_REFERENCE", "/work/ref/vggt"))


def _random_quats(rng, n):
    q = rng.normal(size=(n, 4)).astype(np.float32)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _random_cameras(rng, shape):
    """Random (extrinsics [*shape, 3, 4], intrinsics [*shape, 3, 3]) with centred principal point."""
    n = int(np.prod(shape))
    rot = np.asarray(quat_to_mat(_random_quats(rng, n)))
    t = rng.normal(size=(n, 3, 1)).astype(np.float32)
    ext = np.concatenate([rot, t], axis=-1).reshape(*shape, 3, 4)
    return ext


# ---------------------------------------------------------------- closed-form answers

def test_rotation_known_answers():
    s = math.sqrt(0.5)
    # 90 degrees about z: x -> y.
    rz = np.asarray(quat_to_mat(jnp.array([0.0, 0.0, s, s])))
    np.testing.assert_allclose(rz, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(np.asarray(quat_to_mat(jnp.array([0.0, 0.0, 0.0, 2.0]))), np.eye(3), atol=1e-6)
    # 180 degrees about x (w = 0: the hardest branch of mat_to_quat).
    np.testing.assert_allclose(np.asarray(mat_to_quat(jnp.diag(jnp.array([1.0, -1.0, -1.0])))),
                               [1, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(mat_to_quat(jnp.eye(3))), [0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(np.asarray(mat_to_quat(rz)), [0, 0, s, s], atol=1e-6)


def test_mat_to_quat_in_float64_on_the_host():
    """xp=np keeps the host's float64 (the COLMAP export's quaternions): the round trip is exact to 1e-12,
    including the 180-degree turns, where float32 would leave ~1e-7."""
    rng = np.random.default_rng(1)
    q = _random_quats(rng, 200).astype(np.float64)
    q[:3] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    q = np.where(q[:, 3:] < 0, -q, q) / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q.T
    rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
                    2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
                    2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)
    out = mat_to_quat(rot, xp=np)
    assert isinstance(out, np.ndarray) and out.dtype == np.float64
    np.testing.assert_allclose(out, q, atol=1e-12)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    q = _random_quats(rng, 500)
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, -1]]   # 180-degree turns and -identity
    q_std = np.where(q[:, 3:] < 0, -q, q)
    q2 = np.asarray(jax.jit(lambda x: mat_to_quat(quat_to_mat(x)))(q))
    assert np.all(q2[:, 3] >= 0)
    # q and -q coincide when w == 0; compare up to sign there.
    sign = np.sign(np.sum(q2 * q_std, axis=-1, keepdims=True))
    np.testing.assert_allclose(q2 * sign, q_std, atol=1e-5)
    r = np.asarray(quat_to_mat(q))
    np.testing.assert_allclose(r @ np.swapaxes(r, -1, -2), np.broadcast_to(np.eye(3), r.shape), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-5)


def test_pose_encoding_known_answer():
    # Identity rotation, t = (1, 2, 3); a 100x200 image with fx = 100, fy = 50: fov_w = fov_h = 90 degrees.
    ext = np.concatenate([np.eye(3), [[1.0], [2.0], [3.0]]], axis=-1)[None, None].astype(np.float32)
    intr = np.array([[[[100.0, 0, 100.0], [0, 50.0, 50.0], [0, 0, 1]]]], dtype=np.float32)
    enc = np.asarray(extri_intri_to_pose_encoding(ext, intr, (100, 200)))
    assert enc.shape == (1, 1, 9) and enc.dtype == np.float32
    np.testing.assert_allclose(enc[0, 0], [1, 2, 3, 0, 0, 0, 1, math.pi / 2, math.pi / 2], atol=1e-6)
    ext2, intr2 = pose_encoding_to_extri_intri(enc, (100, 200))
    np.testing.assert_allclose(np.asarray(ext2), ext, atol=1e-6)
    np.testing.assert_allclose(np.asarray(intr2), intr, atol=1e-4)
    e3, i3 = pose_encoding_to_extri_intri(enc, build_intrinsics=False)
    assert i3 is None and e3.shape == (1, 1, 3, 4)


def test_pose_encoding_round_trip_jit():
    rng = np.random.default_rng(1)
    ext = _random_cameras(rng, (2, 5))
    f = rng.uniform(200, 600, size=(2, 5, 2)).astype(np.float32)
    hw = (392, 518)
    intr = np.zeros((2, 5, 3, 3), np.float32)
    intr[..., 0, 0], intr[..., 1, 1] = f[..., 0], f[..., 1]
    intr[..., 0, 2], intr[..., 1, 2], intr[..., 2, 2] = hw[1] / 2, hw[0] / 2, 1
    enc = jax.jit(lambda e, i: extri_intri_to_pose_encoding(e, i, hw))(ext, intr)
    ext2, intr2 = jax.jit(lambda p: pose_encoding_to_extri_intri(p, hw))(enc)
    np.testing.assert_allclose(np.asarray(ext2), ext, atol=1e-5)
    np.testing.assert_allclose(np.asarray(intr2), intr, rtol=1e-5)


def test_pose_encoding_errors():
    with pytest.raises(ValueError, match="only 'absT_quaR_FoV'"):
        pose_encoding_to_extri_intri(jnp.zeros((1, 1, 9)), (14, 14), pose_encoding_type="relT")
    with pytest.raises(ValueError, match="last axis of 9"):
        pose_encoding_to_extri_intri(jnp.zeros((1, 1, 8)), (14, 14))
    with pytest.raises(ValueError, match="image_size_hw"):
        pose_encoding_to_extri_intri(jnp.zeros((1, 1, 9)))
    with pytest.raises(ValueError, match="extrinsics"):
        extri_intri_to_pose_encoding(jnp.zeros((1, 3, 3)), jnp.zeros((1, 3, 3)), (14, 14))


def test_unprojection_known_answer():
    # Camera 0 at the origin looking down +z; camera 1 translated: x_cam = x_world + (0, 0, -1), i.e. its
    # centre is at world (0, 0, 1). Constant depth 2, f = 2, 4x6 image with principal point (3, 2).
    depth = np.full((2, 4, 6, 1), 2.0, np.float32)
    ext = np.zeros((2, 3, 4), np.float32)
    ext[:, :, :3] = np.eye(3)
    ext[1, 2, 3] = -1.0
    intr = np.array([[2.0, 0, 3.0], [0, 2.0, 2.0], [0, 0, 1]], np.float32)[None].repeat(2, 0)
    pts = np.asarray(unproject_depth_map_to_point_map(depth, ext, intr))
    assert pts.shape == (2, 4, 6, 3)
    u, v = np.meshgrid(np.arange(6), np.arange(4))
    np.testing.assert_allclose(pts[0, ..., 0], (u - 3.0), atol=1e-6)   # (u - cx) * z / f = (u - 3)
    np.testing.assert_allclose(pts[0, ..., 1], (v - 2.0), atol=1e-6)
    np.testing.assert_allclose(pts[0, ..., 2], 2.0)
    np.testing.assert_allclose(pts[1, ..., 2], 3.0)                    # 2 in front of a centre at z = 1
    np.testing.assert_allclose(np.asarray(camera_centers(ext)), [[0, 0, 0], [0, 0, 1]], atol=1e-6)
    # [H, W] depth without the channel axis and a batch axis give the same answer.
    pts_b = np.asarray(unproject_depth_map_to_point_map(depth[None, ..., 0], ext[None], intr[None]))
    np.testing.assert_allclose(pts_b[0], pts, atol=1e-6)


def test_unproject_then_project_is_identity():
    rng = np.random.default_rng(2)
    ext = _random_cameras(rng, (3,))
    intr = np.array([[30.0, 0, 8.0], [0, 25.0, 5.0], [0, 0, 1]], np.float32)[None].repeat(3, 0)
    depth = rng.uniform(1, 5, size=(3, 10, 16)).astype(np.float32)
    pts = np.asarray(jax.jit(unproject_depth_map_to_point_map)(depth, ext, intr))
    for c in range(3):
        uv, z = project_world_points(pts[c].reshape(-1, 3), ext[c:c + 1], intr[c:c + 1])
        u, v = np.meshgrid(np.arange(16), np.arange(10))
        np.testing.assert_allclose(np.asarray(uv)[0], np.stack([u, v], -1).reshape(-1, 2), atol=2e-3)
        np.testing.assert_allclose(np.asarray(z)[0], depth[c].reshape(-1), rtol=1e-5)
    inv = np.asarray(closed_form_inverse_se3(ext))
    ext4 = np.concatenate([ext, np.broadcast_to([[[0, 0, 0, 1]]], (3, 1, 4))], axis=1)
    np.testing.assert_allclose(inv @ ext4, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-5)


def test_unprojection_errors():
    with pytest.raises(ValueError, match="leading shapes differ"):
        unproject_depth_map_to_point_map(np.ones((2, 4, 4, 1)), np.zeros((3, 3, 4)), np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="intrinsics"):
        depth_to_cam_coords_points(np.ones((4, 4)), np.zeros((3, 4)))


# ---------------------------------------------------------------- the torch reference

@pytest.fixture(scope="module")
def ref():
    torch = pytest.importorskip("torch", reason="torch is not installed: the reference comparison needs it")
    if not (REF / "vggt" / "utils" / "pose_enc.py").exists():
        pytest.skip(f"the official VGGT code is not at {REF} (set VGGT_REFERENCE to its checkout)")
    sys.path.insert(0, str(REF))
    try:
        from vggt.utils import pose_enc, rotation
        # geometry.py imports the distortion helpers (and through them einops); unprojection does not use
        # them, so load it with that import stubbed.
        stub = types.ModuleType("vggt.dependency.distortion")
        stub.apply_distortion = stub.iterative_undistortion = stub.single_undistortion = None
        saved = {k: sys.modules.get(k) for k in ("vggt.dependency", "vggt.dependency.distortion")}
        sys.modules["vggt.dependency"] = types.ModuleType("vggt.dependency")
        sys.modules["vggt.dependency.distortion"] = stub
        spec = importlib.util.spec_from_file_location("_ref_geometry", REF / "vggt" / "utils" / "geometry.py")
        geometry = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(geometry)
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v
    finally:
        sys.path.remove(str(REF))
    return types.SimpleNamespace(torch=torch, pose_enc=pose_enc, rotation=rotation, geometry=geometry)


def test_rotation_matches_reference(ref):
    rng = np.random.default_rng(3)
    q = rng.normal(size=(2, 64, 4)).astype(np.float32)     # unnormalised on purpose
    m_ref = ref.rotation.quat_to_mat(ref.torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(np.asarray(quat_to_mat(q)), m_ref, atol=1e-5)
    q_ref = ref.rotation.mat_to_quat(ref.torch.from_numpy(m_ref)).numpy()
    np.testing.assert_allclose(np.asarray(mat_to_quat(m_ref)), q_ref, atol=1e-5)


def test_pose_encoding_matches_reference(ref):
    torch = ref.torch
    rng = np.random.default_rng(4)
    ext = _random_cameras(rng, (2, 6))
    intr = np.zeros((2, 6, 3, 3), np.float32)
    intr[..., 0, 0] = rng.uniform(100, 900, (2, 6))
    intr[..., 1, 1] = rng.uniform(100, 900, (2, 6))
    intr[..., 0, 2], intr[..., 1, 2], intr[..., 2, 2] = 259, 196, 1
    hw = (392, 518)
    enc_ref = ref.pose_enc.extri_intri_to_pose_encoding(torch.from_numpy(ext), torch.from_numpy(intr), hw)
    enc = np.asarray(extri_intri_to_pose_encoding(ext, intr, hw))
    np.testing.assert_allclose(enc, enc_ref.numpy(), atol=1e-5)
    raw = rng.normal(size=(2, 6, 9)).astype(np.float32)     # an unnormalised network output
    raw[..., 7:] = rng.uniform(0.3, 2.0, (2, 6, 2))
    e_ref, i_ref = ref.pose_enc.pose_encoding_to_extri_intri(torch.from_numpy(raw), hw)
    e, i = pose_encoding_to_extri_intri(raw, hw)
    np.testing.assert_allclose(np.asarray(e), e_ref.numpy(), atol=1e-5)
    np.testing.assert_allclose(np.asarray(i), i_ref.numpy(), rtol=1e-5)


def test_unprojection_matches_reference(ref):
    rng = np.random.default_rng(5)
    ext = _random_cameras(rng, (3,))
    intr = np.array([[40.0, 0, 9.0], [0, 35.0, 7.0], [0, 0, 1]], np.float32)[None].repeat(3, 0)
    depth = rng.uniform(0.5, 4, size=(3, 14, 18, 1)).astype(np.float32)
    pts_ref = ref.geometry.unproject_depth_map_to_point_map(depth, ext, intr)
    pts = np.asarray(unproject_depth_map_to_point_map(depth, ext, intr))
    np.testing.assert_allclose(pts, pts_ref, atol=1e-5)
