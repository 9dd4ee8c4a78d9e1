"""VGGT-1B: the abstract params tree of the default config takes exactly the released checkpoint's keys.

Nothing is allocated: the tree comes from jax.eval_shape, the keys and shapes from vggt_1b_keys.json.
"""

import json

import jax
import numpy as np
import pytest

from httm_jax.models.vggt import VGGTConfig, abstract_params
from httm_jax.weights.keys import CheckpointMismatchError, key_mapping

N_KEYS = 1797
N_PARAMS = 1_256_537_516


@pytest.fixture(scope="module")
def keys_1b(fixtures_dir):
    return {k: tuple(v) for k, v in json.loads((fixtures_dir / "vggt_1b_keys.json").read_text()).items()}


@pytest.fixture(scope="module")
def target_1b():
    return abstract_params(VGGTConfig())


def test_every_1b_key_maps(keys_1b, target_1b):
    leaves = jax.tree_util.tree_leaves(target_1b)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in leaves)
    mapping = key_mapping(target_1b, keys_1b)  # raises listing every missing / unexpected / mis-shaped key
    assert len(keys_1b) == len(mapping) == N_KEYS
    assert sum(int(np.prod(x.shape)) for x in leaves) == N_PARAMS
    assert sum(int(np.prod(s)) for s in keys_1b.values()) == N_PARAMS
    # spot checks of the layout rules
    assert mapping["aggregator.frame_blocks.23.attn.qkv.weight"].path == (
        "aggregator", "frame_blocks", "attn", "qkv", "kernel")
    assert mapping["aggregator.frame_blocks.23.attn.qkv.weight"].index == 23
    assert mapping["aggregator.patch_embed.patch_embed.proj.weight"].transform == "conv"
    assert mapping["camera_head.poseLN_modulation.1.weight"].path[:2] == ("camera_head", "poseLN_modulation_1")


def test_heads_disabled_drop_their_keys(keys_1b):
    cfg = VGGTConfig(enable_depth=False, enable_point=False, enable_track=False)
    target = abstract_params(cfg)
    assert set(target["params"]) == {"aggregator", "camera_head"}
    kept = {k: v for k, v in keys_1b.items() if k.startswith(("aggregator.", "camera_head."))}
    assert len(key_mapping(target, kept)) == len(kept)
    with pytest.raises(CheckpointMismatchError, match="unexpected"):
        key_mapping(target, keys_1b)
