"""Whole-model latency vs number of frames: dense / fastvggt / httm (the shape of the paper's Table 4).

VGGT-1B architecture with random weights (speed does not depend on the weights' values), camera + depth +
point heads (no tracking), at a chosen resolution and precision. Prints a table and writes JSON.

Installed:       httm-vggt bench --frames 2,4,8        (this module; works from any folder)
CPU (minutes):   python3 benchmarks/latency.py --frames 2 4 8 --height 112 --width 154   (a thin script over it)
GPU (one H100):  bash benchmarks/gpu_check.sh OUT_DIR   (100 / 300 / 1000 frames at 518x392, bf16)

Each row also states the attention share of the aggregator's FLOPs for dense: it bounds what merging can
win at that scale (Amdahl). `--estimate-dense-above N` times dense only up to N frames; above that it times
one dense global-attention call at the full length and adds the measured rest of the model (the merged
model's time minus its own global-attention calls), and says so in the row.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from typing import Any, Callable, Sequence

from httm_jax.io.jsonfile import json_target, write_json

METHODS = ("dense", "fastvggt", "httm")


# ------------------------------------------------------------------ timing, tables, JSON (package-local)
def setup_jax(precision: str = "highest") -> None:
    """Matmul precision; call before the first jit (the compile cache stays whatever the user set)."""
    import jax

    jax.config.update("jax_default_matmul_precision", precision)


def time_fn(fn: Callable[[], Any], repeats: int = 3, warmup: int = 1) -> dict:
    """Median / min wall time of `fn()` (which must return jax arrays), after `warmup` calls."""
    import jax

    if repeats < 1:
        raise ValueError(f"repeats={repeats} must be >= 1")
    first = None
    for i in range(warmup):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        if i == 0:
            first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats,
            "first_call_s": first}


def machine() -> dict:
    import jax

    dev = jax.devices()[0]
    return {"backend": jax.default_backend(), "device": getattr(dev, "device_kind", str(dev)),
            "num_devices": jax.device_count(), "cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__}


def print_table(rows: Sequence[dict], columns: Sequence[str], title: str = "") -> None:
    if title:
        print(f"\n{title}")
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for x in cells:
        print("  ".join(v.rjust(w) for v, w in zip(x, widths)))


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def merge_of(method: str, args):
    """The merge config a method runs with the command line's settings (kept fractions --q / --kv for HTTM)."""
    from httm_jax.ops.config import HTTMConfig, merge_config

    if method == "httm":
        return HTTMConfig.from_keep(args.q, args.kv, spatial_block=args.spatial_block,
                                    temporal_block=args.temporal_block)
    return merge_config(method, **({"merge_ratio": args.fastvggt_ratio} if method == "fastvggt" else {}))


def aggregator_flops(cfg, frames: int, h: int, w: int, q_keep: float = 1.0, kv_keep: float = 1.0) -> dict:
    """Analytic multiply-add x2 FLOPs of the aggregator (DINO + frame + global blocks) for one sequence.

    q_keep / kv_keep: fraction of global-attention queries / keys that remain after merging.
    """
    c = cfg.embed_dim
    p = 1 + cfg.num_register_tokens + h * w
    length = frames * p
    mlp = 2 * cfg.mlp_ratio
    linear_per_token = 2 * c * c * (3 + 1 + mlp)  # qkv, proj, fc1 + fc2
    dino_c = cfg.dino.embed_dim
    dino_p = 1 + cfg.dino.num_register_tokens + h * w
    dino = cfg.dino.depth * frames * (2 * dino_c * dino_c * (3 + 1 + 2 * cfg.dino.mlp_ratio) * dino_p
                                      + 4 * dino_p * dino_p * dino_c)
    linear = cfg.depth * 2 * length * linear_per_token
    frame_attn = cfg.depth * frames * 4 * p * p * c
    global_attn = cfg.depth * 4 * (q_keep * length) * (kv_keep * length) * c
    total = dino + linear + frame_attn + global_attn
    return {"total": total, "global_attention": global_attn, "global_share": global_attn / total,
            "attention_share": (global_attn + frame_attn) / total}


def keep_fractions(method: str, args) -> tuple[float, float]:
    if method == "httm":
        return args.q, args.kv
    if method == "fastvggt":
        keep = 1 - args.fastvggt_ratio * (1 - 0.1)  # rough: protected and dst tokens stay
        return max(keep, 0.34), max(keep, 0.34)
    return 1.0, 1.0


def build(args):
    from httm_jax.models.vggt import VGGTConfig, random_params
    from httm_jax.weights.config import read_config

    common = dict(enable_track=False, dtype=args.dtype, dpt_frames_chunk=args.frames_chunk)
    base = (read_config(args.config, **common) if args.config else VGGTConfig(**common))
    if args.scale_depth:
        base = dataclasses.replace(base, depth=args.scale_depth,
                                   dpt=dataclasses.replace(base.dpt, intermediate_layer_idx=tuple(
                                       min(i, args.scale_depth - 1) for i in base.dpt.intermediate_layer_idx)))
    t0 = time.perf_counter()
    params = random_params(base, seed=0)  # the same weights for every method
    print(f"random params initialised in {time.perf_counter() - t0:.1f} s")
    return base, params


def global_attention_call(method: str, args, cfg, frames: int, h: int, w: int):
    """A jitted single global-attention call at the model's length, and its inputs."""
    import jax

    from httm_jax.ops.merge import merge_attention

    p = 1 + cfg.num_register_tokens + h * w
    heads, e = cfg.num_heads, cfg.embed_dim // cfg.num_heads
    dt = cfg.compute_dtype
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    shape = (1, heads, frames * p, e)
    q, k, v = (jax.random.normal(kk, shape, dt) for kk in keys[:3])
    x = jax.random.normal(keys[3], (1, frames * p, cfg.embed_dim), dt)
    m = merge_of(method, args)
    fn = jax.jit(lambda q, k, v, x: merge_attention(q, k, v, x, merge=m, num_frames=frames, patch_hw=(h, w)))
    return lambda: fn(q, k, v, x)


def run(frames_list, *, methods=METHODS, height=112, width=154, dtype="float32", repeats=2, out=None,
        estimate_dense_above=None, config=None, force=False):
    """Programmatic entry (`httm-vggt bench`): the same as the command line; returns the result dict."""
    argv = ["--frames", *map(str, frames_list), "--methods", *methods, "--height", str(height),
            "--width", str(width), "--dtype", dtype, "--repeats", str(repeats)]
    if config:
        argv += ["--config", str(config)]
    if out:
        argv += ["--out", str(out)]
    if force:
        argv.append("--force")
    if estimate_dense_above:
        argv += ["--estimate-dense-above", str(estimate_dense_above)]
    return main(argv)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="httm_jax.run.bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=154)
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--frames-chunk", type=int, default=8)
    ap.add_argument("--q", type=float, default=0.2, help="HTTM: kept fraction of the query rows (the paper: 0.2)")
    ap.add_argument("--kv", type=float, default=0.3, help="HTTM: kept fraction of the keys (the paper: 0.3)")
    ap.add_argument("--spatial-block", type=int, default=128)
    ap.add_argument("--temporal-block", type=int, default=30)
    ap.add_argument("--fastvggt-ratio", type=float, default=0.9)
    ap.add_argument("--estimate-dense-above", type=int, default=None,
                    help="above this many frames, dense = rest of model + 24 x one timed dense global attention")
    ap.add_argument("--scale-depth", type=int, default=None, help="fewer aggregator layers (CPU smoke runs)")
    ap.add_argument("--config", default=None, help="architecture JSON (reference format; default VGGT-1B)")
    ap.add_argument("--out", default=None, help="JSON file or folder (default: no file)")
    ap.add_argument("--force", action="store_true", help="replace an existing --out JSON written by bench")
    args = ap.parse_args(argv)
    for name, v in (("height", args.height), ("width", args.width)):
        if v < 14 or v % 14:
            ap.error(f"--{name}={v} must be a positive multiple of 14 (the patch size)")
    if args.repeats < 1:
        ap.error(f"--repeats={args.repeats} must be >= 1")
    if not args.frames or min(args.frames) < 1:
        ap.error(f"--frames {args.frames} must be frame counts >= 1")
    target = json_target(args.out, "latency.json") if args.out else None
    if target is not None:
        from httm_jax.safety import check_output_file

        check_output_file(target, force=args.force, option="--json")     # before any work

    import jax
    import jax.numpy as jnp

    from httm_jax.models.vggt import VGGT

    setup_jax("default" if args.dtype == "bfloat16" else "highest")
    base, params = build(args)
    h, w = args.height // base.patch_size, args.width // base.patch_size
    rows = []
    for s in args.frames:
        images = jax.random.uniform(jax.random.PRNGKey(s), (1, s, args.height, args.width, 3), jnp.float32)
        row = {"frames": s, "tokens": s * (1 + base.num_register_tokens + h * w)}
        per_method = {}
        for method in args.methods:
            merge = merge_of(method, args)
            cfg = dataclasses.replace(base, merge=merge)
            skip_dense = method == "dense" and args.estimate_dense_above and s > args.estimate_dense_above
            if skip_dense:
                continue
            fn = jax.jit(VGGT(cfg).apply)
            t0 = time.perf_counter()
            jax.block_until_ready(fn(params, images))
            compile_s = time.perf_counter() - t0
            t = time_fn(lambda: fn(params, images), repeats=args.repeats, warmup=0)
            per_method[method] = t["median_s"]
            row[f"{method}_s"] = t["median_s"]
            row[f"{method}_compile_s"] = compile_s
        if "dense" in args.methods and "dense" not in per_method:
            ref = "httm" if "httm" in per_method else next(iter(per_method))
            t_ref_attn = time_fn(global_attention_call(ref, args, base, s, h, w), repeats=1)["median_s"]
            t_dense_attn = time_fn(global_attention_call("dense", args, base, s, h, w), repeats=1,
                                   warmup=1)["median_s"]
            rest = per_method[ref] - base.depth * t_ref_attn
            per_method["dense"] = row["dense_s"] = rest + base.depth * t_dense_attn
            row["dense_note"] = (f"estimated: {ref} model minus {base.depth} x its global attention "
                                 f"({t_ref_attn:.3g} s) plus {base.depth} x one timed dense global attention "
                                 f"({t_dense_attn:.3g} s)")
        fl = aggregator_flops(base, s, h, w)
        row["dense_attention_flop_share"] = fl["global_share"]
        for method in ("fastvggt", "httm"):
            if method in per_method and "dense" in per_method:
                row[f"{method}_speedup"] = per_method["dense"] / per_method[method]
                qk, kk = keep_fractions(method, args)
                fm = aggregator_flops(base, s, h, w, qk, kk)
                row[f"{method}_flop_bound"] = fl["total"] / fm["total"]
        rows.append(row)
        print_table([row], [c for c in row if not c.endswith("note")], title=f"{s} frames")
        # written after every row: a run cut short (a GPU lease, a timeout) keeps what it measured
        if args.out:
            write_json({"benchmark": "latency", "machine": machine(), "args": vars(args), "rows": rows},
                       args.out, "latency.json", what="bench")
    cols = ["frames", "tokens"] + [f"{m}_s" for m in args.methods] + [
        c for c in ("fastvggt_speedup", "httm_speedup", "httm_flop_bound", "dense_attention_flop_share")
        if any(c in r for r in rows)]
    print_table(rows, cols, title=f"{args.config or 'VGGT-1B'} latency at {args.height}x{args.width}, {args.dtype}")
    result = {"benchmark": "latency", "machine": machine(), "args": vars(args), "rows": rows}
    if args.out:
        print(f"\nwrote {write_json(result, args.out, 'latency.json', what='bench')}")
    return result


if __name__ == "__main__":
    main()
