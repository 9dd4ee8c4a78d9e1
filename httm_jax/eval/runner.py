"""`httm-vggt eval-dataset {7scenes,nrgbd}`: the HTTM paper's reconstruction table (FastVGGT's protocol) for
one or more methods, scene by scene, resumable.

    from httm_jax.eval.runner import run
    res = run("nrgbd", "data/neural_rgbd_data", "ckpt/vggt_tracker_fixed", kf=10,
              methods=["dense", "fastvggt", "httm"], out="eval/nrgbd")

For every scene of `httm_jax.eval.datasets.list_scenes` (read lazily, one at a time) and every method, the
keyframes go through one forward pass (`httm_jax.run`: compile_forward, run_forward, decode), and two
rows are scored with `httm_jax.eval.protocol.protocol_metrics` against the scene's ground truth: "points"
(the point head's world points, the paper's table) and "depth" (depth unprojected with the predicted
cameras). Each row also records the frames, the fraction of global-attention tokens kept, the forward
pass's seconds (compile excluded), the device's peak memory where the backend reports one, and XLA's
memory plan of the compiled forward pass.

OUT holds:
    OUT/.httm-jax-output.json                 our marker (kind "evaluation")
    OUT/runs/<dataset>-<method>-<key>/<scene>/row.json    one finished scene, written atomically
    OUT/results.json                          every run in OUT: per-scene rows and their means (strict JSON)
    OUT/table.md                              the paper's layout: methods x (7 Scenes, NRGBD) x
                                              (Acc, Acc med, Comp, Comp med, NC, NC med)
A scene whose row.json exists with the same configuration (dataset, kf, method and merge settings,
checkpoint, dtype, seed, point cap, protocol) is not recomputed; --force recomputes it. The key in the run
folder's name is a hash of that configuration. The device's peak memory is the process's peak so far (JAX
keeps no per-call peak): the table shows its largest value over a run's scenes.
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
from httm_jax.eval.datasets import DATASETS, Scene, SceneRef, list_scenes, load_scene
from httm_jax.eval import protocol

POINTS = ("points", "depth")          # point head; depth + predicted cameras
PROTOCOL_VERSION = "fastvggt-7andN/1"
DATASET_TITLES = {"7scenes": "7 Scenes", "nrgbd": "NRGBD"}
KIND = "evaluation"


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
               max_points: Optional[int] = protocol.MAX_POINTS) -> dict:
    return {"protocol": PROTOCOL_VERSION, "dataset": dataset, "kf": kf, "method": m.name, "label": m.label,
            "merge": _config_dict(m.merge), "checkpoint": checkpoint_id(checkpoint), "dtype": dtype, "seed": seed,
            "max_points": max_points}


def run_key(cfg: dict) -> str:
    text = json.dumps(cfg, sort_keys=True)
    return f"{cfg['dataset']}-{cfg['method']}-{hashlib.sha256(text.encode()).hexdigest()[:10]}"


def _slug(scene: str) -> str:
    return scene.replace("/", "__")


# ---------------------------------------------------------------- the output folder

def check_out(out, *, inputs: Sequence = ()) -> bool:
    """Before any work: True when `out` is an evaluation folder of ours (resumed), False when it is new or
    empty (created by `create_out` once there is something to write); anything else is refused
    (httm_jax.safety.check_output_target names why)."""
    ours = safety.owner_kind(out) == KIND
    safety.check_output_target(out, kind=KIND, force=ours, inputs=inputs)
    return ours


def create_out(out: pathlib.Path) -> None:
    """A new evaluation folder with our marker."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        safety.write_marker(out, KIND, protocol=PROTOCOL_VERSION)
    except OSError as e:
        raise safety.write_error(e, out) from None


def remove_if_empty(out: pathlib.Path) -> None:
    """Take back a folder this run created when nothing but our marker is in it (the run failed early)."""
    try:
        if {p.name for p in out.iterdir()} <= {safety.MARKER}:
            (out / safety.MARKER).unlink(missing_ok=True)
            out.rmdir()
    except OSError:
        pass


def read_row(out: pathlib.Path, key: str, scene: str, cfg: dict) -> Optional[dict]:
    """The finished row of `scene` under run `key` if its stored configuration equals `cfg`."""
    p = out / "runs" / key / _slug(scene) / "row.json"
    try:
        row = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    return row if row.get("config") == cfg and row.get("scene") == scene else None


def write_row(out: pathlib.Path, key: str, row: dict) -> None:
    dst = out / "runs" / key / _slug(row["scene"])
    with safety.atomic_dir(dst, kind=KIND, force=True, marker=True) as tmp:
        (tmp / "row.json").write_text(safety.dumps_strict(row, indent=1) + "\n")


def collect(out: pathlib.Path) -> list[dict]:
    """Every run stored in OUT: [{"key", "config", "num_scenes", "scenes": [rows], "mean": {points: row,
    depth: row, seconds, frames}, "peak_memory_bytes": the largest over the scenes or None}]."""
    runs = []
    base = out / "runs"
    for d in sorted(base.iterdir()) if base.is_dir() else []:
        rows = []
        for f in sorted(d.glob("*/row.json")):
            try:
                rows.append(json.loads(f.read_text()))
            except (OSError, ValueError):
                continue
        if not rows:
            continue
        cfg = rows[0]["config"]
        rows = [r for r in rows if r.get("config") == cfg]
        entry = {"key": d.name, "config": cfg, "num_scenes": len(rows), "scenes": [], "mean": {}}
        for r in rows:
            entry["scenes"].append({k: v for k, v in r.items() if k != "config"})
        entry["scored"] = {}
        for kind in POINTS:
            metric_rows = [dict(r[kind], frames=r["frames"], seconds=r["seconds"]) for r in rows if kind in r]
            entry["mean"][kind] = protocol.mean_row(metric_rows)
            entry["scored"][kind] = len(metric_rows)        # scenes whose `kind` row was scored
        for k in ("seconds", "frames"):
            entry["mean"][k] = float(np.mean([r[k] for r in rows]))
        peaks = [r["peak_memory_bytes"] for r in rows if isinstance(r.get("peak_memory_bytes"), int)]
        entry["peak_memory_bytes"] = max(peaks) if peaks else None
        runs.append(entry)
    return runs


def table_markdown(runs: list[dict]) -> str:
    """The paper's layout: one row per (method, points), the datasets side by side, each with Acc / Acc med /
    Comp / Comp med / NC / NC med (means over the scenes done), then per dataset the scenes done, the mean
    seconds of a forward pass and the peak device memory."""
    datasets = [d for d in DATASETS if any(r["config"]["dataset"] == d for r in runs)]
    groups: dict[str, dict] = {}
    for r in runs:
        c = r["config"]
        for kind in POINTS:
            if not r["mean"].get(kind):
                continue
            label = f"{c['label']} · {'point head' if kind == 'points' else 'depth + cameras'}"
            label += f" · kf {c['kf']} · {c['dtype']}"
            groups.setdefault(label, {})[c["dataset"]] = (r["mean"][kind], r["scored"][kind], r)
    head = "| Method | " + " | ".join(f"{DATASET_TITLES[d]} {protocol.ROW_LABELS[k]}" for d in datasets
                                     for k in protocol.ROW_KEYS) + " | scenes | s / scene | peak GB |"
    lines = [head, "|" + "---|" * (2 + len(datasets) * len(protocol.ROW_KEYS) + 2)]
    for label, per in groups.items():
        cells = []
        for d in datasets:
            vals = per.get(d, ({}, 0, {}))[0]
            cells += [f"{vals[k]:.3f}" if isinstance(vals.get(k), float) else "-" for k in protocol.ROW_KEYS]
        scenes = " / ".join(str(per[d][1]) if d in per else "-" for d in datasets)
        secs = " / ".join(f"{per[d][2]['mean']['seconds']:.2f}" if d in per else "-" for d in datasets)
        mem = " / ".join(f"{per[d][2]['peak_memory_bytes'] / 1e9:.1f}"
                         if d in per and per[d][2].get("peak_memory_bytes") else "-" for d in datasets)
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {scenes} | {secs} | {mem} |")
    return "\n".join(lines) + "\n"


def write_summary(out: pathlib.Path) -> dict:
    runs = collect(out)
    res = {"protocol": PROTOCOL_VERSION, "runs": runs}
    # files of ours inside our folder (checked before the work): replaced atomically, no second check
    safety.write_output_file(out / "results.json", safety.dumps_strict(res, indent=1) + "\n", check=False)
    safety.write_output_file(out / "table.md", table_markdown(runs), check=False)
    return res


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


def evaluate_scene(scene: Scene, config, params, m: Method, *, seed: int = 0,
                   max_points: Optional[int] = protocol.MAX_POINTS) -> dict:
    """One forward pass of `config` (merge set to m.merge) on the scene's keyframes and both rows."""
    from httm_jax import run as pipeline

    config = dataclasses.replace(config, merge=m.merge, enable_track=False)
    frames = pipeline.frames_from_array(scene.images, [f"{scene.ref.name}/{i}" for i in scene.frame_ids])
    batch = frames.images[None]
    t0 = time.perf_counter()
    compiled = pipeline.compile_forward(config, params, batch)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    outputs = pipeline.run_forward(compiled, params, batch)
    seconds = time.perf_counter() - t0
    rec = pipeline.decode(outputs, frames)
    del outputs
    valid = scene.depth > 0
    row: dict[str, Any] = {
        "scene": scene.ref.name, "frames": scene.num_frames, "frames_in_sequence": scene.ref.num_files,
        "stride": scene.ref.stride, "skipped_frames": list(scene.skipped),
        "tokens_kept": tokens_kept(m, scene.num_frames, (batch.shape[2] // config.patch_size,
                                                         batch.shape[3] // config.patch_size)),
        "seconds": seconds, "compile_seconds": compile_s,
        "peak_memory_bytes": _device_peak_bytes(), "memory_plan_bytes": _plan_bytes(compiled),
    }
    for kind, pts in (("points", rec.world_points), ("depth", rec.world_points_from_depth)):
        if not np.all(np.isfinite(pts[valid])):
            # e.g. depth + cameras of a frame whose predicted camera is unusable (pipeline.decode leaves its
            # depth points NaN): that row is not scored, and says why, rather than scored on part of the frames
            bad = [int(scene.frame_ids[i]) for i in range(pts.shape[0])
                   if not np.all(np.isfinite(pts[i][valid[i]]))]
            row[f"{kind}_not_scored"] = (f"non-finite {kind} points at valid pixels of frame(s) {bad[:8]}"
                                         + (" (their predicted cameras are unusable)" if kind == "depth" else ""))
            continue
        row[kind] = protocol.view_metrics(pts, scene.depth, scene.intrinsics, scene.cam_to_world, seed=seed,
                                          max_points=max_points)
    if not any(kind in row for kind in POINTS):
        raise ValueError(f"{scene.ref.name}: the {m.label} prediction holds non-finite points at valid pixels "
                         f"in both rows ({row['points_not_scored']}); nothing is reported")
    return row


# ---------------------------------------------------------------- the command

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
        log: Callable[[str], None] = print, model=None) -> dict:
    """Evaluate every selected scene with every method (module docstring) -> the summary of OUT.

    model: (config, params) already loaded (tests; None: load `checkpoint`).
    """
    protocol.require_libraries()
    if dataset not in DATASETS:
        raise ValueError(f"dataset {dataset!r} is unknown: choose one of {', '.join(DATASETS)}")
    ms = [method(name, q, kv) for name in dict.fromkeys(methods)]
    refs: list[SceneRef] = list_scenes(dataset, root, kf, scenes)
    if not refs:
        raise ValueError(f"no {dataset} test scenes found in {root}")
    out_real, root_real = pathlib.Path(out).resolve(), pathlib.Path(root).resolve()
    if out_real == root_real or root_real in out_real.parents:
        raise safety.UnsafeOutputError(f"--out {out} lies inside --root {root}, where every folder is read as a "
                                       "scene: choose a folder outside the dataset")
    out = pathlib.Path(out)
    resumed = check_out(out, inputs=[root, *([checkpoint] if pathlib.Path(checkpoint).exists() else [])])
    dtype = resolve_dtype(dtype)
    cfgs = [(m, run_config(dataset, kf, m, checkpoint, dtype, seed, max_points)) for m in ms]
    todo = {(m.name, r.name) for m, c in cfgs for r in refs
            if force or not resumed or read_row(out, run_key(c), r.name, c) is None}
    log(f"{dataset}: {len(refs)} scene(s) x {len(ms)} method(s), {len(todo)} to run "
        f"({len(refs) * len(ms) - len(todo)} already in {out}), dtype {dtype}")
    if todo and model is None:
        model = load_model(checkpoint, dtype)
    if not resumed:
        create_out(out)
    try:
        for ref in refs:
            pending = [(m, c) for m, c in cfgs if (m.name, ref.name) in todo]
            if not pending:
                continue
            scene = load_scene(ref, warn=lambda msg: log(f"warning: {msg}"))
            for m, c in pending:
                row = evaluate_scene(scene, model[0], model[1], m, seed=seed, max_points=max_points)
                row["config"] = c
                write_row(out, run_key(c), row)
                scored = [f"{'point head' if k == 'points' else 'depth + cameras'} Acc {row[k]['acc']:.4f} Comp "
                          f"{row[k]['comp']:.4f} NC {row[k]['nc']:.3f}" for k in POINTS if k in row]
                log(f"{ref.name} [{m.label}]: {row['frames']} frames, {row['seconds']:.2f} s; " + "; ".join(scored))
                for k in POINTS:
                    if f"{k}_not_scored" in row:
                        log(f"warning: {ref.name} [{m.label}]: {k} row not scored: {row[f'{k}_not_scored']}")
            del scene
            write_summary(out)
    except BaseException:
        if not resumed:
            remove_if_empty(out)
        raise
    res = write_summary(out)
    res["out"] = str(out)
    return res
