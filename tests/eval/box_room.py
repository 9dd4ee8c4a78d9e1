"""The synthetic scene of tests/eval: the inside of a box room seen by a pinhole camera, rendered with numpy
(exact depth, a checker texture), shared by the 7-Scenes / NRGBD writers (test_eval_protocol.py) and the
ScanNet writer (scannet_synth.py)."""

from __future__ import annotations

import numpy as np

LO, HI = np.array([-2.0, -1.5, -2.0]), np.array([2.0, 1.5, 3.0])       # the box room (world, metres)


def render(c2w: np.ndarray, k: np.ndarray, size_wh) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [h, w, 3] uint8, depth [h, w] metres, z along the optical axis) of the room seen from c2w [4, 4]
    (camera-to-world, OpenCV axes) through intrinsics k [3, 3], (w, h) = size_wh."""
    w, h = size_wh
    v, u = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing="ij")
    d_cam = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    d = d_cam @ c2w[:3, :3].T
    o = c2w[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d > 0, (HI - o) / d, (LO - o) / d)
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf).min(-1)       # the depth: d_cam has z = 1
    x = o + t[..., None] * d
    check = (np.floor(x * 4).astype(int).sum(-1) % 2).astype(np.float64)
    rgb = np.stack([60 + 150 * check, 90 + 100 * (x[..., 1] > 0), 200 - 120 * check], -1)
    return rgb.astype(np.uint8), t


def on_box(points: np.ndarray) -> np.ndarray:
    """Distance of world points [..., 3] to the nearest wall of the room."""
    return np.minimum(np.abs(points - LO), np.abs(points - HI)).min(-1)
