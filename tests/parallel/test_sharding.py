"""Frame-sharded execution (httm_jax.parallel.sharding, httm_jax.ops.sharded) and its accounting (httm_jax.parallel.comm).

The multi-device checks need several devices, which a CPU jax only fakes when XLA_FLAGS is set before jax
starts; the test process already started jax with one device, so they run in a subprocess: this file run as
a script (`python tests/parallel/test_sharding.py --worker OUT.json`) with 4 fake CPU devices, writing its results
as JSON for the tests below to assert on. A second worker (`--chunks-worker OUT.json CHECKPOINT`, 2 fake devices)
runs more frames a device than one DPT chunk, from the params `load_pretrained` returns (on one device).

Tolerances (fp32, highest matmul precision): sharded and single-device runs differ only in the summation
order of attention over keys (gathered keys come device-major) and in XLA's fusion choices, so
  full model: max |sharded - single| <= 1e-5 * max |single| per output (observed ~1e-7 .. 2e-6), except
  track / vis / conf: <= 1e-4 (the tracker's iterative bilinear sampling amplifies reassociation; observed
  up to 3e-5 on vis, as test_vggt observes against torch);
  one attention layer on identical inputs: <= 1e-5 absolute (observed <= 3e-7).
HTTM's discrete choices (matching argmax, outlier top-k) could in principle flip on a near-tie between the
two summation orders; on these inputs they do not (the bound above would catch a flip).
"""

from __future__ import annotations

import json
import pathlib
import time

from _workers import ROOT, run_worker, serve, worker_jax

NUM_DEVICES = 4
RTOL_MODEL = 1e-5
RTOL_TRACK = 1e-4
ATOL_LAYER = 1e-5
# Small shapes keep the 4 fake devices on 2 cores fast: 56x70 images -> a 4x5 patch grid, P = 25 tokens.
HEIGHT, WIDTH = 56, 70
# The several-chunks-a-device worker: 6 frames on 2 devices, DPT chunks of 2 frames (2 chunks a device).
CHUNK_DEVICES, CHUNK_FRAMES, CHUNK = 2, 6, 2


# ============================================================================================ worker side
def _worker(out_path: str) -> None:
    jax = worker_jax(NUM_DEVICES)
    import jax.numpy as jnp
    import numpy as np
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P
    from safetensors.numpy import load_file

    from httm_jax.parallel import sharding as sh
    from httm_jax.parallel import comm
    from httm_jax.models.aggregator import segments
    from httm_jax.models.vggt import VGGT, VGGTConfig
    from httm_jax.weights.config import read_config
    from httm_jax.ops.attention import dense_attention
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.ops.httm import httm_attention
    from httm_jax.weights.keys import from_torch_state_dict

    res: dict = {"devices": len(jax.devices()), "timings": {}}
    mesh = sh.frame_mesh(NUM_DEVICES)
    rng = np.random.default_rng(0)

    # ---------------------------------------------------------------- one global-attention layer
    gh, gw = HEIGHT // 14, WIDTH // 14
    p_tok = 5 + gh * gw

    def layer(name, frames, merge, batch=1):
        q, k, v = (jnp.asarray(rng.normal(size=(batch, 4, frames * p_tok, 16)), jnp.float32) for _ in range(3))
        x = jnp.zeros((batch, frames * p_tok, 64), jnp.float32)
        fn = jax.jit(lambda q, k, v, x: sh.frame_sharded_attention(
            q, k, v, x, merge=merge, num_frames=frames, patch_hw=(gh, gw), axis="frames"))
        with jax.set_mesh(mesh):
            spec = NamedSharding(mesh, P(None, None, "frames"))
            args = [jax.device_put(t, spec) for t in (q, k, v)] + [x]
            got = fn(*args)
            hlo = fn.lower(*args).compile().as_text()
        if merge is None:
            want, stats = jax.jit(dense_attention)(q, k, v), {}
        else:
            ref = jax.jit(lambda q, k, v: httm_attention(q, k, v, num_frames=frames, return_stats=True,
                                                         config=sh.shard_local_config(merge, frames, NUM_DEVICES)))
            want, stats = ref(q, k, v)
        cols = comm.hlo_collectives(hlo)
        cfg = type("Cfg", (), dict(num_heads=4, embed_dim=64, num_register_tokens=4,
                                   compute_dtype=jnp.float32, merge=merge))()
        ana = comm.communication_bytes(cfg, frames, gh, gw, "dense" if merge is None else "httm", NUM_DEVICES,
                                     batch=batch)
        res[name] = {
            "max_abs_diff": float(jnp.max(jnp.abs(got - want))),
            "out_spec": str(got.sharding.spec),
            "hlo_all_gather_bytes": sum(c["bytes"] for c in cols if c["kind"] == "all-gather"),
            "hlo_all_reduce_bytes": sum(c["bytes"] for c in cols if c["kind"] == "all-reduce"),
            "hlo_other": [c["kind"] for c in cols if c["kind"] not in ("all-gather", "all-reduce")],
            "analytic_all_gather_bytes": ana["all_gather_bytes"],
            "analytic_all_reduce_bytes": ana["all_reduce_bytes"],
            "dense_kv_bytes": 2 * batch * 4 * frames * p_tok * 16 * 4,
            "outliers": int(np.asarray(stats.get("outliers", 0)).sum()),
        }

    t, c = time.time(), time.process_time()
    layer("layer_dense", 8, None)
    # groups aligned with the shards (S/D = 4 frames, n_t = 2 divides it), anchoring on device 0, the
    # histogram quantile (psum of histograms), batch 2
    layer("layer_httm_aligned", 16, HTTMConfig(spatial_block=8, temporal_block=2, quantile="histogram"), batch=2)
    # n_t = 30 >= S/D = 2: one group per shard (== single device with temporal_block = 2); exact quantile,
    # proportional attention (gathered log sizes)
    layer("layer_httm_long_group", 8, HTTMConfig(spatial_block=7, temporal_block=30, proportional_attention=True))
    res["timings"]["layers"] = {"wall_s": time.time() - t, "cpu_s": time.process_time() - c}

    # ---------------------------------------------------------------- the tiny model
    fx = ROOT / "tests" / "fixtures" / "tiny"
    base = read_config(fx / "config.json")  # every head, the track head included
    params = from_torch_state_dict(load_file(str(fx / "weights.safetensors")), base)
    queries = jnp.asarray([[[10.0, 20.0], [33.0, 41.0], [60.0, 12.0]]], jnp.float32)  # [1, N, 2] pixels

    def model_case(name, cfg, images, single_cfg=None, query_points=None):
        """sharded_apply(VGGT(cfg)) against jit(VGGT(single_cfg or cfg).apply) on one device."""
        t0, c0 = time.time(), time.process_time()
        want = jax.block_until_ready(jax.jit(VGGT(single_cfg or cfg).apply)(params_of(cfg), images, query_points))
        t1, c1 = time.time(), time.process_time()
        got = jax.block_until_ready(sh.sharded_apply(VGGT(cfg), params_of(cfg), images, mesh, query_points))
        t2, c2 = time.time(), time.process_time()
        keys = sorted(k for k in want if k != "pose_enc_list")
        res[name] = {
            "rel_err": {k: float(jnp.max(jnp.abs(got[k] - want[k])) / jnp.max(jnp.abs(want[k]))) for k in keys},
            "specs": {k: str(getattr(got[k].sharding, "spec", "")) for k in keys},
            "shapes_match": all(got[k].shape == want[k].shape for k in keys),
        }
        res["timings"][name] = {"single_wall_s": t1 - t0, "sharded_wall_s": t2 - t1,
                                "single_cpu_s": c1 - c0, "sharded_cpu_s": c2 - c1}

    def params_of(cfg):
        drop = {"point_head"} if not cfg.enable_point else set()
        drop |= {"track_head"} if not cfg.enable_track else set()
        return {"params": {k: v for k, v in params["params"].items() if k not in drop}}

    images8 = jnp.asarray(rng.uniform(size=(1, 8, HEIGHT, WIDTH, 3)), jnp.float32)
    model_case("model_dense", base, images8, query_points=queries)
    # what the whole sharded model moves: global attention's k/v, the tracker's (it attends over time), and
    # nothing per frame. Same program as above, so the compile comes from the persistent cache.
    with jax.set_mesh(mesh):
        hlo = sh.sharded_forward_fn(base, mesh).lower(params, sh.shard_frames(images8, mesh), queries).compile()
    cols = comm.hlo_collectives(hlo.as_text())
    attn = [c for c in cols if "shard_map" in c["op_name"] and "attend" in c["op_name"]]
    tracker = [c for c in cols if "tracker" in c["op_name"]]
    res["model_dense_collectives"] = {
        "attention_all_gather_bytes": sum(c["bytes"] for c in attn),  # one layer per scan body
        "scan_bodies": len(segments(base.depth, (None,) * base.depth, sorted(set(base.output_layers()))[-2:-1])),
        "tracker_ops": len(tracker),
        "others": [(c["kind"], c["bytes"], c["op_name"][-80:]) for c in cols if c not in attn and c not in tracker],
        "camera_tokens_bytes": 8 * 2 * 64 * 4,                        # [S, 2C] f32
    }
    cam = dataclasses_replace(base, enable_track=False)
    # HTTM on every global block, B = 2 (batch elements one after the other); n_t = 4 >= S/D = 2: the
    # documented rule (one group per shard) makes it the single-device model with temporal_block = 2.
    # The point head (the same DPT code as the depth head) is left out to save a compile.
    merge = HTTMConfig(spatial_block=8, temporal_block=4)
    images_b2 = jnp.asarray(rng.uniform(size=(2, 8, HEIGHT, WIDTH, 3)), jnp.float32)
    httm_cfg = dataclasses_replace(base, merge=merge, enable_point=False, enable_track=False)
    model_case("model_httm_b2", httm_cfg, images_b2,
               single_cfg=dataclasses_replace(httm_cfg, merge=sh.shard_local_config(merge, 8, NUM_DEVICES)))

    # ---------------------------------------------------------------- bad frame counts
    errors = {}
    for label, frames in (("frames_6", 6), ("frames_9", 9)):
        try:
            sh.sharded_apply(VGGT(cam), params_of(cam), images8[:, :frames] if frames <= 8 else
                             jnp.concatenate([images8, images8[:, :1]], axis=1), mesh)
            errors[label] = None
        except ValueError as err:
            errors[label] = str(err)
    try:
        sh.sharded_apply(VGGT(dataclasses_replace(cam, merge=HTTMConfig(temporal_block=3))), params_of(cam),
                         jnp.concatenate([images8, images8], axis=1), mesh)  # S/D = 4, n_t = 3
        errors["misaligned_groups"] = None
    except ValueError as err:
        errors["misaligned_groups"] = str(err)
    res["errors"] = errors
    pathlib.Path(out_path).write_text(json.dumps(res, indent=1))


def _chunks_worker(out_path: str, checkpoint: str) -> None:
    """Several DPT chunks a device: 6 frames on 2 devices (3 a device) with dpt_frames_chunk 2, so every
    device's DPT heads (depth, points, the track head's feature extractor) run 2 chunks, the last one ragged;
    the camera head and the tracker attend over the 6 frames. Params as a user gets them: `load_pretrained`
    of a converted checkpoint (on one device), handed to sharded_apply as they are."""
    jax = worker_jax(CHUNK_DEVICES)
    import dataclasses

    import jax.numpy as jnp
    import numpy as np

    from httm_jax.parallel import sharding as sh
    from httm_jax.weights.load import load_pretrained
    from httm_jax.models.vggt import VGGT
    from httm_jax.ops.config import HTTMConfig

    model, params = load_pretrained(checkpoint, overrides={"dpt_frames_chunk": CHUNK})
    leaves = jax.tree_util.tree_leaves(params)
    res: dict = {"param_devices": sorted({d.id for x in leaves for d in x.devices()}),
                 "frames_per_device": CHUNK_FRAMES // CHUNK_DEVICES, "chunk": model.config.dpt_frames_chunk}
    mesh = sh.frame_mesh(CHUNK_DEVICES)
    rng = np.random.default_rng(5)
    images = jnp.asarray(rng.uniform(size=(1, CHUNK_FRAMES, HEIGHT, WIDTH, 3)), jnp.float32)
    queries = jnp.asarray([[[10.0, 20.0], [33.0, 41.0], [60.0, 12.0]]], jnp.float32)
    merge = HTTMConfig(spatial_block=8, temporal_block=4)  # n_t >= 3 frames a device: one group per device
    httm = dataclasses.replace(model.config, merge=merge, enable_point=False)
    cases = (("dense", model.config, model.config, queries),
             ("httm", httm, dataclasses.replace(httm, merge=sh.shard_local_config(merge, CHUNK_FRAMES,
                                                                                   CHUNK_DEVICES)), queries))
    for name, cfg, single, q in cases:
        want = jax.jit(VGGT(single).apply)(params, images, q)
        got = sh.sharded_apply(VGGT(cfg), params, images, mesh, q)
        keys = sorted(k for k in want if k != "pose_enc_list")
        res[name] = {
            "rel_err": {k: float(np.max(np.abs(np.asarray(got[k]) - np.asarray(want[k])))
                                 / np.max(np.abs(np.asarray(want[k])))) for k in keys},
            "specs": {k: str(got[k].sharding.spec) for k in keys},
            "shapes_match": all(got[k].shape == want[k].shape for k in keys),
        }
    # the dense-vs-httm gap on one device (HTTM merges at these shapes)
    res["httm_vs_dense_depth"] = float(np.max(np.abs(
        np.asarray(jax.jit(VGGT(cases[1][2]).apply)(params, images)["depth"])
        - np.asarray(jax.jit(VGGT(model.config).apply)(params, images)["depth"]))))
    # replicate_params: copies once, then reuses the copies; params on the mesh are left as they are
    first = jax.tree_util.tree_leaves(sh.replicate_params(params, mesh))
    again = jax.tree_util.tree_leaves(sh.replicate_params(params, mesh))
    placed = sh.replicate_params(params, mesh)
    res["replicated_reused"] = all(a is b for a, b in zip(first, again))
    res["replicated_devices"] = sorted({d.id for x in first for d in x.devices()})
    res["placed_kept"] = sh.replicate_params(placed, mesh) is placed
    pathlib.Path(out_path).write_text(json.dumps(res, indent=1))


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


if __name__ == "__main__":
    serve({"--worker": _worker, "--chunks-worker": _chunks_worker})


# ============================================================================================ pytest side

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from httm_jax.parallel import sharding as sh  # noqa: E402
from httm_jax.parallel import comm  # noqa: E402
from httm_jax.models.vggt import VGGTConfig  # noqa: E402
from httm_jax.ops.config import FastVGGTConfig, HTTMConfig  # noqa: E402

WORKER_TIMEOUT_S = 600


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    t = time.time()
    res = run_worker(__file__, "--worker", tmp_path_factory.mktemp("sharding") / "result.json",
                     timeout_s=WORKER_TIMEOUT_S)
    res["wall_s"] = time.time() - t
    return res


@pytest.fixture(scope="module")
def chunks_worker(tmp_path_factory, tiny_track_checkpoint):
    return run_worker(__file__, "--chunks-worker", tmp_path_factory.mktemp("sharding_chunks") / "result.json",
                      tiny_track_checkpoint, timeout_s=WORKER_TIMEOUT_S)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["dense", "httm"])
def test_several_dpt_chunks_a_device_equal_single_device(chunks_worker, name):
    """load_pretrained's params (on one device) as they are, 3 frames a device in chunks of 2: every head
    equals one device (tolerances as the 4-device model cases)."""
    r = chunks_worker
    assert r["param_devices"] == [0]
    assert r["frames_per_device"] > r["chunk"] == CHUNK
    case = r[name]
    assert case["shapes_match"]
    want = {"pose_enc", "depth", "depth_conf", "track", "vis", "conf"}
    if name == "dense":
        want |= {"world_points", "world_points_conf"}
    assert set(case["rel_err"]) >= want
    for key, err in case["rel_err"].items():
        assert err <= (RTOL_TRACK if key in ("track", "vis", "conf") else RTOL_MODEL), (key, err)
    for key in ("depth", "depth_conf", "images"):
        assert "'frames'" in case["specs"][key], case["specs"]
    # HTTM merges here: it moves the depth far beyond the tolerance
    assert r["httm_vs_dense_depth"] > 1e-3


@pytest.mark.slow
def test_replicate_params_copies_once(chunks_worker):
    assert chunks_worker["replicated_devices"] == list(range(CHUNK_DEVICES))
    assert chunks_worker["replicated_reused"]
    assert chunks_worker["placed_kept"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["layer_dense", "layer_httm_aligned", "layer_httm_long_group"])
def test_layer_matches_single_device_and_analytic_bytes(worker, name):
    r = worker[name]
    assert r["max_abs_diff"] <= ATOL_LAYER, r
    assert r["out_spec"].endswith("(None, None, 'frames')"), r  # outputs stay where their queries are
    # every collective of the compiled layer is accounted for by the analytic model
    assert r["hlo_all_gather_bytes"] == r["analytic_all_gather_bytes"], r
    assert r["hlo_all_reduce_bytes"] == r["analytic_all_reduce_bytes"], r
    assert r["hlo_other"] == [], r
    if name != "layer_dense":  # merged keys/values move, not all of them (tiny shapes: specials are 20%)
        assert r["hlo_all_gather_bytes"] < r["dense_kv_bytes"], r


@pytest.mark.slow
def test_layer_cases_exercise_outliers(worker):
    assert worker["layer_httm_aligned"]["outliers"] > 0
    assert worker["layer_httm_long_group"]["outliers"] > 0   # no per-head cap: outliers per head vary freely


@pytest.mark.slow
@pytest.mark.parametrize("name", ["model_dense", "model_httm_b2"])
def test_tiny_model_sharded_equals_single_device(worker, name):
    r = worker[name]
    assert r["shapes_match"]
    want = {"pose_enc", "depth", "depth_conf"}
    if name == "model_dense":
        want |= {"world_points", "world_points_conf", "track", "vis", "conf"}
    assert set(r["rel_err"]) >= want
    for key, err in r["rel_err"].items():
        assert err <= (RTOL_TRACK if key in ("track", "vis", "conf") else RTOL_MODEL), (key, err)
    for key in ("depth", "images"):
        assert "'frames'" in r["specs"][key], r["specs"]  # per-frame outputs stay sharded


@pytest.mark.slow
def test_sharded_model_moves_only_attention_keys_values(worker):
    """The per-frame parts (DINO, frame blocks, MLPs, DPT heads) move nothing; besides global attention's
    k/v (and the tracker's time attention) only the camera head's S tokens and the frame-0/other
    special-token split move."""
    r = worker["model_dense_collectives"]
    # the aggregator's depth loop has one scan body per segment, each holding one global attention
    assert r["attention_all_gather_bytes"] == r["scan_bodies"] * worker["layer_dense"]["hlo_all_gather_bytes"]
    assert r["tracker_ops"] > 0
    for kind, nbytes, name in r["others"]:
        assert nbytes <= r["camera_tokens_bytes"], (kind, nbytes, name)
        assert "DPTHead" not in name and "dpt" not in name.lower(), (kind, nbytes, name)


@pytest.mark.slow
def test_frames_not_a_multiple_of_devices_is_a_clear_error(worker):
    for label in ("frames_6", "frames_9"):
        msg = worker["errors"][label]
        assert msg is not None and "cannot be split evenly over 4 devices" in msg, msg
    msg = worker["errors"]["misaligned_groups"]
    assert msg is not None and "temporal_block=3 does not divide" in msg, msg


# ------------------------------------------------------------------------ single-process checks (1 device)
def test_check_frames():
    assert sh.check_frames(8, 4) == 2
    with pytest.raises(ValueError, match="use 8 or 12 frames"):
        sh.check_frames(10, 4)


def test_frame_mesh():
    mesh = sh.frame_mesh()
    assert mesh.axis_names == ("frames",) and mesh.shape["frames"] == len(jax.devices())
    assert sh.frame_mesh(1, axis="f").axis_names == ("f",)
    with pytest.raises(ValueError, match="xla_force_host_platform_device_count"):
        sh.frame_mesh(len(jax.devices()) + 1)


def test_shard_local_config_rule():
    m = HTTMConfig(temporal_block=30)
    assert sh.shard_local_config(m, 64, 8).temporal_block == 8       # n_t >= S/D: one group per shard
    assert sh.shard_local_config(HTTMConfig(temporal_block=4), 64, 8).temporal_block == 4  # divides S/D
    with pytest.raises(ValueError, match=r"one of \[1, 2, 4, 8\]"):
        sh.shard_local_config(HTTMConfig(temporal_block=3), 64, 8)
    assert sh.shard_local_config(None, 64, 8) is None
    assert sh.aligned_temporal_block(30, 1000, 8) == 25 and sh.aligned_temporal_block(30, 100, 4) == 25
    assert sh.aligned_temporal_block(3, 64, 8) == 2
    with pytest.raises(ValueError, match="dst_mode='strided' only"):
        sh.shard_local_config(HTTMConfig(dst_mode="random"), 64, 8)
    f = FastVGGTConfig()
    assert sh.shard_local_config(f, 64, 8) is f


def test_frame_axis_without_mesh_is_a_clear_error():
    q = jnp.zeros((1, 2, 2 * 25, 8))
    with pytest.raises(ValueError, match="jax.set_mesh"):
        sh.frame_sharded_attention(q, q, q, None, merge=None, num_frames=2, patch_hw=(4, 5), axis="frames")


def test_config_frame_axis_validation():
    assert VGGTConfig(frame_axis="frames").frame_axis == "frames"
    with pytest.raises(ValueError, match="frame_axis"):
        VGGTConfig(frame_axis="")
    cfg = VGGTConfig(frame_axis="frames")
    assert VGGTConfig.from_dict(cfg.to_dict()) == cfg


def test_single_device_mesh_runs_sharded_path():
    """D = 1: the shard_map path is the plain op (no collectives needed), outputs identical."""
    from httm_jax.ops.httm import httm_attention

    r = np.random.default_rng(1)
    q, k, v = (jnp.asarray(r.normal(size=(1, 4, 4 * 25, 16)), jnp.float32) for _ in range(3))
    mesh = sh.frame_mesh(1)
    merge = HTTMConfig(spatial_block=8, temporal_block=2)
    with jax.set_mesh(mesh):
        got = jax.jit(lambda q, k, v: sh.frame_sharded_attention(q, k, v, None, merge=merge, num_frames=4,
                                                                 patch_hw=(4, 5), axis="frames"))(q, k, v)
    # jitted like the sharded call (one compile instead of dispatching the op's primitives one by one)
    want = jax.jit(lambda q, k, v: httm_attention(q, k, v, num_frames=4, config=merge))(q, k, v)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6, rtol=0)


def _cfg(**kw):
    return VGGTConfig(embed_dim=1024, num_heads=16, dtype="bfloat16", **kw)


def test_communication_bytes_dense_formula():
    r = comm.communication_bytes(_cfg(), 100, 28, 37, "dense", 4)
    l_tok = 100 * (5 + 28 * 37)
    assert r["tokens"] == l_tok
    assert r["all_gather_bytes"] == 2 * 16 * l_tok * 64 * 2         # k and v, bf16
    assert r["per_device_bytes"] == round(0.75 * r["all_gather_bytes"])
    assert r["total_bytes"] == 4 * r["per_device_bytes"]


def test_communication_bytes_ordering():
    """HTTM moves about 30% of dense's k/v; FastVGGT (global matching) moves more than HTTM even at its lower
    bound, and its static scheme (f32 partial cluster sums all-reduced) more than dense."""
    dense = comm.communication_bytes(_cfg(), 120, 28, 37, "dense", 4)["per_device_bytes"]
    httm = comm.communication_bytes(_cfg(merge=HTTMConfig()), 120, 28, 37, "httm", 4)
    fast = comm.communication_bytes(_cfg(merge=FastVGGTConfig()), 120, 28, 37, "fastvggt", 4)
    assert 0.28 < httm["per_device_bytes"] / dense < 0.36, httm
    assert httm["per_device_bytes"] < fast["lower_bound_per_device_bytes"] < dense < fast["per_device_bytes"]
    with pytest.raises(ValueError, match="method="):
        comm.communication_bytes(_cfg(), 8, 4, 5, "ring", 4)
    with pytest.raises(ValueError, match="cannot be split evenly"):
        comm.communication_bytes(_cfg(), 10, 4, 5, "dense", 4)


def test_hlo_collectives_parser():
    text = """
  %all-gather = f32[1,4,200,16]{3,1,0,2} all-gather(%x), channel_id=1, dimensions={2}, metadata={op_name="a/b"}
  %ar = (s32[2]{0}, s32[2,2048]{1,0}) all-reduce(%a, %b), to_apply=%add
  %ags = (bf16[8]{0}, bf16[32]{0}) all-gather-start(%y), dimensions={0}
  %agd = bf16[32]{0} all-gather-done(%ags)
  %add = f32[4]{0} add(%p, %q)
"""
    cols = comm.hlo_collectives(text)
    assert [(c["kind"], c["bytes"]) for c in cols] == [("all-gather", 51200), ("all-reduce", 8 + 16384),
                                                      ("all-gather", 64)]
    assert cols[0]["op_name"] == "a/b"
    assert comm.received_bytes(cols[:1], 4) == 38400
