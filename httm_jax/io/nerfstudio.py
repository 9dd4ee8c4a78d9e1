"""nerfstudio's transforms.json (what `ns-train splatfacto --data DIR` and nerfstudio-format loaders read).

    {"camera_model": "PINHOLE" | "SIMPLE_PINHOLE",
     "fl_x", "fl_y", "cx", "cy", "w", "h":  top level with one shared camera, else in every frame,
     "frames": [{"file_path": "images/NAME", "transform_matrix": 4 x 4 camera-to-world, ...}, ...],
     "ply_file_path": "sparse_pc.ply"}        the initial point cloud (the COLMAP model's points)

Intrinsics are in pixels of the images in images/ (the original resolution) with nerfstudio's (and COLMAP's)
origin at the top-left corner of the top-left pixel. transform_matrix is camera-to-world in nerfstudio's
OpenGL camera axes (x right, y up, z backward): our OpenCV camera-to-world with its y and z columns negated.
The world frame is ours (no axis swap), the frame of sparse_pc.ply too, so nerfstudio's own orientation and
scaling treat the cameras and the points alike.
"""

from __future__ import annotations

from typing import Any

import numpy as np

OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])      # camera axes: y down, z forward -> y up, z backward


def camera_to_world_opengl(extrinsics: np.ndarray) -> np.ndarray:
    """[S, 3, 4] world-to-camera (OpenCV axes) -> [S, 4, 4] camera-to-world in OpenGL camera axes."""
    ext = np.asarray(extrinsics, np.float64)
    rot, t = ext[:, :, :3], ext[:, :, 3]
    c2w = np.tile(np.eye(4), (ext.shape[0], 1, 1))
    c2w[:, :3, :3] = np.transpose(rot, (0, 2, 1))
    c2w[:, :3, 3] = -np.einsum("sji,sj->si", rot, t)
    return c2w @ OPENCV_TO_OPENGL


def transforms_dict(model, image_dir: str = "images", ply_file: str | None = "sparse_pc.ply") -> dict[str, Any]:
    """A io.colmap.SparseModel -> the transforms.json dict (see the module docstring)."""
    k = model.image_intrinsics()
    size = np.asarray(model.camera_size_wh, np.int64)[np.asarray(model.image_camera)]
    c2w = camera_to_world_opengl(model.extrinsics)

    def intrinsics(i: int) -> dict[str, Any]:
        return {"fl_x": float(k[i, 0, 0]), "fl_y": float(k[i, 1, 1]), "cx": float(k[i, 0, 2]),
                "cy": float(k[i, 1, 2]), "w": int(size[i, 0]), "h": int(size[i, 1])}

    shared = len(model.camera_params) == 1
    out: dict[str, Any] = {"camera_model": model.camera_model}
    if shared:
        out.update(intrinsics(0))
    frames = []
    for i, name in enumerate(model.image_names):
        item: dict[str, Any] = {"file_path": f"{image_dir}/{name}", "transform_matrix": c2w[i].tolist(),
                                "colmap_im_id": i + 1}
        if not shared:
            item.update(intrinsics(i))
        frames.append(item)
    out["frames"] = frames
    if ply_file is not None:
        out["ply_file_path"] = ply_file
    return out
