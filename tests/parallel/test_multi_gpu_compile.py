"""Frame-sharded VGGT compiles for 8 and 16 H100s on this CPU (deviceless, with its collectives).

`lowering.compile_for_h100(..., topology=)` compiles against the compile-only H100s of the jax CUDA plugin
("1x1x8": 8 in one host, "2x1x8": two hosts of 8): the frames are split over a 1-D mesh of them, the weights
replicated, and XLA's GPU pipeline turns the frame-sharded global attention's all-gathers into NCCL
collectives. The buffer assignment (`H100Program.memory`) is one device's. Each test checks what the layer
bodies move against `httm_jax.parallel.comm`'s analytic figure (with the ring exchange, what each step of its
loop permutes too), that nothing else of the aggregator moves (the MLP chunk loops included), and that one
device holds its share: the replicated weights, its frames of the images and of the outputs.

FRAMES_PER_DEVICE stays within the tiny model's `dpt_frames_chunk` (8): the DPT heads' chunk loop over
more frames a device does not trace inside shard_map yet; raising it is the whole change once it does.
Skipped, with the install line, where the plugin or ptxas is missing (the parser tests run everywhere).
"""

import math

import jax
import jax.numpy as jnp
import pytest
from jax.sharding import PartitionSpec as P

from httm_jax.parallel import comm
from httm_jax.aot import lowering

_missing = lowering.deviceless_compile_missing()
needs_plugin = pytest.mark.skipif(_missing is not None, reason=f"no H100 compile here: {_missing}")
FRAMES_PER_DEVICE = 2
HEIGHT, WIDTH = 70, 98  # a 5 x 7 patch grid: P = 40 tokens a frame


def test_topology_devices():
    assert [lowering.topology_devices(t) for t in ("1x1x1", "1x1x8", "2x1x8", "1x8x1")] == [1, 8, 16, 8]
    for bad in ("8", "1x1x0", "2x8", "axbxc", 8):
        with pytest.raises(ValueError, match="SLICESxHOSTSxDEVICES"):
            lowering.topology_devices(bad)


def test_layer_collectives_groups_by_loop_body():
    # the second body's loop sits under a method's scope (aggregator._scan), as the aggregator's depth loop does
    text = """
%body.1 (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %ag = bf16[4,80,16]{2,1,0} all-gather-done(%s), metadata={op_name="jit(f)/aggregator.blocks/while/body/attn/all_gather"}
  %in = f32[8]{0} all-gather-done(%t), metadata={op_name="jit(f)/aggregator.blocks/while/body/mlp/while/body/x"}
}

%body.2 (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %ag.2 = (bf16[4,80,16]{2,1,0}, bf16[4,80,16]{2,1,0}) all-gather-done(%u), metadata={op_name="jit(f)/aggregator.blocks/aggregator._scan/while/body/attn/all_gather"}
}

ENTRY %main.3 (a: f32[4]) -> f32[4] {
  %cam = f32[4,8]{1,0} all-gather-done(%v), metadata={op_name="jit(f)/camera_head/attn"}
}
"""
    cols = comm.hlo_collectives(text)
    assert [c["computation"] for c in cols] == ["body.1", "body.1", "body.2", "main.3"]
    layers = comm.layer_collectives(text)
    assert [[c["bytes"] for c in g] for g in layers] == [[4 * 80 * 16 * 2], [2 * 4 * 80 * 16 * 2]]


@needs_plugin
def test_topology_meshes():
    one, eight, sixteen = (lowering.h100_mesh(t, "frames") for t in ("1x1x1", "1x1x8", "2x1x8"))
    assert (one.size, eight.size, sixteen.size) == (1, 8, 16)
    assert sixteen.axis_names == ("frames",)
    assert all(d.device_kind == lowering.H100_KIND for d in sixteen.devices.flat)
    assert sorted({d.process_index for d in sixteen.devices.flat}) == [0, 1]  # two hosts
    with pytest.raises(ValueError, match="in_specs has 1 entries for 2 positional arguments"):
        lowering.compile_for_h100(lambda a, b: a + b, jax.ShapeDtypeStruct((8,), jnp.float32),
                                  jax.ShapeDtypeStruct((8,), jnp.float32), topology="1x1x8", in_specs=(None,))


def _shard_bytes(info) -> int:
    """Bytes of one device's shard of every leaf of a compiled program's out_info."""
    return sum(math.prod(leaf.sharding.shard_shape(leaf.shape)) * leaf.dtype.itemsize
               for leaf in jax.tree_util.tree_leaves(info))


@needs_plugin
@pytest.mark.slow
@pytest.mark.parametrize("topology,method,exchange", [
    ("1x1x8", "dense", "all_gather"), ("1x1x8", "httm", "all_gather"), ("2x1x8", "dense", "all_gather"),
    ("2x1x8", "httm", "all_gather"), ("2x1x8", "httm", "ring")])
def test_tiny_model_compiles_frame_sharded(fixtures_dir, topology, method, exchange):
    from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params
    from httm_jax.ops import HTTMConfig
    from httm_jax.parallel.sharding import sharded_config

    devices = lowering.topology_devices(topology)
    frames = FRAMES_PER_DEVICE * devices
    # MLP chunks of 64 tokens: a few tokens of every frame a step (models.layers.token_chunked)
    from httm_jax.weights.config import read_config

    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_track=False,
                                         dtype="bfloat16", merge=None if method == "dense" else HTTMConfig(),
                                         mlp_chunk_tokens=64, frame_exchange=exchange)
    params = abstract_params(cfg)
    weights = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(params))
    images = jax.ShapeDtypeStruct((1, frames, HEIGHT, WIDTH, 3), jnp.float32)
    program = lowering.compile_for_h100(VGGT(sharded_config(cfg)).apply, params, images, topology=topology,
                                        axis="frames", in_specs=(None, P(None, "frames")), memory_only=True)
    assert program.num_devices == devices
    depth = program.compiled.out_info["depth"]
    assert depth.shape == (1, frames, HEIGHT, WIDTH, 1)
    assert depth.sharding.spec == P(None, "frames") and depth.sharding.mesh.size == devices

    text = program.text()
    assert "all-gather" in text
    layers = comm.layer_collectives(text)
    depth_loops = 2  # the tiny model's layers read (0, 2, 3, 5): two scan bodies (models/aggregator.py)
    assert len(layers) == depth_loops, [[c["op_name"] for c in g] for g in layers]
    ana = comm.communication_bytes(cfg, frames, HEIGHT // 14, WIDTH // 14, method, devices, exchange=exchange)
    for body in layers:  # the ring too: the outlier threshold's candidates, never the merged k/v
        assert {c["kind"] for c in body} == {"all-gather"}
        assert sum(c["bytes"] for c in body) == ana["all_gather_bytes"], (body, ana)
    steps = comm.layer_collectives(text, loop_depth=2)  # the ring's step loop, one in each layer body
    if exchange == "ring":
        assert len(steps) == depth_loops, steps
        assert all({c["kind"] for c in g} == {"collective-permute"} for g in steps), steps
        assert all(sum(c["bytes"] for c in g) == ana["permute_bytes"] > 0 for g in steps), (steps, ana)
    else:
        assert steps == [], steps

    mlp = [c for c in comm.hlo_collectives(text) if "mlp" in c["op_name"]]
    assert not mlp, mlp  # the MLP chunk loops run on each device's own frames

    # one device's memory: the replicated weights and its frames of the images, its shard of the outputs
    mem = program.memory
    image_share = FRAMES_PER_DEVICE * HEIGHT * WIDTH * 3 * 4
    # within 4 KiB: XLA leaves out parameters the program never reads
    assert abs(mem["arguments"] - (weights + image_share)) < 4096, (mem, weights)
    assert mem["outputs"] >= _shard_bytes(program.compiled.out_info)
    assert mem["outputs"] <= _shard_bytes(program.compiled.out_info) + (1 << 16), mem
    assert 0 < mem["temp"] < 64 << 20 and program.device_bytes < 128 << 20, mem
