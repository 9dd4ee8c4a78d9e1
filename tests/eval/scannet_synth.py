"""A synthetic ScanNet scene for the tests of tests/eval: the inside of a box room rendered with numpy (exact
depth, known poses, a checker texture) in ScanNet's layout, with a colour camera and a depth camera of
different sizes and intrinsics, frames with no image and poses with inf / nan, and a ground-truth mesh written
with Open3D (the room's surface as the depth cameras of every valid pose see it)."""

from __future__ import annotations

import pathlib

import numpy as np
from PIL import Image

from box_room import on_box, render  # noqa: F401  (the room, shared with test_eval_protocol.py; on_box for the tests)

COLOR_WH, DEPTH_WH = (320, 240), (640, 480)          # as ScanNet: the depth grid finer than the model's
K_COLOR = np.array([[290.0, 0.0, 161.0], [0.0, 288.0, 118.5], [0.0, 0.0, 1.0]])
K_DEPTH = np.array([[577.0, 0.0, 319.5], [0.0, 575.0, 239.5], [0.0, 0.0, 1.0]])
MESH_STEP = 4                                          # the mesh: every 4th depth pixel of each view
MESH_WH = (DEPTH_WH[0] // MESH_STEP, DEPTH_WH[1] // MESH_STEP)
IDS = tuple(range(10))
NO_IMAGE = (3,)
INF_POSE, NAN_POSE = (6,), (8,)
SCENE = "scene0000_00"


def rot(axis: int, a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    i, j = [k for k in range(3) if k != axis]
    m = np.eye(3)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def pose(i: int) -> np.ndarray:
    """Camera-to-world (OpenCV axes) of frame i in the mesh's frame: inside the room, turning and moving."""
    m = np.eye(4)
    m[:3, :3] = rot(1, 0.05 * i - 0.2) @ rot(0, 0.05)
    m[:3, 3] = [0.1 * i - 0.4, 0.1 + 0.03 * (i % 3), -0.4 + 0.03 * i + 0.005 * i * i]
    return m


def depth_points_world(i: int) -> np.ndarray:
    """Every MESH_STEP-th pixel of frame i's depth view of the room as world points [h * w, 3] (MESH_WH)."""
    _, depth = render(pose(i), K_DEPTH, DEPTH_WH)
    w, h = MESH_WH
    v, u = np.meshgrid(np.arange(h, dtype=np.float64) * MESH_STEP, np.arange(w, dtype=np.float64) * MESH_STEP,
                       indexing="ij")
    mm = np.round(depth[::MESH_STEP, ::MESH_STEP] * 1000) / 1000         # what the PNG holds
    cam = np.stack([(u - K_DEPTH[0, 2]) / K_DEPTH[0, 0] * mm, (v - K_DEPTH[1, 2]) / K_DEPTH[1, 1] * mm, mm], -1)
    return (cam @ pose(i)[:3, :3].T + pose(i)[:3, 3]).reshape(-1, 3)


def write_mesh(path: pathlib.Path, ids) -> np.ndarray:
    """The depth views of `ids` as one triangle mesh (a grid of each view) -> its vertices [M, 3]."""
    import open3d as o3d

    w, h = MESH_WH
    idx = np.arange(w * h).reshape(h, w)
    quad = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1)
    tri_one = quad.reshape(-1, 3)
    verts = np.concatenate([depth_points_world(i) for i in ids])
    tris = np.concatenate([tri_one + n * w * h for n in range(len(ids))])
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(tris))
    path.parent.mkdir(parents=True, exist_ok=True)
    assert o3d.io.write_triangle_mesh(str(path), mesh)
    return verts


def write_matrix(path: pathlib.Path, m: np.ndarray) -> None:
    path.write_text("\n".join(" ".join(f"{x:.10g}" for x in row) for row in m) + "\n")


def make_scannet(root: pathlib.Path, meshes: pathlib.Path, name: str = SCENE, ids=IDS, no_image=NO_IMAGE,
                 inf_pose=INF_POSE, nan_pose=NAN_POSE, depth: bool = True, mesh_ids=None) -> pathlib.Path:
    """ROOT/<name>/{color,pose,depth,intrinsic} and MESHES/<name>/<name>_vh_clean_2.ply (the views of
    mesh_ids; default: those with a valid pose, else all); returns the scene."""
    scene = root / name
    for sub in ("color", "pose", "depth", "intrinsic") if depth else ("color", "pose"):
        (scene / sub).mkdir(parents=True)
    for i in ids:
        if i not in no_image:
            rgb, _ = render(pose(i), K_COLOR, COLOR_WH)
            Image.fromarray(rgb).save(scene / "color" / f"{i}.jpg", quality=95)
        if depth:
            _, d = render(pose(i), K_DEPTH, DEPTH_WH)
            Image.fromarray(np.round(d * 1000).astype(np.uint16)).save(scene / "depth" / f"{i}.png")
        m = pose(i)
        if i in inf_pose:
            m = np.full((4, 4), -np.inf)
        if i in nan_pose:
            m = np.full((4, 4), np.nan)
        write_matrix(scene / "pose" / f"{i}.txt", m)
    if depth:
        for what, k in (("color", K_COLOR), ("depth", K_DEPTH)):
            k4 = np.eye(4)
            k4[:3, :3] = k
            write_matrix(scene / "intrinsic" / f"intrinsic_{what}.txt", k4)
    valid = [i for i in ids if i not in inf_pose + nan_pose]
    write_mesh(meshes / name / f"{name}_vh_clean_2.ply", mesh_ids or valid or list(ids))
    return scene
