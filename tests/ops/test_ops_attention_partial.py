"""Block attention with its softmax left open (httm_jax.ops.attention: attend_partial, combine_partial,
empty_partial, dense_partial, packed_partial): what the ring exchange of frame-sharded global attention
(httm_jax.ops.sharded.ring_exchange) combines one key block at a time into one running partial.

fp32, highest matmul precision (tests/_jax_env.py); blocks combined in any order equal the attention on all
keys up to summation order: <= 1e-6 for one step, <= 1e-5 relative through the chunked loops.
"""

import jax.numpy as jnp
import numpy as np
import pytest

from httm_jax.ops import attention as at


def _rand(r, *shape):
    return jnp.asarray(r.normal(size=shape), jnp.float32)


def test_partials_combine_to_attention():
    """attend_partial on two key blocks, combined (in either order, and with the empty partial), equals
    attend on all keys; a block whose keys are all masked contributes nothing."""
    r = np.random.default_rng(2)
    q, k, v = (_rand(r, 2, 3, n, 8) for n in (5, 9, 9))
    bias = jnp.asarray(np.where(r.uniform(size=(2, 3, 1, 9)) < 0.3, -np.inf, r.normal(size=(2, 3, 1, 9))),
                       jnp.float32)
    want = at.attend(q, k, v, bias)
    a = at.attend_partial(q, k[..., :4, :], v[..., :4, :], bias[..., :4])
    b = at.attend_partial(q, k[..., 4:, :], v[..., 4:, :], bias[..., 4:])
    for part in (at.combine_partial(a, b), at.combine_partial(b, a)):
        np.testing.assert_allclose(np.asarray(at.finish_partial(part, q.dtype)), np.asarray(want),
                                   rtol=1e-6, atol=1e-6)
    empty = at.empty_partial((2, 3, 5), 8)
    for got, want_t in zip(at.combine_partial(empty, a), a):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want_t))
    assert not np.asarray(at.finish_partial(empty, q.dtype)).any()
    masked = at.attend_partial(q, k[..., :4, :], v[..., :4, :], jnp.full((2, 3, 1, 4), -jnp.inf))
    np.testing.assert_allclose(np.asarray(at.finish_partial(at.combine_partial(masked, b), q.dtype)),
                               np.asarray(at.attend(q, k[..., 4:, :], v[..., 4:, :], bias[..., 4:])),
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("path,lq", [("one_step", 300), ("chunked", 256), ("chunked_ragged", 300)])
def test_dense_partial_two_blocks_in_place_equal_attention(monkeypatch, path, lq):
    """dense_partial over two key blocks, the second combined into the first (`into`), equals the attention
    on all keys: in one step, and in per-head query chunks of 64 rows (forced by small thresholds), where 300
    rows end in a ragged chunk that overlaps the one before it and must not combine those rows twice."""
    r = np.random.default_rng(3)
    q, k, v = _rand(r, 2, 2, lq, 8), _rand(r, 2, 2, 700, 8), _rand(r, 2, 2, 700, 8)
    bias = _rand(r, 2, 2, 700)
    want = at.attend(q, k, v, bias[:, :, None, :])
    if path != "one_step":  # logits over the one-step bound; 64-row chunks against a 300-key block
        monkeypatch.setattr(at, "SMALL_LOGITS_BYTES", 1)
        monkeypatch.setattr(at, "RAGGED_LOGITS_BYTES", 64 * 300 * 4)
    first = at.dense_partial(q, k[:, :, :300], v[:, :, :300], bias=bias[:, :, :300])
    both = at.dense_partial(q, k[:, :, 300:], v[:, :, 300:], bias=bias[:, :, 300:], into=first)
    np.testing.assert_allclose(np.asarray(at.finish_partial(both, q.dtype)), np.asarray(want),
                               rtol=1e-5, atol=1e-6)
    # one block alone (into=None starts from the empty partial) is attend_partial of that block
    alone = at.finish_partial(at.dense_partial(q, k, v, bias=bias), q.dtype)
    np.testing.assert_allclose(np.asarray(alone), np.asarray(want), rtol=1e-5, atol=1e-6)


def test_packed_partial_two_blocks_in_place_equal_packed_attention():
    """packed_partial over two key blocks combined in place equals packed_attention on all keys, for one
    batch element and for a batch of two with different used tiles; unused tiles finish to 0."""
    r = np.random.default_rng(4)
    tiles, tile = 4, 16
    k, v, bias = _rand(r, 1, 2, 700, 8), _rand(r, 1, 2, 700, 8), _rand(r, 1, 2, 700)
    qp = _rand(r, 1, tiles * tile, 8)
    heads, used = jnp.asarray([[0, 1, 1, 0]], jnp.int32), jnp.asarray([3], jnp.int32)
    want = np.asarray(at.packed_attention(qp, heads, used, k, v, bias=bias))

    def two_blocks(q, h, u, k, v, bias):
        first = at.packed_partial(q, h, u, k[:, :, :300], v[:, :, :300], bias=bias[:, :, :300])
        both = at.packed_partial(q, h, u, k[:, :, 300:], v[:, :, 300:], bias=bias[:, :, 300:], into=first)
        return np.asarray(at.finish_partial(both, q.dtype))

    got = two_blocks(qp, heads, used, k, v, bias)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert not got[:, 3 * tile:].any()  # the unused tile stays 0

    # batch of two: element 1 has other keys and queries and uses only its first 2 tiles (heads 1, 0)
    k2, v2, b2, q2 = _rand(r, 1, 2, 700, 8), _rand(r, 1, 2, 700, 8), _rand(r, 1, 2, 700), _rand(r, 1, tiles * tile, 8)
    heads2 = jnp.asarray([[1, 0, 0, 1]], jnp.int32)
    cat = lambda a, b: jnp.concatenate([a, b])  # noqa: E731
    got = two_blocks(cat(qp, q2), cat(heads, heads2), jnp.asarray([3, 2], jnp.int32), cat(k, k2), cat(v, v2),
                     cat(bias, b2))
    want2 = np.asarray(at.packed_attention(q2, heads2, jnp.asarray([2], jnp.int32), k2, v2, bias=b2))
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got[1], want2[0], rtol=1e-5, atol=1e-6)
    assert not got[1, 2 * tile:].any()
