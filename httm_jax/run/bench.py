"""Whole-model latency vs number of frames: dense / fastvggt / httm (the shape of the paper's Table 4).

VGGT-1B architecture with random weights (speed does not depend on the weights' values), camera + depth +
point heads (no tracking), at a chosen resolution and precision. Prints a table and writes JSON.

Installed:       httm-vggt bench --frames 2,4,8        (httm_jax.cli.bench; works from any folder)
CPU (minutes):   python3 benchmarks/latency.py --frames 2 4 8 --height 112 --width 154
GPU (one H100):  bash benchmarks/gpu_check.sh OUT_DIR   (100 / 300 / 1000 frames at 518x392, bf16, and more)

Both commands parse their options and call `benchmark`, a plain function of keyword arguments.

Each row also states the attention share of the aggregator's FLOPs for dense: it bounds what merging can
win at that scale (Amdahl). `estimate_dense_above=N` times dense only up to N frames; above that it times
one dense global-attention call at the full length and adds the measured rest of the model (the merged
model's time minus its own global-attention calls), and says so in the row.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from typing import Any, Callable, Optional, Sequence

import numpy as np

from httm_jax.io.jsonfile import json_target, write_json
from httm_jax.ops.config import MERGE_NAMES, FastVGGTConfig, HTTMConfig, keep_fractions, merge_config
from httm_jax.run.forward import compile_forward, run_forward
from httm_jax.utils.preprocess import check_patch_multiple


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


def format_table(rows: Sequence[dict], columns: Sequence[str], title: str = "") -> str:
    """Rows as a right-aligned text table (floats to 4 significant digits), under a blank line and `title`."""
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(columns)]
    lines = [f"\n{title}"] if title else []
    lines += ["  ".join(c.rjust(w) for c, w in zip(columns, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.rjust(w) for v, w in zip(x, widths)) for x in cells]
    return "\n".join(lines)


def print_table(rows: Sequence[dict], columns: Sequence[str], title: str = "") -> None:
    print(format_table(rows, columns, title))


def _fmt(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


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


def kept_fractions(merge) -> tuple[float, float]:
    """(q, kv): the fractions of the global-attention query rows and keys a merge keeps (HTTM: as configured, to
    the 12 digits with_keep_fractions rounds to, i.e. the q / kv it was built from; FastVGGT: rough, its
    protected and dst tokens stay, at least a third; dense: 1)."""
    if isinstance(merge, HTTMConfig):
        q, kv = keep_fractions(merge)
        return round(q, 12), round(kv, 12)
    if isinstance(merge, FastVGGTConfig):
        keep = max(1 - merge.merge_ratio * (1 - merge.protected_ratio), 0.34)
        return keep, keep
    return 1.0, 1.0


def build(*, dtype: str, frames_chunk: Optional[int], scale_depth: Optional[int], config=None,
          log: Callable[[str], None] = print):
    """(VGGTConfig without a merge, random params): VGGT-1B or the architecture JSON `config`, its aggregator
    cut to `scale_depth` layers when given (CPU smoke runs)."""
    from httm_jax.models.vggt import VGGTConfig, random_params

    common = dict(enable_track=False, dtype=dtype, dpt_frames_chunk=frames_chunk)
    from httm_jax.weights.config import read_config

    base = (read_config(config, **common) if config else VGGTConfig(**common))
    if scale_depth:
        base = dataclasses.replace(base, depth=scale_depth,
                                   dpt=dataclasses.replace(base.dpt, intermediate_layer_idx=tuple(
                                       min(i, scale_depth - 1) for i in base.dpt.intermediate_layer_idx)))
    t0 = time.perf_counter()
    params = random_params(base, seed=0)  # the same weights for every method
    log(f"random params initialised in {time.perf_counter() - t0:.1f} s")
    return base, params


def global_attention_call(merge, cfg, frames: int, h: int, w: int):
    """A jitted single global-attention call of `merge` at the model's length, with its inputs bound."""
    import jax

    from httm_jax.ops.merge import merge_attention

    p = 1 + cfg.num_register_tokens + h * w
    heads, e = cfg.num_heads, cfg.embed_dim // cfg.num_heads
    dt = cfg.compute_dtype
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    shape = (1, heads, frames * p, e)
    q, k, v = (jax.random.normal(kk, shape, dt) for kk in keys[:3])
    x = jax.random.normal(keys[3], (1, frames * p, cfg.embed_dim), dt)
    fn = jax.jit(lambda q, k, v, x: merge_attention(q, k, v, x, merge=merge, num_frames=frames, patch_hw=(h, w)))
    return lambda: fn(q, k, v, x)


def benchmark(frames: Sequence[int] = (2, 4, 8), *, methods: Sequence[str] = MERGE_NAMES, height: int = 112,
              width: int = 154, dtype: str = "float32", repeats: int = 2, frames_chunk: Optional[int] = 8,
              q: float = 0.2, kv: float = 0.3, spatial_block: int = 128, temporal_block: int = 30,
              fastvggt_ratio: float = 0.9, estimate_dense_above: Optional[int] = None,
              scale_depth: Optional[int] = None, config=None, out=None, force: bool = False,
              log: Callable[[str], None] = print) -> dict:
    """Time the whole model per frame count and method (module docstring) -> {"benchmark", "machine", "args",
    "rows"}; one row per frame count, with each method's median seconds and compile seconds.

    methods: names of the merge registry (httm_jax.ops.config.MERGE_NAMES); q / kv: HTTM's kept fractions,
    spatial_block / temporal_block its blocks; fastvggt_ratio: FastVGGT's merge ratio. height / width:
    multiples of the patch size. out: a JSON file or folder (latency.json in it), written after every row, so
    that a run cut short keeps what it measured; an existing file is replaced only with `force` and only if
    bench wrote it. log: the progress (one table per row).
    """
    settings = dict(frames=list(frames), methods=list(methods), height=height, width=width, dtype=dtype,
                    repeats=repeats, frames_chunk=frames_chunk, q=q, kv=kv, spatial_block=spatial_block,
                    temporal_block=temporal_block, fastvggt_ratio=fastvggt_ratio,
                    estimate_dense_above=estimate_dense_above, scale_depth=scale_depth, config=config,
                    out=None if out is None else str(out), force=force)
    check_patch_multiple("height", height)
    check_patch_multiple("width", width)
    if repeats < 1:
        raise ValueError(f"repeats {repeats} must be >= 1 (timed runs after the compiling one)")
    if not frames or min(frames) < 1:
        raise ValueError(f"frames {list(frames)} must be frame counts >= 1")
    fields = {"httm": dict(q=q, kv=kv, spatial_block=spatial_block, temporal_block=temporal_block),
              "fastvggt": dict(merge_ratio=fastvggt_ratio)}
    merges = {m: merge_config(m, **fields.get(m, {})) for m in methods}   # unknown names fail here
    if out is not None:
        from httm_jax.safety import check_output_file

        check_output_file(json_target(out, "latency.json"), force=force, option="--json")     # before any work

    import jax
    import jax.numpy as jnp


    setup_jax("default" if dtype == "bfloat16" else "highest")
    base, params = build(dtype=dtype, frames_chunk=frames_chunk, scale_depth=scale_depth, config=config, log=log)
    h, w = height // base.patch_size, width // base.patch_size
    rows = []

    def result():
        return {"benchmark": "latency", "machine": machine(), "args": settings, "rows": rows}

    for s in frames:
        images = np.asarray(jax.random.uniform(jax.random.PRNGKey(s), (1, s, height, width, 3), jnp.float32))
        row = {"frames": s, "tokens": s * (1 + base.num_register_tokens + h * w)}
        per_method = {}
        for method, merge in merges.items():
            if method == "dense" and estimate_dense_above and s > estimate_dense_above:
                continue
            t0 = time.perf_counter()               # the forward pass as every command runs it (run.forward)
            forward = compile_forward(dataclasses.replace(base, merge=merge), params, images)
            compile_s = time.perf_counter() - t0
            t = time_fn(lambda: run_forward(forward, params, images), repeats=repeats, warmup=1)
            per_method[method] = t["median_s"]
            row[f"{method}_s"] = t["median_s"]
            row[f"{method}_compile_s"] = compile_s
        if "dense" in merges and "dense" not in per_method:
            ref = "httm" if "httm" in per_method else next(iter(per_method))
            t_ref_attn = time_fn(global_attention_call(merges[ref], base, s, h, w), repeats=1)["median_s"]
            t_dense_attn = time_fn(global_attention_call(None, base, s, h, w), repeats=1, warmup=1)["median_s"]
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
                fm = aggregator_flops(base, s, h, w, *kept_fractions(merges[method]))
                row[f"{method}_flop_bound"] = fl["total"] / fm["total"]
        rows.append(row)
        log(format_table([row], [c for c in row if not c.endswith("note")], title=f"{s} frames"))
        # written after every row: a run cut short (a GPU lease, a timeout) keeps what it measured
        if out is not None:
            write_json(result(), out, "latency.json", what="bench")
    cols = ["frames", "tokens"] + [f"{m}_s" for m in merges] + [
        c for c in ("fastvggt_speedup", "httm_speedup", "httm_flop_bound", "dense_attention_flop_share")
        if any(c in r for r in rows)]
    log(format_table(rows, cols, title=f"{config or 'VGGT-1B'} latency at {height}x{width}, {dtype}"))
    if out is not None:
        log(f"\nwrote {write_json(result(), out, 'latency.json', what='bench')}")
    return result()
