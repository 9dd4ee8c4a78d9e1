"""Decoded outputs and the reconstruction on disk: `decode` (pose encoding -> extrinsics and intrinsics, depth
unprojected to world points) -> `Reconstruction` (cameras, depth, points, colours, confidences; `.save(folder)`
writes predictions.npz, points.ply, cameras.json, preview.png and optionally a COLMAP model, nerfstudio's
transforms.json and scene.glb through io.export.write_reconstruction; `.load(folder)` reads them back), and
`reconstruct`, the whole path: frames (run.frames) -> the forward pass (run.forward) -> decode.
`Reconstruction.at_original_resolution(i)` gives frame i's depth and points at its original size.
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from httm_jax.io.export import without_unusable_cameras, write_reconstruction
from httm_jax.run.forward import compile_forward, run_forward
from httm_jax.run.frames import Frames, frames_from_array, load_frames
from httm_jax.utils.predictions import read_predictions
from httm_jax.utils.preprocess import (identity_transform, intrinsics_to_original, preprocess_steps,
                                       preprocess_transform, to_processed)

PathLike = Union[str, pathlib.Path]


# ---------------------------------------------------------------- reconstruction

@dataclasses.dataclass
class Reconstruction:
    """One decoded reconstruction (frames S, processed size H x W; no batch axis).

    depth [S, H, W, 1], depth_conf [S, H, W], world_points [S, H, W, 3] (point head), world_points_conf
    [S, H, W], world_points_from_depth [S, H, W, 3], extrinsics [S, 3, 4] world-to-camera (OpenCV axes),
    intrinsics [S, 3, 3] (pixels of the processed frames), pose_enc [S, 9], images [S, H, W, 3] uint8,
    frame_names [S], original_size_wh [S, 2], mode, frame_times [S] seconds (video input) or None;
    preprocess [S, 6] every preprocessing step's parameters (utils.preprocess.preprocess_transform; derived
    from original_size_wh and mode when not given), sources [S] the input image files (None for a video or an
    array), originals [S] decoded video frames at their original size (not saved) or None. The COLMAP and
    nerfstudio exports and at_original_resolution map everything back through preprocess.
    """
    depth: np.ndarray
    depth_conf: np.ndarray
    world_points: np.ndarray
    world_points_conf: np.ndarray
    world_points_from_depth: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    pose_enc: np.ndarray
    images: np.ndarray
    frame_names: list
    original_size_wh: Optional[np.ndarray] = None
    mode: str = "crop"
    frame_times: Optional[np.ndarray] = None
    preprocess: Optional[np.ndarray] = None
    sources: Optional[list] = None
    originals: Optional[list] = None

    ARRAYS = ("depth", "depth_conf", "world_points", "world_points_conf", "world_points_from_depth",
              "extrinsics", "intrinsics", "pose_enc", "images")

    def __post_init__(self):
        if self.preprocess is None:
            h, w = self.image_size_hw
            sizes = (np.asarray([[w, h]] * self.num_frames) if self.original_size_wh is None
                     else np.asarray(self.original_size_wh).reshape(-1, 2))
            # frames given at the size the model saw were not preprocessed
            same = bool(np.all(sizes == [w, h]))
            self.preprocess = np.stack([identity_transform(wh) if same else preprocess_transform(wh, self.mode, (h, w))
                                        for wh in sizes])
        self.preprocess = np.asarray(self.preprocess, np.int64).reshape(self.num_frames, 6)

    @property
    def num_frames(self) -> int:
        return int(self.depth.shape[0])

    @property
    def image_size_hw(self) -> tuple[int, int]:
        return int(self.depth.shape[1]), int(self.depth.shape[2])

    def preprocess_steps(self, i: int) -> list[dict]:
        """Frame i's preprocessing, step by step (resize, crop, pad: utils.preprocess.preprocess_steps)."""
        return preprocess_steps(self.preprocess[i], self.image_size_hw)

    def original_intrinsics(self) -> np.ndarray:
        """[S, 3, 3] intrinsics in pixels of the original images (pixel centres at integers)."""
        return intrinsics_to_original(self.intrinsics, self.preprocess)

    def at_original_resolution(self, i: int) -> dict[str, np.ndarray]:
        """Frame i's predictions resampled to its original w0 x h0 image.

        Returns {"depth" [h0, w0] (bilinear), "depth_conf" [h0, w0], "world_points" [h0, w0, 3] (the depth
        unprojected with the original-resolution camera), "valid" [h0, w0] bool (False where the original was
        cropped away; nan there), "intrinsics" [3, 3] (original pixels), "extrinsics" [3, 4]}.
        """
        if not 0 <= i < self.num_frames:
            raise IndexError(f"frame {i} out of range: the reconstruction has {self.num_frames} frames")
        t = self.preprocess[i]
        w0, h0 = int(t[0]), int(t[1])
        v, u = np.mgrid[0:h0, 0:w0]
        uv = to_processed(np.stack([u, v], -1).astype(np.float64), t)
        depth, valid = _bilinear(self.depth[i, ..., 0], uv, t, self.image_size_hw)
        conf, _ = _bilinear(self.depth_conf[i], uv, t, self.image_size_hw)
        k = self.original_intrinsics()[i]
        ext = np.asarray(self.extrinsics[i], np.float64)
        rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u, np.float64)], -1)
        cam = rays * depth[..., None]
        world = (cam - ext[:, 3]) @ ext[:, :3]                          # R^T (x_cam - t)
        return {"depth": depth.astype(np.float32), "depth_conf": conf.astype(np.float32),
                "world_points": world.astype(np.float32), "valid": valid, "intrinsics": k, "extrinsics": ext}

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of predictions.npz (see io.export)."""
        out = {k: getattr(self, k) for k in self.ARRAYS}
        if self.original_size_wh is not None:
            out["original_size_wh"] = np.asarray(self.original_size_wh, np.int64)
        out["mode"] = np.asarray(self.mode)
        out["preprocess"] = np.asarray(self.preprocess, np.int64)
        if self.sources is not None:
            out["sources"] = np.asarray([str(x) for x in self.sources])
        return out

    def save(self, folder: PathLike, *, conf_threshold: float = 50.0, max_points: Optional[int] = 2_000_000,
             force: bool = False, preview: bool = True, colmap: bool = False, glb: bool = False,
             nerfstudio: bool = False, camera_model: str = "PINHOLE", shared_camera: bool = False,
             sparse=None, meta: Optional[Mapping[str, Any]] = None, inputs: Sequence[PathLike] = (),
             on_step: Optional[Callable[[str, int, int], None]] = None) -> dict[str, Any]:
        """Write predictions.npz, points.ply, cameras.json, preview.png into `folder`, atomically
        (io.export.write_reconstruction: a temporary folder beside `folder`, renamed into place when complete;
        `inputs`: paths `folder` may not be or hold, see httm_jax.safety), and with

          colmap: sparse/0/*.bin + images/ at the original resolution (io.colmap);
          nerfstudio: transforms.json + sparse_pc.ply + images/ (io.nerfstudio);
          glb: scene.glb.

        camera_model ("PINHOLE" | "SIMPLE_PINHOLE") and shared_camera (one camera for all frames) shape the
        COLMAP / nerfstudio cameras; sparse: an io.colmap.SparseModel to export instead of the confident
        depth pixels (bundle_adjust's). on_step(stage, done, total): progress of those exports.
        Returns {"num_points", "files", "warnings"}."""
        writers = []
        if colmap or nerfstudio:
            from httm_jax.io.colmap import scene_writer

            writers.append(scene_writer(
                colmap=colmap, nerfstudio=nerfstudio, transforms=self.preprocess, frame_names=self.frame_names,
                sources=self.sources, originals=self.originals, camera_model=camera_model,
                shared=shared_camera, max_points=max_points, sparse=sparse, on_step=on_step))
        if glb:
            from httm_jax.io import require
            from httm_jax.io.glb import glb_writer

            require("trimesh", "glb", "scene.glb")           # fail before anything is written
            writers.append(glb_writer())
        return write_reconstruction(folder, self.arrays(), self.frame_names, conf_threshold=conf_threshold,
                                    max_points=max_points, force=force, preview=preview, meta=meta,
                                    frame_times=None if self.frame_times is None else list(self.frame_times),
                                    extra_writers=writers, inputs=inputs)

    @classmethod
    def load(cls, folder: PathLike) -> "Reconstruction":
        """Read back a folder written by save (or its predictions.npz; utils.predictions.read_predictions)."""
        z = read_predictions(folder, required=cls.ARRAYS + ("frames",))
        return cls(**{k: z[k] for k in cls.ARRAYS}, frame_names=[str(x) for x in z["frames"]],
                   original_size_wh=z.get("original_size_wh"), mode=str(z.get("mode", "crop")),
                   frame_times=z.get("frame_times"), preprocess=z.get("preprocess"),
                   sources=[str(x) for x in z["sources"]] if "sources" in z else None)


def _bilinear(img: np.ndarray, uv: np.ndarray, transform: np.ndarray, hw) -> tuple[np.ndarray, np.ndarray]:
    """Sample [H, W] img at processed coordinates uv [..., 2] (pixel centres at integers; edges clamped) ->
    (values [...] nan outside the resized image's part of the frame, valid [...])."""
    h, w = int(hw[0]), int(hw[1])
    ox, oy, rw, rh = int(transform[4]), int(transform[5]), int(transform[2]), int(transform[3])
    x0, y0 = max(ox, 0), max(oy, 0)                          # the frame's pixels that show the image
    x1, y1 = min(ox + rw, w) - 1, min(oy + rh, h) - 1
    x, y = uv[..., 0], uv[..., 1]
    valid = (x >= x0 - 0.5) & (x <= x1 + 0.5) & (y >= y0 - 0.5) & (y <= y1 + 0.5)
    x, y = np.clip(x, x0, x1), np.clip(y, y0, y1)
    xf, yf = np.minimum(np.floor(x).astype(np.int64), max(x1 - 1, x0)), np.minimum(np.floor(y).astype(np.int64),
                                                                                  max(y1 - 1, y0))
    xc, yc = np.minimum(xf + 1, x1), np.minimum(yf + 1, y1)
    ax, ay = x - xf, y - yf
    im = np.asarray(img, np.float64)
    out = ((1 - ay) * ((1 - ax) * im[yf, xf] + ax * im[yf, xc]) + ay * ((1 - ax) * im[yc, xf] + ax * im[yc, xc]))
    return np.where(valid, out, np.nan), valid


def decode(outputs: Mapping[str, Any], frames: Frames, mode: str = "crop") -> Reconstruction:
    """Model outputs (batch 1) + their Frames -> Reconstruction: cameras decoded from the pose encoding
    (intrinsics in pixels of the processed frames), depth unprojected to world points. A model without a
    point head (no world_points in outputs) gets those depth points, with depth_conf, as its point map."""
    from httm_jax.utils.geometry import unproject_depth_map_to_point_map
    from httm_jax.utils.pose_enc import pose_encoding_to_extri_intri

    f32 = lambda x: np.asarray(x, dtype=np.float32)[0]  # noqa: E731
    h, w = frames.images.shape[1:3]
    pose_enc = f32(outputs["pose_enc"])
    ext, intr = pose_encoding_to_extri_intri(pose_enc, (h, w))
    depth = f32(outputs["depth"])
    ext, intr = np.asarray(ext, np.float32), np.asarray(intr, np.float32)
    images_u8 = np.clip(np.round(frames.images * 255.0), 0, 255).astype(np.uint8)
    depth_conf = f32(outputs["depth_conf"])
    depth_points = without_unusable_cameras(unproject_depth_map_to_point_map(depth, ext, intr), ext, intr)
    point_head = "world_points" in outputs
    return Reconstruction(
        depth=depth, depth_conf=depth_conf,
        world_points=f32(outputs["world_points"]) if point_head else depth_points,
        world_points_conf=f32(outputs["world_points_conf"]) if point_head else depth_conf,
        world_points_from_depth=depth_points, extrinsics=ext, intrinsics=intr, pose_enc=pose_enc, images=images_u8,
        frame_names=list(frames.names),
        original_size_wh=frames.original_size_wh, mode=mode,
        frame_times=None if frames.times_s is None else np.asarray(frames.times_s, np.float64),
        preprocess=frames.transforms, sources=frames.paths, originals=frames.originals)


def reconstruct(images: Union[Sequence[PathLike], PathLike, np.ndarray, Frames], model, params, *,
                mode: str = "crop", fps: Optional[float] = None, max_frames: Optional[int] = None,
                frames_chunk: Optional[int] = None, runs: int = 1,
                on_step: Optional[Callable[[str, int, int], None]] = None,
                on_compiled: Optional[Callable[[], None]] = None, compile_cache: bool = True,
                devices: Optional[int] = None) -> Reconstruction:
    """Frames -> Reconstruction with one forward pass of `model`.

    Args:
      images: image paths / a folder / one video path (see load_frames), an [S, H, W, 3] array
        (frames_from_array), or Frames.
      model: a VGGT module (its config, merge included, is used) or a VGGTConfig.
      params: its parameters ({"params": ...}).
      fps, max_frames: video sampling. frames_chunk: frames per DPT-head chunk (memory).
      runs: forward passes to run (the first one's outputs are decoded; more are for timing them).
      on_step: progress callback (stage, done, total) after each step of each run. A sequence longer than one
        DPT chunk runs in steps (`runs_in_steps`: aggregator, camera head, each DPT chunk); a shorter one in one
        step ("forward").
      on_compiled: called once the forward pass is compiled, before the first run.
      compile_cache: compile through JAX's persistent compilation cache (run.compile_cache: a second run of
        the same shapes reads the executable from disk; HTTM_JAX_COMPILE_CACHE=0 turns it off).
      devices: local devices to split the frames over (parallel.device_memory.plan_devices: None is one device
        unless several accelerators are present and one device's plan does not fit, then all of them; 1 forces
        one device; S must be a multiple of the count). Sharded, the forward pass is one step
        (run.forward.ShardedForward).
    Raises ValueError for no frames (an empty list or array), or for S not a multiple of the devices. Raises
    httm_jax.parallel.device_memory.DeviceMemoryError (a ValueError) before compiling when the memory plan says
    the run does not fit the GPU's allocator (per device when sharded), naming the fix
    (XLA_PYTHON_CLIENT_MEM_FRACTION, offload, frames).
    """
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.run.compile_cache import enable_compile_cache

    if isinstance(images, Frames):
        frames = images
    elif isinstance(images, np.ndarray):
        if images.ndim == 0 or images.shape[0] == 0:
            raise ValueError(f"reconstruct: no frames (an array of shape {images.shape}); pass [S, H, W, 3] "
                             "images with S >= 1")
        frames = frames_from_array(images)
    elif not isinstance(images, (str, pathlib.Path)) and len(images) == 0:
        raise ValueError("reconstruct: no frames (an empty list); pass image paths, a folder or a video "
                         "(run.sample_frames_dir() holds the bundled sample frames)")
    else:
        frames = load_frames(images, mode=mode, fps=fps, max_frames=max_frames)
    if runs < 1:
        raise ValueError(f"runs={runs} must be >= 1")
    config = model if isinstance(model, VGGTConfig) else model.config
    config = dataclasses.replace(config, enable_track=False)
    if frames_chunk is not None:
        config = dataclasses.replace(config, dpt_frames_chunk=frames_chunk)
    batch = frames.images[None]
    import jax

    from httm_jax.parallel.device_memory import plan_devices
    from httm_jax.parallel.sharding import frame_mesh

    n = plan_devices(config, params, *batch.shape[1:4], devices)       # the fit check, before compiling
    mesh = frame_mesh(n, devices=jax.local_devices()) if n > 1 else None
    enable_compile_cache(compile_cache)
    forward = compile_forward(config, params, batch, mesh=mesh)
    if on_compiled is not None:
        on_compiled()
    out = run_forward(forward, params, batch, on_step)
    for _ in range(runs - 1):
        run_forward(forward, params, batch, on_step)
    return decode(out, frames, mode)




