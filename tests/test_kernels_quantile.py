"""Global outlier threshold: the radix-histogram approximation against the exact (sort) answer.

The bound under test: count(valid & dev > tau) <= budget, and the rank error budget - count is at most
the number of valid values in the final histogram bin (a relative width of 2**-14 with the default
11 + 11 bits). With 31 bits resolved (bits=(11, 10, 10)) the threshold is exact.
"""

import numpy as np
import pytest

import jax.numpy as jnp

from httm_jax.kernels import quantile as qt


def _data(kind, b=3, m=40000, seed=0):
    rng = np.random.RandomState(seed)
    if kind == "halfnormal":       # three rows on very different scales
        v = np.abs(rng.randn(b, m)) * np.array([1.0, 30.0, 1e-3])[:, None]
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
def test_histogram_rank_error_is_bounded(kind, ratio):
    v, valid = _data(kind)
    budget = int(round(ratio * v.shape[1]))
    tau_h = np.asarray(qt.histogram_threshold(jnp.asarray(v), jnp.asarray(valid), budget=budget))
    tau_e = np.asarray(qt.exact_threshold(jnp.asarray(v), jnp.asarray(valid), budget=budget))
    above, in_bin = map(np.asarray, qt.histogram_final_bin(jnp.asarray(v), jnp.asarray(valid), budget=budget))
    c_h = _count_above(v, valid, tau_h)
    c_e = _count_above(v, valid, tau_e)
    assert np.all(c_h <= budget)
    np.testing.assert_array_equal(c_h, above)
    assert np.all(budget - c_h <= in_bin)
    assert np.all(c_h <= c_e + in_bin) and np.all(c_e <= budget)
    if kind in ("halfnormal", "lognormal"):
        # continuous data: the final bin holds few values, so the rank error is tiny
        assert np.all(budget - c_h <= max(2, 1e-3 * budget))
    # tau is within one final bin (relative 2**-14) above the exact quantile
    finite = np.isfinite(tau_e)
    assert np.all(tau_h[finite] >= tau_e[finite])
    assert np.all(tau_h[finite] <= tau_e[finite] * (1 + 2.0 ** -13) + 1e-30)


@pytest.mark.parametrize("kind", ["halfnormal", "lognormal", "clustered", "ties"])
def test_all_31_bits_is_exact(kind):
    v, valid = _data(kind, seed=1)
    for budget in (0, 1, 777, 20000):
        tau_h = qt.histogram_threshold(jnp.asarray(v), jnp.asarray(valid), budget=budget, bits=(11, 10, 10))
        tau_e = qt.exact_threshold(jnp.asarray(v), jnp.asarray(valid), budget=budget)
        np.testing.assert_array_equal(np.asarray(tau_h), np.asarray(tau_e))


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
        qt.histogram_threshold(v, budget=1, bits=(20, 20))
    with pytest.raises(ValueError, match="values must be"):
        qt.histogram_threshold(v[0], budget=1)
