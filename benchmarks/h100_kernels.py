"""Every Pallas kernel compiled for an H100 (sm_90a) on this machine: grid, warps, shared memory, registers.

The kernels at their production tiles and the paper's 1000-frame shapes (aggregation: 16 heads x 306 merging
blocks of 3840 tokens, 512 query / 1280 key clusters; the packed flash attention over the plan's query tiles),
and one HTTM global attention of VGGT-1B at 8 frames (every kernel it launches), in bf16 and fp32, compiled by
`httm_jax.aot.lowering.compile_for_h100` (XLA's GPU pipeline and ptxas; no GPU). Prints a table per case
and writes results/h100_kernels.json; a launch over the card's limits is listed under "over_limits".

    python -m benchmarks.h100_kernels
"""

from __future__ import annotations

import argparse
import time

from benchmarks import _common as C


def cases():
    """{name: (fn, avals)} of the compiled cases."""
    import jax
    import jax.numpy as jnp

    from httm_jax.kernels import aggregation as agg
    from httm_jax.kernels import packed_attention as pk
    from httm_jax.ops import HTTMConfig
    from httm_jax.ops import httm as ht

    g, n, e, heads = 16 * 306, 3840, 64, 16
    plan = ht.httm_plan(1000, 1041, heads, HTTMConfig())
    tiles = ht.num_tiles(heads, plan.num_special + plan.num_q_clusters, plan.budget, pk.BLOCK_Q)
    lk = plan.num_special + plan.num_k_clusters
    out = {}
    for name, dt in (("bf16", jnp.bfloat16), ("fp32", jnp.float32)):
        x = (jax.ShapeDtypeStruct((g, n, e), dt), jax.ShapeDtypeStruct((g, n), jnp.int32),
             jax.ShapeDtypeStruct((g, n), jnp.bool_))

        def pass1(x, a, v):
            means, counts = agg.cluster_means(x, a, v, 512)
            return means, counts, agg.deviations(x, a, v, means, counts)

        out[f"aggregation pass 1 {name}"] = (pass1, x)
        out[f"aggregation pass 2 {name}"] = (lambda x, a, v, o: agg.centroids_without_outliers(x, a, v, o, 1280),
                                             x + (jax.ShapeDtypeStruct((g, n), jnp.bool_),))
        kv = jax.ShapeDtypeStruct((1, heads, lk, e), dt)
        out[f"packed attention {name}"] = (
            lambda *a: pk.packed_attention(*a),
            (jax.ShapeDtypeStruct((1, tiles * pk.BLOCK_Q, e), dt), jax.ShapeDtypeStruct((1, tiles), jnp.int32),
             jax.ShapeDtypeStruct((1,), jnp.int32), kv, kv))
        qkv = jax.ShapeDtypeStruct((1, heads, 8 * 1041, e), dt)
        out[f"httm attention 1B 8 frames {name}"] = (
            lambda q, k, v: ht.httm_attention(q, k, v, num_frames=8, config=HTTMConfig()), (qkv, qkv, qkv))
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(C.RESULTS / "h100_kernels.json"))
    args = ap.parse_args(argv)
    C.setup_jax(cache=False)
    from httm_jax.aot import lowering

    missing = lowering.deviceless_compile_missing()
    if missing:
        raise SystemExit(f"no H100 compile here: {missing}")
    import os

    result = {"machine": f"{os.cpu_count()}-core CPU machine, no GPU (compile only)",
              "device": "compile-only NVIDIA H100 80GB HBM3 (sm_90a), deviceless XLA GPU compile",
              "limits": vars(lowering.h100_limits()), "cases": {}}
    for name, (fn, avals) in cases().items():
        t = time.perf_counter()
        program = lowering.compile_for_h100(fn, *avals, kernels=True)
        pallas = [k for k in program.kernels if k.name.startswith(("httm_", "_kernel"))]
        print(f"\n{name} (compile {time.perf_counter() - t:.1f} s)\n{lowering.kernel_table(pallas)}")
        result["cases"][name] = {"compile_s": time.perf_counter() - t, "over_limits": program.over_limits(),
                                 "kernels": [dict(vars(k), num_warps=k.num_warps) for k in pallas],
                                 "all_launches": len(program.kernels)}
    C.write_json(result, args.out, "h100_kernels.json")
    return result


if __name__ == "__main__":
    main()
