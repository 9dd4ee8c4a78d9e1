"""scene.glb: the coloured point cloud and one wireframe frustum per camera, written with trimesh ([glb] extra).

glTF is y-up with the viewer looking down -z; predictions are in OpenCV axes (y down, z forward). The scene is
turned 180 degrees about x (x, y, z) -> (x, -y, -z) so that it opens upright in glTF viewers; GLB_FROM_WORLD
is that matrix. Frustums are drawn at `frustum_scale` (default: 5% of the point cloud's extent) from each
camera centre through the four corners of its image.
"""

from __future__ import annotations

import os

import numpy as np

GLB_FROM_WORLD = np.diag([1.0, -1.0, -1.0])


def frustum_segments(extrinsics: np.ndarray, intrinsics: np.ndarray, image_size_hw, scale: float) -> np.ndarray:
    """[S, 3, 4] world-to-camera, [S, 3, 3] -> [S, 8, 2, 3] world-space line segments of each frustum
    (4 from the centre to the image corners at depth `scale`, 4 around the image rectangle)."""
    ext = np.asarray(extrinsics, np.float64)
    intr = np.asarray(intrinsics, np.float64)
    h, w = image_size_hw
    rot, t = ext[:, :, :3], ext[:, :, 3]
    centres = -np.einsum("sji,sj->si", rot, t)
    corners_px = np.array([[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [w - 0.5, h - 0.5, 1], [-0.5, h - 0.5, 1]])
    rays = np.einsum("sij,kj->ski", np.linalg.inv(intr), corners_px) * scale          # [S, 4, 3] camera
    corners = np.einsum("sji,skj->ski", rot, rays) + centres[:, None]                 # R^T (x_cam) + c
    spokes = np.stack([np.repeat(centres[:, None], 4, 1), corners], axis=2)           # [S, 4, 2, 3]
    rim = np.stack([corners, np.roll(corners, -1, axis=1)], axis=2)
    return np.concatenate([spokes, rim], axis=1)


def write_glb(path: str | os.PathLike, points: np.ndarray, colors: np.ndarray, extrinsics: np.ndarray,
              intrinsics: np.ndarray, image_size_hw, frustum_scale: float | None = None) -> None:
    """points [N, 3] world, colors [N, 3] uint8, cameras [S, 3, 4] / [S, 3, 3] -> a GLB file.

    Geometry names: "points" (a POINTS primitive with vertex colours) and "camera_000", ... (LINES).
    """
    from httm_jax.io import require

    trimesh = require("trimesh", "glb", "scene.glb")
    points = np.asarray(points, np.float64).reshape(-1, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    if frustum_scale is None:
        extent = float(np.ptp(points, axis=0).max()) if points.shape[0] else 1.0
        frustum_scale = 0.05 * extent if extent > 0 else 0.1
    scene = trimesh.Scene()
    rgba = np.concatenate([colors, np.full((colors.shape[0], 1), 255, np.uint8)], axis=1)
    scene.add_geometry(trimesh.PointCloud(points @ GLB_FROM_WORLD.T, colors=rgba), geom_name="points",
                       node_name="points")
    segs = frustum_segments(extrinsics, intrinsics, image_size_hw, frustum_scale) @ GLB_FROM_WORLD.T
    for i, seg in enumerate(segs):
        scene.add_geometry(trimesh.load_path(seg), geom_name=f"camera_{i:03d}", node_name=f"camera_{i:03d}")
    from httm_jax.safety import write_output_file

    write_output_file(path, scene.export(file_type="glb"), check=False)


def glb_writer():
    """An export.write_reconstruction extra writer: scene.glb of points.ply's points and the cameras."""

    def write(folder, arrays, points, colors, mask):
        write_glb(os.path.join(folder, "scene.glb"), points, colors, arrays["extrinsics"], arrays["intrinsics"],
                  arrays["images"].shape[1:3])
        return ["scene.glb"]

    return write
