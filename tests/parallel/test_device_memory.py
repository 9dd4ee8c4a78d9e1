"""The memory-plan estimate and the fit check told before compiling (httm_jax.parallel.device_memory)."""

import dataclasses

import jax
import jax.numpy as jnp
import pytest

from httm_jax.parallel import device_memory as dm
from httm_jax.models.vggt import VGGTConfig
from httm_jax.ops.config import HTTMConfig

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


def test_the_per_device_plan_of_a_sharded_run():
    """Frames over D devices: the weights on every device, S / D frames' bytes, and the largest all-gather of
    one global layer (the merged keys / values of the whole sequence: parallel.comm's result sizes)."""
    from httm_jax.parallel.comm import communication_bytes

    cfg = VGGTConfig(enable_track=False, dtype="bfloat16", kept_layers_dtype="bfloat16", merge=HTTMConfig())
    per = dm.PER_FRAME_BYTES[("bfloat16", "bfloat16", False, True)]
    gather = communication_bytes(cfg, 8000, 28, 37, "httm", 8)["all_gather_bytes"]
    assert 0.25 * 2 * 8000 * 1041 * 1024 * 2 < gather < 0.35 * 2 * 8000 * 1041 * 1024 * 2   # kv 0.3 of k and v
    assert dm.gathered_bytes(cfg, 8000, 392, 518, 8) == gather
    assert dm.estimate_bytes(cfg, _params(2 * GB), 8000, 392, 518, devices=8) == 2 * GB + 1000 * per + gather
    dense = dataclasses.replace(cfg, merge=None)
    assert dm.gathered_bytes(dense, 8000, 392, 518, 8) == 2 * 8000 * 1041 * 1024 * 2   # every k and v, bf16
    some = dataclasses.replace(cfg, merge_layers=(0, 1))                 # the other layers gather every k, v
    assert dm.gathered_bytes(some, 8000, 392, 518, 8) == dm.gathered_bytes(dense, 8000, 392, 518, 8)
    assert dm.estimate_bytes(dataclasses.replace(cfg, frame_axis="frames"), _params(0), 10, 392, 518) == \
        dm.estimate_bytes(cfg, _params(0), 10, 392, 518)                 # `devices` says the split, not the config
    with pytest.raises(ValueError, match="multiple of the device count"):
        dm.estimate_bytes(cfg, _params(0), 10, 392, 518, devices=3)


def test_plan_devices_shards_only_when_one_device_does_not_hold_the_frames():
    cfg = VGGTConfig(enable_track=False, dtype="bfloat16", kept_layers_dtype="bfloat16", merge=HTTMConfig())
    w, card = _params(2 * GB), 80 * GB
    limit = int(0.92 * card)
    kw = dict(local=8, accelerators=8, limit=limit, card=card)
    assert dm.plan_devices(cfg, w, 1000, 392, 518, **kw) == 1                       # ~40 GB: one H100 holds them
    assert dm.plan_devices(cfg, w, 8000, 392, 518, **kw) == 8                       # one does not: all 8
    assert dm.plan_devices(cfg, w, 1000, 392, 518, 2, **kw) == 2                    # asked for
    assert dm.plan_devices(cfg, w, 8000, 392, 518, local=1, accelerators=0) == 1   # a CPU: nothing changes
    with pytest.raises(ValueError, match=r"8001 frames do not split over 8 devices.*multiple of the device count"
                                         r".*one device does not hold them.*Use 8000 or 8008 frames") as e:
        dm.plan_devices(cfg, w, 8001, 392, 518, **kw)
    assert str(e.value).endswith("a device count that divides 8001 (--devices 1 / 3 / 7)")
    with pytest.raises(ValueError, match="devices=9: this process has 8 device"):
        dm.plan_devices(cfg, w, 900, 392, 518, 9, **kw)
    with pytest.raises(ValueError, match="devices=0"):
        dm.plan_devices(cfg, w, 900, 392, 518, 0, **kw)
    with pytest.raises(dm.DeviceMemoryError, match=r"\(2000 a device over 8 devices\).*frames fit a device"):
        dm.plan_devices(cfg, w, 16000, 392, 518, **kw)                             # too many even on 8
    with pytest.raises(dm.DeviceMemoryError):
        dm.plan_devices(cfg, w, 8000, 392, 518, 1, **kw)                            # forced onto one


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
