"""The memory-plan estimate and the fit check told before compiling (httm_jax.parallel.device_memory)."""

import jax
import jax.numpy as jnp
import pytest

from httm_jax.parallel import device_memory as dm
from httm_jax.models.vggt import VGGTConfig

GB = 10**9


def _params(nbytes):
    return {"params": {"w": jax.ShapeDtypeStruct((nbytes // 2,), jnp.bfloat16)}}


def test_estimate_is_weights_plus_the_plans_bytes_per_frame():
    cfg = VGGTConfig(enable_track=False, dtype="bfloat16", kept_layers_dtype="bfloat16",
                     mlp_chunk_tokens=32768)
    per = dm.PER_FRAME_BYTES[("bfloat16", "bfloat16", False, True)]
    assert dm.estimate_bytes(cfg, _params(2 * GB), 1000, 392, 518) == 2 * GB + 1000 * per
    # a frame of 518x518 has 1374 tokens instead of 1041
    assert dm.estimate_bytes(cfg, _params(0), 10, 518, 518) == int(10 * per * 1374 / 1041)
    assert dm.estimate_bytes(VGGTConfig(enable_track=False), _params(0), 10, 392, 518) is None  # fp32: unmeasured
    sharded = VGGTConfig(enable_track=False, dtype="bfloat16", kept_layers_dtype="bfloat16", mlp_chunk_tokens=32768,
                         frame_axis="frames")
    assert dm.estimate_bytes(sharded, _params(0), 10, 392, 518) is None      # per-device plan unknown


def test_off_gpu_there_is_no_check():
    cfg = VGGTConfig(enable_track=False, dtype="bfloat16")
    assert dm.check_fits(cfg, _params(GB), 10**6, 392, 518) is None   # the suite runs on CPU


def test_a_run_over_the_allocators_share_names_the_fraction():
    cfg = VGGTConfig(enable_track=False, dtype="bfloat16", kept_layers_dtype="bfloat16", mlp_chunk_tokens=32768)
    need = dm.estimate_bytes(cfg, _params(2 * GB), 1000, 392, 518)
    card = 85 * GB
    assert dm.check_fits(cfg, _params(2 * GB), 1000, 392, 518, limit=need, card=card) == need
    if need < 0.9 * card:
        with pytest.raises(dm.DeviceMemoryError, match="XLA_PYTHON_CLIENT_MEM_FRACTION=0"):
            dm.check_fits(cfg, _params(2 * GB), 1000, 392, 518, limit=need - 1, card=card)


def test_a_run_over_the_card_says_how_many_frames_fit():
    cfg = VGGTConfig(enable_track=False, dtype="bfloat16")
    with pytest.raises(dm.DeviceMemoryError, match=r"about \d+ frames fit; use offload_kept_layers=True") as e:
        dm.check_fits(cfg, _params(2 * GB), 10000, 392, 518, limit=60 * GB, card=85 * GB)
    assert "kept_layers_dtype='bfloat16'" in str(e.value)


def test_the_cli_sets_the_fraction_unless_the_user_did(monkeypatch):
    monkeypatch.delenv("XLA_PYTHON_CLIENT_MEM_FRACTION", raising=False)
    dm.default_mem_fraction()
    import os

    assert os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"] == dm.MEM_FRACTION
    monkeypatch.setenv("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.5")
    dm.default_mem_fraction()
    assert os.environ["XLA_PYTHON_CLIENT_MEM_FRACTION"] == "0.5"
