"""`httm-vggt eval-dataset {7scenes,nrgbd,scannet}`: the HTTM paper's reconstruction tables (FastVGGT's
protocols) and camera-pose metrics for one or more methods, scene by scene, resumable.

    from httm_jax.eval.runner import run
    res = run("nrgbd", "data/neural_rgbd_data", "ckpt/vggt_tracker_fixed", kf=10,
              methods=["dense", "fastvggt", "httm"], out="eval/nrgbd")
    res = run("scannet", "data/scannet", "ckpt/vggt_tracker_fixed", gt_mesh="data/scannet/scans", frames=1000,
              num_scenes=15, methods=["dense", "httm"], out="eval/scannet")

For every scene (7-Scenes / NRGBD: `httm_jax.eval.datasets.list_scenes`; ScanNet: `httm_jax.eval.scannet`, read
lazily, one at a time) and every method, the keyframes go through one forward pass (`httm_jax.run`: the
device-memory fit check, compile_forward, run_forward, decode). Every scene's row holds:
- "points" (the point head's world points, the paper's table) and "depth" (depth unprojected with the
  predicted cameras), scored with `httm_jax.eval.protocol.protocol_metrics` against the scene's depth maps
  (ScanNet: its own depth maps on the model's grid, `httm_jax.eval.scannet.gt_in_first_camera`);
- "poses" (`httm_jax.eval.poses.pose_row`): ATE / ARE / RPE through evo, FastVGGT's variant and the corrected
  one, and AUC@30 over all frame pairs; a trajectory.png beside the row;
- ScanNet only, "chamfer" (`httm_jax.eval.scannet.chamfer_rows`): FastVGGT's Chamfer distance to the mesh
  (depth with confidence >= depth_conf), FastVGGT's reference pose and the corrected one;
- the frames, the fraction of global-attention tokens kept, the forward pass's seconds (compile excluded),
  the device's peak memory where the backend reports one, and XLA's memory plan of the compiled forward pass.
A row that cannot be computed records why ("<row>_not_scored") instead of a number.

OUT holds:
    OUT/.httm-jax-output.json                 our marker (kind "evaluation")
    OUT/runs/<dataset>-<method>-<key>/<scene>/row.json    one finished scene, written atomically
                                              (+ trajectory.png, the pose plot)
    OUT/results.json                          every run in OUT: per-scene rows and their means (strict JSON)
    OUT/table.md                              the paper's layout: methods x datasets x (Acc, Acc med, Comp,
                                              Comp med, NC, NC med), then the camera poses, then ScanNet's
                                              Chamfer table
A scene whose row.json exists with the same configuration (dataset, kf or frames, method and merge settings,
checkpoint, dtype, seed, point cap, depth confidence, protocol) and the same scene files (their sizes and
modification times: `scene_inputs`) is not recomputed; a changed scene is, with a warning; --force recomputes
every scene. A run stopped (Ctrl-C, SIGTERM) or ended by a failed write (a full disk) says in its one line how
many scene rows stay in OUT (from earlier runs and from this one) and that the same command resumes
(`kept_rows_note`).
Every scene's files are checked before the first scene runs (datasets.check_scene, scannet.check_scene), and
with `devices` the rule of frame sharding (`check_devices`: the numbers of one device, or refused).
The key in the run folder's name is a hash of that configuration. The device's peak memory is the process's
peak so far (JAX keeps no per-call peak): the table shows its largest value over a run's scenes.

Means: over the scenes whose row was scored (the count is beside them; a mean over no scene is null). ScanNet's
"fastvggt" means, FastVGGT's average_metrics (chamfer_distance, ate, are, rpe_rot, rpe_trans,
inference_time_ms), are over the scenes FastVGGT's script would keep: those with a Chamfer row.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np

from httm_jax import safety
from httm_jax.eval.datasets import check_scene, list_scenes, load_scene
from httm_jax.eval import poses, scannet
from httm_jax.eval import protocol
from httm_jax.eval.results import (DATASETS, POINTS, PROTOCOL_VERSION, SCANNET_PROTOCOL, check_out, create_out,
                                   read_row, remove_if_empty, write_row, write_summary)


@dataclasses.dataclass(frozen=True)
class Method:
    """One method of the table: its name, the merge config of the global attention (None: dense) and the
    label the table prints."""
    name: str
    merge: Any
    label: str


def method(name: str, q: float = 0.2, kv: float = 0.3) -> Method:
    """dense (VGGT), fastvggt (FastVGGTConfig() defaults) or httm (HTTMConfig() at kept fractions q / kv), by
    the merge registry's names (httm_jax.ops.config.merge_config)."""
    from httm_jax.ops.config import merge_config

    if name == "httm":
        return Method(name, merge_config(name, q=q, kv=kv), f"HTTM (q {q:g}, kv {kv:g})")
    return Method(name, merge_config(name), {"dense": "VGGT", "fastvggt": "FastVGGT"}[name])


def tokens_kept(m: Method, num_frames: int, patch_hw: tuple[int, int]) -> dict[str, float]:
    """Fraction of the global attention's query rows and keys a method keeps (HTTM: of the patch tokens,
    as configured; FastVGGT: rows of its static plan over all tokens; dense: 1)."""
    from httm_jax.ops.config import FastVGGTConfig, HTTMConfig, keep_fractions

    if isinstance(m.merge, HTTMConfig):
        q, kv = keep_fractions(m.merge)
        return {"q": float(q), "kv": float(kv)}
    if isinstance(m.merge, FastVGGTConfig):
        from httm_jax.ops.fastvggt import fastvggt_plan

        plan = fastvggt_plan(num_frames, patch_hw, m.merge)
        f = plan.num_rows / plan.num_tokens
        return {"q": float(f), "kv": float(f)}
    return {"q": 1.0, "kv": 1.0}


def _config_dict(merge) -> Optional[dict]:
    if merge is None:
        return None
    return {"type": type(merge).__name__, **safety.json_safe(dataclasses.asdict(merge))}


def checkpoint_id(checkpoint: str) -> str:
    """What identifies the weights in a resume key: a converted folder's manifest hash, else the name."""
    p = pathlib.Path(checkpoint)
    manifest = p / safety.CHECKPOINT_MANIFEST
    if manifest.is_file():
        return "manifest-sha256:" + hashlib.sha256(manifest.read_bytes()).hexdigest()[:16]
    return str(checkpoint)


def run_config(dataset: str, kf: int, m: Method, checkpoint: str, dtype: str, seed: int,
               max_points: Optional[int] = protocol.MAX_POINTS, *, frames: int = scannet.DEFAULT_FRAMES,
               depth_conf: float = scannet.DEPTH_CONF) -> dict:
    """What a row depends on (its resume key): ScanNet's frames and depth confidence in place of the keyframe
    stride."""
    cfg = {"protocol": PROTOCOL_VERSION, "dataset": dataset, "kf": kf}
    if dataset == scannet.DATASET:
        cfg = {"protocol": SCANNET_PROTOCOL, "dataset": dataset, "frames": frames, "depth_conf": float(depth_conf)}
    return {**cfg, "method": m.name, "label": m.label, "merge": _config_dict(m.merge),
            "checkpoint": checkpoint_id(checkpoint), "dtype": dtype, "seed": seed, "max_points": max_points}


def run_key(cfg: dict) -> str:
    text = json.dumps(cfg, sort_keys=True)
    return f"{cfg['dataset']}-{cfg['method']}-{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def scene_inputs(ref) -> str:
    """What a row was computed from, for resuming: a hash of the relative path, size and modification time
    of every file of the scene's folder (and ScanNet's mesh), so a changed scene is recomputed."""
    items = []
    for base in (ref.path, getattr(ref, "mesh", None)):
        if base is None:
            continue
        base = pathlib.Path(base)
        for f in sorted([base] if base.is_file() else base.rglob("*")):
            try:
                st = f.stat()
            except OSError:
                continue
            if f.is_file():
                items.append(f"{f.relative_to(base.parent)}\0{st.st_size}\0{st.st_mtime_ns}")
    return "sha256:" + hashlib.sha256("\n".join(items).encode()).hexdigest()[:16]


# ---------------------------------------------------------------- several devices

def check_devices(m: Method, frames: int, devices: int, where: str = "") -> None:
    """ValueError unless `frames` frames of method m split over `devices` devices give the numbers of one device
    under the same method config (the rule of eval-dataset --devices; docs/EVAL_SCANNET.md).

    Every device holds frames / devices frames (a multiple is needed: httm_jax.ops.sharded.check_frames). Dense
    and FastVGGT attention see every key, sharded or not. HTTM's temporal groups (temporal_block consecutive
    frames, the last one shorter, n_t clipped to the sequence) are formed inside each device's frames by the
    sharded path, which are the one-device groups only when the frames a device holds are a multiple of
    temporal_block; otherwise the groups, hence the merged tokens and the numbers, differ (or the sharded path
    refuses), so the sharded run is refused rather than run under another temporal block."""
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.ops.sharded import check_frames

    if devices <= 1:
        return
    at = f"{where}: " if where else ""
    try:
        local = check_frames(frames, devices)
    except ValueError as e:
        raise ValueError(f"{at}{e}") from None
    if not isinstance(m.merge, HTTMConfig) or local % m.merge.temporal_block == 0:
        return
    n_t = m.merge.temporal_block
    raise ValueError(
        f"{at}--devices {devices} would change the {m.label} method: a sharded run must give the numbers of one "
        f"device under the protocol's config, and frame sharding forms HTTM's temporal groups ({n_t} consecutive "
        f"frames) inside each device's frames, which equals one device only when a device holds a multiple of "
        f"{n_t} frames; {frames} frames over {devices} devices are {local} a device. Run the {m.name} rows on one "
        f"device (--devices 1; --offload-kept-layers where one device's memory is short), or use a frame count "
        f"that is a multiple of {n_t * devices} (ScanNet: --frames); "
        f"dense and fastvggt rows take --devices {devices} whenever it divides the frames")


# ---------------------------------------------------------------- one scene

def _device_peak_bytes() -> Optional[int]:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    v = stats.get("peak_bytes_in_use")
    return int(v) if v is not None else None


def _plan_bytes(compiled) -> Optional[int]:
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                   - m.alias_size_in_bytes)
    except Exception:                                       # backends without a memory analysis
        return None


def forward(frames, config, params, m: Method, devices: Optional[int] = None, where: str = "") -> tuple[Any, dict]:
    """One forward pass of `config` (merge set to m.merge) on httm_jax.run.Frames -> (Reconstruction,
    {tokens_kept, seconds, compile_seconds, peak_memory_bytes, memory_plan_bytes, devices}). The device count
    and the device-memory fit check come first (httm_jax.parallel.device_memory.plan_devices: `devices`, or
    None: one device unless several accelerators are present and one does not hold the frames; a
    DeviceMemoryError naming the fix when the frames do not fit), then `check_devices` (where: the scene, for
    its message)."""
    import jax

    from httm_jax.parallel.device_memory import plan_devices
    from httm_jax.parallel.sharding import frame_mesh
    from httm_jax.run import compile_forward, decode, run_forward

    config = dataclasses.replace(config, merge=m.merge, enable_track=False)
    batch = frames.images[None]
    n = plan_devices(config, params, batch.shape[1], batch.shape[2], batch.shape[3], devices)
    check_devices(m, batch.shape[1], n, where)
    t0 = time.perf_counter()
    compiled = compile_forward(config, params, batch,
                               mesh=frame_mesh(n, devices=jax.local_devices()) if n > 1 else None)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    outputs = run_forward(compiled, params, batch)
    seconds = time.perf_counter() - t0
    rec = decode(outputs, frames)
    del outputs
    patch_hw = (batch.shape[2] // config.patch_size, batch.shape[3] // config.patch_size)
    return rec, {"tokens_kept": tokens_kept(m, batch.shape[1], patch_hw), "seconds": seconds,
                 "compile_seconds": compile_s, "peak_memory_bytes": _device_peak_bytes(),
                 "memory_plan_bytes": _plan_bytes(compiled), "devices": n}


def score_points(row: dict, rec, gt: np.ndarray, valid: np.ndarray, frame_ids: Sequence, *, seed: int,
                 max_points: Optional[int]) -> None:
    """The "points" and "depth" rows (httm_jax.eval.protocol) into `row`, or "<kind>_not_scored" with the
    reason. gt: [S, H, W, 3] in the first frame's camera, valid [S, H, W]."""
    for kind, pts in (("points", rec.world_points), ("depth", rec.world_points_from_depth)):
        if not np.all(np.isfinite(pts[valid])):
            # e.g. depth + cameras of a frame whose predicted camera is unusable (httm_jax.run.decode leaves its
            # depth points NaN): that row is not scored, and says why, rather than scored on part of the frames
            bad = [frame_ids[i] for i in range(pts.shape[0]) if not np.all(np.isfinite(pts[i][valid[i]]))]
            row[f"{kind}_not_scored"] = (f"non-finite {kind} points at valid pixels of frame(s) {bad[:8]}"
                                         + (" (their predicted cameras are unusable)" if kind == "depth" else ""))
            continue
        try:
            row[kind] = protocol.protocol_metrics(pts, gt, valid, seed=seed, max_points=max_points)
        except ValueError as e:
            row[f"{kind}_not_scored"] = str(e)


def score_poses(row: dict, rec, cam_to_world: np.ndarray, frame_ids: Sequence, reference_c2w=None
                ) -> Optional[dict]:
    """The "poses" row (httm_jax.eval.poses.pose_row) into `row` -> the trajectories for the plot, or None
    with "poses_not_scored" and the reason."""
    try:
        row["poses"], traj = poses.pose_row(rec.extrinsics, cam_to_world, reference_c2w,
                                            [int(i) for i in frame_ids])
    except ValueError as e:
        row["poses_not_scored"] = str(e)
        return None
    return traj


def evaluate_scene(scene, config, params, m: Method, *, seed: int = 0,
                   max_points: Optional[int] = protocol.MAX_POINTS,
                   depth_conf: float = scannet.DEPTH_CONF, devices: Optional[int] = None
                   ) -> tuple[dict, Optional[dict]]:
    """One forward pass on the scene's keyframes (a datasets.Scene or a scannet.Scene) and its rows (module
    docstring) -> (row, the trajectories for the plot or None). devices: as `forward`."""
    from httm_jax.run import frames_from_array

    if isinstance(scene, scannet.Scene):
        frames, ids = scene.frames, list(scene.frame_ids)
    else:
        ids = list(scene.frame_ids)
        frames = frames_from_array(scene.images, [f"{scene.ref.name}/{i}" for i in ids])
    rec, info = forward(frames, config, params, m, devices, where=scene.ref.name)
    row: dict[str, Any] = {"scene": scene.ref.name, "frames": scene.num_frames}
    if isinstance(scene, scannet.Scene):
        row.update(frames_in_sequence=scene.counts["usable"], images=scene.counts["images"],
                   step=scene.counts["step"], invalid_poses=scene.counts["invalid_poses"],
                   first_frame_id=ids[0], reference_id=scene.reference_id, **info)
        try:
            gt, valid = scannet.gt_in_first_camera(scene)
        except scannet.NotScored as e:
            for kind in POINTS:
                row[f"{kind}_not_scored"] = str(e)
        else:
            score_points(row, rec, gt, valid, ids, seed=seed, max_points=max_points)
            del gt, valid
        traj = score_poses(row, rec, scene.cam_to_world, ids, scene.reference_c2w)
        try:
            row["chamfer"] = scannet.chamfer_rows(scene, rec.world_points_from_depth, rec.depth_conf, depth_conf)
        except scannet.NotScored as e:
            row["chamfer_not_scored"] = str(e)
        if not any(k in row for k in (*POINTS, "poses", "chamfer")):
            raise ValueError(f"{scene.ref.name}: nothing of the {m.label} prediction could be scored: "
                             f"{row.get('chamfer_not_scored')}; {row.get('poses_not_scored')}")
        return row, traj
    row.update(frames_in_sequence=scene.ref.num_files, stride=scene.ref.stride, skipped_frames=list(scene.skipped),
               **info)
    gt, valid = protocol.points_in_first_camera(scene.depth, scene.intrinsics, scene.cam_to_world)
    score_points(row, rec, gt, valid, [int(i) for i in ids], seed=seed, max_points=max_points)
    if not any(kind in row for kind in POINTS):
        raise ValueError(f"{scene.ref.name}: neither row of the {m.label} prediction can be scored (point head: "
                         f"{row['points_not_scored']}; depth + cameras: {row['depth_not_scored']}); nothing is "
                         "reported")
    traj = score_poses(row, rec, scene.cam_to_world, ids)
    return row, traj


def _scene_log(row: dict, label: str) -> str:
    scored = [f"{'point head' if k == 'points' else 'depth + cameras'} Acc {row[k]['acc']:.4f} Comp "
              f"{row[k]['comp']:.4f} NC {row[k]['nc']:.3f}" for k in POINTS if k in row]
    if "poses" in row:
        c = row["poses"]["corrected"]
        scored.append(f"ATE {c['ate']:.4f} ARE {c['are']:.2f} AUC@30 {row['poses']['pairs']['AUC@30']:.3f}")
    if "chamfer" in row:
        scored.append(f"CD {row['chamfer']['fastvggt']['chamfer_distance']:.4f}")
    return f"{row['scene']} [{label}]: {row['frames']} frames, {row['seconds']:.2f} s; " + "; ".join(scored)


# ---------------------------------------------------------------- the command

def kept_rows_note(out: pathlib.Path, new: int, left: int) -> str:
    """What a stopped run leaves in OUT, for its one-line message: the scene rows kept (from earlier runs and
    `new` from this one) and that the same command resumes (`left` rows still to run); "" when OUT holds no
    row."""
    total = sum(1 for _ in out.glob("runs/*/*/row.json"))
    if not total:
        return ""
    return (f"{total} scene row(s) kept in {out} ({total - new} from earlier runs, {new} from this one); the same "
            f"command again resumes with the {left} left")


def resolve_dtype(dtype: str) -> str:
    """auto: bfloat16 on a GPU (the protocol's precision), float32 elsewhere."""
    if dtype == "auto":
        import jax

        return "bfloat16" if jax.default_backend() == "gpu" else "float32"
    if dtype not in ("float32", "bfloat16"):
        raise ValueError(f"dtype {dtype!r} is unknown: choose auto, float32 or bfloat16")
    return dtype


def load_model(checkpoint: str, dtype: str):
    """(config, params) of any checkpoint name: a hub repo id, a converted folder, a torch file
    (httm_jax.load_pretrained), compute and weights in dtype
    (the protocol casts the whole model to bf16), without the track head."""
    from httm_jax.weights.load import load_pretrained

    model, params = load_pretrained(checkpoint, dtype=dtype, overrides={"enable_track": False, "dtype": dtype})
    return model.config, params


def run(dataset: str, root, checkpoint: str, *, out, kf: int = 10, methods: Sequence[str] = ("httm",),
        q: float = 0.2, kv: float = 0.3, scenes: Optional[Sequence[str]] = None, dtype: str = "auto",
        seed: int = 0, force: bool = False, max_points: Optional[int] = protocol.MAX_POINTS,
        gt_mesh=None, frames: int = scannet.DEFAULT_FRAMES, num_scenes: int = scannet.DEFAULT_NUM_SCENES,
        min_scene_frames: Optional[int] = None, depth_conf: float = scannet.DEPTH_CONF,
        log: Callable[[str], None] = print, model=None, devices: Optional[int] = None,
        offload_kept_layers: bool = False) -> dict:
    """Evaluate every selected scene with every method (module docstring) -> the summary of OUT.

    kf: the keyframe stride (7-Scenes, NRGBD). ScanNet (httm_jax.eval.scannet): gt_mesh (the scans folder),
    frames per scene, num_scenes sampled (scenes: names instead), min_scene_frames, depth_conf (its Chamfer).
    model: (config, params) already loaded (tests; None: load `checkpoint`). devices: local devices to split
    each scene's frames over (`forward`; None: one, unless one accelerator does not hold them).
    offload_kept_layers: the kept layers in host memory (the staged run, httm_jax.run.offload: more frames on
    one device, the same numbers), so that HTTM rows too long for one device need no sharding.
    """
    protocol.require_libraries()
    poses.require_evo()
    if dataset not in DATASETS:
        raise ValueError(f"dataset {dataset!r} is unknown: choose one of {', '.join(DATASETS)}")
    ms = [method(name, q, kv) for name in dict.fromkeys(methods)]
    is_scannet = dataset == scannet.DATASET
    if is_scannet:
        scannet.select_frames([], [], frames)                  # frames >= 2, before any file is read
        if not np.isfinite(depth_conf):
            raise ValueError(f"--depth-conf {depth_conf} must be a finite number")
        refs = scannet.list_scenes(root, gt_mesh, num_scenes, scenes, min_scene_frames)
    else:
        refs = list_scenes(dataset, root, kf, scenes)
    check = (lambda r: scannet.check_scene(r, frames)) if is_scannet else check_scene
    num_frames = {r.name: check(r) for r in refs}   # a bad file of any scene is found before the first scene runs
    if not refs:
        raise ValueError(f"no {dataset} test scenes found in {root}")
    out_real = pathlib.Path(out).resolve()
    for flag, folder in (("--root", root), ("--gt-mesh", gt_mesh if is_scannet else None)):
        real = pathlib.Path(folder).resolve() if folder is not None else None
        if real is not None and (out_real == real or real in out_real.parents):
            raise safety.UnsafeOutputError(f"--out {out} lies inside {flag} {folder}, where every folder is read as "
                                           "a scene: choose a folder outside the dataset")
    out = pathlib.Path(out)
    inputs = [root, *([gt_mesh] if is_scannet else []), *([checkpoint] if pathlib.Path(checkpoint).exists() else [])]
    resumed = check_out(out, inputs=inputs)
    dtype = resolve_dtype(dtype)
    cfgs = [(m, run_config(dataset, kf, m, checkpoint, dtype, seed, max_points, frames=frames, depth_conf=depth_conf))
            for m in ms]
    fingerprints = {r.name: scene_inputs(r) for r in refs}
    todo = set()
    for m, c in cfgs:
        for r in refs:
            row = None if force or not resumed else read_row(out, run_key(c), r.name, c)
            if row is not None and row.get("inputs") != fingerprints[r.name]:
                log(f"warning: {r.name} [{m.label}]: the scene's files changed since its row in {out} was "
                    "computed (sizes or modification times): recomputed")
                row = None
            if row is None:
                todo.add((m.name, r.name))
                if devices is not None and num_frames[r.name]:
                    check_devices(m, num_frames[r.name], devices, r.name)     # before the model loads
    log(f"{dataset}: {len(refs)} scene(s) x {len(ms)} method(s), {len(todo)} to run "
        f"({len(refs) * len(ms) - len(todo)} already in {out}), dtype {dtype}")
    if todo and model is None:
        model = load_model(checkpoint, dtype)
    if model is not None and offload_kept_layers:
        model = (dataclasses.replace(model[0], offload_kept_layers=True), model[1])
    if not resumed:
        create_out(out)
    written: set = set()                           # (method, scene) rows this run wrote
    done: set = set()                              # ... and those it skipped (ScanNet scenes the protocol skips)

    def stopped() -> str:
        if not resumed:
            remove_if_empty(out)                   # a stop before the first row: no folder left
        return kept_rows_note(out, len(written), len(todo - done))

    safety.on_stop(out, stopped)                   # the signal guard's line says what stays in --out
    warn = lambda msg: log(f"warning: {msg}")  # noqa: E731
    try:
        for ref in refs:
            pending = [(m, c) for m, c in cfgs if (m.name, ref.name) in todo]
            if not pending:
                continue
            if is_scannet:
                try:
                    scene = scannet.load_scene(ref, frames, warn=warn)
                except scannet.SceneSkipped as e:
                    warn(f"{e}: scene skipped")
                    done.update((m.name, ref.name) for m, _ in pending)
                    continue
            else:
                scene = load_scene(ref, warn=warn)
            for m, c in pending:
                row, traj = evaluate_scene(scene, model[0], model[1], m, seed=seed, max_points=max_points,
                                           depth_conf=depth_conf, devices=devices)
                row["config"], row["inputs"] = c, fingerprints[ref.name]
                write_row(out, run_key(c), row, traj)
                written.add((m.name, ref.name))
                done.add((m.name, ref.name))
                log(_scene_log(row, m.label))
                for k in (*POINTS, "poses", "chamfer"):
                    if f"{k}_not_scored" in row:
                        warn(f"{ref.name} [{m.label}]: {k} row not scored: {row[f'{k}_not_scored']}")
            del scene
            write_summary(out)
    except BaseException as e:
        note = stopped()
        if note and isinstance(e, (KeyboardInterrupt, OSError)):    # a stop or a failed write (full disk)
            e.add_note(note)
        raise
    finally:
        safety.off_stop(out)
    res = write_summary(out)
    res["out"] = str(out)
    return res
