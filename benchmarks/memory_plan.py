"""Memory plan: peak device memory of the whole VGGT model per frame count, from XLA's buffer assignment.

Nothing is allocated: the model is lowered with abstract params (`abstract_params` cast to the run's
storage) and abstract images, compiled for the local backend (CPU here), and `compiled.memory_analysis()`
gives the arguments (weights + images), the outputs and the temporaries of the program. The named parts:

    weights        the parameter bytes (fp32 storage)
    kept layers    the aggregator's carried buffer of the layers the heads read ([n_out + 1, S, P, 2C])
    attention      temporaries of one global-attention call alone ([1, H, S * P, E]; dense / fastvggt /
                   httm), compiled separately
    rest           total - weights - images - outputs - kept layers (frame blocks, MLPs, DPT chunks, ...)

The peak grows linearly in the frame count S at these sizes (no L x L buffer), so a least-squares line
through the measured S gives the extrapolation, and the largest S that fits `--budget-gb` (80 GB: one
H100 80 GB card less nothing; XLA GPU programs differ from CPU ones, so treat it as an estimate).

    python -m benchmarks.memory_plan --frames 2 4 8 --methods dense httm --dtypes bfloat16
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

from benchmarks import _common as C


def _method_config(method: str):
    from httm_jax.ops import FastVGGTConfig, HTTMConfig

    return {"dense": None, "httm": HTTMConfig(), "fastvggt": FastVGGTConfig()}[method]


def model_memory(frames: int, method: str, dtype: str, height: int, width: int, **overrides) -> dict:
    """Bytes of one whole-model forward pass (camera + depth + points heads) at `frames` frames."""
    import jax
    import jax.numpy as jnp

    from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params

    cfg = VGGTConfig(merge=_method_config(method), dtype=dtype, enable_track=False, **overrides)
    params = abstract_params(cfg)
    images = jax.ShapeDtypeStruct((1, frames, height, width, 3), jnp.float32)
    model = VGGT(cfg)
    t0 = time.perf_counter()
    compiled = jax.jit(lambda p, x: model.apply(p, x)).lower(params, images).compile()
    m = compiled.memory_analysis()
    weights = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(params))
    p_tok = 1 + cfg.num_register_tokens + (height // cfg.patch_size) * (width // cfg.patch_size)
    kept_dtype = jnp.dtype(getattr(cfg, "kept_layers_dtype", "float32"))
    kept = (len(set(cfg.output_layers())) + 1) * frames * p_tok * 2 * cfg.embed_dim * kept_dtype.itemsize
    total = m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
    return {
        "frames": frames, "method": method, "dtype": dtype, "overrides": {k: str(v) for k, v in overrides.items()},
        "weights": weights, "images": frames * height * width * 3 * 4, "arguments": m.argument_size_in_bytes,
        "outputs": m.output_size_in_bytes, "temp": m.temp_size_in_bytes, "kept_layers": kept,
        "rest": total - m.argument_size_in_bytes - m.output_size_in_bytes - kept, "total": total,
        "compile_s": time.perf_counter() - t0,
    }


def attention_memory(frames: int, method: str, dtype: str, patch_hw: tuple[int, int], heads: int = 16,
                     head_dim: int = 64, num_special: int = 5) -> dict:
    """Temporaries of one global-attention call [1, H, S * P, E] of `method` (P = num_special + rows * cols
    of patch_hw), next to its q/k/v bytes. q, k, v (and FastVGGT's similarity input x [1, S * P, H * E]
    f32, the block's LayerNorm output as the model hands it) are parameters of the measured program."""
    import jax
    import jax.numpy as jnp

    from httm_jax.ops import dense_attention, fastvggt_attention, httm_attention

    cfg = _method_config(method)
    length = frames * (num_special + patch_hw[0] * patch_hw[1])
    sd = jax.ShapeDtypeStruct((1, heads, length, head_dim), jnp.dtype(dtype))
    xs = jax.ShapeDtypeStruct((1, length, heads * head_dim), jnp.float32)
    fn = {"dense": lambda q, k, v, x: dense_attention(q, k, v),
          "httm": lambda q, k, v, x: httm_attention(q, k, v, num_frames=frames, config=cfg),
          "fastvggt": lambda q, k, v, x: fastvggt_attention(q, k, v, x, num_frames=frames, patch_hw=patch_hw,
                                                            config=cfg)}[method]
    t0 = time.perf_counter()
    m = jax.jit(fn).lower(sd, sd, sd, xs).compile().memory_analysis()
    qkv = 3 * sd.size * sd.dtype.itemsize
    return {"frames": frames, "method": method, "dtype": dtype, "qkv": qkv, "temp": m.temp_size_in_bytes,
            "temp_over_qkv": m.temp_size_in_bytes / qkv, "compile_s": time.perf_counter() - t0}


def fit(rows: list[dict], key: str = "total") -> tuple[float, float]:
    """Least-squares (intercept, bytes per frame) of rows[key] against rows["frames"]."""
    import numpy as np

    s = np.array([r["frames"] for r in rows], float)
    y = np.array([r[key] for r in rows], float)
    if len(s) == 1:
        return 0.0, float(y[0] / s[0])
    slope, icpt = np.polyfit(s, y, 1)
    return float(icpt), float(slope)


def max_frames(icpt: float, slope: float, budget: float) -> int:
    return int((budget - icpt) // slope) if slope > 0 else -1


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--methods", nargs="+", default=["dense", "fastvggt", "httm"])
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--budget-gb", type=float, default=80.0)
    ap.add_argument("--attention-frames", type=int, nargs="*", default=[100],
                    help="frame counts of the separate one-call attention measurement")
    ap.add_argument("--kept-layers-dtype", default=None, help="VGGTConfig.kept_layers_dtype override")
    ap.add_argument("--dpt-frames-chunk", type=int, default=None)
    ap.add_argument("--attention-only", action="store_true", help="only the one-call attention measurement")
    ap.add_argument("--out", default=str(C.RESULTS / "memory_plan_cpu.json"))
    args = ap.parse_args(argv)
    C.setup_jax(cache=False)
    overrides = {}
    if args.kept_layers_dtype:
        overrides["kept_layers_dtype"] = args.kept_layers_dtype
    if args.dpt_frames_chunk:
        overrides["dpt_frames_chunk"] = args.dpt_frames_chunk
    gb = 1e9
    patch_hw = (args.height // 14, args.width // 14)
    result = {"machine": C.machine() if hasattr(C, "machine") else None, "height": args.height,
              "width": args.width, "budget_gb": args.budget_gb, "model": [], "attention": [], "plan": []}
    for method in args.methods:
        for dtype in args.dtypes:
            rows = []
            for s in ([] if args.attention_only else args.frames):
                r = model_memory(s, method, dtype, args.height, args.width, **overrides)
                rows.append(r)
                result["model"].append(r)
                print(f"{method:8s} {dtype:8s} S={s:4d} total {r['total'] / gb:7.2f} GB  weights "
                      f"{r['weights'] / gb:5.2f}  kept {r['kept_layers'] / gb:6.2f}  temp {r['temp'] / gb:7.2f}  "
                      f"(compile {r['compile_s']:.0f} s)", flush=True)
            if rows:
                icpt, slope = fit(rows)
                n = max_frames(icpt, slope, args.budget_gb * gb)
                result["plan"].append({"method": method, "dtype": dtype, "intercept": icpt,
                                       "bytes_per_frame": slope, "max_frames": n,
                                       "overrides": {k: str(v) for k, v in overrides.items()}})
                print(f"  -> {icpt / gb:.2f} GB + {slope / 1e6:.1f} MB/frame: max {n} frames in "
                      f"{args.budget_gb} GB", flush=True)
            for s in args.attention_frames:
                a = attention_memory(s, method, dtype, patch_hw)
                result["attention"].append(a)
                print(f"{method:8s} {dtype:8s} one global-attention call S={s}: temp {a['temp'] / gb:.3f} GB = "
                      f"{a['temp_over_qkv']:.2f} x q/k/v ({a['qkv'] / gb:.3f} GB; compile {a['compile_s']:.0f} s)",
                      flush=True)
            _write(result, args.out)  # after every (method, dtype): a long run keeps what it measured
    print(f"wrote {args.out}")
    return result


def _write(result: dict, path: str) -> None:
    import pathlib

    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
