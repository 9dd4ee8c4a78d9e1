"""HTTM / FastVGGT inside the VGGT port: one config switch, same keys and shapes, exactness checks.

Tolerances: the ratio-0 HTTM path reorders keys and queries before the same softmax, so it equals dense up
to float32 summation order (observed ~1e-6 relative on tokens); the bound 1e-5 is the golden's token bound.
"""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file

from httm_jax import FastVGGTConfig, HTTMConfig
from httm_jax.models.vggt import VGGT, VGGTConfig
from httm_jax.weights.config import read_config
from httm_jax.weights.keys import from_torch_state_dict

# small enough to compile fast, ragged enough to exercise every block class (10x13 patches, 3 frames)
SMALL_HTTM = HTTMConfig(spatial_block=32, temporal_block=2)


def rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.fixture(scope="module")
def tiny(fixtures_dir):
    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_track=False)
    sd = {k: v for k, v in load_file(str(fixtures_dir / "tiny" / "weights.safetensors")).items()
          if not k.startswith("track_head")}
    params = from_torch_state_dict(sd, cfg)
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    images = np.moveaxis(case["images"], 2, -1)[:, :3]  # [1, 3, 140, 182, 3]
    dense = jax.jit(lambda p, x: VGGT(cfg).apply(p, x, return_aggregator=True))(params, images)
    return cfg, params, images, dense


def run(cfg, params, images, **kw):
    return jax.jit(lambda p, x: VGGT(cfg).apply(p, x, return_aggregator=True, **kw))(params, images)


def test_merge_layers_empty_is_exactly_dense(tiny):
    cfg, params, images, dense = tiny
    out = run(dataclasses.replace(cfg, merge=SMALL_HTTM, merge_layers=()), params, images)
    for key in ("pose_enc", "depth", "world_points"):
        np.testing.assert_array_equal(out[key], dense[key])


def test_zero_ratios_equal_dense(tiny):
    cfg, params, images, dense = tiny
    zero = dataclasses.replace(SMALL_HTTM, q_merge_ratio=0.0, kv_merge_ratio=0.0, q_outlier_ratio=0.0)
    out = run(dataclasses.replace(cfg, merge=zero), params, images)
    for layer, tokens in dense["aggregator"].items():
        assert rel(out["aggregator"][layer], tokens) < 1e-5, layer
    assert rel(out["pose_enc"], dense["pose_enc"]) < 1e-5
    assert rel(out["depth"], dense["depth"]) < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("merge", [SMALL_HTTM, HTTMConfig(), FastVGGTConfig()],
                         ids=["httm_small_blocks", "httm_paper_defaults", "fastvggt"])
def test_merge_configs_compile_finite_same_keys(tiny, merge):
    cfg, params, images, dense = tiny
    c = dataclasses.replace(cfg, merge=merge, merge_layers=(0, 2, 3))
    out = run(c, params, images, return_stats=True)
    assert set(out) - {"merge_stats"} == set(dense)
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        assert out[key].shape == dense[key].shape, key
        assert np.isfinite(np.asarray(out[key])).all(), key
    stats = out["merge_stats"]
    np.testing.assert_array_equal(stats["layer"], [0, 2, 3])
    if isinstance(merge, HTTMConfig):
        h = cfg.num_heads
        assert stats["q_kept"].shape == (3, 1, h) and stats["outliers"].shape == (3, 1, h)
        q = np.asarray(stats["q_merge_quality"])
        assert np.all((q >= -1) & (q <= 1))
        # the merged model moves away from dense, but stays close at these ratios
        assert 0 < rel(out["pose_enc"], dense["pose_enc"]) < 0.5


@pytest.mark.slow
def test_one_trace_per_shape_and_config(tiny):
    cfg, params, images, _ = tiny
    c = dataclasses.replace(cfg, merge=SMALL_HTTM)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def apply(p, x):
        return VGGT(c).apply(p, x)["pose_enc"]

    a = apply(params, images)
    b = apply(params, images + 0.0)
    np.testing.assert_array_equal(a, b)  # deterministic, bit for bit


@pytest.mark.slow
def test_bfloat16_mode_with_merging(tiny):
    cfg, params, images, dense = tiny
    c = dataclasses.replace(cfg, merge=SMALL_HTTM, dtype="bfloat16")
    out = run(c, params, images)
    assert out["depth"].dtype == jnp.float32
    assert np.isfinite(np.asarray(out["depth"])).all()
    assert rel(out["pose_enc"], dense["pose_enc"]) < 0.5
