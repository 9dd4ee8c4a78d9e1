"""Aggregator parity against the official PyTorch VGGT (golden outputs of the tiny random model).

Tolerance: fp32 with highest matmul precision, so the only differences are float32 rounding in a
different summation order: observed ~1e-6 of each tensor's scale (max |x| ~ 6-9) after 6 layers of
frame + global attention. We assert max |jax - torch| <= 1e-5 * max |torch| (the golden README's
"about 1e-5 relative"); a wrong quirk (eps, RoPE layout, pos-embed resize, token order) is >= 1e-3.
"""

import numpy as np
import pytest
import jax
import jax.numpy as jnp
from safetensors.numpy import load_file

from httm_jax.models.aggregator import Aggregator, segments, special_tokens
from httm_jax.models.rope import apply_rope_2d, grid_positions, rope_tables
from httm_jax.models.vggt import VGGTConfig
from httm_jax.weights.config import read_config
from httm_jax.weights.keys import from_torch_state_dict

RTOL = 1e-5


def rel_err(got, want):
    got, want = np.asarray(got), np.asarray(want)
    assert got.shape == want.shape, (got.shape, want.shape)
    return float(np.abs(got - want).max() / np.abs(want).max())


@pytest.fixture(scope="module")
def tiny(fixtures_dir):
    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_depth=False,
                                         enable_point=False, enable_track=False)
    sd = load_file(str(fixtures_dir / "tiny" / "weights.safetensors"))
    sd = {k: v for k, v in sd.items() if k.startswith(("aggregator.", "camera_head."))}
    params = from_torch_state_dict(sd, cfg)["params"]["aggregator"]
    return cfg, {"params": params}


def channels_last(images):
    return np.moveaxis(images, 2, -1)  # torch [B, S, 3, H, W] -> [B, S, H, W, 3]


def test_every_layer_crop_case(tiny, fixtures_dir):
    """Non-square 140x182 input: the pos-embed 37x37 grid is resized to 10x13 (antialiased bicubic)."""
    cfg, params = tiny
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    out = jax.jit(Aggregator(cfg, tuple(range(cfg.depth))).apply)(params, channels_last(case["images"]))
    assert sorted(out) == list(range(cfg.depth))
    for i in range(cfg.depth):
        assert out[i].shape == (1, 4, 5 + 10 * 13, 2 * cfg.embed_dim)
        assert rel_err(out[i], case[f"aggregator_layer{i}"]) < RTOL, i


def test_last_layer_square_case(tiny, fixtures_dir):
    """518x518: the 37x37 pos-embed is used as is; global attention runs over 2 * 1374 tokens (chunked)."""
    cfg, params = tiny
    case = np.load(fixtures_dir / "tiny" / "case_square.npz")
    out = jax.jit(Aggregator(cfg, (cfg.depth - 1,)).apply)(params, channels_last(case["images"]))
    assert list(out) == [cfg.depth - 1]
    assert rel_err(out[cfg.depth - 1], case["aggregator_last"]) < RTOL


def test_only_requested_layers_are_returned(tiny, fixtures_dir):
    cfg, params = tiny
    case = np.load(fixtures_dir / "tiny" / "case_crop.npz")
    images = channels_last(case["images"])[:, :2]  # 2 frames: frame 0 and one "other" frame
    fn = jax.jit(Aggregator(cfg, (2, 0)).apply)
    out = fn(params, images)
    assert sorted(out) == [0, 2]
    # Two scans: layers 0 (writing layer 0 into a one-slot buffer, the layers read but the last) and 1..2 (no
    # buffer: layer 2 is the final carry); layers after the last requested one never run; nothing stacks more.
    jaxpr = jax.make_jaxpr(Aggregator(cfg, (2, 0)).apply)(params, images)
    carry = (2, 135, cfg.embed_dim)
    scans = [e for e in jaxpr.jaxpr.eqns if e.primitive.name == "scan"
             and sum(v.aval.shape == carry for v in e.outvars) == 2]  # the depth loop's: not DINO's
    assert [e.params["length"] for e in scans] == [1, 2]
    stacked = [[v.aval.shape for v in e.outvars if v.aval.ndim > 3] for e in scans]
    assert stacked == [[(1, 1, 2, 135, 2 * cfg.embed_dim)], []]


def test_bad_output_layer(tiny):
    cfg, params = tiny
    with pytest.raises(ValueError, match="out of range"):
        Aggregator(cfg, (cfg.depth,)).apply(params, jnp.zeros((1, 1, 28, 28, 3)))


def test_special_tokens_frame0_vs_others():
    tok = jnp.stack([jnp.full((1, 3), 1.0), jnp.full((1, 3), 2.0)])[None]  # [1, 2, 1, 3]
    out = special_tokens(tok, batch=2, frames=3)
    assert out.shape == (2, 3, 1, 3)
    np.testing.assert_array_equal(out[:, 0], 1.0)
    np.testing.assert_array_equal(out[:, 1:], 2.0)
    out1 = special_tokens(tok, batch=1, frames=1)
    np.testing.assert_array_equal(out1, tok[:, :1])


def test_segments():
    assert segments(4, (False,) * 4) == [(0, 4)]
    assert segments(5, (False, True, True, False, False)) == [(0, 1), (1, 3), (3, 5)]
    assert segments(6, (None,) * 6, ends=(0, 2, 3, 5)) == [(0, 1), (1, 3), (3, 4), (4, 6)]
    assert segments(5, (False, True, True, False, False), ends=(1, 4)) == [(0, 1), (1, 2), (2, 3), (3, 5)]


def test_rope_positions_and_relative_property():
    pos = grid_positions(2, 3, 5)
    assert pos.shape == (11, 2)
    np.testing.assert_array_equal(pos[:5], 0)
    np.testing.assert_array_equal(pos[5:], [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]])
    e = 16
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(1, 1, 1, e)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 1, 1, e)), jnp.float32)
    a = jnp.array([[3, 5], [7, 2], [0, 0]])
    b = a + jnp.array([2, -1])  # the same offset for every pair
    ca, sa = rope_tables(a, e)
    cb, sb = rope_tables(b, e)
    # rotations preserve norms, and q.k after rotation depends only on the position difference
    qa = apply_rope_2d(jnp.broadcast_to(q, (1, 1, 3, e)), ca, sa)
    np.testing.assert_allclose(jnp.linalg.norm(qa, axis=-1), jnp.linalg.norm(q), rtol=1e-5)
    kb = apply_rope_2d(jnp.broadcast_to(k, (1, 1, 3, e)), cb, sb)
    dots = jnp.sum(qa * kb, axis=-1)[0, 0]
    np.testing.assert_allclose(dots, dots[0], rtol=1e-4, atol=1e-5)
    # first pair of the row half turns by angle row * 1 (inv_freq[0] = 1): check one rotation by hand
    x = jnp.zeros((1, 1, 1, e)).at[..., 0].set(1.0)
    c1, s1 = rope_tables(jnp.array([[2, 0]]), e)
    y = apply_rope_2d(x, c1, s1)[0, 0, 0]
    np.testing.assert_allclose(y[0], np.cos(2.0), rtol=1e-6)
    np.testing.assert_allclose(y[e // 4], np.sin(2.0), rtol=1e-6)  # paired with d + F/2, F = E/2
