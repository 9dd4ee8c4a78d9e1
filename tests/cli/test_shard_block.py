"""reconstruct --devices with HTTM: the temporal block the sharded run uses is the one logged and recorded."""

import dataclasses

from httm_jax.cli.reconstruct import _merge_within_shards
from httm_jax.models.vggt import VGGTConfig
from httm_jax.ops.config import HTTMConfig


def _config(block):
    return dataclasses.replace(VGGTConfig(), merge=dataclasses.replace(HTTMConfig(), temporal_block=block))


def test_block_larger_than_a_device_is_lowered_and_said():
    lines = []
    out = _merge_within_shards(_config(30), 8, 2, lines.append)       # 4 frames a device: one group each
    assert out.merge.temporal_block == 4
    assert len(lines) == 1 and "30 -> 4" in lines[0] and "one device would group 8" in lines[0]


def test_block_not_dividing_a_device_is_lowered_and_said():
    lines = []
    out = _merge_within_shards(_config(3), 8, 2, lines.append)
    assert out.merge.temporal_block == 2 and "3 -> 2" in lines[0]


def test_block_dividing_a_device_is_kept_silently():
    lines = []
    cfg = _config(2)
    assert _merge_within_shards(cfg, 8, 2, lines.append) is cfg and not lines
    dense = dataclasses.replace(cfg, merge=None)
    assert _merge_within_shards(dense, 8, 2, lines.append) is dense and not lines
