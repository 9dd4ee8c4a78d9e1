"""The reconstruction pipeline: frames -> VGGT forward pass -> decoded cameras and points -> files on disk.

    from httm_jax import load_pretrained
    from httm_jax.pipeline import reconstruct

    model, params = load_pretrained("ckpt/vggt-1b")
    rec = reconstruct(["frames/"], model, params)          # or a video, or an [S, H, W, 3] array
    rec.save("out/", colmap=True, glb=True)

Stages (each usable alone): `load_frames` (image files, a folder, or a video sampled at `fps`) ->
`compile_forward` / `run_forward` (one jitted VGGT forward pass) -> `decode` (pose encoding -> extrinsics and
intrinsics, depth unprojected to world points) -> `Reconstruction.save` (predictions.npz, points.ply,
cameras.json, preview.png, and optionally a COLMAP model and scene.glb, written atomically by
utils.export.write_reconstruction). The CLI (`httm-vggt reconstruct`) is a thin layer over these.
"""

from __future__ import annotations

import dataclasses
import pathlib
import warnings
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from httm_jax.io.video import is_video, read_video_frames
from httm_jax.utils.export import write_reconstruction
from httm_jax.utils.preprocess import (IMAGE_EXTENSIONS, list_images, load_and_preprocess_images,
                                       preprocess_image)

PathLike = Union[str, pathlib.Path]


def sample_frames_dir() -> pathlib.Path:
    """Folder of the sample frames bundled with the package (kitchen, Mip-NeRF 360; see assets/README.md)."""
    from importlib.resources import files

    return pathlib.Path(str(files("httm_jax") / "assets" / "sample_frames"))


# ---------------------------------------------------------------- frames

@dataclasses.dataclass(frozen=True)
class Frames:
    """Preprocessed input frames.

    images [S, H, W, 3] float32 in [0, 1]; names [S] (file names, or "<video stem>_00000", ...);
    original_size_wh [S, 2] int; times_s [S] seconds into the video (None for image files);
    source: the video path (None for image files); bundled: the package's sample frames were used.
    """
    images: np.ndarray
    names: list
    original_size_wh: np.ndarray
    times_s: Optional[list] = None
    source: Optional[str] = None
    bundled: bool = False


def collect_image_paths(inputs: Sequence[PathLike]) -> tuple[list[pathlib.Path], bool]:
    """Inputs (folders and/or image files; none: the bundled samples) -> (image paths, bundled)."""
    if not inputs:
        paths = list_images(sample_frames_dir())
        if not paths:
            raise ValueError(f"the bundled sample frames are missing from {sample_frames_dir()} (broken install?)")
        return paths, True
    paths: list[pathlib.Path] = []
    for item in inputs:
        p = pathlib.Path(item)
        if p.is_dir():
            found = list_images(p)
            if not found:
                raise ValueError(f"no image files in {p}{_folder_hint(p)}; expected {', '.join(IMAGE_EXTENSIONS)}")
            paths.extend(found)
        elif p.exists():
            paths.append(p)
        else:
            raise ValueError(f"input not found: {p}")
    return paths, False


def _folder_hint(p: pathlib.Path) -> str:
    """What a folder without images holds: files, only subfolders, or nothing."""
    files = sorted(f.name for f in p.iterdir() if f.is_file())
    dirs = sorted(f.name for f in p.iterdir() if f.is_dir())
    if files:
        return f" (it holds {', '.join(files[:5])}{', ...' if len(files) > 5 else ''})"
    if dirs:
        return (f" (it holds only folders: {', '.join(dirs[:5])}{', ...' if len(dirs) > 5 else ''}; pass one of "
                "them, frames are not searched recursively)")
    return " (it is empty)"


def load_frames(inputs: Sequence[PathLike] = (), mode: str = "crop", fps: Optional[float] = None,
                max_frames: Optional[int] = None,
                warn: Optional[Callable[[str], None]] = None) -> Frames:
    """Image files / folders (read in name order) or one video file -> Frames.

    A video is sampled at `fps` (default 2) frames per second, keeping at most `max_frames`; fps and
    max_frames are refused for image inputs (nothing is dropped silently). `warn` receives preprocessing
    warnings (mixed sizes); default: they are re-issued as Python warnings.
    """
    inputs = [inputs] if isinstance(inputs, (str, pathlib.Path)) else list(inputs)
    videos = [p for p in inputs if is_video(p)]
    if videos:
        if len(inputs) != 1:
            raise ValueError(f"a video input must be the only input; got {len(inputs)} inputs including "
                             f"{videos[0]}")
        vid = read_video_frames(videos[0], fps=2.0 if fps is None else fps, max_frames=max_frames)
        images = np.stack([preprocess_image(im, mode) for im in vid.images])
        return Frames(images, list(vid.names), np.asarray([vid.size_wh] * len(vid.names), np.int64),
                      list(vid.times_s), str(videos[0]))
    if fps is not None or max_frames is not None:
        raise ValueError("--fps and --max-frames apply to a video input only (pass an .mp4/.mov/... file)")
    paths, bundled = collect_image_paths(inputs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        images = load_and_preprocess_images(paths, mode=mode)
    for w in caught:
        (warn or (lambda m: warnings.warn(m, stacklevel=2)))(str(w.message))
    from PIL import Image

    sizes = []
    for p in paths:
        with Image.open(p) as im:
            sizes.append(im.size)
    return Frames(images, [p.name for p in paths], np.asarray(sizes, np.int64), bundled=bundled)


def frames_from_array(images: np.ndarray, names: Optional[Sequence[str]] = None) -> Frames:
    """An [S, H, W, 3] array (uint8, or float in [0, 1]; H, W multiples of 14) -> Frames, as is."""
    x = np.asarray(images)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images must be [S, H, W, 3], got shape {x.shape}")
    x = x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)
    s, h, w = x.shape[:3]
    names = list(names) if names is not None else [f"frame_{i:05d}" for i in range(s)]
    if len(names) != s:
        raise ValueError(f"{len(names)} names for {s} frames")
    return Frames(x, names, np.asarray([[w, h]] * s, np.int64))


# ---------------------------------------------------------------- model

def compile_forward(config, params, batch):
    """Jit-compile VGGT(config).apply for this batch [1, S, H, W, 3] -> a compiled executable."""
    import jax

    from httm_jax.models.vggt import VGGT

    return jax.jit(VGGT(config).apply).lower(params, batch).compile()


def run_forward(compiled, params, batch) -> dict:
    """One forward pass, waited for (so that timings are real)."""
    import jax

    return jax.block_until_ready(compiled(params, batch))


class StagedForward:
    """VGGT(config)'s forward pass as separately compiled steps, so that a long sequence reports where it is:
    the aggregator, the camera head, then the depth and point heads `config.dpt_frames_chunk` frames at a
    time. Same outputs as VGGT(config).apply (the DPT heads see every frame on its own; the ragged last chunk
    overlaps the previous one instead of being padded, as DPTHead._chunked does).

    TODO(issue 14): this repeats VGGT.__call__'s head wiring; once the model has one head-wiring forward
    pass, build the steps from it.

        staged = StagedForward(config, params, batch)      # compiles every step
        out = staged(params, batch, on_step=lambda stage, done, total: ...)
    """

    def __init__(self, config, params, batch):
        import jax

        from httm_jax.models.aggregator import Aggregator
        from httm_jax.models.camera_head import CameraHead
        from httm_jax.models.dpt_head import DPTHead

        if config.enable_track:
            raise ValueError("StagedForward runs the camera, depth and point heads only (enable_track=False)")
        self.config = config
        c = config
        b, self.num_frames = batch.shape[:2]
        if b != 1:
            raise ValueError(f"StagedForward takes one sequence (batch 1), got batch {b}")
        self.chunk = min(int(c.dpt_frames_chunk), self.num_frames)
        self.psi = 1 + c.num_register_tokens
        p = params["params"] if "params" in params else params
        # the aggregator returns its kept-layer buffer (no copies of the layers); the heads read slices of it
        aggregator = Aggregator(c, c.output_layers(), kept_buffer=True)

        def agg(pp, x):
            return aggregator.apply({"params": pp}, x)

        self._agg = jax.jit(agg).lower(p["aggregator"], batch).compile()
        kept = jax.eval_shape(agg, p["aggregator"], batch)
        layer_shape, dtype = kept.buffer.shape[1:], kept.buffer.dtype
        self._heads = {}
        if c.enable_camera:
            cam = CameraHead(c.camera_head)
            self._cam = jax.jit(lambda pp, t: cam.apply({"params": pp}, t)[-1]).lower(
                p["camera_head"], jax.ShapeDtypeStruct((*layer_shape[:2], 1, layer_shape[3]), dtype)).compile()
        chunk_tokens = {k: jax.ShapeDtypeStruct((1, self.chunk, *layer_shape[2:]), dtype) for k in kept}
        chunk_images = jax.ShapeDtypeStruct((1, self.chunk, *batch.shape[2:]), batch.dtype)
        for name, on, hcfg, keys in (("depth_head", c.enable_depth, c.depth_head_config, ("depth", "depth_conf")),
                                     ("point_head", c.enable_point, c.point_head_config,
                                      ("world_points", "world_points_conf"))):
            if not on:
                continue
            head = DPTHead(hcfg())
            fn = jax.jit(lambda pp, t, x, head=head: head.apply({"params": pp}, t, x, self.psi,
                                                               frames_chunk=self.chunk))
            needed = {k: chunk_tokens[k] for k in hcfg().intermediate_layer_idx}
            self._heads[name] = (fn.lower(p[name], needed, chunk_images).compile(), keys,
                                 hcfg().intermediate_layer_idx)

    def steps(self) -> int:
        """Number of steps a call reports: aggregator, camera head, then each DPT chunk of each head."""
        n_chunks = -(-self.num_frames // self.chunk)
        return 1 + int(self.config.enable_camera) + n_chunks * len(self._heads)

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax
        import jax.numpy as jnp

        p = params["params"] if "params" in params else params
        total, done = self.steps(), 0

        def step(stage):
            nonlocal done
            done += 1
            if on_step is not None:
                on_step(stage, done, total)

        tokens = jax.block_until_ready(self._agg(p["aggregator"], batch))
        step("aggregator")
        out: dict[str, Any] = {}
        if self.config.enable_camera:
            out["pose_enc"] = jax.block_until_ready(self._cam(p["camera_head"],
                                                              tokens.tokens(self.config.depth - 1, 0, 1)))
            step("camera head")
        s, chunk = self.num_frames, self.chunk
        starts = [min(i * chunk, s - chunk) for i in range(-(-s // chunk))]
        for name, (fn, keys, layers) in self._heads.items():
            parts = []
            for k, a in enumerate(starts):
                tok = {i: tokens.frames(i, a, chunk)[None] for i in layers}  # batch 1: frames a .. a + chunk
                res = jax.block_until_ready(fn(p[name], tok, batch[:, a:a + chunk]))
                lo = 0 if k == 0 else (starts[k - 1] + chunk) - a          # skip the overlap
                parts.append([r[:, lo:] for r in res])
                step(f"{name.replace('_', ' ')} {k + 1}/{len(starts)}")
            for j, key in enumerate(keys):
                out[key] = jnp.concatenate([pt[j] for pt in parts], axis=1)
        out["images"] = batch
        return out


# ---------------------------------------------------------------- reconstruction

@dataclasses.dataclass
class Reconstruction:
    """One decoded reconstruction (frames S, processed size H x W; no batch axis).

    depth [S, H, W, 1], depth_conf [S, H, W], world_points [S, H, W, 3] (point head), world_points_conf
    [S, H, W], world_points_from_depth [S, H, W, 3], extrinsics [S, 3, 4] world-to-camera (OpenCV axes),
    intrinsics [S, 3, 3] (pixels of the processed frames), pose_enc [S, 9], images [S, H, W, 3] uint8,
    frame_names [S], original_size_wh [S, 2], mode, frame_times [S] seconds (video input) or None.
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

    ARRAYS = ("depth", "depth_conf", "world_points", "world_points_conf", "world_points_from_depth",
              "extrinsics", "intrinsics", "pose_enc", "images")

    @property
    def num_frames(self) -> int:
        return int(self.depth.shape[0])

    @property
    def image_size_hw(self) -> tuple[int, int]:
        return int(self.depth.shape[1]), int(self.depth.shape[2])

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays of predictions.npz (see utils.export)."""
        out = {k: getattr(self, k) for k in self.ARRAYS}
        if self.original_size_wh is not None:
            out["original_size_wh"] = np.asarray(self.original_size_wh, np.int64)
        out["mode"] = np.asarray(self.mode)
        return out

    def save(self, folder: PathLike, *, conf_threshold: float = 50.0, max_points: Optional[int] = 2_000_000,
             force: bool = False, preview: bool = True, colmap: bool = False, glb: bool = False,
             meta: Optional[Mapping[str, Any]] = None, inputs: Sequence[PathLike] = ()) -> dict[str, Any]:
        """Write predictions.npz, points.ply, cameras.json, preview.png (+ sparse/0 and images/ with colmap,
        scene.glb with glb) into `folder`, atomically (utils.export.write_reconstruction: a temporary folder
        beside `folder`, renamed into place when complete; `inputs`: paths `folder` may not be or hold, see
        httm_jax.safety). Returns {"num_points", "files", "warnings"}."""
        writers = []
        if colmap:
            from httm_jax.io.colmap import colmap_writer

            writers.append(colmap_writer(max_points=max_points))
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
        """Read back a folder written by save (or its predictions.npz)."""
        p = pathlib.Path(folder)
        npz = p / "predictions.npz" if p.is_dir() else p
        if not npz.is_file():
            raise ValueError(f"{npz} not found: expected a folder written by `httm-vggt reconstruct`")
        with np.load(npz) as z:
            missing = [k for k in cls.ARRAYS + ("frames",) if k not in z]
            if missing:
                raise ValueError(f"{npz} is missing {missing}: not written by `httm-vggt reconstruct`?")
            kw = {k: z[k] for k in cls.ARRAYS}
            return cls(**kw, frame_names=[str(x) for x in z["frames"]],
                       original_size_wh=z["original_size_wh"] if "original_size_wh" in z else None,
                       mode=str(z["mode"]) if "mode" in z else "crop",
                       frame_times=z["frame_times"] if "frame_times" in z else None)


def decode(outputs: Mapping[str, Any], frames: Frames, mode: str = "crop") -> Reconstruction:
    """Model outputs (batch 1) + their Frames -> Reconstruction: cameras decoded from the pose encoding
    (intrinsics in pixels of the processed frames), depth unprojected to world points."""
    from httm_jax.utils.geometry import unproject_depth_map_to_point_map
    from httm_jax.utils.pose_enc import pose_encoding_to_extri_intri

    f32 = lambda x: np.asarray(x, dtype=np.float32)[0]  # noqa: E731
    h, w = frames.images.shape[1:3]
    pose_enc = f32(outputs["pose_enc"])
    ext, intr = pose_encoding_to_extri_intri(pose_enc, (h, w))
    depth = f32(outputs["depth"])
    ext, intr = np.asarray(ext, np.float32), np.asarray(intr, np.float32)
    images_u8 = np.clip(np.round(frames.images * 255.0), 0, 255).astype(np.uint8)
    return Reconstruction(
        depth=depth, depth_conf=f32(outputs["depth_conf"]), world_points=f32(outputs["world_points"]),
        world_points_conf=f32(outputs["world_points_conf"]),
        world_points_from_depth=np.asarray(unproject_depth_map_to_point_map(depth, ext, intr), np.float32),
        extrinsics=ext, intrinsics=intr, pose_enc=pose_enc, images=images_u8, frame_names=list(frames.names),
        original_size_wh=frames.original_size_wh, mode=mode,
        frame_times=None if frames.times_s is None else np.asarray(frames.times_s, np.float64))


def reconstruct(images: Union[Sequence[PathLike], PathLike, np.ndarray, Frames], model, params, *,
                mode: str = "crop", fps: Optional[float] = None, max_frames: Optional[int] = None,
                frames_chunk: Optional[int] = None,
                on_step: Optional[Callable[[str, int, int], None]] = None) -> Reconstruction:
    """Frames -> Reconstruction with one forward pass of `model`.

    Args:
      images: image paths / a folder / one video path (see load_frames), an [S, H, W, 3] array
        (frames_from_array), or Frames.
      model: a VGGT module (its config, merge included, is used) or a VGGTConfig.
      params: its parameters ({"params": ...}).
      fps, max_frames: video sampling. frames_chunk: frames per DPT-head chunk (memory).
      on_step: progress callback (stage, done, total); given, the forward pass runs in steps (StagedForward:
        the same outputs) and it is called after each.
    Raises httm_jax.device_memory.DeviceMemoryError (a ValueError) before compiling when the memory plan says
    the run does not fit the GPU's allocator, naming the fix (XLA_PYTHON_CLIENT_MEM_FRACTION, offload, frames).
    """
    from httm_jax.models.vggt import VGGTConfig

    if isinstance(images, Frames):
        frames = images
    elif isinstance(images, np.ndarray):
        frames = frames_from_array(images)
    else:
        frames = load_frames(images, mode=mode, fps=fps, max_frames=max_frames)
    config = model if isinstance(model, VGGTConfig) else model.config
    config = dataclasses.replace(config, enable_track=False)
    if frames_chunk is not None:
        config = dataclasses.replace(config, dpt_frames_chunk=frames_chunk)
    batch = frames.images[None]
    from httm_jax.device_memory import check_fits

    check_fits(config, params, batch.shape[1], batch.shape[2], batch.shape[3])  # before compiling
    if on_step is not None:
        out = StagedForward(config, params, batch)(params, batch, on_step=on_step)
    else:
        out = run_forward(compile_forward(config, params, batch), params, batch)
    return decode(out, frames, mode)
