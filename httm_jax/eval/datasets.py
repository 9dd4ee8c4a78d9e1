"""7-Scenes and NRGBD test scenes as FastVGGT's evaluation reads them (eval/data.py and eval/base.py of
mystorm16/FastVGGT; written from a reading of it, none of its code), for `httm-vggt eval-dataset`.

Layouts (ROOT is what `--root` names):

    7-Scenes: ROOT/<scene>/TestSplit.txt          lines "sequenceN" -> test sequence ROOT/<scene>/seq-0N
              ROOT/<scene>/seq-0N/frame-000000.color.png       640 x 480 RGB
                                  frame-000000.depth.proj.png  uint16 mm, depth registered to the colour
                                                               camera (65535 invalid)
                                  frame-000000.pose.txt        4 x 4 camera-to-world, OpenCV axes
              frames: i = 0 .. n - 1 (n = files with "color" in the name), keyframes [::kf];
              intrinsics fx = fy = 525, cx = 320, cy = 240.
    NRGBD:    ROOT/<scene>/images/img{i}.png, ROOT/<scene>/depth/depth{i}.png (uint16 mm),
              ROOT/<scene>/poses.txt                    4 lines per 4 x 4 camera-to-world, OpenGL axes
                                                        (converted to OpenCV by negating columns 1 and 2)
              every sub-folder of ROOT is a scene; keyframes [::min(kf, n // 2)];
              intrinsics fx = fy = 554.2562584220408, cx = 320, cy = 240.

Depth: / 1000 to metres (float32); valid where 1e-3 <= d <= 10 (values outside are set to 0, as the
protocol does), 65535 invalid in 7-Scenes. A frame whose pose is not finite ("nan" in NRGBD's poses.txt) is
skipped with a warning and counted (FastVGGT keeps such a frame with an identity pose, a wrong ground truth).

Every kept frame is cropped and resized as the protocol does (`crop_resize`): crop to the largest window
centred on the principal point, resize so that both sides cover 518 x 392 (image: LANCZOS when shrinking,
BICUBIC when enlarging; depth: nearest neighbour with OpenCV's INTER_NEAREST index rule, floor(x * src /
dst)), centre-crop to 518 x 392; the intrinsics follow every step. A colour image whose size differs from
its depth map is first resized to it (PIL bilinear).
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
import warnings
from typing import Optional, Sequence

import numpy as np

DATASETS = ("7scenes", "nrgbd")
SIZE_WH = (518, 392)
INTRINSICS = {"7scenes": (525.0, 525.0, 320.0, 240.0),
              "nrgbd": (554.2562584220408, 554.2562584220408, 320.0, 240.0)}
DEPTH_RANGE = (1e-3, 10.0)
MIN_FRAMES = 2
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


class DatasetLayoutError(ValueError):
    """ROOT (or one scene) is not laid out as the dataset's protocol expects; the message names the file."""


@dataclasses.dataclass(frozen=True)
class SceneRef:
    """One test scene, found but not read: its name ("chess/seq-03", "kitchen"), folder and the keyframe
    ids to read (7-Scenes "000010", NRGBD "10")."""
    dataset: str
    name: str
    path: pathlib.Path
    frame_ids: tuple[str, ...]
    num_files: int
    stride: int


@dataclasses.dataclass
class Scene:
    """The kept keyframes of one scene after the protocol's crop: images [S, 392, 518, 3] uint8, depth
    [S, 392, 518] float32 metres (0 invalid), intrinsics [S, 3, 3], cam_to_world [S, 4, 4] (OpenCV axes),
    frame_ids [S]; skipped: ids of keyframes left out for a non-finite pose."""
    ref: SceneRef
    images: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    cam_to_world: np.ndarray
    frame_ids: list[str]
    skipped: list[str]

    @property
    def num_frames(self) -> int:
        return int(self.images.shape[0])


# ---------------------------------------------------------------- crop and resize

def _colmap_crop_matrix(k: np.ndarray, in_wh, out_wh, scale: float = 1.0) -> np.ndarray:
    """Intrinsics after scaling by `scale` and cropping the centred out_wh window (pixel centres at
    integers, scaled about the pixel corner as in COLMAP's convention)."""
    margins = np.asarray(in_wh, np.float64) * scale - np.asarray(out_wh, np.float64)
    if np.any(margins < 0):
        raise ValueError(f"cannot crop {tuple(out_wh)} out of {tuple(in_wh)} scaled by {scale}")
    k = np.array(k, np.float64)
    k[:2, 2] += 0.5
    k[:2, :] *= scale
    k[:2, 2] -= 0.5 * margins
    k[:2, 2] -= 0.5
    return k


def nearest_resize(depth: np.ndarray, out_wh: tuple[int, int]) -> np.ndarray:
    """[h, w] -> [out_h, out_w] nearest neighbour with OpenCV INTER_NEAREST's rule: source index
    min(floor(x / (out / in)), in - 1), in float64 as OpenCV computes it."""
    h, w = depth.shape
    ow, oh = int(out_wh[0]), int(out_wh[1])
    xs = np.minimum(np.floor(np.arange(ow) * (1.0 / (ow / w))).astype(np.int64), w - 1)
    ys = np.minimum(np.floor(np.arange(oh) * (1.0 / (oh / h))).astype(np.int64), h - 1)
    return depth[ys[:, None], xs[None, :]]


def crop_resize(image: np.ndarray, depth: np.ndarray, intrinsics: np.ndarray,
                size_wh: tuple[int, int] = SIZE_WH) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The protocol's crop of one view (module docstring).

    Args:
      image: [h, w, 3] uint8. depth: [h, w] float32 metres. intrinsics: [3, 3].
      size_wh: the output (width, height), landscape.
    Returns:
      (image [H, W, 3] uint8, depth [H, W] float32, intrinsics [3, 3] float64) with (W, H) = size_wh.
    """
    from PIL import Image

    h, w = depth.shape
    if image.shape[:2] != (h, w):
        image = np.asarray(Image.fromarray(image).resize((w, h), Image.Resampling.BILINEAR))
    k = np.array(intrinsics, np.float64)
    cx, cy = (int(v) for v in np.round(k[:2, 2]))
    mx, my = min(cx, w - cx), min(cy, h - cy)
    if not (mx > w / 5 and my > h / 5):
        raise ValueError(f"principal point ({k[0, 2]:g}, {k[1, 2]:g}) lies too close to the border of a {w}x{h} "
                         "frame for the protocol's crop around it")
    l, t = cx - mx, cy - my
    image, depth = image[t:cy + my, l:cx + mx], depth[t:cy + my, l:cx + mx]
    k[0, 2] -= l
    k[1, 2] -= t
    w, h = 2 * mx, 2 * my
    if h > 1.1 * w or 0.9 < h / w < 1.1:
        raise ValueError(f"a {w}x{h} (portrait or square) frame: the protocol's {size_wh[0]}x{size_wh[1]} "
                         "evaluation reads landscape frames only")
    scale = max(size_wh[0] / w, size_wh[1] / h) + 1e-8
    out = np.floor(np.array([w, h]) * scale).astype(int)
    pil = Image.fromarray(image).resize(tuple(int(v) for v in out), Image.Resampling.LANCZOS if scale < 1
                                        else Image.Resampling.BICUBIC)
    depth = nearest_resize(depth, tuple(out))
    k = _colmap_crop_matrix(k, (w, h), out, scale)
    k2 = _colmap_crop_matrix(k, out, size_wh)
    l, t = (int(v) for v in np.round(k[:2, 2] - k2[:2, 2]))
    image = np.asarray(pil)[t:t + size_wh[1], l:l + size_wh[0]]
    depth = depth[t:t + size_wh[1], l:l + size_wh[0]]
    k[0, 2] -= l
    k[1, 2] -= t
    return np.ascontiguousarray(image), np.ascontiguousarray(depth, np.float32), k


# ---------------------------------------------------------------- files

def _require(path: pathlib.Path, what: str, hint: str = "") -> pathlib.Path:
    if not path.is_file():
        raise DatasetLayoutError(f"{what} {path} not found{hint}")
    return path


def read_depth_png(path: pathlib.Path, scale: float, dtype=np.float32, invalid: Optional[int] = None) -> np.ndarray:
    """The one reader of 16-bit depth PNGs: [h, w] metres in `dtype` (raw / scale, the division in `dtype`), 0
    where the raw value is 0, 65535 (the sensors' no-return value) or `invalid`. Anything but a single-channel
    16-bit image is a DatasetLayoutError naming the file."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            check_depth_mode(path, im.mode)
            raw = np.asarray(im)
    except OSError as e:
        raise DatasetLayoutError(f"cannot read depth map {path}: {e}") from None
    if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
        raise DatasetLayoutError(f"depth map {path} is {raw.dtype} of shape {raw.shape}: expected a single-channel "
                                 "16-bit PNG")
    bad = (raw == 0) | (raw == 65535) | ((raw == invalid) if invalid is not None else False)
    d = raw.astype(dtype) / dtype(scale)
    return np.where(bad, dtype(0.0), d)


def read_depth_mm(path: pathlib.Path, invalid: Optional[int] = None) -> np.ndarray:
    """A 16-bit depth PNG in millimetres -> [h, w] float32 metres, 0 where invalid (module docstring)."""
    d = read_depth_png(path, 1000.0, np.float32, invalid)
    lo, hi = (np.float32(v) for v in DEPTH_RANGE)
    return np.where((d >= lo) & (d <= hi), d, np.float32(0.0))


DEPTH_MODES = ("I;16", "I;16B", "I;16L", "I")       # PIL's modes of a 16-bit single-channel PNG


def check_depth_mode(path: pathlib.Path, mode: str) -> None:
    """DatasetLayoutError unless PIL's `mode` of the depth map is 16-bit single-channel (the protocol's depth
    is uint16 millimetres: an 8-bit map would be read as 0 .. 0.255 m)."""
    if mode not in DEPTH_MODES:
        what = {"L": "an 8-bit single-channel", "P": "a palette", "1": "a 1-bit", "RGB": "an 8-bit RGB",
                "RGBA": "an 8-bit RGBA", "LA": "an 8-bit grey + alpha"}.get(mode, f"a {mode}")
        raise DatasetLayoutError(f"depth map {path} is {what} image (PIL mode {mode}): the protocol's depth is a "
                                 "single-channel 16-bit PNG in millimetres; convert the dataset's original depth "
                                 "maps, not a preview of them")


def read_rgb(path: pathlib.Path) -> np.ndarray:
    """An image file -> [h, w, 3] uint8 RGB (alpha dropped)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB"))
    except OSError as e:
        raise DatasetLayoutError(f"cannot read image {path}: {e}") from None


def read_pose(path: pathlib.Path) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as e:
        raise DatasetLayoutError(f"cannot parse the pose in {path}: {e}") from None
    if m.size != 16:
        raise DatasetLayoutError(f"{path} holds {m.size} numbers: expected a 4x4 camera-to-world matrix")
    m = m.reshape(4, 4)
    check_invertible(m, str(path))
    return m


def check_invertible(c2w: np.ndarray, where: str) -> None:
    """DatasetLayoutError when a finite 4x4 pose cannot be a camera-to-world matrix (all zeros, or a rotation
    block that is not invertible); a non-finite pose is the protocol's "invalid frame", skipped elsewhere."""
    if np.all(np.isfinite(c2w)) and not abs(np.linalg.det(c2w[:3, :3])) > 1e-6:
        kind = "all zeros" if not np.any(c2w) else "not invertible (its 3x3 rotation block is singular)"
        raise DatasetLayoutError(f"the pose in {where} is {kind}: expected a 4x4 camera-to-world matrix (a frame "
                                 "without a pose is written as nan, which the protocol skips)")


def read_nrgbd_poses(path: pathlib.Path) -> np.ndarray:
    """NRGBD's poses.txt -> [N, 4, 4] camera-to-world in OpenCV axes (NaN where the file says nan)."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) % 4:
        raise DatasetLayoutError(f"{path} has {len(lines)} non-empty lines: expected 4 per 4x4 pose")
    rows = []
    for n, ln in enumerate(lines, 1):
        try:
            row = [float(x) for x in ln.split()]
        except ValueError as e:
            raise DatasetLayoutError(f"cannot parse {path}, non-empty line {n} ({ln.strip()[:60]!r}): {e}") from None
        if len(row) != 4:
            raise DatasetLayoutError(f"{path}, non-empty line {n} holds {len(row)} numbers ({ln.strip()[:60]!r}): "
                                     "every line holds 4, one row of a 4x4 camera-to-world pose")
        rows.append(row)
    m = np.array(rows, np.float64).reshape(-1, 4, 4)
    for i, c2w in enumerate(m):
        check_invertible(c2w, f"{path} (pose {i}, non-empty lines {4 * i + 1}-{4 * i + 4})")
    return m @ _GL_TO_CV


# ---------------------------------------------------------------- scenes

def _folders(root: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))


def _select(refs: list[SceneRef], names: Optional[Sequence[str]], dataset: str) -> list[SceneRef]:
    if not names:
        return refs
    out, unknown = [], []
    for n in names:
        hit = [r for r in refs if r.name == n or r.name.split("/")[0] == n]
        if not hit:
            unknown.append(n)
        out.extend(h for h in hit if h not in out)
    if unknown:
        raise DatasetLayoutError(f"--scenes {unknown} not found in the {dataset} test scenes: "
                                 f"{', '.join(r.name for r in refs)}")
    return out


def list_scenes(dataset: str, root, kf: int = 10, scenes: Optional[Sequence[str]] = None) -> list[SceneRef]:
    """The test scenes of ROOT (module docstring), without reading any frame. scenes: names to keep
    ("chess/seq-03", or "chess" for all its test sequences; NRGBD: folder names)."""
    if dataset not in DATASETS:
        raise ValueError(f"dataset {dataset!r} is unknown: choose one of {', '.join(DATASETS)}")
    if not isinstance(kf, int) or isinstance(kf, bool) or kf < 1:
        raise ValueError(f"kf={kf!r} is invalid: the keyframe stride must be an integer >= 1")
    root = pathlib.Path(root)
    if not root.is_dir():
        raise DatasetLayoutError(f"--root {root} is not a folder")
    one = root / ("TestSplit.txt" if dataset == "7scenes" else "poses.txt")
    if one.is_file():
        raise DatasetLayoutError(f"{root} is one {dataset} scene ({one.name} is in it): pass the folder that holds "
                                 f"the scenes, {root.parent}, and choose scenes with --scenes {root.name}")
    folders = _folders(root)
    refs = _seven_scenes(root, folders, kf) if dataset == "7scenes" else _nrgbd(root, folders, kf)
    return _select(refs, scenes, dataset)


def _seven_scenes(root: pathlib.Path, folders: list[pathlib.Path], kf: int) -> list[SceneRef]:
    if not folders:
        raise DatasetLayoutError(f"{root} holds no scene folders: expected {root}/<scene>/TestSplit.txt "
                                 "(the 7-Scenes scenes chess, fire, heads, office, pumpkin, redkitchen, stairs)")
    refs = []
    for scene in folders:
        split = _require(scene / "TestSplit.txt", "7-Scenes split file",
                         f": {root} must hold the 7-Scenes scene folders, each with TestSplit.txt and its "
                         "seq-XX folders")
        for line in split.read_text().splitlines():
            digits = "".join(c for c in line if c.isdigit())
            if not digits:
                continue
            seq = scene / f"seq-{digits.zfill(2)}"
            if not seq.is_dir():
                raise DatasetLayoutError(f"{split} lists {line.strip()!r} but {seq} is not a folder")
            n = sum(1 for f in seq.iterdir() if "color" in f.name)
            ids = tuple(f"{i:06d}" for i in range(n))[::kf]
            if len(ids) < MIN_FRAMES:
                fix = (f"pass --kf {max(n - 1, 1)} or less" if n >= MIN_FRAMES
                       else "the sequence holds too few colour images")
                raise DatasetLayoutError(f"--kf {kf} over the {n} frame(s) of {seq} leaves {len(ids)} keyframe(s); "
                                         f"the protocol needs at least {MIN_FRAMES}: {fix}")
            refs.append(SceneRef("7scenes", f"{scene.name}/{seq.name}", seq, ids, n, kf))
    return refs


_IMG = re.compile(r"^img(\d+)\.png$")


def _nrgbd(root: pathlib.Path, folders: list[pathlib.Path], kf: int) -> list[SceneRef]:
    if not folders:
        raise DatasetLayoutError(f"{root} holds no scene folders: expected {root}/<scene>/images/img0.png, "
                                 f"{root}/<scene>/depth/depth0.png and {root}/<scene>/poses.txt")
    refs = []
    for scene in folders:
        _require(scene / "poses.txt", "NRGBD poses file", f": every folder of {root} is read as an NRGBD scene")
        if not (scene / "images").is_dir():
            raise DatasetLayoutError(f"NRGBD image folder {scene / 'images'} not found (expected images/img0.png)")
        n = sum(1 for f in (scene / "images").iterdir() if _IMG.match(f.name))
        stride = min(kf, n // 2)
        if stride < 1:
            raise DatasetLayoutError(f"{scene / 'images'} holds {n} img<i>.png frame(s): the protocol needs at "
                                     f"least {MIN_FRAMES}")
        refs.append(SceneRef("nrgbd", scene.name, scene, tuple(str(i) for i in range(n))[::stride], n, stride))
    return refs


def _view_paths(ref: SceneRef, i: str) -> tuple[pathlib.Path, pathlib.Path, Optional[pathlib.Path]]:
    if ref.dataset == "7scenes":
        p = ref.path / f"frame-{i}"
        color = _require(p.with_name(p.name + ".color.png"), "colour image")
        raw = p.with_name(p.name + ".depth.png")
        hint = (f" ({raw.name} is there, but the protocol reads the depth registered to the colour camera, "
                "depth.proj.png, which SimpleRecon's data_scripts/7scenes_preprocessing.py writes)"
                if raw.is_file() else "")
        depth = _require(p.with_name(p.name + ".depth.proj.png"), "depth map", hint)
        pose = _require(p.with_name(p.name + ".pose.txt"), "pose file")
        return color, depth, pose
    color = _require(ref.path / "images" / f"img{i}.png", "colour image")
    depth = _require(ref.path / "depth" / f"depth{i}.png", "depth map")
    return color, depth, None


def check_scene(ref: SceneRef) -> int:
    """What can be checked of a scene without decoding a frame, so that a bad file of any scene is found
    before the first scene runs: every keyframe's colour image, depth map (16-bit: from its header) and pose
    (read: finite poses must be invertible) -> the number of frames the scene runs (keyframes with a finite
    pose, as `load_scene` keeps them). Raises DatasetLayoutError."""
    from PIL import Image

    poses_all = _nrgbd_poses(ref) if ref.dataset == "nrgbd" else None
    kept = 0
    for i in ref.frame_ids:
        color, depth, pose = _view_paths(ref, i)
        kept += bool(np.all(np.isfinite(read_pose(pose) if pose is not None else poses_all[int(i)])))
        try:
            with Image.open(depth) as d:
                check_depth_mode(depth, d.mode)
        except OSError as e:
            raise DatasetLayoutError(f"cannot read depth map {depth}: {e}") from None
    return kept


def _nrgbd_poses(ref: SceneRef) -> np.ndarray:
    poses_all = read_nrgbd_poses(ref.path / "poses.txt")
    if poses_all.shape[0] < ref.num_files:
        raise DatasetLayoutError(f"{ref.path / 'poses.txt'} holds {poses_all.shape[0]} poses for "
                                 f"{ref.num_files} images")
    return poses_all


def load_scene(ref: SceneRef, size_wh: tuple[int, int] = SIZE_WH, warn=None) -> Scene:
    """Read and crop every keyframe of `ref` (module docstring). warn(msg): skipped frames (default: a
    Python warning). Raises DatasetLayoutError (a missing file, named) or ValueError when fewer than
    MIN_FRAMES keyframes have a finite pose and valid depth."""
    fx, fy, cx, cy = INTRINSICS[ref.dataset]
    k0 = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    poses_all = None
    if ref.dataset == "nrgbd":
        poses_all = _nrgbd_poses(ref)
    images, depths, intrs, poses, kept, skipped = [], [], [], [], [], []
    usable = 0
    for i in ref.frame_ids:
        color, depth_path, pose_path = _view_paths(ref, i)
        pose = read_pose(pose_path) if pose_path is not None else poses_all[int(i)]
        if not np.all(np.isfinite(pose)):
            skipped.append(i)
            continue
        depth = read_depth_mm(depth_path, invalid=65535 if ref.dataset == "7scenes" else None)
        rgb = read_rgb(color)
        try:
            img, dep, k = crop_resize(rgb, depth, k0, size_wh)
        except ValueError as e:
            sizes = (f" (the colour image is {rgb.shape[1]}x{rgb.shape[0]}, resized to its depth map's "
                     f"{depth.shape[1]}x{depth.shape[0]}: is {depth_path.name} the depth of this frame?)"
                     if rgb.shape[:2] != depth.shape else "")
            raise DatasetLayoutError(f"frame {i} of {ref.dataset} {ref.name} ({color}, {depth_path}): {e}{sizes}"
                                     ) from None
        usable += bool(np.any(dep > 0))
        images.append(img)
        depths.append(dep)
        intrs.append(k)
        poses.append(pose)
        kept.append(i)
    if skipped:
        msg = (f"{ref.dataset} {ref.name}: {len(skipped)} of {len(ref.frame_ids)} keyframes skipped for a "
               f"non-finite pose (frames {', '.join(skipped[:8])}{', ...' if len(skipped) > 8 else ''})")
        (warn or (lambda m: warnings.warn(m, stacklevel=3)))(msg)
    if usable < MIN_FRAMES:
        raise ValueError(f"{ref.dataset} {ref.name}: only {usable} of {len(ref.frame_ids)} keyframes (stride "
                         f"{ref.stride} over {ref.num_files} frames) have a finite pose and valid depth; the "
                         f"protocol needs at least {MIN_FRAMES}")
    return Scene(ref, np.stack(images), np.stack(depths), np.stack(intrs), np.stack(poses), kept, skipped)
