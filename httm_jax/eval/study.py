"""Choose a merge setting on your own frames and weights: error against attention cost for a grid of configs.

`run_study(config, params, images, variants)` runs one dense reference, then every variant (a name and a
VGGTConfig with its merge) and records for each:

- error against dense: relative L2 error of depth, world points and pose encodings, and the relative pose
  errors of the decoded cameras (RRA/RTA/AUC@30 of `utils.metrics.pose_metrics` with dense as the truth);
- error against ground truth when `gt` is given (the reconstruction written to a temporary folder as
  `httm-vggt reconstruct` writes it and scored by `utils.evaluation.evaluate`, as `httm-vggt eval` does), for
  dense as well;
- tokens kept per merged global layer (query rows, keys; mean over heads), merge quality per layer (10th
  percentile of the src-to-dst cosine, higher is better);
- attention cost: analytic FLOPs of all global attention calls (the two attention matmuls on the kept rows
  and keys, plus HTTM's matching dot products; dense layers count L x L), and the measured time of one
  global attention call per distinct layer setting on the q/k/v of a middle global layer, summed over layers.

`grid_variants` builds the variants of a (q, kv) kept-fraction grid (q: query rows = centroids + outliers,
kv: keys; the paper's setting is q 0.2 / kv 0.3) crossed with option sets (`parse_options`: HTTMConfig fields
such as dst_ratio=0.5, spatial_tile=8x16, proportional_attention=1, or schedule=ramp_up|ramp_down, a per-layer
ratio schedule of the same mean). `summarise` finds, per option set, the cheapest grid point whose errors all
match the paper setting's; `plot_pareto` draws error against attention FLOPs. `httm-vggt study` is the CLI.
"""

from __future__ import annotations

import dataclasses
import pathlib
import tempfile
import time
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from httm_jax.ops.config import HTTMConfig, with_keep_fractions

PAPER = (0.2, 0.3)
SCHEDULES = ("ramp_up", "ramp_down")
ERROR_KEYS = ("depth", "points", "pose_enc")  # points: depth unprojected with the predicted cameras


# ---------------------------------------------------------------- grid and options


def parse_grid(items: Sequence[str]) -> dict[str, list[float]]:
    """["q=0.1,0.2", "kv=0.3"] -> {"q": [0.1, 0.2], "kv": [0.3]} (both keys needed, values in (0, 1])."""
    out: dict[str, list[float]] = {}
    for item in items:
        key, sep, vals = item.partition("=")
        key = key.strip()
        if not sep or key not in ("q", "kv") or key in out:
            raise ValueError(f"grid item {item!r} is invalid: write q=0.1,0.15,0.2 kv=0.2,0.25,0.3 (each key once)")
        try:
            nums = [float(x) for x in vals.split(",") if x.strip()]
        except ValueError:
            raise ValueError(f"grid item {item!r} holds a value that is not a number") from None
        bad = [x for x in nums if not 0.0 < x <= 1.0]
        if not nums or bad:
            raise ValueError(f"grid item {item!r}: kept fractions must lie in (0, 1]")
        out[key] = nums
    for key in ("q", "kv"):
        if key not in out:
            raise ValueError(f"the grid lacks {key}=...: give both q=... and kv=... (kept fractions)")
    return out


def _parse_value(field: dataclasses.Field, raw: str):
    default = field.default
    if field.name == "spatial_tile":
        if raw.lower() in ("none", ""):
            return None
        parts = raw.lower().split("x")
        if len(parts) != 2:
            raise ValueError(f"spatial_tile={raw!r}: write ROWSxCOLS, e.g. 8x16")
        return (int(parts[0]), int(parts[1]))
    if isinstance(default, bool):
        if raw.lower() not in ("1", "0", "true", "false", "on", "off"):
            raise ValueError(f"{field.name}={raw!r}: write 1/0 (or true/false)")
        return raw.lower() in ("1", "true", "on")
    if isinstance(default, int):
        return int(raw)
    if isinstance(default, float):
        return float(raw)
    return raw


def parse_options(text: str) -> dict[str, Any]:
    """"dst_ratio=0.5+proportional_attention=1" -> {"dst_ratio": 0.5, "proportional_attention": True};
    "paper" or "" -> {} (the base config). Keys: HTTMConfig fields, or schedule (ramp_up / ramp_down)."""
    if text.strip() in ("", "paper", "base"):
        return {}
    fields = {f.name: f for f in dataclasses.fields(HTTMConfig)}
    out: dict[str, Any] = {}
    for part in text.split("+"):
        key, sep, raw = part.partition("=")
        key = key.strip()
        if not sep:
            raise ValueError(f"option {part!r} is invalid: write KEY=VALUE (several joined by +)")
        if key == "schedule":
            if raw not in SCHEDULES:
                raise ValueError(f"schedule={raw!r} is unknown: choose one of {', '.join(SCHEDULES)}")
            out[key] = raw
        elif key in ("q_merge_ratio", "kv_merge_ratio", "q_outlier_ratio"):
            raise ValueError(f"option {key} is set by the grid (q=..., kv=...): leave it out of --options")
        elif key in fields:
            out[key] = _parse_value(fields[key], raw.strip())
        else:
            raise ValueError(f"option {key!r} is unknown: use an HTTMConfig field ({', '.join(sorted(fields))}) "
                             "or schedule")
    return out


def option_name(options: Mapping[str, Any]) -> str:
    if not options:
        return "paper"
    fmt = lambda v: "x".join(map(str, v)) if isinstance(v, tuple) else str(v)  # noqa: E731
    return "+".join(f"{k}={fmt(v)}" for k, v in options.items())


def schedule(kind: str, q: float, kv: float, layers: Sequence[int], depth: int, spread: float = 0.5,
             steps: int = 3):
    """Per-layer (q, kv) kept fractions over the merged `layers`, in `steps` equal runs of layers (one scan
    each) from (1 - spread) to (1 + spread) times (q, kv) (ramp_up: later layers keep more; ramp_down: the
    reverse), shifted so that the mean over the merged layers is (q, kv) (equal total kept tokens), clipped
    to (0, 1]. Layers outside `layers` get (q, kv) (unused: they run dense)."""
    n = len(layers)
    if kind not in SCHEDULES:
        raise ValueError(f"schedule={kind!r} is unknown: choose one of {', '.join(SCHEDULES)}")
    steps = max(1, min(steps, n))
    level = np.linspace(-1.0, 1.0, steps) if steps > 1 else np.zeros(1)
    w = level[(np.arange(n) * steps) // max(n, 1)]
    w = w - w.mean()
    if kind == "ramp_down":
        w = -w
    out = [(q, kv)] * depth
    for i, wi in zip(layers, w):
        f = 1.0 + spread * wi
        out[i] = (float(min(max(q * f, 1e-3), 1.0)), float(min(max(kv * f, 1e-3), 1.0)))
    return tuple(out)


def grid_variants(config, grid: Mapping[str, Sequence[float]], option_sets: Sequence[Mapping[str, Any]],
                  base: HTTMConfig = HTTMConfig()) -> list[dict]:
    """[{"name", "option", "q", "kv", "config"}] for every option set x q x kv (config: VGGTConfig)."""
    out = []
    merged = list(range(config.depth)) if config.merge_layers is None else sorted(config.merge_layers)
    for opts in option_sets:
        opts = dict(opts)
        kind = opts.pop("schedule", None)
        for q in grid["q"]:
            for kv in grid["kv"]:
                m = with_keep_fractions(dataclasses.replace(base, **opts), q, kv)
                sch = schedule(kind, q, kv, merged, config.depth) if kind else None
                c = dataclasses.replace(config, merge=m, merge_schedule=sch)
                name = f"{option_name({**opts, **({'schedule': kind} if kind else {})})} q={q:g} kv={kv:g}"
                out.append({"name": name, "option": option_name({**opts, **({"schedule": kind} if kind else {})}),
                            "q": q, "kv": kv, "config": c})
    return out


# ---------------------------------------------------------------- measurements


def relative_error(y, ref) -> float:
    y, ref = np.asarray(y, np.float64), np.asarray(ref, np.float64)
    return float(np.linalg.norm(y - ref) / max(np.linalg.norm(ref), 1e-30))


def global_qkv(config, params, images, layer: int):
    """q, k, v [B, H, S*P, E] of dense global block `layer` (from its input, the frame block's output), as
    the model's own global block computes them (norm1, qkv, q/k norms, RoPE)."""
    import jax

    from httm_jax.models.aggregator import Aggregator
    from httm_jax.models.vggt import VGGT

    dense = dataclasses.replace(config, merge=None, merge_schedule=None)
    out = jax.jit(lambda p, x: VGGT(dense).apply(p, x, return_aggregator=True))(params, images)
    x = out["aggregator"][layer][..., :config.embed_dim]
    b, s, p, c = x.shape
    hw = (images.shape[2] // config.patch_size, images.shape[3] // config.patch_size)
    blk = jax.tree_util.tree_map(lambda a: a[layer], params["params"]["aggregator"]["global_blocks"])
    agg = Aggregator(dense, ())
    _, pos = agg.positions(hw, s)
    return agg.block().apply({"params": blk}, x.reshape(b, s * p, c), pos, qkv_only=True)


def matching_flops(merge: HTTMConfig, frames: int, tokens_per_frame: int, heads: int, head_dim: int) -> float:
    """Dot products of HTTM's matching (q and k): 2 E per (src, dst candidate) pair, every head, batch 1."""
    from httm_jax.ops.httm import httm_plan, tile_inner_config

    cfg = tile_inner_config(merge) if merge.spatial_tile is not None else merge
    plan = httm_plan(frames, tokens_per_frame, heads, cfg)
    total = 0
    for c, cls in enumerate(plan.classes):
        for dsts, tops in ((plan.q_dst, plan.q_top_r), (plan.k_dst, plan.k_top_r)):
            d = (tops[c].match if tops and tops[c] is not None else dsts[c])
            total += int(((d.dst_id < 0).sum(1) * d.num_clusters).sum())
    return 2.0 * head_dim * heads * total


def attention_flops(config, frames: int, tokens_per_frame: int, stats: Optional[Mapping] = None) -> dict:
    """Analytic FLOPs of the global attention calls of one forward (batch 1): 4 E H Lq Lk per layer (the two
    matmuls) on the kept query rows / keys (from `stats`, mean over heads) or L x L for dense layers, plus
    matching. Only the layers up to the last one the heads read run."""
    e = config.embed_dim // config.num_heads
    h = config.num_heads
    big_l = frames * tokens_per_frame
    last = _last_layer(config)
    kept = {}
    if stats:
        for i, layer in enumerate(np.asarray(stats["layer"])):
            kept[int(layer)] = (float(np.mean(stats["q_kept"][i])), float(np.mean(stats["k_kept"][i])))
    att = match = 0.0
    for i in range(last + 1):
        m = config.layer_merge(i)
        lq, lk = kept.get(i, (big_l, big_l)) if m is not None else (big_l, big_l)
        att += 4.0 * e * h * lq * lk
        if isinstance(m, HTTMConfig):
            match += matching_flops(m, frames, tokens_per_frame, h, e)
    return {"attention": att, "matching": match, "total": att + match}


def _last_layer(config) -> int:
    idx = []
    if config.enable_depth or config.enable_point:
        idx += list(config.dpt.intermediate_layer_idx)
    if config.enable_camera or not idx:
        idx.append(config.depth - 1)
    if config.enable_track:
        idx += list(config.track_head.intermediate_layer_idx)
    return max(idx)


def time_attention(config, qkv, frames: int, patch_hw, repeats: int = 2) -> dict:
    """Median time of one global attention call per distinct layer setting on `qkv`, summed over the
    global layers that run -> {"total_s", "per_setting": {repr: s}}."""
    import jax

    from httm_jax.ops.merge import merge_attention

    q, k, v = qkv
    cache: dict = {}
    total = 0.0
    for i in range(_last_layer(config) + 1):
        m = config.layer_merge(i)
        key = repr(m)
        if key not in cache:
            fn = jax.jit(lambda q, k, v, m=m: merge_attention(q, k, v, None, merge=m, num_frames=frames,
                                                              patch_hw=patch_hw))
            jax.block_until_ready(fn(q, k, v))
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                jax.block_until_ready(fn(q, k, v))
                times.append(time.perf_counter() - t0)
            cache[key] = float(np.median(times))
        total += cache[key]
    return {"total_s": total, "per_setting": {k_: v_ for k_, v_ in cache.items()}}


def _forward(config, params, images):
    """One forward pass through the run package's compile-and-run path (with the merge's statistics)."""
    import jax

    from httm_jax.run.forward import compile_forward, run_forward

    images = np.asarray(images)
    forward = compile_forward(config, params, images, return_stats=config.merge is not None)
    return jax.tree_util.tree_map(np.asarray, run_forward(forward, params, images))


def _points(out, hw):
    from httm_jax.utils.geometry import unproject_depth_map_to_point_map

    ext, intr = _cameras(out, hw)
    return np.asarray(unproject_depth_map_to_point_map(np.asarray(out["depth"], np.float32)[0], ext, intr))


def _error(out, ref, hw) -> dict:
    """Relative errors against dense: depth, points (depth + cameras), pose_enc, and the point head's
    world_points when the model has it."""
    err = {"depth": relative_error(out["depth"], ref["depth"]),
           "points": relative_error(_points(out, hw), _points(ref, hw)),
           "pose_enc": relative_error(out["pose_enc"], ref["pose_enc"])}
    if "world_points" in out:
        err["world_points"] = relative_error(out["world_points"], ref["world_points"])
    return err


def _cameras(out, hw):
    from httm_jax.utils.pose_enc import pose_encoding_to_extri_intri

    ext, intr = pose_encoding_to_extri_intri(np.asarray(out["pose_enc"], np.float32)[0], hw)
    return np.asarray(ext, np.float64), np.asarray(intr, np.float64)


def _gt_metrics(out, images, frame_names, gt, folder: pathlib.Path, eval_kwargs, original_size_wh=None,
               mode: str = "crop") -> dict:
    """Write the reconstruction into `folder` exactly as `httm-vggt reconstruct` does (httm_jax.run.decode ->
    Reconstruction.save: predictions.npz, points.ply, cameras.json) and score it as `httm-vggt eval` does
    (utils.evaluation.evaluate). out: model outputs (batch 1); images [1, S, H, W, 3] in [0, 1];
    original_size_wh [S, 2] the input image sizes (None: unknown, then a GT of depth maps cannot be sampled)."""
    from httm_jax.eval.evaluation import evaluate
    from httm_jax.run import Frames, decode

    frames = Frames(images=images[0], names=list(frame_names), original_size_wh=original_size_wh)
    decode(out, frames, mode).save(folder, preview=False)
    return evaluate(folder, gt, **eval_kwargs)


def run_study(config, params, images, variants: Sequence[Mapping], *, gt=None, frame_names=None,
              time_layer: Optional[int] = None, repeats: int = 2, log=print, eval_kwargs=None,
              original_size_wh=None, mode: str = "crop") -> dict:
    """Dense reference + every variant on `images` [1, S, H, W, 3]; see the module doc. -> JSON-able dict.

    With `gt`: eval_kwargs go to utils.evaluation.evaluate; original_size_wh [S, 2] (the input images'
    sizes) and mode (their preprocessing, "crop" | "pad") are recorded in each scored predictions.npz as
    `httm-vggt reconstruct` records them (a GT of depth maps is sampled through them)."""
    from httm_jax.utils.metrics import pose_metrics

    images = np.asarray(images, np.float32)
    s = images.shape[1]
    hw = (images.shape[2] // config.patch_size, images.shape[3] // config.patch_size)
    ppf = 1 + config.num_register_tokens + hw[0] * hw[1]
    dense_cfg = dataclasses.replace(config, merge=None, merge_schedule=None)
    t0 = time.perf_counter()
    ref = _forward(dense_cfg, params, images)
    log(f"dense reference: {time.perf_counter() - t0:.1f} s")
    layer = (_last_layer(config) // 2) if time_layer is None else time_layer
    qkv = global_qkv(config, params, images, layer)
    ref_ext, _ = _cameras(ref, images.shape[2:4])
    frame_names = list(frame_names or [f"{i:06d}" for i in range(s)])

    def _gt(out, name):
        if gt is None:
            return None
        with tempfile.TemporaryDirectory(prefix="httm_study_") as scratch:    # removed once scored
            return _gt_metrics(out, images, frame_names, gt, pathlib.Path(scratch) / name, dict(eval_kwargs or {}),
                               original_size_wh, mode)

    dense_row = {"name": "dense", "option": "dense", "q": 1.0, "kv": 1.0,
                 "flops": attention_flops(dense_cfg, s, ppf),
                 "attention_time": time_attention(dense_cfg, qkv, s, hw, repeats), "gt": _gt(ref, "dense")}
    rows = []
    for i, var in enumerate(variants):
        cfg = var["config"]
        t0 = time.perf_counter()
        out = _forward(cfg, params, images)
        st = out.get("merge_stats") or {}
        row = {"name": var["name"], "option": var["option"], "q": var["q"], "kv": var["kv"],
               "merge": cfg.to_dict()["merge"], "merge_schedule": cfg.merge_schedule}
        row["error"] = _error(out, ref, images.shape[2:4])
        ext, _ = _cameras(out, images.shape[2:4])
        if s >= 2:
            row["pose_vs_dense"] = pose_metrics(ext, ref_ext)
        if st:
            row["layers"] = [int(x) for x in np.asarray(st["layer"])]
            row["q_kept"] = [float(np.mean(x)) for x in np.asarray(st["q_kept"])]
            row["k_kept"] = [float(np.mean(x)) for x in np.asarray(st["k_kept"])]
            for key in ("q_merge_quality", "k_merge_quality"):
                if key in st:
                    row[key] = [float(np.nanmean(x)) for x in np.asarray(st[key])]
        row["tokens"] = s * ppf
        row["flops"] = attention_flops(cfg, s, ppf, st)
        row["attention_time"] = time_attention(cfg, qkv, s, hw, repeats)
        row["gt"] = _gt(out, f"v{i}")
        rows.append(row)
        e = row["error"]
        log(f"[{i + 1}/{len(variants)}] {var['name']}: depth {e['depth']:.4g}  points {e['points']:.4g}  "
            f"pose {e['pose_enc']:.4g}  GFLOP {row['flops']['total'] / 1e9:.3g}  "
            f"attn {row['attention_time']['total_s'] * 1e3:.1f} ms  ({time.perf_counter() - t0:.0f} s)")
    return {"frames": s, "image_hw": list(images.shape[2:4]), "patch_hw": list(hw), "tokens_per_frame": ppf,
            "time_layer": layer, "dense": dense_row, "rows": rows, "summary": summarise(rows)}


# ---------------------------------------------------------------- summary and plot


def _errors(row) -> tuple[float, ...]:
    return tuple(row["error"][k] for k in ERROR_KEYS)


def summarise(rows: Sequence[Mapping], paper: tuple[float, float] = PAPER) -> dict:
    """Per option set: its row at the paper's (q, kv) (if in the grid) against the paper row (errors, their
    ratios), and the cheapest grid point (total FLOPs) whose three errors are all <= the paper row's."""
    ref = next((r for r in rows if r["option"] == "paper" and np.isclose(r["q"], paper[0])
                and np.isclose(r["kv"], paper[1])), None)
    out: dict[str, Any] = {"paper": None if ref is None else ref["name"], "options": {}}
    for opt in dict.fromkeys(r["option"] for r in rows):
        sub = [r for r in rows if r["option"] == opt]
        entry: dict[str, Any] = {}
        at = next((r for r in sub if np.isclose(r["q"], paper[0]) and np.isclose(r["kv"], paper[1])), None)
        if at is not None and ref is not None:
            entry["at_paper_setting"] = {k: at["error"][k] for k in ERROR_KEYS}
            entry["ratio_to_paper"] = {k: at["error"][k] / max(ref["error"][k], 1e-30) for k in ERROR_KEYS}
            entry["wins_all"] = bool(all(a <= b for a, b in zip(_errors(at), _errors(ref))))
        if ref is not None:
            ok = [r for r in sub if all(a <= b for a, b in zip(_errors(r), _errors(ref)))]
            best = min(ok, key=lambda r: r["flops"]["total"]) if ok else None
            entry["cheapest_matching_paper"] = None if best is None else {
                "name": best["name"], "q": best["q"], "kv": best["kv"],
                "flops_vs_paper": best["flops"]["total"] / ref["flops"]["total"]}
        out["options"][opt] = entry
    return out


def pareto_front(points):
    """(cost, error) points not beaten by a cheaper-or-equal point of lower error, sorted by cost."""
    front, best = [], np.inf
    for cost, err in sorted(points, key=lambda t: (t[0], t[1])):
        if err < best:
            front.append((cost, err))
            best = err
    return front


def plot_pareto(studies: Sequence[Mapping], path, error: str = "points") -> pathlib.Path:
    """One panel per study (its "title"): `error` against total attention GFLOPs, a marker per option set,
    the Pareto front dashed. Needs matplotlib (the `bench` extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(studies)
    cols = min(n, 3)
    rws = -(-n // cols)
    fig, axes = plt.subplots(rws, cols, figsize=(5.2 * cols, 4.2 * rws), squeeze=False)
    markers = "os^Dv<>P*X"
    for ax, st in zip(axes.reshape(-1), studies):
        opts = list(dict.fromkeys(r["option"] for r in st["rows"]))
        for j, opt in enumerate(opts):
            pts = [(r["flops"]["total"] / 1e9, r["error"][error], r) for r in st["rows"] if r["option"] == opt]
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], marker=markers[j % len(markers)], s=28,
                       label=opt, alpha=0.8)
            if opt == "paper":
                for x, y, r in pts:
                    ax.annotate(f"{r['q']:g}/{r['kv']:g}", (x, y), fontsize=6, alpha=0.7)
        front = pareto_front([(r["flops"]["total"] / 1e9, r["error"][error]) for r in st["rows"]])
        if front:
            ax.plot(*zip(*front), "k--", lw=1, alpha=0.5, label="Pareto front")
        ax.set_xlabel(f"global attention GFLOP (dense: {st['dense']['flops']['total'] / 1e9:.3g})")
        ax.set_ylabel(f"relative {error} error vs dense")
        ax.set_title(st.get("title", ""), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6)
    for ax in axes.reshape(-1)[n:]:
        ax.axis("off")
    fig.tight_layout()
    path = pathlib.Path(path)
    from httm_jax.safety import atomic_file, png_metadata

    try:
        with atomic_file(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png", metadata=png_metadata("study"))
    finally:
        plt.close(fig)
    return path


