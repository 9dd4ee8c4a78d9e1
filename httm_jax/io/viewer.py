"""`httm-vggt view`: one self-contained HTML page with a small WebGL2 viewer of a saved reconstruction.

The page (template assets/viewer/viewer.html, written for this project) needs no network and no server: the
points, colours, confidences and camera thumbnails are embedded as base64. It shows the points coloured by
image or by confidence, each camera as a frustum with its frame on the image plane, a confidence slider (a
percentile of the depth confidence, as --conf-threshold) and a frame range filter. The URL fragment sets the
initial state: `viewer.html#conf=90&frames=0-3&mode=1&cams=0` (mode 1: colour by confidence).

Coordinates are the reconstruction's own world frame (frame 0's camera, OpenCV axes); the view starts
behind frame 0's camera, looking along it, with its -y axis up.
"""

from __future__ import annotations

from typing import Sequence

import base64
import io
import json
import os
from importlib.resources import files

import numpy as np

THUMB_WIDTH = 192


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _thumb_uri(img: np.ndarray) -> str:
    from PIL import Image

    im = Image.fromarray(np.asarray(img, np.uint8))
    if im.width > THUMB_WIDTH:
        im = im.resize((THUMB_WIDTH, max(1, round(im.height * THUMB_WIDTH / im.width))), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    im.save(buf, format="JPEG", quality=80)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def confidence_percentiles(conf: np.ndarray) -> np.ndarray:
    """[N] confidences -> [N] float32 percentile ranks in [0, 100) (share of values below each one)."""
    conf = np.asarray(conf).reshape(-1)
    order = np.argsort(conf, kind="stable")
    ranks = np.empty(conf.size, np.float64)
    sorted_conf = conf[order]
    # ties share the lowest rank, so "conf >= percentile P" keeps the same pixels as export.confidence_mask
    ranks[order] = np.searchsorted(sorted_conf, sorted_conf, side="left")
    return (100.0 * ranks / max(conf.size, 1)).astype(np.float32)


def viewer_payload(rec, max_points: int = 300_000, seed: int = 0, title: str = "reconstruction") -> dict:
    """A Reconstruction -> the JSON-ready dict the page reads (see the module docstring)."""
    from httm_jax.io.glb import frustum_segments

    pts = np.asarray(rec.world_points_from_depth, np.float32).reshape(-1, 3)
    conf = np.asarray(rec.depth_conf, np.float32).reshape(-1)
    s, h, w = rec.depth.shape[:3]
    frame = np.repeat(np.arange(s, dtype=np.uint16), h * w)
    cols = np.asarray(rec.images, np.uint8).reshape(-1, 3)
    valid = np.all(np.isfinite(pts), axis=-1) & np.isfinite(conf)
    pct = np.zeros(conf.size, np.float32)
    pct[valid] = confidence_percentiles(conf[valid])
    idx = np.nonzero(valid)[0]
    if idx.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx.size, max_points, replace=False))
        idx = np.nonzero(valid)[0][idx]
    pts, cols, pct, frame = pts[idx], cols[idx], pct[idx], frame[idx]

    ext = np.asarray(rec.extrinsics, np.float64)
    centres = -np.einsum("sji,sj->si", ext[:, :, :3], ext[:, :, 3])
    # the view's statistics in float64: finite float32 points near its limit (3e38) overflow a float32 mean
    confident = (pts[pct >= 50.0] if np.any(pct >= 50.0) else pts).astype(np.float64)
    fallback = centres[0] + ext[0, 2, :3]
    if confident.shape[0]:
        target = np.median(confident, axis=0)
        lo, hi = np.percentile(confident, [2, 98], axis=0)
        extent = float(np.max(hi - lo))
    else:
        target, extent = fallback, 1.0
    extent = extent if np.isfinite(extent) and extent > 0 else 1.0
    forward, up = ext[0, 2, :3], -ext[0, 1, :3]
    distance = max(float(np.linalg.norm(target - centres[0])) * 1.6, 0.8 * extent)
    if not (np.all(np.isfinite(target)) and np.isfinite(distance) and distance > 0):
        target, distance = fallback, 1.6
    segs = frustum_segments(ext, rec.intrinsics, (h, w), 0.06 * extent)
    cameras = []
    for i in range(s):
        corners = segs[i, :4, 1]
        if not np.all(np.isfinite(corners)):        # unusable intrinsics (e.g. random weights): a point
            corners = np.repeat(centres[i][None], 4, 0)
        cameras.append({"name": str(rec.frame_names[i]), "centre": centres[i].tolist(),
                        "corners": corners.tolist(), "thumb": _thumb_uri(rec.images[i])})
    return {
        "title": title, "num_points": int(pts.shape[0]),
        "positions": _b64(pts.astype("<f4")), "colors": _b64(cols), "conf_pct": _b64(pct.astype("<f4")),
        "frame": _b64(frame.astype("<u2")), "cameras": cameras,
        "view": {"target": target.tolist(), "distance": distance, "forward": forward.tolist(), "up": up.tolist()},
    }


def render_html(payload: dict) -> str:
    template = (files("httm_jax") / "assets" / "viewer" / "viewer.html").read_text(encoding="utf-8")
    data = json.dumps(payload, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    title = payload["title"].replace("&", "&amp;").replace("<", "&lt;")
    from httm_jax.safety import html_signature

    page = template.replace("__TITLE__", f"httm-vggt view: {title}").replace("__DATA__", data)
    return page.replace("<head>", "<head>\n" + html_signature("view"), 1)     # marks the page as ours


def write_viewer(rec, out: str | os.PathLike, max_points: int = 300_000, *, title: str = "reconstruction",
                 inputs: Sequence = (), force: bool = False) -> dict:
    """A reconstruction (anything with Reconstruction's arrays, e.g. `run.Reconstruction.load(folder)`) -> a
    self-contained viewer page at `out`.

    `out` follows httm_jax.safety.check_output_file (an existing page of ours is replaced only with force;
    never one of `inputs` or a user's file); a reconstruction without one finite point is refused.
    """
    from httm_jax import safety

    if max_points < 1:
        raise ValueError(f"--max-points {max_points} must be >= 1")
    safety.check_output_file(out, force=force, inputs=list(inputs), option="--out")
    payload = viewer_payload(rec, max_points=max_points, title=title)
    if payload["num_points"] == 0:
        raise ValueError(f"{title}: no point to show: every predicted point is NaN/Inf (non-finite weights or "
                         "inputs); nothing was written")
    html = render_html(payload)
    safety.write_output_file(out, html, check=False)
    return {"num_points": payload["num_points"], "num_frames": len(payload["cameras"]), "bytes": len(html)}
