"""Benchmark one global-attention call: dense (query-chunked) vs FastVGGT vs HTTM (paper defaults).

    PYTHONPATH=. python3 benchmarks/attention.py [--sizes 4k,8k,16k,33k] [--repeats 3] [--out PATH]

Frames of P = 1041 tokens (5 special + a 28 x 37 patch grid, VGGT at 518 x 392), H = 16 heads of E = 64;
4k / 8k / 16k / 33k = 4 / 8 / 16 / 32 frames (an integer size is read as a frame count). Every function is
jitted and warmed up; a time is the median of `--repeats` calls. The merging methods also get the split
matching / aggregation / attention, each stage jitted on its own with the previous stage's outputs:
  httm:     match = reorder + head-wise block matching of q and k; aggregate = cluster means, deviations,
            global outlier quantile, centroids without outliers, query/key sets; attend = attention + unmerge.
  fastvggt: match = global cosine matching on x [B, L, 1024]; aggregate = shared cluster means of q, k, v;
            attend = attention + unmerge.
FastVGGT is the repository's merge (contiguous cell dst layout, protected rows with dst duplicates, bf16
similarity); HTTM has no per-head outlier cap (packed query buffer, only the used tiles attend).
Sizes from --dense-estimate-from frames on (default 64) time dense attention on 1/16 of the query rows
against all keys and scale by 16 (marked "estimated"). Every method's call also gets its FLOP count
(matching + aggregation + attention, `flops`) and its achieved GFLOP/s, next to a plain f32 matmul timed in
the same run: the two products of one 128-row attention tile against 32k keys (Q K^T and P V, the shapes
the CPU path runs), [4096 x 64] @ [64 x 32768] (memory-bound) and [2048]^3 (compute-bound).
Rows used per layer (/ L): httm query rows (mean over heads) and key rows; fastvggt rows.
Writes JSON to benchmarks/results/attention.json (or --out) and prints a table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from httm_jax.ops import FastVGGTConfig, HTTMConfig, dense_attention  # noqa: E402
from httm_jax.ops import fastvggt as fv  # noqa: E402
from httm_jax.ops import httm as ht  # noqa: E402

PATCH_HW = (28, 37)
NUM_SPECIAL = 5
P = NUM_SPECIAL + PATCH_HW[0] * PATCH_HW[1]  # 1041
NAMED = {"4k": 4, "8k": 8, "16k": 16, "33k": 32}


def parse_sizes(text: str) -> list[tuple[str, int]]:
    out = []
    for item in text.split(","):
        item = item.strip().lower()
        if not item:
            continue
        if item in NAMED:
            out.append((item, NAMED[item]))
        elif item.isdigit():
            out.append((f"{int(item)}f", int(item)))
        else:
            raise SystemExit(f"--sizes: {item!r} is neither one of {', '.join(NAMED)} nor a frame count")
    return out


def make_inputs(frames: int, heads: int, dim: int, channels: int, dtype, seed: int = 0):
    """q, k, v [1, H, L, E] and x [1, L, C] with a per-patch signal shared by all frames plus noise, so
    that tokens of the same patch in different frames are similar (like a video)."""
    rng = np.random.default_rng(seed)
    l_ = frames * P

    def field(last):
        base = rng.standard_normal((1, P, last), dtype=np.float32)
        noise = rng.standard_normal((frames, P, last), dtype=np.float32)
        return (base + 0.5 * noise).reshape(l_, last)

    qkv = [field(heads * dim).reshape(l_, heads, dim).transpose(1, 0, 2)[None] for _ in range(3)]
    x = field(channels)[None]
    return [jnp.asarray(a, dtype) for a in qkv] + [jnp.asarray(x, dtype)]


def timeit(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # compile + warm
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def httm_flops(frames: int, heads: int, dim: int, cfg: HTTMConfig, q_rows_total: int) -> dict:
    """FLOPs of one HTTM call (batch 1): block matching of q and k (n x d x E x 2 per block and head),
    aggregation (segment sums of q twice, k, v; deviations: about 7 L H E), attention (4 E per query-key
    pair of every head's used rows)."""
    plan = ht.httm_plan(frames, P, heads, cfg)
    match = sum(2 * c.num_blocks * c.size * (plan.q_dst[i].max_clusters + plan.k_dst[i].max_clusters) * dim
                for i, c in enumerate(plan.classes)) * heads
    aggregate = 7 * frames * P * heads * dim
    attend = 4 * q_rows_total * (plan.num_special + plan.num_k_clusters) * dim
    return {"match": match, "aggregate": aggregate, "attend": attend, "total": match + aggregate + attend}


def fastvggt_flops(frames: int, heads: int, dim: int, channels: int, cfg: FastVGGTConfig) -> dict:
    """FLOPs of one FastVGGT call: global matching (candidates x dst x C x 2), cluster means (3 L H E),
    attention on the merged rows (4 E M^2 per head)."""
    plan = fv.fastvggt_plan(frames, PATCH_HW, cfg)
    match = 2 * plan.cand_idx.size * plan.dst_idx.size * channels
    aggregate = 3 * frames * P * heads * dim
    attend = 4 * heads * plan.num_rows ** 2 * dim
    return {"match": match, "aggregate": aggregate, "attend": attend, "total": match + aggregate + attend}


def matmul_rates(repeats: int) -> dict:
    """GFLOP/s of plain f32 matmuls timed in this run (the machine's reference rates): the two products of one
    attention tile as the CPU path runs it (128 query rows against 32k keys: logits Q K^T, then P V), their
    combined rate (`attention_tile`: equal FLOPs, so the harmonic mean), a whole-sequence logits product
    [4096 x 64] @ [64 x 32768] (memory-bound: a 512 MiB result) and the compute-bound [2048]^3."""
    out = {}
    rng = np.random.default_rng(0)
    shapes = {"128x64x32768": (128, 64, 32768), "128x32768x64": (128, 32768, 64),
              "4096x64x32768": (4096, 64, 32768), "2048^3": (2048, 2048, 2048)}
    for name, (m, kk, n) in shapes.items():
        a = jnp.asarray(rng.standard_normal((m, kk)), jnp.float32)
        b = jnp.asarray(rng.standard_normal((kk, n)), jnp.float32)
        f = jax.jit(jnp.dot)
        inner = max(1, int(2e9 // (2 * m * kk * n)))  # small products: time a batch of calls
        t = timeit(lambda a, b: [f(a, b) for _ in range(inner)][-1], (a, b), max(5, repeats)) / inner
        out[name] = {"seconds": t, "gflops": 2 * m * kk * n / t / 1e9}
    qk, pv = out["128x64x32768"]["gflops"], out["128x32768x64"]["gflops"]
    out["attention_tile"] = {"gflops": 2 / (1 / qk + 1 / pv)}
    return out


def bench_size(frames: int, args, cfg_h: HTTMConfig, cfg_f: FastVGGTConfig) -> dict:
    dtype = jnp.dtype(args.dtype)
    q, k, v, x = make_inputs(frames, args.heads, args.dim, args.heads * args.dim, dtype)
    res = {"frames": frames, "L": frames * P}
    methods = args.methods.split(",")
    repeats = args.repeats if frames < args.dense_estimate_from else 1
    if "dense" in methods:
        f = jax.jit(dense_attention)
        if frames < args.dense_estimate_from:
            res["dense"] = {"total": timeit(f, (q, k, v), repeats)}
        else:  # 1/16 of the query rows against every key, scaled by 16
            part = q[:, :, : q.shape[2] // 16]
            res["dense"] = {"total": 16 * timeit(f, (part, k, v), repeats), "estimated": True}
        res["dense"]["flops"] = 4 * args.heads * (frames * P) ** 2 * args.dim
    if "fastvggt" in methods:
        kw = dict(num_frames=frames, patch_hw=PATCH_HW, config=cfg_f)
        full = jax.jit(lambda q, k, v, x: fv.fastvggt_attention(q, k, v, x, **kw))
        r = {"total": timeit(full, (q, k, v, x), repeats)}
        if not args.no_split and frames < args.dense_estimate_from:
            f1 = jax.jit(lambda x: fv.fastvggt_match(x, **kw))
            f2 = jax.jit(lambda q, k, v, m: fv.fastvggt_aggregate(q, k, v, m, **kw))
            f3 = jax.jit(fv.fastvggt_attend)
            m = f1(x)
            qm, km, vm = f2(q, k, v, m)
            r["match"] = timeit(f1, (x,), args.repeats)
            r["aggregate"] = timeit(f2, (q, k, v, m), args.repeats)
            r["attend"] = timeit(f3, (qm, km, vm, m), args.repeats)
        r["kept"] = int(fv.fastvggt_plan(frames, PATCH_HW, cfg_f).num_rows)
        r["rows_per_L"] = r["kept"] / (frames * P)
        r["flops"] = fastvggt_flops(frames, args.heads, args.dim, args.heads * args.dim, cfg_f)
        res["fastvggt"] = r
    if "httm" in methods:
        kw = dict(num_frames=frames, config=cfg_h)
        full = jax.jit(lambda q, k, v: ht.httm_attention(q, k, v, **kw))
        r = {"total": timeit(full, (q, k, v), repeats)}
        stats = jax.jit(lambda q, k, v: ht.httm_attention(q, k, v, return_stats=True, **kw)[1])(q, k, v)
        if not args.no_split and frames < args.dense_estimate_from:
            f1 = jax.jit(lambda q, k: ht.httm_match(q, k, **kw))
            f2 = jax.jit(lambda q, k, v, m: ht.httm_aggregate(q, k, v, m, **kw))
            f3 = jax.jit(lambda mg: ht.httm_attend(mg, **kw))
            m = f1(q, k)
            mg = f2(q, k, v, m)
            r["match"] = timeit(f1, (q, k), args.repeats)
            r["aggregate"] = timeit(f2, (q, k, v, m), args.repeats)
            r["attend"] = timeit(f3, (mg,), args.repeats)
        plan = ht.httm_plan(frames, P, args.heads, cfg_h)
        q_rows = np.asarray(stats["q_rows"]) * frames * P                   # [1, H] used query rows
        r["q_rows"] = float(q_rows.mean())
        r["q_rows_per_head_min_max"] = [int(q_rows.min()), int(q_rows.max())]
        r["k_rows"] = int(plan.num_special + plan.num_k_clusters)
        r["q_rows_per_L"] = r["q_rows"] / (frames * P)
        r["k_rows_per_L"] = r["k_rows"] / (frames * P)
        r["anchor_clusters"] = int(plan.num_q_clusters - ht.httm_plan(
            frames, P, args.heads, dataclasses.replace(cfg_h, first_frame_anchor=False)).num_q_clusters)
        r["padded_query_rows"] = int(np.asarray(stats["padded_rows"]).sum())
        r["flops"] = httm_flops(frames, args.heads, args.dim, cfg_h, int(q_rows.sum()))
        res["httm"] = r
    for name in ("dense", "fastvggt", "httm"):
        if name in res:
            fl = res[name]["flops"]
            res[name]["gflops_per_s"] = (fl if isinstance(fl, int) else fl["total"]) / res[name]["total"] / 1e9
    return res


def fmt(t):
    return "-" if t is None else f"{t:8.3f}"


def print_table(rows):
    print()
    print(f"{'L':>6} {'frames':>6} | {'dense':>8} | {'fastvggt':>8} {'match':>8} {'aggr':>8} {'attn':>8} |"
          f" {'httm':>8} {'match':>8} {'aggr':>8} {'attn':>8} | {'d/httm':>6} {'f/httm':>6} {'m+a%':>5}")
    for r in rows:
        d = r.get("dense", {}).get("total")
        f = r.get("fastvggt", {})
        h = r.get("httm", {})
        ratio = lambda a, b: f"{a / b:6.2f}" if a and b else "     -"  # noqa: E731
        share = (f"{100 * (h['match'] + h['aggregate']) / h['total']:5.1f}" if "match" in h else "    -")
        print(f"{r['L']:>6} {r['frames']:>6} | {fmt(d)} | {fmt(f.get('total'))} {fmt(f.get('match'))} "
              f"{fmt(f.get('aggregate'))} {fmt(f.get('attend'))} | {fmt(h.get('total'))} {fmt(h.get('match'))} "
              f"{fmt(h.get('aggregate'))} {fmt(h.get('attend'))} | {ratio(d, h.get('total'))} "
              f"{ratio(f.get('total'), h.get('total'))} {share}")
    print("times in seconds (median); m+a% = httm (match + aggregate) / httm total")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="4k,8k,16k,33k,100", help="comma list of 4k,8k,16k,33k or frame counts")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--methods", default="dense,fastvggt,httm")
    ap.add_argument("--heads", type=int, default=16)
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--no-split", action="store_true", help="skip the per-stage timings")
    ap.add_argument("--dense-estimate-from", type=int, default=64,
                    help="from this many frames: dense estimated from 1/16 of the query rows, one repeat, no split")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parent / "results" / "attention.json"))
    args = ap.parse_args(argv)
    cfg_h, cfg_f = HTTMConfig(), FastVGGTConfig()  # paper defaults (aggregation "auto": XLA off GPU)
    rows = []
    load_before = os.getloadavg()
    rates = matmul_rates(args.repeats)
    print("plain f32 matmul GFLOP/s:", {k: round(v["gflops"], 1) for k, v in rates.items()}, flush=True)
    for name, frames in parse_sizes(args.sizes):
        print(f"[{name}] {frames} frames, L={frames * P} ...", flush=True)
        r = bench_size(frames, args, cfg_h, cfg_f)
        r["name"] = name
        rows.append(r)
        print(json.dumps(r), flush=True)
    print_table(rows)
    for r in rows:
        print(f"{r['name']}: GFLOP/s " + ", ".join(f"{m} {r[m]['gflops_per_s']:.1f}" for m in ("dense", "fastvggt", "httm")
                                              if m in r)
              + f" (plain matmuls: attention tile {rates['attention_tile']['gflops']:.1f}, [4096x64]@[64x32768] "
              f"{rates['4096x64x32768']['gflops']:.1f}, 2048^3 {rates['2048^3']['gflops']:.1f})")
    meta = {
        "matmul": rates, "load_average_1_5_15_min": {"start": load_before, "end": os.getloadavg()},
        "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()], "jax": jax.__version__,
        "cpu_count": os.cpu_count(), "machine": platform.machine(), "heads": args.heads, "dim": args.dim,
        "dtype": args.dtype, "repeats": args.repeats, "tokens_per_frame": P, "httm_config": repr(cfg_h),
        "fastvggt_config": repr(cfg_f),
    }
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(__import__("httm_jax.safety").safety.dumps_strict({"meta": meta, "results": rows}, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
