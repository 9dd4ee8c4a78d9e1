"""Every Pallas kernel, the merged attentions and the tiny model compile for an H100 (sm_90a) on this CPU.

`lowering.compile_for_h100` runs XLA's GPU pipeline and ptxas against the compile-only H100 of the jax CUDA
plugin. Each test reads the kernel launches of the compiled program (grid, threads, shared memory; registers
and spills from ptxas) and fails when one exceeds the card's limits; `-s` prints each kernel table. The
kernels compile at their production tiles (the defaults) and at the paper's 1000-frame shapes where the
shapes only set the grid. Skipped, with the install line, where the plugin or ptxas is missing.
"""

import jax
import jax.numpy as jnp
import pytest

from httm_jax.kernels import aggregation as agg
from httm_jax.aot import lowering
from httm_jax.kernels import packed_attention as pk

_missing = lowering.deviceless_compile_missing()
pytestmark = pytest.mark.skipif(_missing is not None, reason=f"no H100 compile here: {_missing}")

G, N, E = 16 * 306, 3840, 64          # 1000 frames: 16 heads x 306 merging blocks of 3840 tokens
S1B, P1B, H1B = 8, 1041, 16           # VGGT-1B at 518x392: 8 frames of 1041 tokens, 16 heads


def _compile(fn, *avals):
    program = lowering.compile_for_h100(fn, *avals, kernels=True)
    print("\n" + lowering.kernel_table(program.kernels))
    assert program.kernels, "the compiled program launched no kernel"
    assert not program.over_limits(), program.over_limits()
    assert all(k.registers is not None for k in program.kernels), "ptxas did not report every kernel"
    return program


def _by_name(program, name):
    found = [k for k in program.kernels if k.name == name]
    assert len(found) == 1, (name, [k.name for k in program.kernels])
    return found[0]


def _agg_avals(dtype):
    return (jax.ShapeDtypeStruct((G, N, E), dtype), jax.ShapeDtypeStruct((G, N), jnp.int32),
            jax.ShapeDtypeStruct((G, N), jnp.bool_))


def test_limits_are_the_h100s():
    lim = lowering.h100_limits()
    assert lim.shared_memory_per_block == 227 * 1024
    assert (lim.threads_per_block, lim.registers_per_thread, lim.registers_per_block) == (1024, 255, 65536)
    assert 80e9 < lim.device_memory < 86e9


def test_a_launch_over_the_limits_is_reported():
    fits = lowering.KernelLaunch("k", (1, 1, 1), (128, 1, 1), 227 * 1024, registers=255)
    assert fits.over_limits() == [] and fits.num_warps == 4
    big = lowering.KernelLaunch("k", (1, 1, 1), (1024, 1, 1), 227 * 1024 + 1, registers=128)
    bad = big.over_limits()
    assert len(bad) == 2 and "shared memory" in bad[0] and "registers x 1024 threads" in bad[1]
    program = lowering.H100Program(compiled=None, memory={}, kernels=(fits, big))
    assert program.over_limits() == bad


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_aggregation_pass1_compiles(dtype):
    k = 512                                     # query clusters of a 3840-token block
    def pass1(x, a, v):
        means, counts = agg.cluster_means(x, a, v, k)
        return means, counts, agg.deviations(x, a, v, means, counts)

    program = _compile(pass1, *_agg_avals(dtype))
    sums, dev = _by_name(program, "httm_cluster_sums"), _by_name(program, "httm_deviations")
    assert sums.grid == (k // 64, G, 1) and sums.num_warps == 4     # block_k 64, 4 warps
    assert dev.grid == (N // 128, G, 1) and dev.num_warps == 4      # block_n 128
    assert sums.shared_memory > 0 and sums.spill_bytes == 0


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_aggregation_pass2_compiles(dtype):
    k = 1280                                    # key clusters: 0.3 * 3840 + 128 anchors
    outlier = jax.ShapeDtypeStruct((G, N), jnp.bool_)
    program = _compile(lambda x, a, v, o: agg.centroids_without_outliers(x, a, v, o, k), *_agg_avals(dtype),
                       outlier)
    assert _by_name(program, "httm_cluster_sums").grid == (k // 64, G, 1)


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_packed_attention_compiles_at_1000_frames(dtype):
    from httm_jax.ops import HTTMConfig
    from httm_jax.ops import httm as ht

    plan = ht.httm_plan(1000, P1B, H1B, HTTMConfig())
    tiles = ht.num_tiles(H1B, plan.num_special + plan.num_q_clusters, plan.budget, pk.BLOCK_Q)
    lk = plan.num_special + plan.num_k_clusters
    kv = jax.ShapeDtypeStruct((1, H1B, lk, E), dtype)
    avals = (jax.ShapeDtypeStruct((1, tiles * pk.BLOCK_Q, E), dtype), jax.ShapeDtypeStruct((1, tiles), jnp.int32),
             jax.ShapeDtypeStruct((1,), jnp.int32), kv, kv)
    program = _compile(lambda *a: pk.packed_attention(*a), *avals)
    kernel = [k for k in program.kernels if k.grid == (1, tiles, 1)]
    assert len(kernel) == 1 and kernel[0].num_warps == (8 if dtype == jnp.float32 else 4), program.kernels


def _attention_avals(dtype=jnp.bfloat16):
    qkv = jax.ShapeDtypeStruct((1, H1B, S1B * P1B, E), dtype)
    return qkv, qkv, qkv, jax.ShapeDtypeStruct((1, S1B * P1B, H1B * E), jnp.float32)


@pytest.mark.parametrize("method", ["dense", "httm", "fastvggt"])
def test_global_attention_compiles(method):
    # one global attention of VGGT-1B at 8 frames as a block calls it (bf16 q/k/v after RoPE): dense is one
    # cuDNN call; HTTM the aggregation kernels and the packed attention; FastVGGT cuDNN on the merged tokens
    from httm_jax.ops import FastVGGTConfig, HTTMConfig
    from httm_jax.ops.merge import merge_attention

    merge = {"dense": None, "httm": HTTMConfig(), "fastvggt": FastVGGTConfig()}[method]
    program = _compile(lambda q, k, v, x: merge_attention(q, k, v, x, merge=merge, num_frames=S1B,
                                                          patch_hw=(28, 37)), *_attention_avals())
    text = program.text()
    names = {k.name for k in program.kernels}
    if method == "httm":
        assert {"httm_cluster_sums", "httm_deviations"} <= names
        assert lowering.cudnn_call_count(text) == 0
    else:
        assert lowering.cudnn_call_count(text) == 1 and "httm_cluster_sums" not in names


@pytest.mark.slow
@pytest.mark.parametrize("method", ["dense", "httm", "fastvggt"])
def test_tiny_model_compiles(fixtures_dir, method):
    from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params
    from httm_jax.weights.config import read_config
    from httm_jax.ops import FastVGGTConfig, HTTMConfig

    merge = {"dense": None, "httm": HTTMConfig(), "fastvggt": FastVGGTConfig()}[method]
    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_track=False,
                                         dtype="bfloat16", merge=merge)
    images = jax.ShapeDtypeStruct((1, 4, 70, 98, 3), jnp.float32)
    program = _compile(VGGT(cfg).apply, abstract_params(cfg), images)
    depth = program.compiled.out_info["depth"]
    assert depth.shape == (1, 4, 70, 98, 1) and depth.dtype == jnp.float32
    assert lowering.cudnn_call_count(program.text()) >= 2   # frame attention, camera trunk
    assert 0 < program.device_bytes < 1 << 30
