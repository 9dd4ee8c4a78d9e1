"""The reconstruction pipeline: frames -> VGGT forward pass -> decoded cameras and points -> files on disk.

    from httm_jax import load_pretrained
    from httm_jax.run.pipeline import reconstruct

    model, params = load_pretrained("ckpt/vggt-1b")
    rec = reconstruct(["frames/"], model, params)          # or a video, or an [S, H, W, 3] array
    rec.save("out/", colmap=True, glb=True)

Stages (each usable alone): `load_frames` (image files, a folder, or a video sampled at `fps`) ->
`compile_forward` / `run_forward` (one compiled VGGT forward pass, in steps for long sequences) -> `decode` (pose encoding -> extrinsics and
intrinsics, depth unprojected to world points) -> `Reconstruction.save` (predictions.npz, points.ply,
cameras.json, preview.png, and optionally a COLMAP model and nerfstudio's transforms.json at the original
image resolution, and scene.glb, written atomically by io.export.write_reconstruction). `bundle_adjust`
refines the cameras with the model's own tracks (`predict_tracks`) before a COLMAP / nerfstudio export:

    sparse, stats = bundle_adjust(rec, model, params)      # needs a checkpoint with the track head
    rec.save("out/", colmap=True, nerfstudio=True, sparse=sparse)

`Reconstruction.at_original_resolution(i)` gives frame i's depth and points at its original size. The CLI
(`httm-vggt reconstruct`) is a thin layer over these.
"""

from __future__ import annotations

import dataclasses
import pathlib
import warnings
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from httm_jax.io.video import is_video, read_video_frames
from httm_jax.io.export import without_unusable_cameras, write_reconstruction
from httm_jax.utils.predictions import read_predictions
from httm_jax.utils.preprocess import (IMAGE_EXTENSIONS, check_readable_file, identity_transform, intrinsics_to_original,
                                       list_images, load_and_preprocess_images, preprocess_image,
                                       preprocess_steps, preprocess_transform, to_processed)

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
    source: the video path (None for image files); bundled: the package's sample frames were used;
    transforms [S, 6] the preprocessing of each frame (utils.preprocess.preprocess_transform; None: derived
    from original_size_wh); paths [S] the image files (None for a video or an array); originals [S] the
    decoded video frames at their original size (PIL images; None for image files).
    """
    images: np.ndarray
    names: list
    original_size_wh: np.ndarray
    times_s: Optional[list] = None
    source: Optional[str] = None
    bundled: bool = False
    transforms: Optional[np.ndarray] = None
    paths: Optional[list] = None
    originals: Optional[list] = None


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
        elif p.exists() or p.is_symlink():
            paths.append(check_readable_file(p))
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
        check_readable_file(videos[0], "video")
        vid = read_video_frames(videos[0], fps=2.0 if fps is None else fps, max_frames=max_frames)
        images = np.stack([preprocess_image(im, mode) for im in vid.images])
        sizes = np.asarray([vid.size_wh] * len(vid.names), np.int64)
        return Frames(images, list(vid.names), sizes, list(vid.times_s), str(videos[0]),
                      transforms=_transforms(sizes, mode, images.shape[1:3]), originals=list(vid.images))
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
    sizes = np.asarray(sizes, np.int64)
    return Frames(images, [p.name for p in paths], sizes, bundled=bundled,
                  transforms=_transforms(sizes, mode, images.shape[1:3]), paths=[str(p) for p in paths])


def _transforms(sizes_wh: np.ndarray, mode: str, out_hw) -> np.ndarray:
    """[S, 2] original sizes -> [S, 6] preprocessing transforms (utils.preprocess.preprocess_transform)."""
    return np.stack([preprocess_transform(wh, mode, out_hw) for wh in np.asarray(sizes_wh).reshape(-1, 2)])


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
    return Frames(x, names, np.asarray([[w, h]] * s, np.int64),
                  transforms=np.stack([identity_transform((w, h))] * s))


# ---------------------------------------------------------------- model

def runs_in_steps(config, num_frames: int) -> bool:
    """The rule for running the forward pass in steps (StagedForward): the sequence needs more than one DPT chunk,
    so that a long run reports where it is and the first chunk gives an ETA (the outputs are the same)."""
    return num_frames > config.dpt_frames_chunk


def compile_forward(config, params, batch):
    """Compile VGGT(config)'s forward pass for batch [1, S, H, W, 3] (a host array) -> forward(params, batch,
    on_step=None) -> the outputs of `VGGT.apply(..., return_images=False)`: a StagedForward when `runs_in_steps`,
    else one executable (on_step then sees one step, ("forward", 1, 1))."""
    import jax

    from httm_jax.models.vggt import VGGT

    if runs_in_steps(config, batch.shape[1]):
        return StagedForward(config, params, batch)
    fn, donate = one_step_program(VGGT(config))
    return _OneStep(jax.jit(fn, donate_argnums=donate).lower(params, batch).compile())


def one_step_program(model) -> tuple[Callable, tuple[int, ...]]:
    """The one-step forward pass of `compile_forward` (and of benchmarks/memory_plan.py): fn(params, batch) ->
    outputs without the `images` echo (the caller has the frames), and the argnums to donate: the batch (host
    data, transferred for each call), whose device copy becomes `world_points`, the one output of its shape and
    dtype (nothing when the point head is off)."""
    def fn(p, x):
        return model.apply(p, x, return_images=False)

    return fn, ((1,) if model.config.enable_point else ())


def check_batch(batch) -> None:
    """The image checks model.apply makes eagerly (NaN / Inf, [0, 1], float dtype), made on the concrete
    batch [B, S, H, W, 3] before a compiled forward pass, where the traced model cannot make them."""
    from httm_jax.models.vggt import _check_image_values

    _check_image_values(np.asarray(batch))


class _OneStep:
    """A compiled whole forward pass with the on_step interface of StagedForward."""

    def __init__(self, compiled):
        self.compiled = compiled

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax

        check_batch(batch)
        out = jax.block_until_ready(self.compiled(params, batch))
        if on_step is not None:
            on_step("forward", 1, 1)
        return out


def run_forward(forward, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
    """One forward pass of a `compile_forward` result, waited for (so that timings are real); both kinds of
    result check the batch first (check_batch)."""
    return forward(params, batch, on_step=on_step)


class StagedForward:
    """VGGT(config)'s forward pass run as its own steps (`VGGT.aggregate`, `VGGT.camera`, `VGGT.depth` /
    `VGGT.points`), each compiled separately, so that a long sequence reports where it is: the aggregator, the
    camera head, then the depth and point heads `config.dpt_frames_chunk` frames at a time. Same outputs as
    VGGT(config).apply(..., return_images=False) (the DPT heads see every frame on its own; the ragged last chunk overlaps the previous
    one instead of being padded, as DPTHead._chunked does).

        staged = StagedForward(config, params, batch)      # compiles every step
        out = staged(params, batch, on_step=lambda stage, done, total: ...)
    """

    def __init__(self, config, params, batch):
        import jax

        from httm_jax.models.vggt import VGGT

        if config.enable_track:
            raise ValueError("StagedForward runs the camera, depth and point heads only (enable_track=False)")
        b, self.num_frames = batch.shape[:2]
        if b != 1:
            raise ValueError(f"StagedForward takes one sequence (batch 1), got batch {b}")
        self.chunk = min(int(config.dpt_frames_chunk), self.num_frames)
        self.config = config = dataclasses.replace(config, dpt_frames_chunk=self.chunk)
        self.model = model = VGGT(config)
        p = params["params"] if "params" in params else params

        def step(name, method):
            """A jitted model step that reads only its submodule's params."""
            return jax.jit(lambda pp, *a: model.apply({"params": {name: pp}}, *a, method=method))

        self._agg = step("aggregator", VGGT.aggregate).lower(p["aggregator"], batch).compile()
        kept = jax.eval_shape(lambda pp, x: model.apply({"params": {"aggregator": pp}}, x, method=VGGT.aggregate),
                              p["aggregator"], batch)
        layer_shape, dtype = kept.layer_shape(), kept.dtype
        if config.enable_camera:
            self._cam = step("camera_head", VGGT.camera).lower(
                p["camera_head"], jax.ShapeDtypeStruct((*layer_shape[:2], 1, layer_shape[3]), dtype)).compile()
        chunk_tokens = {k: jax.ShapeDtypeStruct((1, self.chunk, *layer_shape[2:]), dtype) for k in kept}
        chunk_images = jax.ShapeDtypeStruct((1, self.chunk, *batch.shape[2:]), batch.dtype)
        self._heads = {}
        for name, on, method, hcfg, keys in (
                ("depth_head", config.enable_depth, VGGT.depth, config.depth_head_config(), ("depth", "depth_conf")),
                ("point_head", config.enable_point, VGGT.points, config.point_head_config(),
                 ("world_points", "world_points_conf"))):
            if on:
                layers = hcfg.intermediate_layer_idx
                needed = {k: chunk_tokens[k] for k in layers}
                self._heads[name] = (step(name, method).lower(p[name], needed, chunk_images).compile(), keys, layers)

    def steps(self) -> int:
        """Number of steps a call reports: aggregator, camera head, then each DPT chunk of each head."""
        n_chunks = -(-self.num_frames // self.chunk)
        return 1 + int(self.config.enable_camera) + n_chunks * len(self._heads)

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax
        import jax.numpy as jnp

        check_batch(batch)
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
            poses = self._cam(p["camera_head"], self.model.camera_tokens(tokens))
            out["pose_enc"] = jax.block_until_ready(poses[-1])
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
        return out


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
                on_compiled: Optional[Callable[[], None]] = None) -> Reconstruction:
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
    Raises httm_jax.parallel.device_memory.DeviceMemoryError (a ValueError) before compiling when the memory plan says
    the run does not fit the GPU's allocator, naming the fix (XLA_PYTHON_CLIENT_MEM_FRACTION, offload, frames).
    """
    from httm_jax.models.vggt import VGGTConfig

    if isinstance(images, Frames):
        frames = images
    elif isinstance(images, np.ndarray):
        frames = frames_from_array(images)
    else:
        frames = load_frames(images, mode=mode, fps=fps, max_frames=max_frames)
    if runs < 1:
        raise ValueError(f"runs={runs} must be >= 1")
    config = model if isinstance(model, VGGTConfig) else model.config
    config = dataclasses.replace(config, enable_track=False)
    if frames_chunk is not None:
        config = dataclasses.replace(config, dpt_frames_chunk=frames_chunk)
    batch = frames.images[None]
    from httm_jax.parallel.device_memory import check_fits

    check_fits(config, params, batch.shape[1], batch.shape[2], batch.shape[3])  # before compiling
    forward = compile_forward(config, params, batch)
    if on_compiled is not None:
        on_compiled()
    out = run_forward(forward, params, batch, on_step)
    for _ in range(runs - 1):
        run_forward(forward, params, batch, on_step)
    return decode(out, frames, mode)


# ---------------------------------------------------------------- bundle adjustment

@dataclasses.dataclass(frozen=True)
class BundleAdjustConfig:
    """Settings of bundle_adjust (see io.sfm for what each filter does).

    query_frames: frames whose pixels are tracked (spread over the sequence; each costs one forward pass of
    the aggregator and the track head); query_points: pixels per query frame; query_method: "grid" or
    "keypoints" (corners); vis_thresh / conf_thresh: the track head's visibility and confidence an
    observation needs; max_reproj_error (original pixels); min_track_length (>= 2); refine_focal_length;
    camera_model / shared_camera: the cameras refined (as the export writes them).
    """
    query_frames: int = 3
    query_points: int = 1024
    query_method: str = "grid"
    vis_thresh: float = 0.2
    conf_thresh: float = 0.2
    max_reproj_error: float = 8.0
    min_track_length: int = 2
    refine_focal_length: bool = False
    max_iterations: int = 100
    camera_model: str = "PINHOLE"
    shared_camera: bool = False

    def __post_init__(self):
        from httm_jax.io.sfm import QUERY_METHODS

        if self.query_method not in QUERY_METHODS:
            raise ValueError(f"query method {self.query_method!r} is unknown: choose {' or '.join(QUERY_METHODS)}")
        for name in ("query_frames", "query_points", "max_iterations"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.min_track_length < 2:
            raise ValueError(f"min_track_length={self.min_track_length} must be >= 2 (one view does not "
                             "constrain a point)")
        if not self.max_reproj_error > 0:
            raise ValueError(f"max_reproj_error={self.max_reproj_error} must be > 0 (pixels)")
        for name in ("vis_thresh", "conf_thresh"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name}={getattr(self, name)} must be in [0, 1)")


def require_track_head(params) -> None:
    """ValueError unless params ({"params": ...} or the inner tree) hold the track head's weights."""
    inner = params.get("params", params) if hasattr(params, "get") else params
    if not (hasattr(inner, "keys") and "track_head" in inner):
        raise ValueError("--ba needs the track head's weights, and these parameters have none: convert the "
                         "released checkpoint with the default config (httm-vggt-convert keeps track_head.* "
                         "unless the config sets enable_track false)")


def predict_tracks(recon: Reconstruction, model, params, cfg: BundleAdjustConfig = BundleAdjustConfig(), *,
                   on_step: Optional[Callable[[str, int, int], None]] = None) -> list[dict]:
    """The track head's tracks of query pixels (io.sfm.grid_query_points / keypoint_query_points on
    confident, non-padded pixels) of cfg.query_frames frames -> [{"frame", "queries" [N, 2], "track" [S, N, 2],
    "vis" [S, N], "conf" [S, N]}] in processed pixels.

    The track head follows pixels of the sequence's first frame, so each query frame q runs the aggregator and
    the track head on the frames reordered to put q first (the reference does the same); one compilation
    serves all (query sets are padded to one size).
    """
    import jax

    from httm_jax.io.sfm import grid_query_points, keypoint_query_points, query_frame_indices
    from httm_jax.models.vggt import VGGT, VGGTConfig
    from httm_jax.utils.metrics import confidence_mask

    require_track_head(params)
    config = model if isinstance(model, VGGTConfig) else model.config
    config = dataclasses.replace(config, enable_track=True, enable_camera=False, enable_depth=False,
                                 enable_point=False)
    s, (h, w) = recon.num_frames, recon.image_size_hw
    t = recon.preprocess
    v, u = np.mgrid[0:h, 0:w]
    conf_ok = confidence_mask(recon.depth_conf, 50.0)                 # the confident half of the pixels
    queries = []
    for q in query_frame_indices(s, cfg.query_frames):
        on_image = (u >= t[q, 4]) & (u < t[q, 4] + t[q, 2]) & (v >= t[q, 5]) & (v < t[q, 5] + t[q, 3])
        valid = on_image & conf_ok[q] & np.all(np.isfinite(recon.world_points_from_depth[q]), -1)
        pts = (grid_query_points(valid, cfg.query_points) if cfg.query_method == "grid"
               else keypoint_query_points(recon.images[q], valid, cfg.query_points))
        if len(pts):
            queries.append((q, pts))
    if not queries:
        raise ValueError("no pixel of the query frames is confident enough to track: nothing to adjust")
    n = max(len(p) for _, p in queries)
    images = recon.images.astype(np.float32) / np.float32(255.0)
    apply = jax.jit(VGGT(config).apply)
    out = []
    for k, (q, pts) in enumerate(queries):
        order = np.array([q] + [i for i in range(s) if i != q])
        padded = np.concatenate([pts, np.repeat(pts[:1], n - len(pts), 0)]).astype(np.float32)
        res = jax.device_get(apply(params, images[order][None], padded[None]))
        back = np.argsort(order)                                      # reordered frame j -> frame order[j]
        conf = res.get("conf")
        out.append({"frame": q, "queries": pts,
                    "track": np.asarray(res["track"][0], np.float64)[back][:, :len(pts)],
                    "vis": np.asarray(res["vis"][0], np.float64)[back][:, :len(pts)],
                    "conf": None if conf is None else np.asarray(conf[0], np.float64)[back][:, :len(pts)]})
        if on_step is not None:
            on_step(f"tracks of frame {q}", k + 1, len(queries))
    return out


def bundle_adjust(recon: Reconstruction, model, params, cfg: BundleAdjustConfig = BundleAdjustConfig(), *,
                  tracks: Optional[Sequence[dict]] = None,
                  on_step: Optional[Callable[[str, int, int], None]] = None):
    """The reconstruction's cameras and points refined with its own tracks (predict_tracks -> io.sfm.tracks_model
    -> io.sfm.bundle_adjust), at the original image resolution -> (io.colmap.SparseModel for
    Reconstruction.save(sparse=...), stats: {"tracks_predicted", "tracks_kept", "observations",
    "mean_reprojection_error_before", "mean_reprojection_error_after", ...}).

    model / params: the model and its parameters, the track head included; cfg: BundleAdjustConfig;
    tracks: predict_tracks' output (or tracks of another tracker in its format) instead of running the track
    head (model and params are then unused)."""
    from httm_jax.io import require
    from httm_jax.io.sfm import bundle_adjust as adjust, tracks_model

    require("pycolmap", "colmap", "bundle adjustment (--ba)")              # before the track head runs
    if recon.num_frames < 2:
        raise ValueError("bundle adjustment needs at least two frames")
    k = np.asarray(recon.intrinsics, np.float64)
    bad = [i for i in range(recon.num_frames) if not (np.all(np.isfinite(k[i])) and k[i, 0, 0] > 0 and k[i, 1, 1] > 0
                                                      and np.all(np.isfinite(recon.extrinsics[i])))]
    if bad:
        raise ValueError(f"bundle adjustment cannot start from the predicted cameras: frame(s) {bad[:5]} have a "
                         f"non-finite or non-positive focal length or pose (e.g. fx={k[bad[0], 0, 0]:.4g}); "
                         "run without --ba")
    if tracks is None:
        tracks = predict_tracks(recon, model, params, cfg, on_step=on_step)
    sparse, stats = tracks_model(tracks, recon.extrinsics, recon.intrinsics, recon.preprocess,
                                 recon.world_points_from_depth, recon.images, recon.frame_names,
                                 camera_model=cfg.camera_model, shared=cfg.shared_camera,
                                 vis_thresh=cfg.vis_thresh, conf_thresh=cfg.conf_thresh,
                                 max_reproj_error=cfg.max_reproj_error, min_track_length=cfg.min_track_length)
    refined, ba = adjust(sparse, max_reproj_error=cfg.max_reproj_error, min_track_length=cfg.min_track_length,
                         refine_focal_length=cfg.refine_focal_length, max_iterations=cfg.max_iterations,
                         on_step=on_step)
    stats = {**stats, **ba, "tracks_before_adjustment": stats["tracks_kept"]}
    return refined, stats


def describe_bundle_adjustment(stats: Mapping[str, Any]) -> str:
    """One line: the mean reprojection error before and after and the tracks kept."""
    return (f"bundle adjustment: mean reprojection error {stats['mean_reprojection_error_before']:.3f} -> "
            f"{stats['mean_reprojection_error_after']:.3f} px; {stats['tracks_kept']:,} of "
            f"{stats['tracks_predicted']:,} tracks kept ({stats['observations']:,} observations; "
            f"{stats['termination']})")
