"""The timed items of the jax phase, each a function of (phase, item): whole-model latency rows, dense at the
large slot estimated from one timed layer, the split of one global layer, the tile sweep of the cluster-sums
kernel, the kept layers offloaded to host memory (in one program, and staged: one program per step) against
on the device, and the staged offload at more frames than the device alone holds."""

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


COMPARED = ("depth", "world_points", "pose_enc")   # the outputs the offload rows compare


def _compared(out) -> dict:
    """The compared outputs of a forward pass as fp32 numpy arrays (those the model gave)."""
    import numpy as np

    return {k: np.asarray(out[k], np.float32) for k in COMPARED if k in out}


def _rel_diff(got: dict, ref: dict) -> dict:
    """Per output: max |got - ref| / max |ref|."""
    import numpy as np

    return {k: float(np.abs(got[k] - ref[k]).max() / max(float(np.abs(ref[k]).max()), 1e-6)) for k in ref}


def _finite(outs: dict) -> bool:
    import numpy as np

    return all(bool(np.isfinite(v).all()) for v in outs.values())


def offload(ph, item):
    """VGGTConfig(offload_kept_layers=True) against the same httm model without it, bf16: XLA's memory
    figures of both programs (device and host temporaries), one run each, outputs compared. The on-device
    row's outputs stay with the phase for the staged row (`staged`)."""
    from httm_jax.models.vggt import VGGT
    from httm_jax.ops.config import HTTMConfig

    frames = ph.scale.frames[item.split(":")[1]]
    params, base = ph.head_params()
    images = _random_images(ph, frames)
    outs, recs = {}, {}
    for off in (False, True):
        cfg = dataclasses.replace(base, merge=HTTMConfig(), offload_kept_layers=off)
        out, rec = ph.timed(VGGT(cfg).apply, params, images)
        outs[off] = _compared(out)
        del out
        rec["device_memory_after"] = ph.device_memory()
        recs["offloaded" if off else "on_device"] = rec
    ph.offload_reference[frames] = outs[False]
    diff = _rel_diff(outs[True], outs[False])
    finite = _finite(outs[True]) and _finite(outs[False])
    with ph.rep.edit() as data:   # the staged row (item staged) may already be in this entry
        data.setdefault("offload", {}).setdefault(f"httm@{frames}", {}).update(
            {"frames": frames, "dtype": base.dtype, **recs, "rel_diff": diff, "outputs_finite": finite})
    t = {k: r["compiled_memory"].get("temp_size_in_bytes", 0) / 1e9 for k, r in recs.items()}
    log(f"offload httm@{frames}: device temporaries {t['on_device']:.2f} -> {t['offloaded']:.2f} GB, "
        f"run {recs['on_device']['run_s']:.2f} -> {recs['offloaded']['run_s']:.2f} s, rel diff {diff}")


def _staged_config(ph, base, slot: str, **overrides):
    """The httm model with offload_kept_layers=True (compile_forward then runs the staged offload, when the
    frames are more than one DPT chunk) and the scale's DPT chunk of that slot."""
    from httm_jax.ops.config import HTTMConfig

    cfg = dataclasses.replace(base, merge=HTTMConfig(), offload_kept_layers=True, **overrides)
    if slot in ph.scale.dpt_chunk:
        cfg = dataclasses.replace(cfg, dpt_frames_chunk=ph.scale.dpt_chunk[slot])
    return cfg


def _memory_kinds(shardings) -> list[str]:
    import jax

    return sorted({str(getattr(sh, "memory_kind", None)) for sh in jax.tree_util.tree_leaves(shardings)})


def _nbytes(tree) -> int:
    import jax
    import numpy as np

    return int(sum(x.size * np.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree)))


def staged_programs(ph, forward, params) -> dict:
    """What the compiled steps of a compile_forward result say about the staged offload: `program` (the class),
    `offloaded_steps` (it runs run.offload.OffloadedSteps), and then per program its name, kind, XLA's memory
    figures, `resident` (arguments + outputs + temp - alias on the device, plus the weights it does not take,
    as benchmarks/memory_plan.py counts them) and the memory kind of the kept layer it returns (a segment) or
    takes (a DPT head); `resident_peak` / `resident_peak_program` (the largest), `kept_layers_memory_kinds`
    (those of every returned layer) and `kept_layers_on_host` (all a host kind)."""
    steps = getattr(forward, "_offloaded", None)
    rec = {"program": type(forward).__name__, "offloaded_steps": steps is not None}
    if steps is None:
        return rec
    rows, kept, weights = [], set(), _nbytes(params)
    for pr, compiled in zip(steps.programs, steps.compiled):
        mem = ph.compiled_memory(compiled)
        row = {"program": pr.name, "kind": pr.kind, "compiled_memory": mem}
        if mem:
            row["resident"] = (mem.get("argument_size_in_bytes", 0) + mem.get("output_size_in_bytes", 0)
                               + mem.get("temp_size_in_bytes", 0) - mem.get("alias_size_in_bytes", 0)
                               + weights - _nbytes(pr.args[0]))
        try:
            if pr.keeps:
                row["layer_memory_kind"] = _memory_kinds(compiled.output_shardings["layer"])
                kept.update(row["layer_memory_kind"])
            if pr.kind == "head":
                row["layers_memory_kind"] = _memory_kinds(compiled.input_shardings[0][1])
        except Exception as err:  # an executable that does not list its shardings
            row["memory_kind_error"] = f"{type(err).__name__}: {err}"[:300]
        rows.append(row)
    worst = max(rows, key=lambda r: r.get("resident", -1))
    if "resident" in worst:
        rec.update({"resident_peak": worst["resident"], "resident_peak_program": worst["program"]})
    rec.update({"host_memory_kind": steps.host.memory_kind, "programs": rows,
                "kept_layers_memory_kinds": sorted(kept),
                "kept_layers_on_host": bool(kept) and all("host" in k for k in kept)})
    return rec


def _step_times(marks: list) -> dict:
    """Seconds per step of one staged run from on_step's (stage, time since start) marks; the DPT chunks of a
    head summed under the head's name ("depth head 3/300" -> "depth head")."""
    out, before = {}, 0.0
    for stage, t in marks:
        name = stage.rsplit(" ", 1)[0] if stage.split(" ")[-1].count("/") == 1 else stage
        out[name] = out.get(name, 0.0) + (t - before)
        before = t
    return out


def staged(ph, item):
    """The staged host offload (httm, kept layers in host memory between programs) through
    `run.compile_forward`, as a user runs it, against the on-device row of offload:small (timed here when that
    item did not run in this phase): compile and run times, the device memory after, outputs compared, where
    the kept layers were. The images come from the host, as compile_forward takes them."""
    import time

    import numpy as np

    from httm_jax.models.vggt import VGGT
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.run.forward import compile_forward

    slot = item.split(":")[1]
    frames = ph.scale.frames[slot]
    params, base = ph.head_params()
    images = _random_images(ph, frames)
    extra = {}
    ref = ph.offload_reference.get(frames)
    if ref is None:
        out, extra["on_device"] = ph.timed(VGGT(dataclasses.replace(base, merge=HTTMConfig())).apply, params, images)
        ref = ph.offload_reference[frames] = _compared(out)
        del out
    images = np.asarray(images)
    cfg = _staged_config(ph, base, slot)
    t = time.perf_counter()
    forward = compile_forward(cfg, params, images)
    rec = {"compile_s": time.perf_counter() - t, "frames": frames, "dpt_frames_chunk": cfg.dpt_frames_chunk,
           "kept_layers_dtype": cfg.kept_layers_dtype, **staged_programs(ph, forward, params)}
    runs = []
    while not runs or (len(runs) < 2 and (runs[0] < ph.scale.repeat_below_s or ph.smoke)):
        marks, t = [], time.perf_counter()
        out = forward(params, images, on_step=lambda stage, done, total: marks.append((stage, time.perf_counter() - t)))
        runs.append(time.perf_counter() - t)
        got = _compared(out)
        del out
    rec.update({"runs_s": runs, "run_s": min(runs), "step_s": _step_times(marks),
                "device_memory_after": ph.device_memory(), "rel_diff": _rel_diff(got, ref),
                "outputs_finite": _finite(got) and _finite(ref),
                "reference": "on_device row of this entry" if not extra else "on_device row timed here", **extra})
    with ph.rep.edit() as data:
        data.setdefault("offload", {}).setdefault(f"httm@{frames}", {})["staged"] = rec
    log(f"staged offload httm@{frames} ({rec['program']}, kept layers on host: {rec.get('kept_layers_on_host')}): "
        f"compile {rec['compile_s']:.1f} s, run {rec['run_s']:.2f} s, rel diff {rec['rel_diff']}")


def _host_images(shape, seed: int):
    """Uniform float32 images made in host memory (numpy), as a user's frames arrive: a sequence the device
    could not hold with the model never goes to it whole."""
    import numpy as np

    return np.random.default_rng(seed).random(shape, dtype=np.float32)


def _out_of_memory(err) -> bool:
    text = str(err)
    return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower() or isinstance(err, MemoryError)


def capacity(ph, item):
    """The staged offload at more frames than the device alone holds (httm, bf16 weights and kept layers,
    mlp_chunk_tokens 32768: the row of results/memory_plan_h100_staged_offload.json), one run through
    `run.compile_forward`: `ok` and the run time, step times and device memory; or, out of memory, `ok: false`,
    `failed_at` (compile / run) and XLA's error text. Any other error is recorded and raised."""
    import time

    import jax.numpy as jnp
    import numpy as np

    from httm_jax.run.forward import compile_forward

    slot = item.split(":")[1]
    frames = ph.scale.frames[slot]
    # bf16 weights as a user loads them (the phase's fp32 params are not loaded: the device is the programs')
    params, base = ph.load_with_heads(dtype="bfloat16")
    cfg = _staged_config(ph, base, slot, kept_layers_dtype="bfloat16", mlp_chunk_tokens=32768)
    p_tok = 1 + cfg.num_register_tokens + (ph.scale.height // cfg.patch_size) * (ph.scale.width // cfg.patch_size)
    shape = (1, frames, ph.scale.height, ph.scale.width, 3)
    t = time.perf_counter()
    images = _host_images(shape, frames)
    dtypes = sorted({str(x.dtype) for x in ph.jax.tree_util.tree_leaves(params)})
    rec = {"frames": frames, "method": "httm", "dtype": cfg.dtype, "params_dtype": "/".join(dtypes),
           "kept_layers_dtype": cfg.kept_layers_dtype, "mlp_chunk_tokens": cfg.mlp_chunk_tokens,
           "dpt_frames_chunk": min(cfg.dpt_frames_chunk, frames), "tokens": frames * p_tok,
           "host_kept_layers": (len(set(cfg.output_layers())) * frames * p_tok * 2 * cfg.embed_dim
                                * jnp.dtype(cfg.kept_layers_dtype).itemsize),
           "images_bytes": images.nbytes, "images_s": time.perf_counter() - t,
           "device_memory_before": ph.device_memory()}
    key = f"httm@{frames}"
    stage = "compile"
    try:
        t = time.perf_counter()
        forward = compile_forward(cfg, params, images)
        rec["compile_s"] = time.perf_counter() - t
        rec.update(staged_programs(ph, forward, params))
        ph.rep.put("capacity", key, rec)   # the compile's figures stay if the run is killed at the deadline
        stage = "run"
        marks, t = [], time.perf_counter()
        out = forward(params, images, on_step=lambda st, done, total: marks.append((st, time.perf_counter() - t)))
        rec["run_s"] = time.perf_counter() - t
        rec["step_s"] = _step_times(marks)
        rec["outputs_finite"] = all(bool(np.isfinite(np.asarray(v)).all()) for v in out.values())
        rec["output_shapes"] = {k: list(v.shape) for k, v in out.items()}
        del out
        rec.update({"ok": True, "device_memory_after": ph.device_memory()})
    except Exception as err:
        rec.update({"ok": False, "failed_at": stage, "out_of_memory": _out_of_memory(err),
                    "error": f"{type(err).__name__}: {err}"[:3000], "device_memory_after": ph.device_memory()})
        ph.rep.put("capacity", key, rec)
        log(f"capacity {key}: {stage} failed: {rec['error'][:300]}")
        if not rec["out_of_memory"]:
            raise
        return None
    ph.rep.put("capacity", key, rec)
    peak = rec["device_memory_after"].get("peak_bytes_in_use", 0) / 1e9
    log(f"capacity {key}: ok, compile {rec['compile_s']:.1f} s, run {rec['run_s']:.1f} s, peak {peak:.1f} GB, "
        f"finite={rec['outputs_finite']}")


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
