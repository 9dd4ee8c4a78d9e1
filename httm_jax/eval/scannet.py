"""ScanNet long sequences as FastVGGT's ScanNet evaluation reads them (eval/eval_scannet.py and
vggt/utils/eval_utils.py of mystorm16/FastVGGT; written from a reading of it, none of its code), for
`httm-vggt eval-dataset scannet`: its scene sampling, frame selection, reference pose and Chamfer distance
against the scene's mesh, and the 7-Scenes / NRGBD table metric (httm_jax.eval.protocol) on ScanNet's own
depth maps.

Layout (ROOT is what `--root` names, MESHES what `--gt-mesh` names):

    ROOT/<scene>/color/<id>.jpg                  colour frames (.png / .jpeg too), <id> an integer
    ROOT/<scene>/pose/<id>.txt                   4 x 4 camera-to-world in the mesh's frame, OpenCV axes;
                                                 one holding inf / nan (ScanNet's lost tracking) is invalid
    ROOT/<scene>/depth/<id>.png                  uint16 millimetres (the Acc / Comp / NC rows; optional)
    ROOT/<scene>/intrinsic/intrinsic_depth.txt   the depth camera's K (4 x 4 or 3 x 3), with depth/
    ROOT/<scene>/intrinsic/intrinsic_color.txt   the colour camera's K (may be left out when the colour
                                                 frames have the depth maps' size: then the depth's K)
    MESHES/<scene>/<scene>_vh_clean_2.ply        ScanNet's ground-truth mesh (its vertices are read)

Scenes (`sample_scenes`): the sorted names of ROOT's folders (hidden ones left out); with more than
num_scenes of them, every (n // num_scenes)-th, at most num_scenes. `--scenes` names scenes instead.
Frames (`select_frames`): the ids that have both a colour image and a valid pose, sorted; with more than
`frames` of them, the first plus every ((n - 1) // (frames - 1))-th of the rest, at most frames - 1 of them.
Images: VGGT's "crop" preprocessing (width 518, height round(h * 518 / w / 14) * 14, bicubic, the centre
518 rows kept if taller): 1296 x 968 ScanNet frames become 518 x 392, as in FastVGGT.

Chamfer (`chamfer_row`), FastVGGT's ScanNet protocol: the depth unprojected with the predicted cameras where
its confidence is >= --depth-conf (3.0), placed in the mesh's frame by the reference pose, scaled about its
bounding-box centre by the ratio of the two bounding-box diagonals and moved onto the mesh's box centre;
each cloud capped at 100,000 points (numpy's legacy generator seeded with 33 for each cloud), both
voxel-down-sampled at 5 cm (Open3D), nearest distances both ways (Open3D) clipped at 0.5; acc and comp their
means, chamfer_distance = acc + comp. The model's world is its first frame's camera, so the reference pose
should be the first selected frame's. FastVGGT uses the first VALID pose file of the scene (an id that may
have no image); "fastvggt" keeps that and "corrected" uses the first selected frame; they differ only when
the first valid pose has no image.

Acc / Comp / NC on ScanNet's depth (`gt_points_on_grid`): for every pixel of the model's grid, the
colour-image point it comes from (the crop preprocessing), its ray through the colour camera, the depth-map
pixel nearest to that ray through the depth camera (the two cameras taken to share their centre, as
ScanNet's registered streams do), and that depth pixel's own 3D point; depth outside [1 mm, 10 m] is invalid.
Those points feed `httm_jax.eval.protocol` exactly as the 7-Scenes / NRGBD ground truth does.
"""

from __future__ import annotations

import dataclasses
import pathlib
import re
import warnings
from typing import Any, Callable, Optional, Sequence

import numpy as np

from httm_jax.eval.datasets import DatasetLayoutError, read_depth_mm

DATASET = "scannet"
IMAGE_EXTENSIONS = (".jpg", ".png", ".jpeg")      # FastVGGT's glob order; a later one wins for the same id
DEFAULT_FRAMES = 1000
DEFAULT_NUM_SCENES = 15
DEPTH_CONF = 3.0
CHAMFER_MAX_DIST = 0.5
VOXEL = 0.05
CHAMFER_CAP = 100_000
CHAMFER_SEED = 33
MIN_FRAMES = 3
MESH_SUFFIX = "_vh_clean_2.ply"
_INT = re.compile(r"^[0-9]+$")


class SceneSkipped(ValueError):
    """A scene FastVGGT's script skips as well (no valid pose, fewer than MIN_FRAMES usable frames); the
    message says why. The evaluation goes on with the next scene."""


class NotScored(ValueError):
    """One row of a scene cannot be computed (e.g. no depth passes the confidence threshold); the message
    says why, and the row records it instead of a number."""


# ---------------------------------------------------------------- the protocol's selection rules

def sample_scenes(names: Sequence[str], num_scenes: int) -> list[str]:
    """FastVGGT's scene sampling: sorted names; more than num_scenes: every (n // num_scenes)-th, at most
    num_scenes of them."""
    if not isinstance(num_scenes, int) or isinstance(num_scenes, bool) or num_scenes < 1:
        raise ValueError(f"num_scenes={num_scenes!r} must be an integer >= 1")
    names = sorted(names)
    if len(names) <= num_scenes:
        return names
    return names[::max(1, len(names) // num_scenes)][:num_scenes]


def select_frames(image_ids: Sequence[int], pose_ids: Sequence[int], frames: int) -> tuple[list[int], int]:
    """FastVGGT's frame selection -> (selected ids, step; 1 when all are kept).

    Args:
      image_ids: ids with a colour image. pose_ids: ids with a valid pose. frames: the most to keep (>= 2).
    """
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 2:
        raise ValueError(f"frames={frames!r} must be an integer >= 2")
    valid = sorted(set(int(i) for i in image_ids) & set(int(i) for i in pose_ids))
    if len(valid) <= frames:
        return valid, 1
    step = max(1, (len(valid) - 1) // (frames - 1))
    return [valid[0]] + valid[1:][::step][:frames - 1], step


# ---------------------------------------------------------------- files

def _int_stem(path: pathlib.Path, what: str) -> int:
    if not _INT.match(path.stem):
        raise DatasetLayoutError(f"{what} {path}: the file name must be the frame id, an integer (<id>{path.suffix})")
    return int(path.stem)


def image_files(color_dir: pathlib.Path) -> dict[int, pathlib.Path]:
    """{id: colour image} of ROOT/<scene>/color."""
    out: dict[int, pathlib.Path] = {}
    for ext in IMAGE_EXTENSIONS:
        for f in sorted(color_dir.glob(f"*{ext}")):
            out[_int_stem(f, "colour image")] = f
    return out


def read_poses(pose_dir: pathlib.Path) -> tuple[list[int], np.ndarray, list[int]]:
    """ROOT/<scene>/pose -> (ids of the valid poses in id order, their camera-to-world [N, 4, 4] float64,
    ids of the invalid ones: non-finite numbers, or a file that is not 16 numbers)."""
    files = sorted(pose_dir.glob("*.txt"), key=lambda f: _int_stem(f, "pose file"))
    ids, mats, bad = [], [], []
    for f in files:
        try:
            m = np.array(f.read_text().split(), np.float64)
        except ValueError:
            m = np.array([np.nan])
        if m.size != 16 or not np.all(np.isfinite(m)):
            bad.append(int(f.stem))
            continue
        ids.append(int(f.stem))
        mats.append(m.reshape(4, 4))
    return ids, (np.stack(mats) if mats else np.zeros((0, 4, 4))), bad


def read_intrinsics(path: pathlib.Path) -> np.ndarray:
    """A 4 x 4 or 3 x 3 ScanNet intrinsics file -> K [3, 3] float64."""
    try:
        m = np.array(path.read_text().split(), np.float64)
    except (OSError, ValueError) as e:
        raise DatasetLayoutError(f"cannot read the intrinsics in {path}: {e}") from None
    if m.size not in (9, 16):
        raise DatasetLayoutError(f"{path} holds {m.size} numbers: expected a 4x4 or 3x3 intrinsics matrix")
    n = 4 if m.size == 16 else 3
    k = m.reshape(n, n)[:3, :3]
    if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0):
        raise DatasetLayoutError(f"{path}: the intrinsics need finite, positive focal lengths, got fx {k[0, 0]:g}, "
                                 f"fy {k[1, 1]:g}")
    return k


def _check_principal_point(k: np.ndarray, size_wh: tuple[int, int], source: str, images: str) -> None:
    w, h = size_wh
    if abs(k[0, 2] - (w - 1) / 2) > 0.1 * w or abs(k[1, 2] - (h - 1) / 2) > 0.1 * h:
        raise DatasetLayoutError(f"{source}: principal point ({k[0, 2]:g}, {k[1, 2]:g}) is far from the centre of the "
                                 f"{w}x{h} {images}: these intrinsics do not describe those images (resized copies "
                                 "need their intrinsics scaled with them)")


def read_mesh_points(path: pathlib.Path) -> np.ndarray:
    """The vertices [M, 3] float64 of a PLY mesh (Open3D's point-cloud reader, as the protocol reads it)."""
    from httm_jax.eval.protocol import require_libraries

    o3d, _ = require_libraries()
    pts = np.asarray(o3d.io.read_point_cloud(str(path)).points, np.float64)
    if pts.shape[0] == 0:
        raise DatasetLayoutError(f"ground-truth mesh {path} holds no vertices (not a PLY file Open3D can read?)")
    return pts


# ---------------------------------------------------------------- scenes

@dataclasses.dataclass(frozen=True)
class SceneRef:
    """One ScanNet scene, found but not read: its name, folder and ground-truth mesh."""
    name: str
    path: pathlib.Path
    mesh: pathlib.Path
    dataset: str = DATASET


@dataclasses.dataclass
class Scene:
    """The selected frames of one scene.

    frames: httm_jax.run.Frames (images [S, H, W, 3] float32, their preprocessing); frame_ids [S];
    cam_to_world [S, 4, 4] (the mesh's frame); reference_id / reference_c2w: FastVGGT's reference pose (the
    first valid pose file); gt_points [S, H, W, 3] float32 ScanNet's depth as 3D points in each frame's own
    camera on the model's grid, gt_valid [S, H, W] (both None without depth/); mesh_points [M, 3];
    counts: {"images", "valid_poses", "invalid_poses", "usable", "step"}.
    """
    ref: SceneRef
    frames: Any
    frame_ids: list[int]
    cam_to_world: np.ndarray
    reference_id: int
    reference_c2w: np.ndarray
    gt_points: Optional[np.ndarray]
    gt_valid: Optional[np.ndarray]
    mesh_points: np.ndarray
    counts: dict

    @property
    def num_frames(self) -> int:
        return len(self.frame_ids)


def _folders(root: pathlib.Path) -> list[pathlib.Path]:
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))


def list_scenes(root, gt_mesh, num_scenes: int = DEFAULT_NUM_SCENES, scenes: Optional[Sequence[str]] = None,
                min_scene_frames: Optional[int] = None) -> list[SceneRef]:
    """The scenes to evaluate (module docstring), without reading a frame; each one's color/, pose/ and mesh
    checked. scenes: names to evaluate instead of the sampling. min_scene_frames: only scenes with at least
    that many colour images take part in the sampling (None: all)."""
    root = pathlib.Path(root)
    if not root.is_dir():
        raise DatasetLayoutError(f"--root {root} is not a folder")
    if gt_mesh is None:
        raise DatasetLayoutError("scannet needs --gt-mesh: the folder of ScanNet's scans "
                                 f"(<scene>/<scene>{MESH_SUFFIX} in it)")
    meshes = pathlib.Path(gt_mesh)
    if not meshes.is_dir():
        raise DatasetLayoutError(f"--gt-mesh {meshes} is not a folder (expected <scene>/<scene>{MESH_SUFFIX} in it)")
    if (root / "color").is_dir() and (root / "pose").is_dir():
        raise DatasetLayoutError(f"{root} is one ScanNet scene (color/ and pose/ are in it): pass the folder that "
                                 f"holds the scenes, {root.parent}, and choose scenes with --scenes {root.name}")
    folders = {p.name: p for p in _folders(root)}
    if not folders:
        raise DatasetLayoutError(f"{root} holds no scene folders: expected {root}/<scene>/color/<id>.jpg and "
                                 f"{root}/<scene>/pose/<id>.txt")
    if scenes:
        unknown = [s for s in scenes if s not in folders]
        if unknown:
            raise DatasetLayoutError(f"--scenes {unknown} not found in {root}: {', '.join(sorted(folders)[:20])}"
                                     + (", ..." if len(folders) > 20 else ""))
        names = list(dict.fromkeys(scenes))
    else:
        names = sorted(folders)
        if min_scene_frames:
            names = [n for n in names if (folders[n] / "color").is_dir()
                     and len(image_files(folders[n] / "color")) >= min_scene_frames]
            if not names:
                raise DatasetLayoutError(f"no scene of {root} has {min_scene_frames} colour images or more")
        names = sample_scenes(names, num_scenes)
    refs = []
    for n in names:
        p = folders[n]
        _require_folders(p)
        mesh = _require(meshes / n / f"{n}{MESH_SUFFIX}", "ground-truth mesh", _MESH_HINT)
        refs.append(SceneRef(n, p, mesh))
    return refs


def _grid_points(frames, i: int, depth: np.ndarray, k_color: np.ndarray, k_depth: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Frame i's ground truth on the model's grid (module docstring) -> (points [H, W, 3] in the camera,
    valid [H, W])."""
    from httm_jax.utils.preprocess import to_original

    h, w = frames.images.shape[1:3]
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    t = np.asarray(frames.transforms[i])
    xy = to_original(np.stack([u, v], -1).astype(np.float64), t)
    ow, oh = int(t[0]), int(t[1])
    inside = (xy[..., 0] > -0.5) & (xy[..., 0] < ow - 0.5) & (xy[..., 1] > -0.5) & (xy[..., 1] < oh - 0.5)
    ray = np.stack([(xy[..., 0] - k_color[0, 2]) / k_color[0, 0], (xy[..., 1] - k_color[1, 2]) / k_color[1, 1]], -1)
    ud = np.round(ray[..., 0] * k_depth[0, 0] + k_depth[0, 2]).astype(np.int64)
    vd = np.round(ray[..., 1] * k_depth[1, 1] + k_depth[1, 2]).astype(np.int64)
    dh, dw = depth.shape
    inside &= (ud >= 0) & (ud < dw) & (vd >= 0) & (vd < dh)
    d = np.where(inside, depth[np.clip(vd, 0, dh - 1), np.clip(ud, 0, dw - 1)], 0.0).astype(np.float64)
    pts = np.stack([(ud - k_depth[0, 2]) / k_depth[0, 0] * d, (vd - k_depth[1, 2]) / k_depth[1, 1] * d, d], -1)
    return pts.astype(np.float32), d > 0


def gt_points_on_grid(ref: SceneRef, frames, frame_ids: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """ScanNet's depth maps of the selected frames as points on the model's grid (module docstring) ->
    (points [S, H, W, 3] float32 in each frame's camera, valid [S, H, W])."""
    s, h, w = frames.images.shape[:3]
    pts = np.zeros((s, h, w, 3), np.float32)
    valid = np.zeros((s, h, w), bool)
    k_color = k_depth = None
    for i, fid in enumerate(frame_ids):
        depth = read_depth_mm(_require(ref.path / "depth" / f"{fid}.png", "depth map"))
        size = tuple(int(x) for x in frames.original_size_wh[i])
        if i == 0:
            k_color, k_depth = scene_intrinsics(ref, size, depth.shape[::-1])
        k_c = _color_intrinsics(ref, k_color, k_depth, size, depth.shape[::-1])
        pts[i], valid[i] = _grid_points(frames, i, depth, k_c, k_depth)
    return pts, valid


def scene_intrinsics(ref: SceneRef, color_wh: tuple[int, int], depth_wh: tuple[int, int]
                     ) -> tuple[Optional[np.ndarray], np.ndarray]:
    """(K of the colour camera or None when intrinsic_color.txt is left out, K of the depth camera) of a scene
    with depth/, checked against the first selected frame's colour and depth sizes (their principal points
    near the image centres). Raises DatasetLayoutError naming the file."""
    intr = ref.path / "intrinsic"
    depth_file = _require(intr / "intrinsic_depth.txt", "depth intrinsics",
                          " (ScanNet's intrinsic/ folder, written beside color/, depth/ and pose/)")
    k_depth = read_intrinsics(depth_file)
    _check_principal_point(k_depth, depth_wh, str(depth_file), "depth maps")
    color_file = intr / "intrinsic_color.txt"
    k_color = read_intrinsics(color_file) if color_file.is_file() else None
    _check_principal_point(_color_intrinsics(ref, k_color, k_depth, color_wh, depth_wh), color_wh,
                           str(color_file if k_color is not None else depth_file), "colour frames")
    return k_color, k_depth


def _color_intrinsics(ref: SceneRef, k_color: Optional[np.ndarray], k_depth: np.ndarray,
                      color_wh: tuple[int, int], depth_wh: tuple[int, int]) -> np.ndarray:
    """The colour camera's K of one frame: intrinsic_color.txt's, else the depth camera's when the colour frame
    has the depth map's size (DatasetLayoutError otherwise)."""
    if k_color is not None:
        return k_color
    if tuple(color_wh) != tuple(depth_wh):
        raise DatasetLayoutError(f"colour intrinsics {ref.path / 'intrinsic' / 'intrinsic_color.txt'} not found, "
                                 f"and the colour frames ({color_wh[0]}x{color_wh[1]}) do not have the depth maps' "
                                 f"size ({depth_wh[0]}x{depth_wh[1]}), whose intrinsics would then apply")
    return k_depth


_MESH_HINT = f" (ScanNet's scans/<scene>/<scene>{MESH_SUFFIX}; --gt-mesh names the scans folder)"


def _require(path: pathlib.Path, what: str, hint: str = "") -> pathlib.Path:
    if not path.is_file():
        raise DatasetLayoutError(f"{what} {path} not found{hint}")
    return path


def _require_folders(scene: pathlib.Path) -> None:
    for sub, example in (("color", "<id>.jpg"), ("pose", "<id>.txt")):
        if not (scene / sub).is_dir():
            raise DatasetLayoutError(f"ScanNet folder {scene / sub} not found (expected {scene / sub / example}): "
                                     f"every folder of {scene.parent} is read as a scene")


def _check_mesh(path: pathlib.Path) -> None:
    """The ground-truth mesh's PLY header (the file starts with "ply", declares vertices, ends its header)."""
    _require(path, "ground-truth mesh", _MESH_HINT)
    try:
        with path.open("rb") as f:
            head = f.read(1 << 16)
    except OSError as e:
        raise DatasetLayoutError(f"cannot read ground-truth mesh {path}: {e}") from None
    lines = head.split(b"end_header")[0].decode("latin-1").splitlines()
    if not lines or lines[0].strip() != "ply" or b"end_header" not in head:
        raise DatasetLayoutError(f"ground-truth mesh {path} is not a PLY file (its header must start with 'ply' and "
                                 "end with 'end_header'): expected ScanNet's mesh, <scene>" + MESH_SUFFIX)
    counts = [ln.split() for ln in lines if ln.startswith("element vertex")]
    if not counts or len(counts[0]) != 3 or not counts[0][2].isdigit() or int(counts[0][2]) == 0:
        raise DatasetLayoutError(f"ground-truth mesh {path} declares no vertices (no 'element vertex N' line with N "
                                 "> 0 in its PLY header)")


def _header_size(path: pathlib.Path, what: str, depth: bool = False) -> tuple[int, int]:
    """(width, height) of an image from its header (nothing decoded); a depth map must be 16-bit."""
    from PIL import Image

    from httm_jax.eval.datasets import check_depth_mode

    try:
        with Image.open(path) as im:
            if depth:
                check_depth_mode(path, im.mode)
            return im.size
    except OSError as e:
        raise DatasetLayoutError(f"cannot read {what} {path}: {e}") from None


def check_scene(ref: SceneRef, frames: int = DEFAULT_FRAMES) -> int:
    """What can be checked of a scene without decoding a frame, so that a bad file of any scene is found before
    the first scene runs: color/ and pose/, a pose file for every colour image (ScanNet's export writes one
    per frame, inf / nan where tracking was lost), the mesh's PLY header, and for the frames `load_scene`
    selects their colour images and, with depth/, their depth maps (headers; depth 16-bit) and the
    intrinsics. -> the number of frames the scene runs (0: the protocol skips it; load_scene says why).
    Raises DatasetLayoutError naming the file and what to do."""
    _require_folders(ref.path)
    _check_mesh(ref.mesh)
    images = image_files(ref.path / "color")
    ids, _, bad = read_poses(ref.path / "pose")
    missing = sorted(set(images) - set(ids) - set(bad))
    if missing:
        first = ref.path / "pose" / f"{missing[0]}.txt"
        raise DatasetLayoutError(f"pose file {first} not found for colour image {images[missing[0]]} ({len(missing)} "
                                 f"colour image(s) of {ref.name} without a pose file, ids "
                                 f"{', '.join(map(str, missing[:8]))}{', ...' if len(missing) > 8 else ''}): "
                                 "ScanNet's export writes a pose for every frame (inf where tracking was lost); "
                                 "copy the scene's pose/ folder whole")
    selected, _ = select_frames(list(images), ids, frames)
    if len(selected) < MIN_FRAMES:
        return 0
    color_wh = [_header_size(images[i], "colour image") for i in selected]
    if (ref.path / "depth").is_dir():
        depth_wh = [_header_size(_require(ref.path / "depth" / f"{i}.png", "depth map"), "depth map", depth=True)
                    for i in selected]
        k_color, k_depth = scene_intrinsics(ref, color_wh[0], depth_wh[0])
        for c, d in zip(color_wh, depth_wh):
            _color_intrinsics(ref, k_color, k_depth, c, d)
    return len(selected)


def load_scene(ref: SceneRef, frames: int = DEFAULT_FRAMES, warn: Optional[Callable[[str], None]] = None,
               with_depth: bool = True) -> Scene:
    """Select and read one scene's frames (module docstring). warn(msg): invalid poses and the like (default:
    a Python warning). with_depth: read depth/ (when the folder is there) for the Acc / Comp / NC rows.
    Raises DatasetLayoutError (a missing or unreadable file, named) or SceneSkipped."""
    from httm_jax.run import load_frames

    say = warn or (lambda m: warnings.warn(m, stacklevel=3))
    images = image_files(ref.path / "color")
    ids, c2w, bad = read_poses(ref.path / "pose")
    if not ids:
        raise SceneSkipped(f"scannet {ref.name}: no valid pose in {ref.path / 'pose'} "
                           f"({len(bad)} file(s) with inf / nan or not 16 numbers)")
    if bad:
        say(f"scannet {ref.name}: {len(bad)} pose file(s) invalid (inf / nan), those frames left out "
            f"(ids {', '.join(map(str, bad[:8]))}{', ...' if len(bad) > 8 else ''})")
    selected, step = select_frames(list(images), ids, frames)
    usable = len(set(images) & set(ids))
    if len(selected) < MIN_FRAMES:
        raise SceneSkipped(f"scannet {ref.name}: {len(selected)} frame(s) have both a colour image and a valid pose "
                           f"({len(images)} images, {len(ids)} valid poses); the protocol needs {MIN_FRAMES}")
    index = {fid: j for j, fid in enumerate(ids)}
    fr = load_frames([images[i] for i in selected], mode="crop", warn=lambda m: say(f"{ref.name}: {m}"))
    gt_points = gt_valid = None
    if with_depth and (ref.path / "depth").is_dir():
        gt_points, gt_valid = gt_points_on_grid(ref, fr, selected)
    counts = {"images": len(images), "valid_poses": len(ids), "invalid_poses": len(bad), "usable": usable,
              "step": step}
    return Scene(ref, fr, selected, c2w[[index[i] for i in selected]], ids[0], c2w[0].copy(), gt_points, gt_valid,
                 read_mesh_points(ref.mesh), counts)


def gt_in_first_camera(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """The depth ground truth moved into the first selected frame's camera (the model's world) ->
    (points [S, H, W, 3] float64, valid [S, H, W]); the input of httm_jax.eval.protocol.protocol_metrics."""
    if scene.gt_points is None:
        raise NotScored(f"no depth maps in {scene.ref.path / 'depth'}: the Acc / Comp / NC rows need them")
    first_from = np.linalg.inv(scene.cam_to_world[0]) @ scene.cam_to_world
    pts = np.einsum("sij,shwj->shwi", first_from[:, :3, :3], scene.gt_points.astype(np.float64))
    pts += first_from[:, None, None, :3, 3]
    return pts, scene.gt_valid & np.all(np.isfinite(pts), -1)


# ---------------------------------------------------------------- the Chamfer protocol

def bbox_scale(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float]:
    """src [N, 3] scaled about its bounding-box centre by diag(dst box) / diag(src box) and moved onto dst's
    box centre -> (points [N, 3], factor). A src box of zero size keeps the factor 1."""
    lo, hi = src.min(0), src.max(0)
    dlo, dhi = dst.min(0), dst.max(0)
    diag = float(np.linalg.norm(hi - lo))
    factor = float(np.linalg.norm(dhi - dlo)) / diag if diag >= 1e-8 else 1.0
    return (src - (lo + hi) / 2) * factor + (dlo + dhi) / 2, factor


def _cap(points: np.ndarray, cap: int, seed: int) -> np.ndarray:
    if points.shape[0] <= cap:
        return points
    return points[np.random.RandomState(seed).choice(points.shape[0], cap, replace=False)]


def chamfer(pred: np.ndarray, gt: np.ndarray, *, max_dist: float = CHAMFER_MAX_DIST, voxel: float = VOXEL,
            cap: int = CHAMFER_CAP, seed: int = CHAMFER_SEED) -> dict[str, float]:
    """The protocol's distance of two aligned clouds [N, 3] / [M, 3] (module docstring) ->
    {acc, comp, chamfer_distance, num_points_pred, num_points_gt} (counts after the cap and voxel grid)."""
    from httm_jax.eval.protocol import require_libraries

    o3d, _ = require_libraries()
    clouds = []
    for p in (pred, gt):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(_cap(np.asarray(p, np.float64), cap, seed)))
        clouds.append(pc.voxel_down_sample(voxel))
    d_acc = np.clip(np.asarray(clouds[0].compute_point_cloud_distance(clouds[1])), 0.0, max_dist)
    d_comp = np.clip(np.asarray(clouds[1].compute_point_cloud_distance(clouds[0])), 0.0, max_dist)
    acc, comp = float(np.mean(d_acc)), float(np.mean(d_comp))
    return {"acc": acc, "comp": comp, "chamfer_distance": acc + comp,
            "num_points_pred": int(len(clouds[0].points)), "num_points_gt": int(len(clouds[1].points))}


def confident_points(depth_points: np.ndarray, depth_conf: np.ndarray, threshold: float) -> np.ndarray:
    """The protocol's predicted cloud: depth points [S, H, W, 3] where depth_conf [S, H, W] >= threshold and
    finite, frame by frame in pixel order -> [N, 3] float64."""
    pts = np.asarray(depth_points)
    keep = (np.asarray(depth_conf) >= threshold) & np.all(np.isfinite(pts), -1)
    return pts[keep].astype(np.float64)


def chamfer_row(points: np.ndarray, reference_c2w: np.ndarray, mesh_points: np.ndarray, **kwargs) -> dict:
    """One variant's Chamfer row: points [N, 3] in the model's world (`confident_points`), placed by
    reference_c2w [4, 4], bounding-box scaled onto mesh_points [M, 3] -> chamfer() + {scale_factor}.
    Raises NotScored when there are no points."""
    if points.shape[0] == 0:
        raise NotScored("no predicted depth passes the confidence threshold")
    ref = np.asarray(reference_c2w, np.float64)
    world = points @ ref[:3, :3].T + ref[:3, 3]
    scaled, factor = bbox_scale(world, mesh_points)
    return {**chamfer(scaled, mesh_points, **kwargs), "scale_factor": factor}


def chamfer_rows(scene: Scene, depth_points: np.ndarray, depth_conf: np.ndarray,
                 threshold: float = DEPTH_CONF) -> dict:
    """{"fastvggt": row with FastVGGT's reference pose, "corrected": row with the first selected frame's,
    "threshold", "confident_points"} (module docstring); raises NotScored."""
    pts = confident_points(depth_points, depth_conf, threshold)
    if pts.shape[0] == 0:
        raise NotScored(f"no predicted depth has confidence >= {threshold:g} (--depth-conf); FastVGGT's script "
                        "leaves such a scene out of every average")
    row = {"fastvggt": chamfer_row(pts, scene.reference_c2w, scene.mesh_points)}
    same = scene.reference_id == scene.frame_ids[0]
    row["corrected"] = dict(row["fastvggt"]) if same else chamfer_row(pts, scene.cam_to_world[0], scene.mesh_points)
    row.update(threshold=float(threshold), confident_points=int(pts.shape[0]))
    return row


# ---------------------------------------------------------------- the command line


