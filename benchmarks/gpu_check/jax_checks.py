"""The correctness items of the jax phase, each a function of (phase, item) that writes one entry of
"correctness": the Pallas kernels against the XLA path, httm_attention on the GPU against the CPU, and the
tiny golden model against the PyTorch golden outputs."""

from __future__ import annotations

import json

from benchmarks.gpu_check.plan import FIXTURES
from benchmarks.gpu_check.report import log
from benchmarks.gpu_check.weights import head_filter


def _record(ph, key: str, label: str, res: dict, rows=()):
    """res -> correctness[key] and the log; with `rows` (keys of res), res["ok"] is whether each row is ok."""
    if rows:
        res["ok"] = bool(all(res[r]["ok"] for r in rows))
    ph.rep.put("correctness", key, res)
    log(f"{label}: {json.dumps(res)}")


def kernels(ph, item):
    """Pallas kernels (native on a GPU, interpreter elsewhere) against the XLA path, bf16 and fp32."""
    jax = ph.jax
    import jax.numpy as jnp

    from httm_jax.kernels import aggregation as kagg
    from httm_jax.ops import aggregate as xagg

    g, n, k, e = ph.scale.kernels
    res = {"shape": {"G": g, "N": n, "K": k, "E": e}, "interpret": kagg.default_interpret()}
    dtypes = ("bfloat16", "float32")
    for dt in dtypes:
        kx, ka, kv, ko = jax.random.split(jax.random.PRNGKey(1), 4)
        x = jax.random.normal(kx, (g, n, e), jnp.float32).astype(dt)
        a = jax.random.randint(ka, (g, n), 0, k, jnp.int32)
        valid = jax.random.uniform(kv, (g, n)) > 0.05
        outl = jax.random.uniform(ko, (g, n)) > 0.9

        def both(impl, x, a, valid, outl):
            means, counts = impl.cluster_means(x, a, valid, k)
            dev = impl.deviations(x, a, valid, means, counts)
            m2, c2 = impl.centroids_without_outliers(x, a, valid, outl, k)
            return means, counts, dev, m2, c2

        got = jax.jit(lambda *xs: both(kagg, *xs))(x, a, valid, outl)
        want = jax.jit(lambda *xs: both(xagg, *xs))(x, a, valid, outl)
        names = ("means", "counts", "deviations", "means_without_outliers", "counts_without_outliers")
        diffs = {nm: float(jnp.max(jnp.abs(jnp.asarray(gg, jnp.float32) - jnp.asarray(ww, jnp.float32))))
                 for nm, gg, ww in zip(names, got, want)}
        tol = 1e-2 if dt == "bfloat16" else 1e-5
        row_ok = all(d <= (0 if "counts" in nm else tol) for nm, d in diffs.items())
        res[dt] = {"max_abs_diff": diffs, "tolerance": tol, "ok": row_ok}
    _record(ph, "kernels", "kernels", res, dtypes)


def httm_attention(ph, item):
    """httm_attention on the default device (GPU path) against the same call on the CPU (CPU path)."""
    jax = ph.jax
    import jax.numpy as jnp
    import numpy as np

    from httm_jax.ops import HTTMConfig, httm_attention

    h, s, p, e = ph.scale.attention
    cpu = jax.devices("cpu")[0]
    cfg = HTTMConfig(spatial_block=ph.scale.httm_block[0], temporal_block=min(ph.scale.httm_block[1], s))
    res = {"shape": {"H": h, "S": s, "P": p, "E": e}, "gpu_device": str(jax.devices()[0]),
           "same_device": jax.devices()[0].platform == "cpu"}
    dtypes = ("float32",) if ph.smoke else ("float32", "bfloat16")
    for dt in dtypes:
        keys = jax.random.split(jax.random.PRNGKey(2), 4)
        base = np.asarray(jax.random.normal(keys[0], (3, 1, h, 1, p, e)))
        noise = np.asarray(jax.random.normal(keys[1], (3, 1, h, s, p, e)))
        qkv = (base + 0.5 * noise).reshape(3, 1, h, s * p, e).astype(np.float32)
        qkv = [jnp.asarray(x).astype(dt) for x in qkv]
        fn = jax.jit(lambda q, k, v: httm_attention(q, k, v, num_frames=s, config=cfg))
        with jax.default_matmul_precision("highest"):
            got = np.asarray(jax.block_until_ready(fn(*qkv)), np.float32)
            with jax.default_device(cpu):
                ref = np.asarray(fn(*[jax.device_put(x, cpu) for x in qkv]), np.float32)
        err = np.abs(got - ref)
        rel_rms = float(np.sqrt(np.mean(err ** 2) / np.mean(ref ** 2)))
        tol = 2e-2 if dt == "bfloat16" else 1e-4
        row = {"max_abs_diff": float(err.max()), "rel_rms_diff": rel_rms,
               "frac_tokens_diff_gt_1e-2": float(np.mean(err.max(-1) > 1e-2)), "tolerance_rel_rms": tol,
               "finite": bool(np.isfinite(got).all()), "ok": bool(rel_rms <= tol and np.isfinite(got).all())}
        res[dt] = row
    _record(ph, "httm_attention", "httm_attention", res, dtypes)


def golden(ph, item):
    """The tiny golden model in fp32, highest matmul precision, against the PyTorch golden outputs."""
    jax = ph.jax
    import numpy as np

    from httm_jax.models.vggt import VGGT
    from httm_jax.weights.config import read_config
    from httm_jax.weights.keys import from_torch_state_dict
    from httm_jax.weights.safetensors_io import iter_tensors, read_header

    track = full = ph.scale.golden_track  # smoke: camera head only (compile time)
    cfg = read_config(FIXTURES / "tiny" / "config.json", enable_track=track,
                                         enable_depth=full, enable_point=full)
    header = read_header(FIXTURES / "tiny" / "weights.safetensors")
    names = [n for n in header.tensors if head_filter(cfg)(n)]
    params = from_torch_state_dict(dict(iter_tensors(header, names)), cfg)
    case = np.load(FIXTURES / "tiny" / "case_crop.npz")
    images = np.moveaxis(case["images"], 2, -1)
    with jax.default_matmul_precision("highest"):
        if track:
            out = jax.jit(VGGT(cfg).apply)(params, images, case["query_points"])
        else:
            out = jax.jit(VGGT(cfg).apply)(params, images)
    tol = {"pose_enc": 1e-5}
    if full:
        tol.update({"depth": 1e-4, "depth_conf": 1e-4, "world_points": 1e-4, "world_points_conf": 1e-4})
    if track:
        tol.update({"track": 1e-4, "vis": 1e-4, "conf": 1e-4})
    rel = {k: float(np.abs(np.asarray(out[k]) - case[k]).max() / np.abs(case[k]).max()) for k in tol}
    res = {"relative_error": rel, "tolerance": tol, "tracks": track,
           "ok": all(rel[k] < tol[k] for k in tol)}
    _record(ph, "golden_tiny_fp32", "golden", res)
