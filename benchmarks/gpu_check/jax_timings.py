"""The timed items of the jax phase, each a function of (phase, item): whole-model latency rows, dense at the
large slot estimated from one timed layer, the split of one global layer, the tile sweep of the cluster-sums
kernel, and the kept layers offloaded to host memory against on the device."""

from __future__ import annotations

import dataclasses
import json

from benchmarks.gpu_check.plan import PAPER_A100_S
from benchmarks.gpu_check.report import log


def _random_images(ph, frames: int):
    """[1, S, H, W, 3] uniform images of the run's resolution, seeded by the frame count."""
    jax = ph.jax
    return jax.random.uniform(jax.random.PRNGKey(frames), (1, frames, ph.scale.height, ph.scale.width, 3))


def latency(ph, item):
    """One row of the latency table: the whole model (camera + depth + point heads), bf16."""
    import jax.numpy as jnp

    from httm_jax.models.vggt import VGGT
    from httm_jax.ops.config import merge_config

    _, method, slot = item.split(":")
    frames = ph.scale.frames[slot]
    params = ph.params()
    cfg = dataclasses.replace(ph.base, merge=merge_config(method))
    out, rec = ph.timed(VGGT(cfg).apply, params, _random_images(ph, frames))
    finite = all(bool(jnp.all(jnp.isfinite(v))) for k, v in out.items()
                 if k != "images" and hasattr(v, "dtype"))
    rec["output_devices"] = ph.devices_of(out)
    ph.rep.put("placement", f"outputs:{method}@{frames}", {"devices": rec["output_devices"]})
    del out
    p = 1 + cfg.num_register_tokens + (ph.scale.height // 14) * (ph.scale.width // 14)
    rec.update({"method": method, "slot": slot, "frames": frames, "tokens": frames * p,
                "height": ph.scale.height, "width": ph.scale.width, "dtype": cfg.dtype,
                "outputs_finite": finite, "device_memory_after": ph.device_memory(),
                "paper_a100_s": None if ph.smoke else PAPER_A100_S[slot].get(method)})
    ph.rep.put("latency", f"{method}@{frames}", rec)
    if slot == "large":
        ph.rep.put("correctness", f"bf16_finite_{method}_{frames}f",
                   {"ok": finite, "note": "outputs of the timed latency row"})
    log(f"latency {method}@{frames}: {rec['run_s']:.3f} s (compile {rec['compile_s']:.1f} s), finite={finite}")


def offload(ph, item):
    """VGGTConfig(offload_kept_layers=True) against the same httm model without it, bf16: XLA's memory
    figures of both programs (device and host temporaries), one run each, outputs compared."""
    import numpy as np

    from httm_jax.models.vggt import VGGT
    from httm_jax.ops.config import HTTMConfig

    frames = ph.scale.frames[item.split(":")[1]]
    params = ph.params()
    images = _random_images(ph, frames)
    outs, recs = {}, {}
    for off in (False, True):
        cfg = dataclasses.replace(ph.base, merge=HTTMConfig(), offload_kept_layers=off)
        out, rec = ph.timed(VGGT(cfg).apply, params, images)
        outs[off] = {k: np.asarray(v, np.float32) for k, v in out.items() if k in ("depth", "world_points",
                                                                                   "pose_enc")}
        del out
        rec["device_memory_after"] = ph.device_memory()
        recs["offloaded" if off else "on_device"] = rec
    diff = {k: float(np.abs(outs[True][k] - outs[False][k]).max() / max(np.abs(outs[False][k]).max(), 1e-6))
            for k in outs[False]}
    finite = all(bool(np.isfinite(v).all()) for o in outs.values() for v in o.values())
    ph.rep.put("offload", f"httm@{frames}", {"frames": frames, "dtype": ph.base.dtype, **recs,
                                             "rel_diff": diff, "outputs_finite": finite})
    t = {k: r["compiled_memory"].get("temp_size_in_bytes", 0) / 1e9 for k, r in recs.items()}
    log(f"offload httm@{frames}: device temporaries {t['on_device']:.2f} -> {t['offloaded']:.2f} GB, "
        f"run {recs['on_device']['run_s']:.2f} -> {recs['offloaded']['run_s']:.2f} s, rel diff {diff}")


def global_layer(ph, method: str, frames: int):
    """A jitted single global-attention call (merge_attention) at the model's length, and its inputs."""
    jax = ph.jax
    import jax.numpy as jnp

    from httm_jax.ops.config import merge_config
    from httm_jax.ops.merge import merge_attention

    cfg = ph.base or ph.base_config()
    hp, wp = ph.scale.height // 14, ph.scale.width // 14
    p = 1 + cfg.num_register_tokens + hp * wp
    heads, e = cfg.num_heads, cfg.embed_dim // cfg.num_heads
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    shape = (1, heads, frames * p, e)
    q, k, v = (jax.random.normal(kk, shape, jnp.bfloat16) for kk in keys[:3])
    x = jax.random.normal(keys[3], (1, frames * p, cfg.embed_dim), jnp.bfloat16)
    m = merge_config(method)
    fn = lambda q, k, v, x: merge_attention(q, k, v, x, merge=m, num_frames=frames, patch_hw=(hp, wp))  # noqa: E731
    return fn, (q, k, v, x)


def dense_estimate(ph, item):
    """Dense at the large slot, estimated: httm model - depth x httm layer + depth x one timed dense layer."""
    frames = ph.scale.frames["large"]
    ph.rep.reload()
    row = ph.rep.data.get("latency", {}).get(f"httm@{frames}")
    if not row or "run_s" not in row:
        return "needs the latency:httm:large row, which did not run"
    depth = (ph.base or ph.base_config()).depth
    fn, args = global_layer(ph, "httm", frames)
    _, t_httm = ph.timed(fn, *args)
    del args
    fn, args = global_layer(ph, "dense", frames)
    _, t_dense = ph.timed(fn, *args)
    del args
    rest = row["run_s"] - depth * t_httm["run_s"]
    est = rest + depth * t_dense["run_s"]
    rec = {"method": "dense", "slot": "large", "frames": frames, "run_s": est, "estimated": True,
           "rest_of_model_s": rest, "reliable": rest > 0,
           "note": (f"estimated: httm model ({row['run_s']:.3g} s) minus {depth} x its global attention "
                    f"({t_httm['run_s']:.3g} s) plus {depth} x one timed dense global attention "
                    f"({t_dense['run_s']:.3g} s)"),
           "httm_layer": t_httm, "dense_layer": t_dense,
           "paper_a100_s": None if ph.smoke else PAPER_A100_S["large"]["dense"]}
    ph.rep.put("latency", f"dense@{frames}", rec)
    log(f"dense@{frames} estimated {est:.2f} s")


def split(ph, item):
    """One global layer at the large slot: matching / aggregation (XLA, Pallas) / attention + unmerge."""
    jax = ph.jax
    import jax.numpy as jnp

    from httm_jax.ops import HTTMConfig, httm

    frames = ph.scale.frames["large"]
    h, p, e = ph.scale.layer
    nsb, ntb = ph.scale.httm_block
    cfg = {a: HTTMConfig(spatial_block=nsb, temporal_block=ntb, aggregation=a) for a in ("xla", "pallas")}

    @jax.jit
    def build(key):  # tokens = per-(head, position) base + frame-scaled noise: meaningful clusters
        kb, kn, ks = jax.random.split(key, 3)
        base = jax.random.normal(kb, (3, 1, h, 1, p, e), jnp.float32)
        scale = 0.2 + 0.6 * jax.random.uniform(ks, (1, 1, 1, frames, 1, 1))
        noise = jax.random.normal(kn, (3, 1, h, frames, p, e), jnp.float32)
        return (base + scale * noise).reshape(3, 1, h, frames * p, e).astype(jnp.bfloat16)

    qkv = build(jax.random.PRNGKey(3))
    q, k, v = qkv[0], qkv[1], qkv[2]
    del qkv
    res = {"shape": {"B": 1, "H": h, "S": frames, "P": p, "E": e, "n_s": nsb, "n_t": ntb}}
    m, res["matching"] = ph.timed(lambda q, k: httm.httm_match(q, k, num_frames=frames, config=cfg["xla"]), q, k)
    ph.rep.put("split", "matching", res["matching"])
    merged = {}
    for a in ("xla", "pallas"):
        merged[a], res[f"aggregation_{a}"] = ph.timed(
            lambda q, k, v, m, c=cfg[a]: httm.httm_aggregate(q, k, v, m, num_frames=frames, config=c), q, k, v, m)
        ph.rep.put("split", f"aggregation_{a}", res[f"aggregation_{a}"])
    outs = {}
    attend = lambda mg: httm.httm_attend(mg, num_frames=frames, config=cfg["xla"])  # noqa: E731
    outs["xla"], res["attention"] = ph.timed(attend, merged["xla"])
    outs["pallas"] = jax.block_until_ready(jax.jit(attend)(merged["pallas"]))
    err = jnp.abs(outs["xla"].astype(jnp.float32) - outs["pallas"].astype(jnp.float32))
    ref = outs["xla"].astype(jnp.float32)
    agree = {"max_abs_diff": float(jnp.max(err)),
             "rel_rms_diff": float(jnp.sqrt(jnp.mean(err ** 2) / jnp.mean(ref ** 2)))}
    t = {key: res[key]["run_s"] for key in ("matching", "aggregation_xla", "aggregation_pallas", "attention")}
    with ph.rep.edit() as data:
        data.setdefault("split", {}).update({
            "shape": res["shape"], "attention": res["attention"], "pallas_vs_xla_output": agree,
            "times_s": t, "paper_a100_s": PAPER_A100_S["layer_split"],
            "ratio_matching_aggregation_to_attention": (t["matching"] + t["aggregation_pallas"]) / t["attention"],
            "ratio_with_xla_aggregation": (t["matching"] + t["aggregation_xla"]) / t["attention"],
            "target": "(matching + aggregation[pallas]) / attention <= 0.05"})
    log(f"split: {json.dumps(t)}")


def sweep(ph, item):
    """Tile sweep of the cluster-sums kernel on the largest class of the large-slot layer (GPU only)."""
    if ph.jax.default_backend() != "gpu":
        return "no GPU: tile timings in Pallas' interpreter mean nothing"
    jax = ph.jax
    import jax.numpy as jnp

    from httm_jax.kernels import aggregation as kagg

    h, p, e = ph.scale.layer
    g, n, k = h * 306, 3840, 512
    x = jax.random.normal(jax.random.PRNGKey(4), (g, n, e), jnp.bfloat16)
    a = jax.random.randint(jax.random.PRNGKey(5), (g, n), 0, k, jnp.int32)
    valid = jnp.ones((g, n), bool)
    rows = []
    for bk, bn, nw, ns in [(64, 64, 4, 3), (64, 128, 4, 3), (128, 64, 8, 3), (64, 64, 8, 3), (32, 64, 4, 3)]:
        if ph.left() < 10:
            break
        tiles = {"block_k": bk, "block_n": bn, "num_warps": nw, "num_stages": ns}
        try:
            _, rec = ph.timed(lambda x, a, vv: kagg.cluster_means(
                x, a, vv, k, block_k=bk, block_n=bn, num_warps=nw, num_stages=ns), x, a, valid)
            rows.append({**tiles, "run_s": rec["run_s"]})
        except Exception as err:
            rows.append({**tiles, "error": str(err)[:300]})
        ph.rep.put("sweep", "cluster_means", {"shape": {"G": g, "N": n, "K": k, "E": e}, "rows": rows})
