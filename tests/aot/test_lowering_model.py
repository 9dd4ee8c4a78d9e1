"""The whole VGGT, with its GPU branches selected, lowers for an H100 on a CPU-only machine.

Under `lowering.lower_for_gpu` (an abstract H100 mesh) `ops.backend.targets_gpu()` is True, so the traced
program is the one a GPU runs: cuDNN flash attention (bf16), the padded HTTM attention and the native Pallas
aggregation kernels (Triton custom calls). Params are abstract (jax.eval_shape): nothing is allocated.
Also: the per-key bias that `_cudnn` folds into two extra feature columns gives the same attention.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.aot import lowering
from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params
from httm_jax.weights.config import read_config
from httm_jax.ops import attention
from httm_jax.utils.backend import targets_gpu
from httm_jax.ops.config import HTTMConfig


def _skip_unless_lowerable():
    if lowering.lowering_compiles_triton():
        from jax._src.lib import triton

        if not triton.has_compilation_handler("cuda"):
            pytest.skip("this jaxlib (> 0.10.2) compiles Triton while lowering and needs the jax CUDA plugin")
    if not lowering.cudnn_lowering_supported():
        pytest.skip("this jax's cuDNN attention cannot be lowered without a GPU (its version query moved)")


def _tiny(fixtures_dir, **kw):
    return read_config(fixtures_dir / "tiny" / "config.json", enable_track=False,
                                          dtype="bfloat16", **kw)


def test_abstract_gpu_mesh_selects_the_gpu_branches():
    assert not targets_gpu()  # the suite runs on CPU
    with jax.sharding.use_abstract_mesh(lowering.gpu_abstract_mesh()):
        assert targets_gpu()
    with jax.default_device(jax.devices("cpu")[0]):
        assert not targets_gpu()


# dense: frame attention, global attention and the camera trunk are cuDNN; HTTM: the global attention is the
# Pallas packed flash-attention kernel (work in proportion to the rows each head uses), so cuDNN runs
# the frame attention and the camera trunk, and Triton the 8 aggregation kernels + the attention kernel.
# The aggregator has two scan bodies (up to the second-to-last layer read, and the rest), each with its own
# cuDNN calls; the camera trunk has one. Kernels inside functions the bodies share are one call site in the
# module text, so a body's 9 Triton kernels count at least 9 times.
@pytest.mark.parametrize("merge, cudnn_calls, triton_calls", [(None, 2 * 2 + 1, 0), (HTTMConfig(), 2 + 1, 9)])
def test_tiny_model_lowers_for_h100(fixtures_dir, merge, cudnn_calls, triton_calls):
    _skip_unless_lowerable()
    cfg = _tiny(fixtures_dir, merge=merge)
    images = jax.ShapeDtypeStruct((1, 4, 140, 182, 3), jnp.float32)
    low = lowering.lower_for_gpu(VGGT(cfg).apply, abstract_params(cfg), images)
    text = low.as_text()
    # no XLA softmax fallback: every attention is cuDNN or the packed Pallas kernel
    assert lowering.cudnn_call_count(text) == cudnn_calls
    assert (lowering.triton_call_count(text) >= triton_calls) if triton_calls else not lowering.triton_call_count(text)
    assert low.out_info["depth"].shape == (1, 4, 140, 182, 1)


def test_proportional_attention_lowers_for_h100(fixtures_dir):
    _skip_unless_lowerable()
    cfg = _tiny(fixtures_dir, merge=HTTMConfig(proportional_attention=True), enable_depth=False,
                enable_point=False)
    images = jax.ShapeDtypeStruct((1, 3, 70, 98, 3), jnp.float32)
    text = lowering.lower_for_gpu(VGGT(cfg).apply, abstract_params(cfg), images).as_text()
    assert lowering.cudnn_call_count(text) >= 2 and lowering.triton_call_count(text) > 0


@pytest.mark.slow
def test_vggt_1b_httm_lowers_for_h100_at_8_frames():
    # the check: VGGT-1B, bf16, HTTM (paper defaults), 8 frames at 518x392
    _skip_unless_lowerable()
    cfg = VGGTConfig(enable_track=False, dtype="bfloat16", merge=HTTMConfig())
    images = jax.ShapeDtypeStruct((1, 8, 392, 518, 3), jnp.float32)
    text = lowering.lower_for_gpu(VGGT(cfg).apply, abstract_params(cfg), images).as_text()
    assert lowering.triton_call_count(text) >= 9       # 8 aggregation kernels + the packed attention kernel
    assert lowering.cudnn_call_count(text) >= 2        # frame attention, camera trunk


def test_folded_key_bias_equals_the_bias(monkeypatch):
    # _cudnn's per-key bias folding, run through jax's XLA attention (cuDNN needs a GPU): same result as
    # the plain bias, in bf16 within bf16 rounding.
    real = jax.nn.dot_product_attention
    monkeypatch.setattr(jax.nn, "dot_product_attention",
                        lambda *a, implementation=None, **kw: real(*a, implementation="xla", **kw))
    kq, kk, kv, kb = jax.random.split(jax.random.PRNGKey(0), 4)
    b, h, lq, lk, e = 1, 2, 24, 40, 64
    q = jax.random.normal(kq, (b, h, lq, e), jnp.float32)
    k = jax.random.normal(kk, (b, h, lk, e), jnp.float32)
    v = jax.random.normal(kv, (b, h, lk, e), jnp.float32)
    bias = jnp.log(jax.random.randint(kb, (b, h, 1, lk), 1, 3840).astype(jnp.float32))
    want = attention.attend(q, k, v, bias)
    got = attention._cudnn(q.astype(jnp.bfloat16), k.astype(jnp.bfloat16), v.astype(jnp.bfloat16), bias)
    assert got.shape == want.shape and got.dtype == jnp.bfloat16
    ref_bf16 = attention.attend(q.astype(jnp.bfloat16), k.astype(jnp.bfloat16), v.astype(jnp.bfloat16), bias)
    err = float(jnp.max(jnp.abs(got.astype(jnp.float32) - ref_bf16.astype(jnp.float32))))
    assert err < 2e-2, err
    assert float(jnp.max(jnp.abs(got.astype(jnp.float32) - want))) < 5e-2
    # a full [B, H, Lq, Lk] bias goes to cuDNN as it is
    full = jnp.broadcast_to(bias, (b, h, lq, lk))
    got_full = attention._cudnn(q.astype(jnp.bfloat16), k.astype(jnp.bfloat16), v.astype(jnp.bfloat16), full)
    np.testing.assert_allclose(np.asarray(got_full, np.float32), np.asarray(ref_bf16, np.float32), atol=2e-2)
    assert math.isfinite(err)


@pytest.mark.slow
def test_offloaded_kept_layers_go_to_pinned_host_for_h100(fixtures_dir):
    # VGGTConfig(offload_kept_layers=True) puts each layer the heads read in host memory as it is produced
    _skip_unless_lowerable()
    images = jax.ShapeDtypeStruct((1, 2, 70, 98, 3), jnp.float32)
    texts = {}
    for offload in (False, True):
        cfg = _tiny(fixtures_dir, offload_kept_layers=offload, dpt_frames_chunk=1)
        texts[offload] = lowering.lower_for_gpu(VGGT(cfg).apply, abstract_params(cfg), images).as_text()
    placed = [line for line in texts[True].splitlines() if "annotate_device_placement" in line]
    host = [line for line in placed if '_xla_buffer_placement = "pinned_host"' in line]
    assert host and "pinned_host" not in texts[False]
    n_kept = len(set(_tiny(fixtures_dir).output_layers()))
    p_tok, c2 = 40, 2 * cfg.embed_dim
    assert sum(f"tensor<1x2x{p_tok}x{c2}x" in line for line in host) == n_kept  # each kept layer, once
    assert len(host) == n_kept                                                 # and nothing else
    # the heads read device copies of what each needs, never a whole layer: the camera tokens [1, 2, 1, 2C]
    # and, per DPT step, one frame of each of its 4 layers [1, P, 2C] (2 heads x 4 layers)
    device = [line for line in placed if '_xla_buffer_placement = "device"' in line]
    assert sum(f"tensor<1x2x1x{c2}x" in line for line in device) == 1
    assert sum(f"tensor<1x{p_tok}x{c2}x" in line for line in device) == 8
    assert len(device) == 9
