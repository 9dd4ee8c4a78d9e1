"""The aggregation kernels lower for an H100 on a CPU-only machine (abstract GPU mesh, cuda lowering).

At the paper's 1000-frame shapes (G = 16 heads * 306 blocks, n_b = 3840, E = 64): the lowered StableHLO
holds the Pallas Triton custom calls with the grid we expect and the Triton module's name.
"""

import re

import pytest

import jax
import jax.numpy as jnp

from httm_jax.kernels import aggregation as agg
from httm_jax.aot import lowering

if lowering.lowering_compiles_triton():
    from jax._src.lib import triton as _triton

    if not _triton.has_compilation_handler("cuda"):
        pytest.skip("this jaxlib (> 0.10.2) compiles Triton while lowering and needs the jax CUDA plugin; "
                    "jaxlib 0.10.2 lowers without it", allow_module_level=True)

G, N, E = 16 * 306, 3840, 64


def _avals(dtype, g=G, n=N, e=E):
    return (jax.ShapeDtypeStruct((g, n, e), dtype), jax.ShapeDtypeStruct((g, n), jnp.int32),
            jax.ShapeDtypeStruct((g, n), jnp.bool_))


def _grids(text):
    return [tuple(int(v) for v in m) for m in
            re.findall(r"grid_x = (\d+) : i32, grid_y = (\d+) : i32, grid_z = (\d+) : i32", text)]


def test_abstract_mesh_is_an_h100():
    mesh = lowering.gpu_abstract_mesh()
    assert mesh.abstract_device.platform == "cuda"
    assert "H100" in mesh.abstract_device.device_kind


def _pass1(x, a, v, k):
    means, counts = agg.cluster_means(x, a, v, k, interpret=False)
    return means, counts, agg.deviations(x, a, v, means, counts, interpret=False)


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float32])
def test_pass1_lowers_to_two_triton_calls(dtype):
    k = 512
    low = lowering.lower_for_gpu(lambda x, a, v: _pass1(x, a, v, k), *_avals(dtype))
    text = low.as_text()
    assert lowering.triton_call_count(text) == 2
    assert "httm_cluster_sums" in text and "httm_deviations" in text
    if not lowering.lowering_compiles_triton():
        # cluster tiles x blocks, then token tiles x blocks
        assert _grids(text) == [(k // 64, G, 1), (N // 128, G, 1)]
    out = low.out_info
    assert out[0].shape == (G, k, E) and out[0].dtype == jnp.float32
    assert out[2].shape == (G, N) and out[2].dtype == jnp.float32


def test_pass2_lowers_to_one_triton_call():
    k = 1280  # keys: 0.3 * n_b + 128 anchors
    outlier = jax.ShapeDtypeStruct((G, N), jnp.bool_)
    low = lowering.lower_for_gpu(
        lambda x, a, v, o: agg.centroids_without_outliers(x, a, v, o, k, interpret=False), *_avals(jnp.bfloat16),
        outlier)
    text = low.as_text()
    assert lowering.triton_call_count(text) == 1
    assert "httm_deviations" not in text


def test_triton_module_uses_tensor_core_dots():
    # The TTIR of the sums kernel contracts the one-hot with x by tt.dot on bf16 operands (three of them
    # for fp32 input: the exact hi/mid/lo split; a fourth counts the members), never a TF32 dot.
    mods = lowering.triton_modules(lambda x, a, v: _pass1(x, a, v, 64),
                                   *_avals(jnp.float32, g=8, n=300))
    assert len(mods) == 2
    sums, dev = mods
    assert sums.count("tt.dot") == 4 and "tf32" not in sums
    assert re.search(r"tt\.dot .*tensor<64x64xbf16>", sums)
    assert "tt.dot" not in dev


def test_whole_httm_aggregate_lowers_with_the_kernels():
    # h-ops' aggregation stage with config.aggregation="pallas", traced under the abstract H100 mesh: the
    # kernels pick native (non-interpret) mode by themselves. Per block class three distinct kernels
    # (q cluster sums, shared by passes 1 and 2; q deviations; k/v cluster sums, shared by k and v: jit
    # emits a function once per signature and calls it twice).
    from httm_jax.ops import HTTMConfig
    from httm_jax.ops import httm

    b, h, s, p, e = 1, 16, 1000, 1041, 64
    cfg = HTTMConfig(aggregation="pallas")
    qkv = jax.ShapeDtypeStruct((b, h, s * p, e), jnp.bfloat16)
    matched = jax.eval_shape(lambda q, k: httm.httm_match(q, k, num_frames=s, config=cfg), qkv, qkv)
    low = lowering.lower_for_gpu(
        lambda q, k, v, m: httm.httm_aggregate(q, k, v, m, num_frames=s, config=cfg), qkv, qkv, qkv, matched)
    classes = httm.httm_plan(s, p, h, cfg).classes
    assert len(classes) == 4
    assert lowering.triton_call_count(low.as_text()) == 3 * len(classes)
