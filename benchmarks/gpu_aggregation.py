"""HTTM aggregation on GPU: the Pallas (Triton) kernels against the XLA path, and the global-attention split.

At the paper's 1000-frame shape (B=1, H=16, S=1000 frames of P=1041 tokens: L=1,041,000, E=64, bf16,
n_s=128, n_t=30 -> n_b=3840) it measures, each stage jitted on its own (median of --repeats runs after a
compile run):
  1. matching (httm_match: reorder + head-wise block matching of q and k);
  2. aggregation, XLA vs Pallas: the whole httm_aggregate stage and its parts (query pass 1 = cluster means
     + deviations, the global threshold exact / h-ops histogram / radix histogram, query pass 2 = centroids
     without outliers, key and value means);
  3. attention + unmerge (httm_attend on the merged sets);
  4. agreement of the Pallas path with the XLA path on this GPU (means, counts, deviations, the outlier
     sets, the attention output);
  5. a small tile sweep of the cluster-sums kernel (block_k, block_n, num_warps, num_stages).
Prints a table and writes <out>/gpu_aggregation.json (rewritten after every section, so a run cut short
keeps what it measured). A section that fails is recorded with its error and the run goes on.

GPU (one H100, < 6 min):   python benchmarks/gpu_aggregation.py --out results/
CPU smoke run (interpret):  python benchmarks/gpu_aggregation.py --out /tmp/agg --scale 0.004 \\
                                --heads 2 --patches 60 --spatial-block 32 --temporal-block 2 --repeats 1
--scale multiplies the frame count (1000); the other dims have their own flags. Off GPU the kernels run
in Pallas' interpreter, so CPU timings say nothing about the GPU.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import statistics
import sys
import time
import traceback

_ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from httm_jax.kernels import aggregation as kagg  # noqa: E402
from httm_jax.kernels import quantile as kq  # noqa: E402
from httm_jax.ops import HTTMConfig  # noqa: E402
from httm_jax.ops import aggregate as xagg  # noqa: E402
from httm_jax.ops import httm  # noqa: E402

# Paper, A100, one global layer at 1000 frames (HTTM_SPEC.md).
PAPER_S = {"matching": 0.12, "aggregation": 0.41, "attention": 2.95}
SWEEP = [  # (block_k, block_n, num_warps, num_stages); the first is the default
    (64, 64, 4, 3), (64, 128, 4, 3), (128, 64, 8, 3), (64, 64, 8, 3), (128, 128, 8, 2), (32, 64, 4, 3),
    (64, 32, 4, 4),
]


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="folder for gpu_aggregation.json")
    p.add_argument("--scale", type=float, default=1.0, help="frames = round(1000 * scale), at least 2")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--heads", type=int, default=16)
    p.add_argument("--patches", type=int, default=1036, help="patch tokens per frame (+5 special)")
    p.add_argument("--head-dim", type=int, default=64)
    p.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16")
    p.add_argument("--spatial-block", type=int, default=128)
    p.add_argument("--temporal-block", type=int, default=30)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-sweep", action="store_true", help="skip the tile sweep")
    p.add_argument("--sweep-in-interpret", action="store_true",
                   help="run the tile sweep off GPU too (checks the code path; the timings mean nothing)")
    p.add_argument("--time-budget", type=float, default=320.0,
                   help="seconds after which optional sections (sweep) are skipped")
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


class Bench:
    def __init__(self, args):
        self.args = args
        self.t0 = time.perf_counter()
        self.out = pathlib.Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        dev = jax.devices()[0]
        self.report = {
            "device": f"{dev.platform}:{getattr(dev, 'device_kind', '?')}",
            "jax": jax.__version__, "python": platform.python_version(),
            "interpret": kagg.default_interpret(), "args": vars(args), "times_s": {}, "compile_s": {},
            "agreement": {}, "sweep": [], "errors": {}, "notes": [],
        }
        if self.report["interpret"]:
            self.report["notes"].append("no GPU: Pallas kernels ran in interpret mode; timings are not GPU "
                                        "timings")

    def elapsed(self):
        return time.perf_counter() - self.t0

    def save(self):
        self.report["elapsed_s"] = self.elapsed()
        (self.out / "gpu_aggregation.json").write_text(json.dumps(self.report, indent=2, default=_jsonable))

    def time(self, name, fn, *args):
        """Compile + first run, then the median of `repeats` runs. Returns the last output."""
        t = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        self.report["compile_s"][name] = time.perf_counter() - t
        runs = []
        for _ in range(max(1, self.args.repeats)):
            t = time.perf_counter()
            out = jax.block_until_ready(fn(*args))
            runs.append(time.perf_counter() - t)
        self.report["times_s"][name] = statistics.median(runs)
        print(f"  {name:<40s} {1e3 * self.report['times_s'][name]:10.2f} ms   "
              f"(first run {self.report['compile_s'][name]:.1f} s)", flush=True)
        return out

    def section(self, name, fn):
        print(f"[{self.elapsed():6.1f} s] {name}", flush=True)
        try:
            fn()
        except Exception as err:  # a failed section is recorded and the run goes on
            traceback.print_exc()
            self.report["errors"][name] = f"{type(err).__name__}: {err}"[:4000]
        self.save()


def _jsonable(x):
    if isinstance(x, (np.generic,)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def make_inputs(args):
    """q, k, v [B, H, L, E] with temporal structure: a token is a per-(head, position) base vector plus
    noise that grows with its frame, so clusters are meaningful and deviations spread."""
    frames = max(2, int(round(1000 * args.scale)))
    p = 5 + args.patches
    b, h, e = args.batch, args.heads, args.head_dim
    dtype = jnp.dtype(args.dtype)

    @jax.jit
    def build(key):
        kb, kn, ks = jax.random.split(key, 3)
        base = jax.random.normal(kb, (3, b, h, 1, p, e), jnp.float32)
        frame_scale = 0.2 + 0.6 * jax.random.uniform(ks, (1, 1, 1, frames, 1, 1))
        noise = jax.random.normal(kn, (3, b, h, frames, p, e), jnp.float32)
        x = (base + frame_scale * noise).reshape(3, b, h, frames * p, e)
        return x.astype(dtype)

    qkv = build(jax.random.PRNGKey(args.seed))
    return qkv[0], qkv[1], qkv[2], frames


def _flat(x):
    return x.reshape(-1, *x.shape[3:])


def aggregation_parts(impl, plan, q):
    """The parts of httm_aggregate for one implementation, each a jitted function of its inputs."""
    b, h = q.shape[:2]
    ri = plan.reorder

    def q_pass1(qb, qa):
        outs = []
        for c in range(len(plan.classes)):
            x, a = _flat(qb[c]), _flat(qa[c])
            valid = jnp.ones(a.shape, bool)
            means, counts = impl.cluster_means(x, a, valid, plan.q_dst[c].max_clusters)
            outs.append((means, counts, impl.deviations(x, a, valid, means, counts)))
        return outs

    def q_pass2(qb, qa, is_out):
        outs = []
        for c, cls in enumerate(plan.classes):
            x, a = _flat(qb[c]), _flat(qa[c])
            off, n = plan.slot_offset[c], cls.size
            o = is_out[..., off:off + cls.num_blocks * n].reshape(-1, n)
            outs.append(impl.centroids_without_outliers(x, a, jnp.ones(a.shape, bool), o,
                                                        plan.q_dst[c].max_clusters))
        return outs

    def kv_means(kb, ka, v):
        outs = []
        for c, cls in enumerate(plan.classes):
            xk, a = _flat(kb[c]), _flat(ka[c])
            xv = _flat(httm.ro.to_blocks(v, ri, cls))
            valid = jnp.ones(a.shape, bool)
            d = plan.k_dst[c].max_clusters
            outs.append((impl.cluster_means(xk, a, valid, d), impl.cluster_means(xv, a, valid, d)))
        return outs

    return jax.jit(q_pass1), jax.jit(q_pass2), jax.jit(kv_means)


def kernel_extras(plan, q, v):
    """Kernel entries that h-ops' httm_aggregate does not use (yet): k and v means in one kernel, and pass 2
    written straight into the packed query set [specials; centroids; outliers]."""
    b, h, _, e = q.shape
    ri, ns = plan.reorder, plan.num_special

    def kv_multi(kb, ka, v):
        outs = []
        for c, cls in enumerate(plan.classes):
            xk, a = _flat(kb[c]), _flat(ka[c])
            xv = _flat(httm.ro.to_blocks(v, ri, cls))
            outs.append(kagg.cluster_means_multi((xk, xv), a, jnp.ones(a.shape, bool),
                                                 plan.k_dst[c].max_clusters))
        return outs

    def q_packed(qb, qa, is_out, q_set):
        buf = q_set.reshape(b * h, -1, e)
        counts = []
        for c, cls in enumerate(plan.classes):
            x, a = _flat(qb[c]), _flat(qa[c])
            off, n = plan.slot_offset[c], cls.size
            o = is_out[..., off:off + cls.num_blocks * n].reshape(-1, n)
            cmp = plan.q_compact[c]
            rows = np.where(cmp >= 0, ns + cmp, -1).reshape(cls.num_blocks, plan.q_dst[c].max_clusters)
            buf, cnt = kagg.pass2_packed(x, a, jnp.ones(a.shape, bool), o, plan.q_dst[c].max_clusters,
                                         jnp.asarray(rows), buf)
            counts.append(cnt)
        return buf.reshape(q_set.shape), counts

    return jax.jit(kv_multi), jax.jit(q_packed)


def dev_from_pass1(p1, b, h):
    devs = [d.reshape(b, h, -1) for (_, _, d) in p1]
    return jnp.concatenate(devs, axis=-1) if len(devs) > 1 else devs[0]


def is_outlier(out, n_slots):
    del n_slots
    return out.mask


def run(args):
    bench = Bench(args)
    rep = bench.report
    q, k, v, frames = make_inputs(args)
    b, h, l_, e = q.shape
    cfg_x = HTTMConfig(spatial_block=args.spatial_block, temporal_block=args.temporal_block, aggregation="xla")
    cfg_p = HTTMConfig(spatial_block=args.spatial_block, temporal_block=args.temporal_block,
                       aggregation="pallas")
    plan = httm.httm_plan(frames, l_ // frames, h, cfg_x)
    rep["shape"] = {"B": b, "H": h, "S": frames, "L": l_, "E": e, "dtype": args.dtype,
                    "classes": [(c.num_blocks, c.size) for c in plan.classes],
                    "q_clusters": [d.max_clusters for d in plan.q_dst],
                    "k_clusters": [d.max_clusters for d in plan.k_dst],
                    "budget": plan.budget}
    print(f"shape {rep['shape']}  device {rep['device']}  interpret={rep['interpret']}", flush=True)
    state = {}

    def s_match():
        f = jax.jit(lambda q, k: httm.httm_match(q, k, num_frames=frames, config=cfg_x))
        state["m"] = bench.time("matching", f, q, k)

    def s_aggregate():
        m = state["m"]
        for name, cfg in (("xla", cfg_x), ("pallas", cfg_p)):
            f = jax.jit(lambda q, k, v, m, cfg=cfg: httm.httm_aggregate(q, k, v, m, num_frames=frames,
                                                                           config=cfg))
            state[f"merged_{name}"] = bench.time(f"aggregation[{name}]", f, q, k, v, m)

    def s_parts():
        m = state["m"]
        for name in ("xla", "pallas"):
            impl = xagg.aggregation_impl(name)
            p1, p2, kv = aggregation_parts(impl, plan, q)
            r1 = bench.time(f"q_pass1[{name}]", p1, m.q_blocks, m.q_assign)
            state[f"p1_{name}"] = r1
            dev = dev_from_pass1(r1, b, h)
            state[f"dev_{name}"] = dev
            sel = jax.jit(lambda d, quant: xagg.select_outliers(d, plan.budget, quant),
                          static_argnums=1)
            if name == "xla":
                out = bench.time("threshold[exact top_k]", sel, dev, "exact")
                bench.time("threshold[h-ops histogram]", sel, dev, "histogram")
                flat = jnp.where(dev > 0, dev, -jnp.inf).reshape(b, -1)
                radix = jax.jit(lambda f: kq.histogram_threshold_ge(f, plan.budget))
                tau = bench.time("threshold[radix 16+15 bits]", radix, flat)
                rep["agreement"]["radix_selected_minus_budget"] = np.asarray(
                    jnp.sum(flat >= tau[:, None], axis=-1) - plan.budget).tolist()
                state["out"] = out
            is_out = is_outlier(state["out"], dev.shape[-1])  # the same outliers for both paths
            state[f"p2_{name}"] = bench.time(f"q_pass2[{name}]", p2, m.q_blocks, m.q_assign, is_out)
            state[f"kv_{name}"] = bench.time(f"kv_means[{name}]", kv, m.k_blocks, m.k_assign, v)
            if name == "pallas":
                pk, pq = kernel_extras(plan, q, v)
                bench.time("kv_means[pallas, k+v in one kernel]", pk, m.k_blocks, m.k_assign, v)
                ref = state["merged_xla"].q_set
                ns, n_q = plan.num_special, plan.num_q_clusters
                blank = jax.block_until_ready(ref.at[:, :, ns:ns + n_q].set(jnp.nan))  # rows to be written
                packed, _ = bench.time("q_pass2[pallas, packed into q_set]", pq, m.q_blocks, m.q_assign,
                                       is_out, blank)
                err = jnp.abs(packed.astype(jnp.float32) - ref.astype(jnp.float32))
                rep["agreement"]["max_abs_diff_q_set_packed_vs_xla"] = float(jnp.max(err))  # NaN: a row missed

    def s_attend():
        f = jax.jit(lambda mg: httm.httm_attend(mg, num_frames=frames, config=cfg_x))
        state["o_xla"] = bench.time("attention", f, state["merged_xla"])
        state["o_pallas"] = jax.block_until_ready(f(state["merged_pallas"]))

    def s_agree():
        ag = rep["agreement"]
        diffs = {"q_means": 0.0, "q_dev": 0.0, "q2_means": 0.0, "k_means": 0.0, "v_means": 0.0}
        counts_equal = True
        for (mx, cx, dx), (mp, cp, dp) in zip(state["p1_xla"], state["p1_pallas"]):
            diffs["q_means"] = max(diffs["q_means"], float(jnp.max(jnp.abs(mx - mp))))
            diffs["q_dev"] = max(diffs["q_dev"], float(jnp.max(jnp.abs(dx - dp))))
            counts_equal &= bool(jnp.all(cx == cp))
        for (mx, cx), (mp, cp) in zip(state["p2_xla"], state["p2_pallas"]):
            diffs["q2_means"] = max(diffs["q2_means"], float(jnp.max(jnp.abs(mx - mp))))
            counts_equal &= bool(jnp.all(cx == cp))
        for ((kx, kcx), (vx, _)), ((kp, kcp), (vp, _)) in zip(state["kv_xla"], state["kv_pallas"]):
            diffs["k_means"] = max(diffs["k_means"], float(jnp.max(jnp.abs(kx - kp))))
            diffs["v_means"] = max(diffs["v_means"], float(jnp.max(jnp.abs(vx - vp))))
            counts_equal &= bool(jnp.all(kcx == kcp))
        ag.update({f"max_abs_diff_{k_}": v_ for k_, v_ in diffs.items()})
        ag["counts_equal"] = counts_equal
        ox = xagg.select_outliers(state["dev_xla"], plan.budget, "exact")
        op = xagg.select_outliers(state["dev_pallas"], plan.budget, "exact")
        sx, sp = is_outlier(ox, state["dev_xla"].shape[-1]), is_outlier(op, state["dev_xla"].shape[-1])
        ag["outlier_sets_differ"] = int(jnp.sum(sx != sp))
        ag["outliers"] = int(jnp.sum(sx))
        o_x = state["o_xla"].astype(jnp.float32)
        o_p = state["o_pallas"].astype(jnp.float32)
        err = jnp.abs(o_x - o_p)
        ag["attention_max_abs_diff"] = float(jnp.max(err))
        ag["attention_rel_rms_diff"] = float(jnp.sqrt(jnp.mean(err ** 2) / jnp.mean(o_x ** 2)))
        ag["attention_frac_tokens_diff_gt_1e-2"] = float(jnp.mean(jnp.max(err, axis=-1) > 1e-2))
        tol = 1e-2 if args.dtype == "bfloat16" else 1e-4
        packed_ok = ag.get("max_abs_diff_q_set_packed_vs_xla", 0.0) <= tol  # NaN (a row missed) fails
        ag["ok"] = bool(counts_equal and packed_ok and all(d_ <= tol for d_ in diffs.values()))
        print("  agreement", json.dumps(ag), flush=True)

    def s_sweep():
        if args.no_sweep or (rep["interpret"] and not args.sweep_in_interpret):
            rep["notes"].append("tile sweep skipped" + (" (interpret mode)" if rep["interpret"] else ""))
            return
        m = state["m"]
        c = int(np.argmax([cls.num_blocks * cls.size for cls in plan.classes]))  # the largest class
        xq, aq = _flat(m.q_blocks[c]), _flat(m.q_assign[c])
        xk, ak = _flat(m.k_blocks[c]), _flat(m.k_assign[c])
        valid = jnp.ones(aq.shape, bool)
        for bk, bn, nw, ns in SWEEP:
            if bench.elapsed() > args.time_budget:
                rep["notes"].append(f"sweep cut at {bench.elapsed():.0f} s (time budget)")
                break
            row = {"block_k": bk, "block_n": bn, "num_warps": nw, "num_stages": ns}
            try:
                for tag, x, a, d in (("q", xq, aq, plan.q_dst[c].max_clusters),
                                     ("k", xk, ak, plan.k_dst[c].max_clusters)):
                    f = jax.jit(lambda x, a, vv, d=d: kagg.cluster_means(
                        x, a, vv, d, block_k=bk, block_n=bn, num_warps=nw, num_stages=ns))
                    bench.time(f"sweep {tag} {bk}x{bn} w{nw} s{ns}", f, x, a, valid)
                    row[f"{tag}_ms"] = 1e3 * rep["times_s"][f"sweep {tag} {bk}x{bn} w{nw} s{ns}"]
            except Exception as err:
                row["error"] = f"{type(err).__name__}: {err}"[:500]
            rep["sweep"].append(row)
            bench.save()

    bench.section("matching", s_match)
    bench.section("aggregation (whole stage)", s_aggregate)
    bench.section("aggregation parts", s_parts)
    bench.section("attention", s_attend)
    bench.section("agreement", s_agree)
    bench.section("tile sweep", s_sweep)
    summarize(bench)
    bench.save()
    return rep


def summarize(bench):
    rep, t = bench.report, bench.report["times_s"]
    print("\n| stage | XLA (ms) | Pallas (ms) | paper A100 (ms) |")
    print("|---|---:|---:|---:|")

    def ms(key):
        return f"{1e3 * t[key]:.2f}" if key in t else "-"

    print(f"| matching | {ms('matching')} | (same) | {1e3 * PAPER_S['matching']:.0f} |")
    print(f"| aggregation (httm_aggregate) | {ms('aggregation[xla]')} | {ms('aggregation[pallas]')} | "
          f"{1e3 * PAPER_S['aggregation']:.0f} |")
    for part in ("q_pass1", "q_pass2", "kv_means"):
        print(f"| - {part} | {ms(part + '[xla]')} | {ms(part + '[pallas]')} | |")
    print(f"| - kv_means, k+v in one kernel | | {ms('kv_means[pallas, k+v in one kernel]')} | |")
    print(f"| - q_pass2, packed into q_set | | {ms('q_pass2[pallas, packed into q_set]')} | |")
    for th in ("exact top_k", "h-ops histogram", "radix 16+15 bits"):
        print(f"| - threshold ({th}) | {ms('threshold[' + th + ']')} | | |")
    print(f"| attention + unmerge | {ms('attention')} | (same) | {1e3 * PAPER_S['attention']:.0f} |")
    summary = {}
    if {"matching", "aggregation[pallas]", "attention"} <= t.keys():
        ratio = (t["matching"] + t["aggregation[pallas]"]) / t["attention"]
        summary["(matching + aggregation[pallas]) / attention"] = ratio
        summary["target <= 0.05 met"] = bool(ratio <= 0.05)
    if {"aggregation[xla]", "aggregation[pallas]"} <= t.keys():
        summary["aggregation speed-up pallas vs xla"] = t["aggregation[xla]"] / t["aggregation[pallas]"]
    timed = [r for r in rep["sweep"] if "q_ms" in r and "k_ms" in r]
    if timed:
        best = min(timed, key=lambda r: r["q_ms"] + r["k_ms"])
        summary["best tiles (q + k)"] = {k_: best[k_] for k_ in ("block_k", "block_n", "num_warps", "num_stages")}
    rep["summary"] = summary
    for k_, v_ in summary.items():
        print(f"{k_}: {v_:.4f}" if isinstance(v_, float) else f"{k_}: {v_}")
    if rep["sweep"]:
        print("\n| block_k | block_n | warps | stages | q (ms) | k (ms) |")
        print("|---:|---:|---:|---:|---:|---:|")
        for r in rep["sweep"]:
            print(f"| {r['block_k']} | {r['block_n']} | {r['num_warps']} | {r['num_stages']} | "
                  f"{r.get('q_ms', float('nan')):.2f} | {r.get('k_ms', float('nan')):.2f} |"
                  + (f" {r['error'][:80]}" if "error" in r else ""))
    if rep["errors"]:
        print("\nerrors:", json.dumps(rep["errors"], indent=1))
    print(f"\nwrote {bench.out / 'gpu_aggregation.json'}  ({bench.elapsed():.0f} s)")


def main(argv=None):
    args = parse_args(argv)
    rep = run(args)
    return 1 if rep["errors"] else 0


if __name__ == "__main__":
    sys.exit(main())
