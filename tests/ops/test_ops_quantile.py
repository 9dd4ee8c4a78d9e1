"""Global outlier threshold: the radix histogram against the exact (sort / top_k) answer.

With the default digits (16, 15) all 31 bits are resolved in two passes: exact. With coarser digits the
bound under test is count(valid & dev > tau) <= budget, with a rank error budget - count of at most the
number of valid values in the final histogram bin (a relative width of 2**-(sum(bits) - 8)).
"""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from httm_jax.ops import quantile as qt


def _data(kind, b=3, m=40000, seed=0):
    rng = np.random.RandomState(seed)
    if kind == "halfnormal":       # three rows on very different scales
        v = np.abs(rng.randn(b, m)) * np.array([1.0, 30.0, 1e-3] * b)[:b, None]
    elif kind == "lognormal":      # heavy tail
        v = rng.lognormal(0, 2, (b, m))
    elif kind == "clustered":      # most mass in a narrow range: many values share the coarse bins
        v = 1.0 + 1e-3 * rng.rand(b, m)
    elif kind == "ties":           # few distinct values, zeros (singletons) included
        v = rng.randint(0, 5, (b, m)) * 0.25
    else:
        raise ValueError(kind)
    valid = rng.rand(b, m) > 0.1
    return v.astype(np.float32), valid


def _count_above(v, valid, tau):
    return ((v > tau[:, None]) & valid).sum(axis=1)


@pytest.mark.parametrize("kind", ["halfnormal", "lognormal", "clustered", "ties"])
@pytest.mark.parametrize("ratio", [0.0, 0.001, 0.1, 0.5])
@pytest.mark.parametrize("bits", [(11, 11), (8, 6)])
def test_coarse_histogram_rank_error_is_bounded(kind, ratio, bits):
    v, valid = _data(kind)
    budget = int(round(ratio * v.shape[1]))
    args = (jnp.asarray(v), jnp.asarray(valid))
    tau_h = np.asarray(qt.histogram_threshold(*args, budget=budget, bits=bits))
    tau_e = np.asarray(qt.exact_threshold(*args, budget=budget))
    above, in_bin = map(np.asarray, qt.histogram_final_bin(*args, budget=budget, bits=bits))
    c_h = _count_above(v, valid, tau_h)
    c_e = _count_above(v, valid, tau_e)
    assert np.all(c_h <= budget)
    np.testing.assert_array_equal(c_h, above)
    assert np.all(budget - c_h <= in_bin)
    assert np.all(c_h <= c_e + in_bin) and np.all(c_e <= budget)
    if kind in ("halfnormal", "lognormal") and bits == (11, 11):
        # continuous data: the final bin holds few values, so the rank error is tiny
        assert np.all(budget - c_h <= max(2, 1e-3 * budget))
    # tau lies within one final bin above the exact quantile
    finite = np.isfinite(tau_e)
    assert np.all(tau_h[finite] >= tau_e[finite])
    assert np.all(tau_h[finite] <= tau_e[finite] * (1 + 2.0 ** -(sum(bits) - 9)) + 1e-30)


@pytest.mark.parametrize("kind", ["halfnormal", "lognormal", "clustered", "ties"])
@pytest.mark.parametrize("bits", [(16, 15), (11, 10, 10)])
def test_all_31_bits_is_exact(kind, bits):
    v, valid = _data(kind, seed=1)
    args = (jnp.asarray(v), jnp.asarray(valid))
    for budget in (0, 1, 777, 20000):
        tau_h = qt.histogram_threshold(*args, budget=budget, bits=bits)
        tau_e = qt.exact_threshold(*args, budget=budget)
        np.testing.assert_array_equal(np.asarray(tau_h), np.asarray(tau_e))
        _, in_bin = qt.histogram_final_bin(*args, budget=budget, bits=bits)
        assert np.all(np.asarray(in_bin) <= np.asarray(in_bin).max())


@pytest.mark.parametrize("kind", ["halfnormal", "lognormal", "clustered"])
def test_ge_threshold_selects_what_top_k_selects(kind):
    # select_outliers' convention: dev [B, H*M] with -inf for slots that can never be outliers, dev >= tau.
    v, valid = _data(kind, b=2, m=30000, seed=3)
    dev = jnp.where(jnp.asarray(valid) & (jnp.asarray(v) > 0), jnp.asarray(v), -jnp.inf)
    budget = 3000
    tau = qt.histogram_threshold_ge(dev, budget)
    sel = np.asarray(dev >= tau[:, None])
    vals, idx = jax.lax.top_k(dev, budget)
    top = np.zeros(sel.shape, bool)
    top[np.arange(2)[:, None], np.asarray(idx)] = True
    if kind == "clustered":  # float32 ties at the boundary: only values above the tie are taken
        tau_e = np.asarray(qt.exact_threshold(jnp.where(dev > 0, dev, 0.0), dev > 0, budget=budget))
        np.testing.assert_array_equal(sel, np.asarray(dev) > tau_e[:, None])
        assert np.all(sel.sum(1) <= budget) and np.all(sel <= top)
    else:
        np.testing.assert_array_equal(sel, top)


def test_distinct_values_give_the_budget_exactly():
    v, valid = _data("halfnormal", seed=2)
    budget = 4321
    tau = np.asarray(qt.exact_threshold(jnp.asarray(v), jnp.asarray(valid), budget=budget))
    np.testing.assert_array_equal(_count_above(v, valid, tau), budget)


def test_edge_budgets_and_invalid_slots():
    v = np.array([[3.0, 1.0, 2.0, 100.0], [0.0, 0.0, 5.0, 1.0]], np.float32)
    valid = np.array([[True, True, True, False], [True, True, True, True]])
    for fn in (qt.exact_threshold, qt.histogram_threshold):
        tau0 = np.asarray(fn(jnp.asarray(v), jnp.asarray(valid), budget=0))
        assert np.all(_count_above(v, valid, tau0) == 0)
        assert tau0[0] >= 3.0 and tau0[0] < 100.0    # the invalid 100 is ignored
        tau_all = np.asarray(fn(jnp.asarray(v), jnp.asarray(valid), budget=4))
        assert tau_all[0] == -np.inf                 # budget >= valid count: every valid slot
        tau2 = np.asarray(fn(jnp.asarray(v), jnp.asarray(valid), budget=2))
        assert _count_above(v, valid, tau2)[1] == 2 and 0.0 <= tau2[1] < 1.0   # 5 and 1 above the zeros


def test_bad_arguments():
    v = jnp.zeros((2, 8))
    with pytest.raises(ValueError, match="budget"):
        qt.histogram_threshold(v, budget=-1)
    with pytest.raises(ValueError, match="bits"):
        qt.histogram_threshold(v, budget=1, bits=(20, 11))
    with pytest.raises(ValueError, match="bits"):
        qt.histogram_threshold(v, budget=1, bits=(16, 16))
    with pytest.raises(ValueError, match="values must be"):
        qt.histogram_threshold(v[0], budget=1)
