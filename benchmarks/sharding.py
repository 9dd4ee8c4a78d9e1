"""Frame-sharded VGGT: bytes moved per global-attention layer (the main figure) and wall time vs one device.

1. Communication volume (analytic, `httm_jax.parallel.comm.communication_bytes`) of ONE global layer of VGGT-1B
   (C 1024, 16 heads, bf16) at 518x392 for dense / fastvggt / httm, over frames and device counts. HTTM's
   temporal block is the paper's 30 made shard-aligned (`aligned_temporal_block`).
2. Validation: one global layer at VGGT-1B head sizes is compiled on `--cpu-devices` fake CPU devices and
   the collectives of its HLO are counted (dense and httm must equal the analytic numbers; fastvggt is
   left to XLA's automatic partitioning of the global op, whose bytes are reported as measured).
3. Wall time, one device vs the mesh: one global layer and the whole tiny model (random weights). On CPU
   the fake devices share the same cores, so this measures overhead, not speed-up: volume is the figure.

CPU:        python3 benchmarks/sharding.py                       (about 1-2 minutes on 2 cores)
Multi-GPU:  python3 benchmarks/sharding.py --model 1b --frames 1000 --height 392 --width 518 --skip-validation
            (uses every visible GPU; S must be a multiple of the GPU count; it times sharded_apply against
            one device (reported as failed when one device runs out of memory) and reports each device's
            peak memory; this path has not been run: no multi-GPU machine was available)
Writes benchmarks/results/sharding.json (or --out).
"""

from __future__ import annotations

import argparse
import os
import sys


def parse() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cpu-devices", type=int, default=4, help="fake CPU devices (ignored on GPU)")
    ap.add_argument("--volume-frames", type=int, nargs="+", default=[100, 300, 500, 1000])
    ap.add_argument("--volume-devices", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--model", choices=("tiny", "1b"), default="tiny", help="model of the wall-time runs")
    ap.add_argument("--frames", type=int, default=8, help="frames of the wall-time runs")
    ap.add_argument("--height", type=int, default=112)
    ap.add_argument("--width", type=int, default=154)
    ap.add_argument("--layer-frames", type=int, default=8, help="frames of the compiled validation layer")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-validation", action="store_true")
    ap.add_argument("--skip-wall", action="store_true")
    ap.add_argument("--out", default=None)
    return ap.parse_args()


ARGS = parse() if __name__ == "__main__" else None
if ARGS is not None and "--xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    # must happen before jax starts; only CPU reads it
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_force_host_platform_device_count={ARGS.cpu_devices}")

from _common import machine, print_table, setup_jax, time_fn, write_result  # noqa: E402

def gpu_note() -> str:
    """What a multi-GPU user runs, with the interconnect time the volume table implies (arithmetic)."""
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.parallel.comm import communication_bytes
    from httm_jax.parallel.sharding import aligned_temporal_block

    s, d, link = 1000, 8, 450e9  # frames, GPUs, NVLink bytes/s per direction (H100 SXM)
    dense = communication_bytes(VGGTConfig(dtype="bfloat16"), s, 28, 37, "dense", d)["per_device_bytes"]
    httm = communication_bytes(VGGTConfig(dtype="bfloat16", merge=HTTMConfig(
        temporal_block=aligned_temporal_block(30, s, d))), s, 28, 37, "httm", d)["per_device_bytes"]
    return (
        "Multi-GPU: on a machine with N GPUs run `python3 benchmarks/sharding.py --model 1b --frames 1000 "
        "--height 392 --width 518 --skip-validation` (S a multiple of N). In your own code: "
        "`mesh = httm_jax.parallel.sharding.frame_mesh(); out = httm_jax.parallel.sharding.sharded_apply(model, params, images, "
        "mesh)` with model = VGGT(VGGTConfig(dtype='bfloat16', enable_track=False, merge=HTTMConfig("
        "temporal_block=httm_jax.parallel.sharding.aligned_temporal_block(30, S, N)))). Every device then holds S/N "
        "frames of activations and each global layer all-gathers only the merged keys/values. Arithmetic "
        f"from the volume table (not a measurement; no multi-GPU machine was available): {s} frames on {d} "
        f"GPUs, each GPU receives {dense / 1e9:.2f} GB per dense global layer and {httm / 1e9:.2f} GB per "
        f"HTTM layer, i.e. ~{dense / link * 1e3:.1f} ms vs ~{httm / link * 1e3:.1f} ms at {link / 1e9:.0f} GB/s "
        f"NVLink ({24 * dense / link:.2f} s vs {24 * httm / link:.2f} s over 24 layers, against the paper's "
        "~100 s HTTM forward pass on one A100): communication is not the bottleneck over NVLink; over PCIe "
        "(~25 GB/s) it is 18x more.")


def volume_table(args) -> list[dict]:
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
    from httm_jax.parallel.comm import communication_bytes
    from httm_jax.parallel.sharding import aligned_temporal_block

    h, w = 392 // 14, 518 // 14
    rows = []
    for d in args.volume_devices:
        for s in args.volume_frames:
            if s % d:
                continue
            base = VGGTConfig(dtype="bfloat16")
            dense = communication_bytes(base, s, h, w, "dense", d)
            n_t = aligned_temporal_block(30, s, d)
            cases = (("dense", base), ("fastvggt", VGGTConfig(dtype="bfloat16", merge=FastVGGTConfig())),
                     ("httm", VGGTConfig(dtype="bfloat16", merge=HTTMConfig(temporal_block=n_t))))
            for method, cfg in cases:
                r = communication_bytes(cfg, s, h, w, method, d)
                row = {"frames": s, "devices": d, "method": method, "tokens": r["tokens"],
                       "tokens_moved": r["tokens_moved"],
                       "MB_per_device": r["per_device_bytes"] / 1e6,
                       "vs_dense": r["per_device_bytes"] / dense["per_device_bytes"],
                       "GB_per_device_24_layers": 24 * r["per_device_bytes"] / 1e9,
                       "n_t": n_t if method == "httm" else "",
                       "collectives": [(a, b, c) for a, b, c in r["collectives"]]}
                if method == "fastvggt":
                    row["lower_bound_MB"] = r["lower_bound_per_device_bytes"] / 1e6
                rows.append(row)
    return rows


def _layer_inputs(frames, h, w, heads, e, dtype, batch=1, seed=0):
    import jax
    import jax.numpy as jnp

    p = 5 + h * w
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    q, k, v = (jax.random.normal(kk, (batch, heads, frames * p, e), jnp.float32).astype(dtype) for kk in keys[:3])
    x = jax.random.normal(keys[3], (batch, frames * p, heads * e), jnp.float32).astype(dtype)
    return q, k, v, x


def _layer_fn(merge, frames, hw, axis="frames"):
    import jax

    from httm_jax.ops.sharded import frame_sharded_attention

    return jax.jit(lambda q, k, v, x: frame_sharded_attention(q, k, v, x, merge=merge, num_frames=frames,
                                                              patch_hw=hw, axis=axis))


def _single_fn(merge, frames, hw):
    import jax

    from httm_jax.ops.merge import merge_attention

    return jax.jit(lambda q, k, v, x: merge_attention(q, k, v, x, merge=merge, num_frames=frames, patch_hw=hw))


def _place(mesh, q, k, v, x):
    import jax
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P

    spec = NamedSharding(mesh, P(None, None, "frames"))
    return [jax.device_put(t, spec) for t in (q, k, v)] + [jax.device_put(x, NamedSharding(mesh, P(None, "frames")))]


def validation(args) -> list[dict]:
    """Compile one VGGT-1B-sized global layer on the mesh and count its collectives."""
    import jax
    import jax.numpy as jnp

    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.ops.config import FastVGGTConfig, HTTMConfig
    from httm_jax.parallel.comm import communication_bytes, hlo_collectives, received_bytes
    from httm_jax.parallel.sharding import aligned_temporal_block, frame_mesh

    d = jax.device_count()
    s = args.layer_frames
    h, w = 392 // 14, 518 // 14
    mesh = frame_mesh(d)
    n_t = aligned_temporal_block(30, s, d)
    rows = []
    # XLA:CPU computes (and gathers) bf16 in f32, so CPU validates f32 against f32; GPU validates bf16
    dtype = jnp.bfloat16 if jax.default_backend() == "gpu" else jnp.float32
    for method, merge in (("dense", None), ("httm", HTTMConfig(temporal_block=n_t)), ("fastvggt", FastVGGTConfig())):
        cfg = VGGTConfig(dtype="bfloat16" if dtype == jnp.bfloat16 else "float32", merge=merge)
        args_ = _layer_inputs(s, h, w, 16, 64, dtype)
        with jax.set_mesh(mesh):
            hlo = _layer_fn(merge, s, (h, w)).lower(*_place(mesh, *args_)).compile().as_text()
        cols = hlo_collectives(hlo)
        ana = communication_bytes(cfg, s, h, w, method, d)
        rows.append({"method": method, "frames": s, "devices": d, "dtype": jnp.dtype(dtype).name,
                     "hlo_all_gather_MB": sum(c["bytes"] for c in cols if c["kind"] == "all-gather") / 1e6,
                     "hlo_all_reduce_MB": sum(c["bytes"] for c in cols if c["kind"] == "all-reduce") / 1e6,
                     "hlo_received_MB": received_bytes(cols, d) / 1e6,
                     "analytic_received_MB": ana["per_device_bytes"] / 1e6,
                     "hlo_ops": [(c["kind"], c["shape"]) for c in cols],
                     "note": "XLA auto-partition of the global op" if method == "fastvggt" else "shard_map"})
    return rows


def wall_times(args) -> list[dict]:
    import dataclasses

    import jax
    import jax.numpy as jnp

    from httm_jax.models.vggt import VGGT, VGGTConfig
    from httm_jax.weights.config import read_config
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.parallel.sharding import aligned_temporal_block, frame_mesh, shard_frames, sharded_apply

    d = jax.device_count()
    mesh = frame_mesh(d)
    s = args.frames
    rows = []
    n_t = aligned_temporal_block(30, s, d)

    # one global layer (VGGT-1B head sizes), fp32 on CPU / bf16 on GPU
    gpu = jax.default_backend() == "gpu"
    dtype = jnp.bfloat16 if gpu else jnp.float32
    h, w = args.height // 14, args.width // 14
    for method, merge in (("dense", None), ("httm", HTTMConfig(temporal_block=n_t))):
        inputs = _layer_inputs(s, h, w, 16, 64, dtype)
        single = _single_fn(merge, s, (h, w))
        t1 = time_fn(lambda: single(*inputs), repeats=args.repeats)
        placed = _place(mesh, *inputs)
        fn = _layer_fn(merge, s, (h, w))
        with jax.set_mesh(mesh):
            t2 = time_fn(lambda: fn(*placed), repeats=args.repeats)
        rows.append({"what": f"global layer {method}", "frames": s, "devices": d,
                     "single_s": t1["median_s"], "sharded_s": t2["median_s"],
                     "sharded/single": t2["median_s"] / t1["median_s"]})

    # whole model (random weights: speed does not depend on them)
    dt = "bfloat16" if gpu else "float32"
    if args.model == "tiny":  # the test fixture's architecture (random weights here)
        from _common import ROOT

        base = read_config(ROOT / "tests" / "fixtures" / "tiny" / "config.json",
                                              enable_track=False, dtype=dt)
    else:
        base = VGGTConfig(enable_track=False, dtype=dt)
    images = jax.random.uniform(jax.random.PRNGKey(1), (1, s, args.height, args.width, 3), jnp.float32)
    for method, merge in (("dense", None), ("httm", HTTMConfig(temporal_block=n_t))):
        cfg = dataclasses.replace(base, merge=merge)
        model = VGGT(cfg)
        params = jax.jit(model.init)(jax.random.PRNGKey(0), images[:, :2])
        row = {"what": f"{args.model} model {method}", "frames": s, "devices": d}
        try:  # n_t is shard-aligned, so the single-device model with the same config is the same model
            apply = jax.jit(model.apply)
            row["single_s"] = time_fn(lambda: apply(params, images), repeats=args.repeats)["median_s"]
        except Exception as err:  # e.g. out of memory on one GPU: the point of sharding
            row["single_s"] = f"failed: {type(err).__name__}"
        t = time_fn(lambda: sharded_apply(model, params, images, mesh), repeats=args.repeats)
        row["sharded_s"] = t["median_s"]
        if isinstance(row["single_s"], float):
            row["sharded/single"] = row["sharded_s"] / row["single_s"]
        if gpu:
            row["peak_GB_per_device"] = [round(dv.memory_stats().get("peak_bytes_in_use", 0) / 1e9, 2)
                                         for dv in jax.devices()]
        rows.append(row)
    return rows


def main(args) -> None:
    setup_jax(precision="default")
    import jax

    info = machine()
    print(f"{info['backend']} x{info['num_devices']} ({info['device']}), jax {info['jax']}")
    note = gpu_note()
    out = {"machine": info, "gpu_note": note, "args": vars(args)}

    vol = volume_table(args)
    print_table(vol, ["frames", "devices", "method", "tokens", "tokens_moved", "MB_per_device", "vs_dense",
                      "GB_per_device_24_layers", "n_t"],
                title="Bytes each device receives per global-attention layer (VGGT-1B, bf16, 518x392; analytic)")
    fv = [r for r in vol if r["method"] == "fastvggt"]
    if fv:
        print("fastvggt lower bound (dst features + scores + every merged row's k, v once), MB per device: "
              + ", ".join(f"S={r['frames']}/D={r['devices']}: {r['lower_bound_MB']:.0f}" for r in fv))
    out["volume"] = vol

    if not args.skip_validation:
        if jax.device_count() < 2:
            print("\nvalidation skipped: one device (set --cpu-devices on CPU)")
        else:
            val = validation(args)
            print_table(val, ["method", "frames", "devices", "dtype", "hlo_all_gather_MB", "hlo_all_reduce_MB",
                              "hlo_received_MB", "analytic_received_MB", "note"],
                        title="Compiled HLO of one global layer vs the analytic model (received = ring estimate)")
            out["validation"] = val

    if not args.skip_wall:
        wall = wall_times(args)
        print_table(wall, ["what", "frames", "devices", "single_s", "sharded_s", "sharded/single"],
                    title="Wall time, one device vs the mesh" +
                          (" (fake CPU devices share the same cores: overhead, not speed-up)"
                           if jax.default_backend() == "cpu" else ""))
        out["wall"] = wall
    print("\n" + note)
    write_result(out, args.out, "sharding.json")


if __name__ == "__main__":
    main(ARGS)
