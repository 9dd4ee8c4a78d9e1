"""The ring exchange of frame-sharded global attention (`frame_exchange="ring"`, httm_jax.ops.sharded).

Each device attends its queries to one key / value block at a time and passes the block on with
`lax.ppermute`; the blocks' partial softmaxes combine online. It must equal the all-gather exchange (and
the single device) up to fp32 summation order, and move the same bytes as collective-permutes.

The multi-device checks run in a subprocess with 4 fake CPU devices (this file run as a script,
`python tests/parallel/test_ring.py --worker OUT.json`, writing JSON for the tests to assert on;
tests/parallel/_workers.py), as in test_sharding.py. Tolerances (fp32, highest precision): one layer on
identical inputs <= 1e-5 absolute (the ring and the gather differ only in the order keys are summed:
observed <= 1e-6); the whole tiny model <= 1e-5 x max |output| per output. The block attention itself
(dense_partial / packed_partial combined in place) is tested in tests/ops/test_ops_attention_partial.py.
"""

from __future__ import annotations

import json
import pathlib

from _workers import ROOT, run_worker, serve, worker_jax

NUM_DEVICES = 4
ATOL_LAYER = 1e-5
RTOL_MODEL = 1e-5
HEIGHT, WIDTH = 56, 70  # a 4 x 5 patch grid: P = 25 tokens a frame


# ============================================================================================ worker side
def _worker(out_path: str) -> None:
    jax = worker_jax(NUM_DEVICES)
    import dataclasses

    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P
    from safetensors.numpy import load_file

    from httm_jax.parallel import sharding as sh
    from httm_jax.parallel import comm
    from httm_jax.models.vggt import VGGT
    from httm_jax.weights.config import read_config
    from httm_jax.ops.attention import dense_attention
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.weights.keys import from_torch_state_dict

    res: dict = {}
    mesh = sh.frame_mesh(NUM_DEVICES)
    rng = np.random.default_rng(0)
    gh, gw = HEIGHT // 14, WIDTH // 14
    p_tok = 5 + gh * gw

    def layer(name, frames, merge):
        q, k, v = (jnp.asarray(rng.normal(size=(1, 4, frames * p_tok, 16)), jnp.float32) for _ in range(3))
        x = jnp.zeros((1, frames * p_tok, 64), jnp.float32)
        outs, cols = {}, {}
        for exchange in ("all_gather", "ring"):
            fn = jax.jit(lambda q, k, v, x, ex=exchange: sh.frame_sharded_attention(
                q, k, v, x, merge=merge, num_frames=frames, patch_hw=(gh, gw), axis="frames", exchange=ex))
            with jax.set_mesh(mesh):
                args = [jax.device_put(t, NamedSharding(mesh, P(None, None, "frames"))) for t in (q, k, v)] + [x]
                outs[exchange] = fn(*args)
                cols[exchange] = comm.hlo_collectives(fn.lower(*args).compile().as_text())
        cfg = type("Cfg", (), dict(num_heads=4, embed_dim=64, num_register_tokens=4, compute_dtype=jnp.float32,
                                   merge=merge))()
        ana = comm.communication_bytes(cfg, frames, gh, gw, "dense" if merge is None else "httm", NUM_DEVICES,
                                       exchange="ring")
        ring = cols["ring"]
        res[name] = {
            "ring_vs_gather": float(jnp.max(jnp.abs(outs["ring"] - outs["all_gather"]))),
            "ring_vs_single": (float(jnp.max(jnp.abs(outs["ring"] - jax.jit(dense_attention)(q, k, v))))
                               if merge is None else None),
            "out_spec": str(outs["ring"].sharding.spec),
            "hlo_permute_bytes": sum(c["bytes"] for c in ring if c["kind"] == "collective-permute"),
            "hlo_all_gather_bytes": sum(c["bytes"] for c in ring if c["kind"] == "all-gather"),
            "hlo_kinds": sorted({c["kind"] for c in ring}),
            "analytic_permute_bytes": ana["permute_bytes"], "analytic_all_gather_bytes": ana["all_gather_bytes"],
            "ring_steps": ana["ring_steps"],
            "gather_all_gather_bytes": sum(c["bytes"] for c in cols["all_gather"] if c["kind"] == "all-gather"),
        }

    layer("layer_dense", 8, None)
    # anchoring on device 0: ragged merged key sets, the padding masked by a bias that travels with the block
    layer("layer_httm_anchored", 16, HTTMConfig(spatial_block=8, temporal_block=2))
    # proportional attention (log cluster sizes as the bias), exact quantile, one group per shard
    layer("layer_httm_proportional", 8, HTTMConfig(spatial_block=7, temporal_block=30, proportional_attention=True))

    fx = ROOT / "tests" / "fixtures" / "tiny"
    base = read_config(fx / "config.json", enable_track=False, merge=HTTMConfig())
    full = from_torch_state_dict(load_file(str(fx / "weights.safetensors")),
                                 read_config(fx / "config.json"))
    params = {"params": {k: v for k, v in full["params"].items() if k != "track_head"}}
    params = jax.device_put(params, NamedSharding(mesh, P()))
    images = jnp.asarray(rng.uniform(size=(1, 8, HEIGHT, WIDTH, 3)), jnp.float32)
    outs = {ex: sh.sharded_apply(VGGT(dataclasses.replace(base, frame_exchange=ex)), params, images, mesh)
            for ex in ("all_gather", "ring")}
    # the single-device model with the shards' temporal groups (n_t 30 >= 2 frames a device: one group each)
    local = dataclasses.replace(base, merge=sh.shard_local_config(base.merge, 8, NUM_DEVICES))
    single = jax.jit(VGGT(local).apply)(jax.device_get(params), images)
    keys = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")
    res["model_httm"] = {
        "ring_vs_gather": {k: float(jnp.max(jnp.abs(outs["ring"][k] - outs["all_gather"][k])) /
                                    jnp.max(jnp.abs(outs["all_gather"][k]))) for k in keys},
        "ring_vs_single": {k: float(jnp.max(jnp.abs(outs["ring"][k] - single[k])) / jnp.max(jnp.abs(single[k])))
                           for k in keys},
        "depth_spec": str(outs["ring"]["depth"].sharding.spec),
    }
    pathlib.Path(out_path).write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    serve({"--worker": _worker})


# ============================================================================================ pytest side

import pytest  # noqa: E402

from httm_jax.parallel import comm  # noqa: E402
from httm_jax.models.vggt import VGGTConfig  # noqa: E402
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig  # noqa: E402
from httm_jax.ops.merge import GlobalAttention  # noqa: E402

WORKER_TIMEOUT_S = 900


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    return run_worker(__file__, "--worker", tmp_path_factory.mktemp("ring") / "result.json",
                      timeout_s=WORKER_TIMEOUT_S)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["layer_dense", "layer_httm_anchored", "layer_httm_proportional"])
def test_ring_layer_equals_all_gather(worker, name):
    r = worker[name]
    assert r["ring_vs_gather"] <= ATOL_LAYER, r
    if r["ring_vs_single"] is not None:
        assert r["ring_vs_single"] <= ATOL_LAYER, r
    assert r["out_spec"].endswith("(None, None, 'frames')"), r
    # the keys / values move as collective-permutes of one block a step (the step loop lists each once),
    # as the analytic model says; only the outlier threshold's candidates are still all-gathered
    assert "collective-permute" in r["hlo_kinds"], r
    assert r["hlo_permute_bytes"] == r["analytic_permute_bytes"] > 0, r
    assert r["hlo_all_gather_bytes"] == r["analytic_all_gather_bytes"], r
    assert r["hlo_all_gather_bytes"] < r["gather_all_gather_bytes"], r
    assert r["ring_steps"] == NUM_DEVICES - 1


@pytest.mark.slow
def test_ring_tiny_model_equals_all_gather_and_single_device(worker):
    r = worker["model_httm"]
    for key, err in r["ring_vs_gather"].items():
        assert err <= RTOL_MODEL, (key, err)
    for key, err in r["ring_vs_single"].items():
        assert err <= RTOL_MODEL, (key, err)
    assert "'frames'" in r["depth_spec"]


# ------------------------------------------------------------------------ single-process checks (1 device)
def test_frame_exchange_is_validated():
    assert VGGTConfig(frame_axis="frames", frame_exchange="ring").global_attention().frame_exchange == "ring"
    assert VGGTConfig().frame_exchange == "all_gather"
    with pytest.raises(ValueError, match="frame_exchange='rings' is unknown"):
        VGGTConfig(frame_exchange="rings")
    with pytest.raises(ValueError, match="FastVGGT"):
        GlobalAttention(FastVGGTConfig(), "frames", "ring")
    cfg = VGGTConfig(frame_axis="frames", frame_exchange="ring", merge=HTTMConfig())
    assert VGGTConfig.from_dict(cfg.to_dict()) == cfg


def test_ring_bytes_equal_all_gather_received_bytes():
    """The ring receives what the all-gather receives (D - 1 blocks of the gathered array), except the key
    bias block that the ragged (anchored) HTTM shards carry along instead of a static mask."""
    cfg = VGGTConfig(embed_dim=1024, num_heads=16, dtype="bfloat16")
    for method, merge in (("dense", None), ("httm", HTTMConfig(first_frame_anchor=False))):
        c = VGGTConfig(embed_dim=1024, num_heads=16, dtype="bfloat16", merge=merge)
        gather = comm.communication_bytes(c, 160, 28, 37, method, 16)
        ring = comm.communication_bytes(c, 160, 28, 37, method, 16, exchange="ring")
        assert ring["ring_steps"] == 15 and ring["per_device_bytes"] == gather["per_device_bytes"], (gather, ring)
    with pytest.raises(ValueError, match="exchange="):
        comm.communication_bytes(cfg, 16, 28, 37, "dense", 4, exchange="tree")
    with pytest.raises(ValueError, match="dense and httm"):
        comm.communication_bytes(cfg, 16, 28, 37, "fastvggt", 4, exchange="ring")
