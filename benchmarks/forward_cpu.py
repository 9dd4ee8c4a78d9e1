"""Jit compile time and wall time of one VGGT forward on this machine's CPU (random weights).

    PYTHONPATH=. python3 benchmarks/forward_cpu.py --frames 2 --height 392 --width 518 \
        --out benchmarks/results/forward_cpu.json

Default: the VGGT-1B architecture in fp32 with the camera, depth and point heads (the track head has
params but runs only with query points: --queries N). Prints a table and writes JSON. Needs ~5 GB
for the fp32 params plus the activations.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import resource
import statistics
import time


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    ap.add_argument("--queries", type=int, default=0, help="track this many query points (0: no tracking)")
    ap.add_argument("--repeats", type=int, default=1, help="timed forwards after the first (compiled) one")
    ap.add_argument("--config", default=None, help="reference config.json (default: VGGT-1B)")
    ap.add_argument("--out", default="benchmarks/results/forward_cpu.json")
    args = ap.parse_args(argv)

    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    import numpy as np

    from httm_jax.models.vggt import VGGT, VGGTConfig, random_params
    from httm_jax.weights.config import read_config

    cfg = VGGTConfig(dtype=args.dtype) if args.config is None else read_config(
        args.config, dtype=args.dtype)
    model = VGGT(cfg)

    t0 = time.perf_counter()
    params = random_params(cfg, seed=0)
    init_s = time.perf_counter() - t0
    n_params = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(params))

    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(1, args.frames, args.height, args.width, 3)), jnp.float32)
    call_args = (params, images)
    if args.queries:
        pts = rng.uniform(size=(1, args.queries, 2)) * np.array([args.width - 1, args.height - 1])
        call_args = call_args + (jnp.asarray(pts, jnp.float32),)

    t0 = time.perf_counter()
    compiled = jax.jit(model.apply).lower(*call_args).compile()
    compile_s = time.perf_counter() - t0

    times = []
    for _ in range(1 + args.repeats):
        t0 = time.perf_counter()
        out = compiled(*call_args)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
    finite = bool(np.isfinite(np.asarray(out["pose_enc"])).all())

    result = {
        "model": "VGGT-1B" if args.config is None else args.config,
        "params": n_params,
        "dtype": args.dtype,
        "frames": args.frames,
        "height": args.height,
        "width": args.width,
        "queries": args.queries,
        "heads": [h for h, on in (("camera", cfg.enable_camera), ("depth", cfg.enable_depth),
                                  ("point", cfg.enable_point), ("track", cfg.enable_track and args.queries))
                  if on],
        "random_params_s": round(init_s, 2),
        "compile_s": round(compile_s, 2),
        "first_forward_s": round(times[0], 2),
        "forward_s": round(statistics.median(times[1:]) if len(times) > 1 else times[0], 2),
        "forward_runs_s": [round(t, 2) for t in times],
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
        "outputs_finite": finite,
        "jax": jax.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "machine": platform.processor() or platform.machine(),
        "load_avg_1m": os.getloadavg()[0],
    }
    width = max(len(k) for k in result)
    for k, v in result.items():
        print(f"{k:<{width}}  {v}")
    out_path = pathlib.Path(args.out)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(__import__("httm_jax.safety").safety.dumps_strict(result, indent=2))
    print(f"wrote {out_path}")


if __name__ == "__main__":
    main()
