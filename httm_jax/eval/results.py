"""The folder eval-dataset writes (`httm-vggt eval-dataset --out OUT`) and the tables it holds: the marker,
one row per scene and setting (runs/<key>/<scene>/row.json, with its trajectory plot), results.json (every row
and the means) and table.md; the protocol's names and versions (a row is reused only under the same ones)."""

from __future__ import annotations

import json
import pathlib
from typing import Optional, Sequence

import numpy as np

from httm_jax import safety
from httm_jax.eval import poses, protocol, scannet
from httm_jax.eval.datasets import DATASETS as VIEW_DATASETS

POINTS = ("points", "depth")          # point head; depth + predicted cameras


PROTOCOL_VERSION = "fastvggt-7andN/2"


SCANNET_PROTOCOL = "fastvggt-scannet/1"


DATASETS = (*VIEW_DATASETS, scannet.DATASET)


DATASET_TITLES = {"7scenes": "7 Scenes", "nrgbd": "NRGBD", "scannet": "ScanNet"}


SCANNET_MEANS = ("chamfer_distance", "ate", "are", "rpe_rot", "rpe_trans", "inference_time_ms")


KIND = "evaluation"


def setting_label(cfg: dict) -> str:
    """How a run's sampling reads in the tables: "kf 10" or "1000 frames"."""
    return f"{cfg['frames']} frames" if "frames" in cfg else f"kf {cfg['kf']}"


def _slug(scene: str) -> str:
    return scene.replace("/", "__")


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
    """Take back a folder this run created when nothing but our marker and empty folders (runs/<key>/, left
    by a row that was never finished) is in it: the run failed or was stopped before its first row."""
    try:
        for d in sorted((p for p in out.rglob("*") if p.is_dir() and not p.is_symlink()),
                        key=lambda p: len(p.parts), reverse=True):
            if not any(d.iterdir()):
                d.rmdir()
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


def write_row(out: pathlib.Path, key: str, row: dict, trajectories: Optional[dict] = None) -> None:
    """row.json (and trajectory.png of `trajectories`, poses.plot_trajectories) into the scene's folder."""
    dst = out / "runs" / key / _slug(row["scene"])
    try:
        with safety.atomic_dir(dst, kind=KIND, force=True, marker=True) as tmp:
            (tmp / "row.json").write_text(safety.dumps_strict(row, indent=1) + "\n")
            if trajectories:
                poses.plot_trajectories(tmp / "trajectory.png", trajectories,
                                        f"{row['scene']} · {row['config']['label']} · {row['frames']} frames")
    except OSError as e:
        if isinstance(e, safety.OutputWriteError):
            raise
        raise safety.write_error(e, dst / "row.json") from None


def _means(rows: list[dict]) -> tuple[dict, int]:
    """(protocol.mean_row of rows, how many), {} / 0 for none."""
    return protocol.mean_row(rows), len(rows)


def collect(out: pathlib.Path) -> list[dict]:
    """Every run stored in OUT: [{"key", "config", "num_scenes", "scenes": [rows], "mean": {points: row,
    depth: row, poses: {fastvggt, corrected, pairs}, seconds, frames, tokens_kept, and for ScanNet chamfer:
    {fastvggt, corrected} and fastvggt_scannet: FastVGGT's averages}, "scored": {row: scenes it is the mean
    of}, "peak_memory_bytes": the largest over the scenes or None}]."""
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
        entry = {"key": d.name, "config": cfg, "num_scenes": len(rows), "scenes": [], "mean": {}, "scored": {}}
        for r in rows:
            entry["scenes"].append({k: v for k, v in r.items() if k != "config"})
        for kind in POINTS:
            entry["mean"][kind], entry["scored"][kind] = _means(
                [dict(r[kind], frames=r["frames"], seconds=r["seconds"]) for r in rows if kind in r])
        posed = [r for r in rows if "poses" in r]
        entry["mean"]["poses"] = {v: _means([r["poses"][v] for r in posed])[0] for v in (*poses.VARIANTS, "pairs")}
        entry["scored"]["poses"] = len(posed)
        if cfg["dataset"] == scannet.DATASET:
            scored = [r for r in rows if "chamfer" in r]
            entry["mean"]["chamfer"] = {v: _means([r["chamfer"][v] for r in scored])[0] for v in poses.VARIANTS}
            entry["scored"]["chamfer"] = len(scored)
            # FastVGGT's average_metrics: its script keeps only the scenes with a Chamfer row
            kept = [dict(chamfer_distance=r["chamfer"]["fastvggt"]["chamfer_distance"], **r["poses"]["fastvggt"],
                         inference_time_ms=1000.0 * r["seconds"]) for r in scored if "poses" in r]
            entry["mean"]["fastvggt_scannet"] = {k: v for k, v in _means(kept)[0].items() if k in SCANNET_MEANS}
            entry["scored"]["fastvggt_scannet"] = len(kept)
        for k in ("seconds", "frames"):
            entry["mean"][k] = float(np.mean([r[k] for r in rows]))
        entry["mean"]["tokens_kept"] = {k: float(np.mean([r["tokens_kept"][k] for r in rows])) for k in ("q", "kv")}
        peaks = [r["peak_memory_bytes"] for r in rows if isinstance(r.get("peak_memory_bytes"), int)]
        entry["peak_memory_bytes"] = max(peaks) if peaks else None
        runs.append(entry)
    return runs


def _num(v, fmt: str = ".3f") -> str:
    return format(v, fmt) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def _reconstruction_table(runs: list[dict]) -> list[str]:
    datasets = [d for d in DATASETS if any(r["config"]["dataset"] == d for r in runs)]
    groups: dict[str, dict] = {}
    for r in runs:
        c = r["config"]
        for kind in POINTS:
            if not r["mean"].get(kind):
                continue
            label = f"{c['label']} · {'point head' if kind == 'points' else 'depth + cameras'}"
            label += f" · {setting_label(c)} · {c['dtype']}"
            groups.setdefault(label, {})[c["dataset"]] = (r["mean"][kind], r["scored"][kind], r)
    head = "| Method | " + " | ".join(f"{DATASET_TITLES[d]} {protocol.ROW_LABELS[k]}" for d in datasets
                                     for k in protocol.ROW_KEYS) + " | scenes | s / scene | kept q / kv | peak GB |"
    lines = [head, "|" + "---|" * (2 + len(datasets) * len(protocol.ROW_KEYS) + 3)]
    for label, per in groups.items():
        cells = []
        for d in datasets:
            vals = per.get(d, ({}, 0, {}))[0]
            cells += [_num(vals.get(k)) for k in protocol.ROW_KEYS]
        scenes = " / ".join(str(per[d][1]) if d in per else "-" for d in datasets)
        secs = " / ".join(f"{per[d][2]['mean']['seconds']:.2f}" if d in per else "-" for d in datasets)
        kept = " / ".join("{q:.2f} / {kv:.2f}".format(**per[d][2]["mean"]["tokens_kept"]) if d in per else "-"
                          for d in datasets)
        mem = " / ".join(f"{per[d][2]['peak_memory_bytes'] / 1e9:.1f}"
                         if d in per and per[d][2].get("peak_memory_bytes") else "-" for d in datasets)
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {scenes} | {secs} | {kept} | {mem} |")
    return lines


def _pose_table(runs: list[dict]) -> list[str]:
    lines = ["| Method | Dataset | Variant | " + " | ".join(poses.FIGURE_LABELS[k] for k in poses.FIGURES)
             + " | AUC@30 | scenes |", "|" + "---|" * (3 + len(poses.FIGURES) + 2)]
    for r in runs:
        c, m = r["config"], r["mean"].get("poses", {})
        if not r["scored"].get("poses"):
            continue
        for v in poses.VARIANTS:
            auc = _num(m["pairs"].get("AUC@30")) if v == "corrected" else "(same)"
            lines.append(f"| {c['label']} · {setting_label(c)} · {c['dtype']} | {DATASET_TITLES[c['dataset']]} | "
                         f"{poses.VARIANT_LABELS[v]} | " + " | ".join(_num(m[v].get(k)) for k in poses.FIGURES)
                         + f" | {auc} | {r['scored']['poses']} |")
    return lines


def _scannet_table(runs: list[dict]) -> list[str]:
    lines = ["| Method | Frames | Variant | CD | Acc | Comp | ATE | ARE (deg) | RPE rot | RPE trans | ms / scene "
             "| kept q / kv | scenes |", "|" + "---|" * 13]
    for r in runs:
        c = r["config"]
        if c["dataset"] != scannet.DATASET:
            continue
        m = r["mean"]
        for v in poses.VARIANTS:
            ch = m["chamfer"][v]
            ps = m["fastvggt_scannet"] if v == "fastvggt" else m["poses"][v]
            sc = r["scored"]
            n = sc["fastvggt_scannet"] if v == "fastvggt" else f"{sc['chamfer']} / {sc['poses']}"
            ms = m["fastvggt_scannet"].get("inference_time_ms") if v == "fastvggt" else 1000.0 * m["seconds"]
            lines.append(f"| {c['label']} · {c['dtype']} | {c['frames']} | {poses.VARIANT_LABELS[v]} | "
                         + " | ".join(_num(ch.get(k)) for k in ("chamfer_distance", "acc", "comp"))
                         + " | " + " | ".join(_num(ps.get(k)) for k in poses.FIGURES)
                         + f" | {_num(ms, '.0f')} | " + "{q:.2f} / {kv:.2f}".format(**m["tokens_kept"]) + f" | {n} |")
    return lines


def table_markdown(runs: list[dict]) -> str:
    """The paper's layout: one row per (method, points), the datasets side by side, each with Acc / Acc med /
    Comp / Comp med / NC / NC med (means over the scenes done), then per dataset the scenes done, the mean
    seconds of a forward pass, the tokens kept and the peak device memory. Then the camera poses (both
    variants, AUC@30) and, with ScanNet runs, FastVGGT's ScanNet table (Chamfer distance to the mesh, its
    pose figures, ms per scene)."""
    lines = _reconstruction_table(runs)
    pose_lines = _pose_table(runs)
    if len(pose_lines) > 2:
        lines += ["", "Camera poses (ATE / ARE / RPE: RMSE after evo's Sim(3) alignment; AUC@30 over all frame "
                  "pairs, no alignment):", "", *pose_lines]
    if any(r["config"]["dataset"] == scannet.DATASET for r in runs):
        lines += ["", "ScanNet, FastVGGT's protocol (CD = Acc + Comp to the mesh, clipped at 0.5, 5 cm voxels; "
                  "scenes: FastVGGT's set, or chamfer / poses scored):", "", *_scannet_table(runs)]
    return "\n".join(lines) + "\n"


def write_summary(out: pathlib.Path) -> dict:
    runs = collect(out)
    res = {"protocol": PROTOCOL_VERSION, "runs": runs}
    # files of ours inside our folder (checked before the work): replaced atomically, no second check
    safety.write_output_file(out / "results.json", safety.dumps_strict(res, indent=1) + "\n", check=False)
    safety.write_output_file(out / "table.md", table_markdown(runs), check=False)
    return res
