"""Global outlier threshold of HTTM's adaptive filtering (docs/HTTM.md step 4), fast path: a radix histogram.

The threshold tau of a batch element is chosen so that the queries with deviation > tau are its
`budget` largest deviations (the (1 - outlier_ratio) quantile over all heads and patch tokens).

`histogram_threshold` (XLA, `HTTMConfig.quantile == "histogram"`) never sorts. Deviations are >= 0,
so their float32 bit patterns order like the values; each pass histograms one digit of the bit
pattern among the candidates that share the digits fixed so far (one scatter-add over the values),
and fixes the digit whose bin holds the rank `budget`. The default digits (16, 15) cover all 31 bits
in two passes of 65536 bins: the threshold is exact. Coarser digits (e.g. (11, 11)) leave
31 - sum(bits) low bits unresolved: tau is then the largest float of the final bin, so

    count(dev > tau) <= budget  and  budget - count(dev > tau) <= (valid values in the final bin),

a bin spanning a relative width of 2**-(sum(bits) - 8) of the values. `exact_threshold` is the
sort-based answer (for tests; httm_jax.ops holds the production exact path, top_k).
`budget` may be a Python int or a traced int32 scalar (no recompilation per budget).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

__all__ = ["histogram_threshold", "histogram_threshold_ge", "threshold_ge", "exact_threshold", "histogram_final_bin"]

_TOTAL_BITS = 31  # nonnegative float32: the sign bit is always 0


def _check(values, valid, budget, fn):
    if values.ndim != 2:
        raise ValueError(f"{fn}: values must be [B, M], got shape {values.shape}")
    if valid is not None and valid.shape != values.shape:
        raise ValueError(f"{fn}: valid must be [B, M] = {values.shape}, got {valid.shape}")
    if isinstance(budget, bool) or (isinstance(budget, (int, float)) and (budget < 0 or budget != int(budget))):
        raise ValueError(f"{fn}: budget={budget!r} must be an integer >= 0 (a Python int or an int array)")


def _check_bits(bits):
    if (not isinstance(bits, tuple) or not bits or any(not isinstance(b, int) or b < 1 for b in bits)
            or sum(bits) > _TOTAL_BITS or max(bits) > 16):
        raise ValueError(f"bits={bits!r} is invalid: a tuple of digit widths in [1, 16] that sum to <= 31")


def _as_bits(values, valid):
    """[B, M] f32 >= 0 -> uint32 bit patterns (NaN and negatives clamp to 0) and the validity mask."""
    v = values.astype(jnp.float32)
    v = jnp.where(v > 0, v, 0.0)  # also maps -0.0 and NaN to +0.0
    u = jax.lax.bitcast_convert_type(v, jnp.uint32)
    ok = jnp.ones(values.shape, bool) if valid is None else valid
    return u, ok


def _radix_select(values, valid, *, budget, bits, reduce_sum=None):
    """Digits of the rank-`budget` (0-based, descending) valid value (traced inside a jit).

    reduce_sum: combines the per-row histograms of a row split across devices (e.g. a lax.psum over a
    mesh axis inside shard_map); None: the row is whole. Returns (prefix [B] uint32: its resolved top bits, shift: the static number of unresolved low bits,
    above [B] int32: count of valid values above the final bin)."""
    u, ok = _as_bits(values, valid)
    b = values.shape[0]
    rows = jnp.arange(b)[:, None]
    prefix = jnp.zeros((b,), jnp.uint32)
    # The rank still to skip inside the current candidates.
    rank = jnp.broadcast_to(jnp.asarray(budget, jnp.int32), (b,))
    above = jnp.zeros((b,), jnp.int32)
    shift = _TOTAL_BITS
    for width in bits:
        shift -= width
        nbins = 1 << width
        top_shift = shift + width
        if top_shift >= 32:
            cand = ok
        else:
            cand = ok & ((u >> top_shift) == prefix[:, None])
        digit = ((u >> shift) & (nbins - 1)).astype(jnp.int32)
        hist = jnp.zeros((b, nbins), jnp.int32).at[rows, digit].add(cand.astype(jnp.int32))
        if reduce_sum is not None:
            hist = reduce_sum(hist)
        # from_top[d] = count of candidates with a digit > d.
        from_top = jnp.cumsum(hist[:, ::-1], axis=1)[:, ::-1] - hist
        # The selected digit: the largest d with from_top[d] <= rank < from_top[d] + hist[d].
        hit = (from_top <= rank[:, None]) & (rank[:, None] < from_top + hist)
        d_star = jnp.argmax(hit, axis=1).astype(jnp.int32)
        found = jnp.any(hit, axis=1)
        skipped = jnp.take_along_axis(from_top, d_star[:, None], axis=1)[:, 0]
        # No hit: rank >= candidate count (budget >= valid count); pick digit 0 and skip everything.
        skipped = jnp.where(found, skipped, jnp.sum(hist, axis=1))
        prefix = (prefix << width) | jnp.where(found, d_star, 0).astype(jnp.uint32)
        rank = rank - skipped
        above = above + skipped
    return prefix, shift, above


def histogram_threshold(values, valid=None, *, budget: int, bits: tuple[int, ...] = (16, 15)):
    """Per-row threshold tau [B] f32 with count(valid & values > tau) <= budget, via radix histograms.

    values [B, M] f32 (deviations, >= 0), valid [B, M] bool (None: all), budget = outliers per row
    (an int, or an int32 scalar or [B] array: traced, no recompilation). Exact (== exact_threshold)
    when sum(bits) == 31, as with the default (16, 15); coarser digits leave 31 - sum(bits) low bits
    unresolved (see the module docstring for the rank bound).
    budget == 0 gives tau = the largest valid value (no outlier); budget >= the valid count gives
    tau = -inf (every valid slot is an outlier).
    """
    _check(values, valid, budget, "histogram_threshold")
    _check_bits(bits)
    return _histogram_threshold(values, valid, budget=budget, bits=bits)


@functools.partial(jax.jit, static_argnames=("bits",))
def _histogram_threshold(values, valid, *, budget, bits):
    u, ok = _as_bits(values, valid)
    prefix, shift, _ = _radix_select(values, valid, budget=budget, bits=bits)
    low = jnp.uint32((1 << shift) - 1)
    tau = jax.lax.bitcast_convert_type((prefix << shift) | low, jnp.float32)
    enough = jnp.sum(ok, axis=1) > budget
    return jnp.where(enough, tau, -jnp.inf)


def histogram_final_bin(values, valid=None, *, budget: int, bits: tuple[int, ...] = (16, 15)):
    """Diagnostics of histogram_threshold: (count(> final bin) [B], valid values in the final bin [B])."""
    _check(values, valid, budget, "histogram_final_bin")
    _check_bits(bits)
    return _histogram_final_bin(values, valid, budget=budget, bits=bits)


@functools.partial(jax.jit, static_argnames=("bits",))
def _histogram_final_bin(values, valid, *, budget, bits):
    u, ok = _as_bits(values, valid)
    prefix, shift, above = _radix_select(values, valid, budget=budget, bits=bits)
    in_bin = ok & ((u >> shift) == prefix[:, None])
    enough = jnp.sum(ok, axis=1) > budget
    return above, jnp.where(enough, jnp.sum(in_bin, axis=1), 0)


def exact_threshold(values, valid=None, *, budget: int):
    """Per-row tau [B] f32 = the rank-`budget` (0-based, descending) valid value, by sort: exactly
    `budget` valid values exceed it when they are distinct. -inf when budget >= the valid count."""
    _check(values, valid, budget, "exact_threshold")
    return _exact_threshold(values, valid, budget=budget)


@jax.jit
def _exact_threshold(values, valid, *, budget):
    v = jnp.where(values > 0, values.astype(jnp.float32), 0.0)
    ok = jnp.ones(values.shape, bool) if valid is None else valid
    v = jnp.where(ok, v, -jnp.inf)
    m = values.shape[1]
    srt = -jnp.sort(-v, axis=1)
    budget = jnp.asarray(budget, jnp.int32)
    tau = srt[:, jnp.minimum(budget, m - 1)]
    return jnp.where(budget < m, tau, -jnp.inf)


def histogram_threshold_ge(dev, budget, *, bits: tuple[int, ...] = (16, 15)):
    """Drop-in threshold for `httm_jax.ops.aggregate.select_outliers`' histogram branch, which selects
    `dev >= tau`: dev [B, M] f32 with -inf (or any value <= 0) for slots that can never be outliers.

    Returns tau [B] f32 with count(dev >= tau) <= budget and the same rank bound as histogram_threshold
    (exact with sum(bits) == 31): tau is the float right above histogram_threshold's strict threshold.
    """
    _check(dev, None, budget, "histogram_threshold_ge")
    _check_bits(bits)
    return _histogram_threshold_ge(dev, budget=budget, bits=bits)


@functools.partial(jax.jit, static_argnames=("bits",))
def _histogram_threshold_ge(dev, *, budget, bits):
    return threshold_ge(dev, budget, bits=bits)


def threshold_ge(dev, budget, *, bits: tuple[int, ...] = (16, 15), reduce_sum=None):
    """The one histogram threshold of HTTM (traced; call it inside a jit or shard_map).

    dev [B, M] f32, slots <= 0 (or -inf) never count; returns tau [B] f32 such that the selection
    dev >= tau holds at most `budget` slots per row (exactly the budget largest with the default digits
    when the values are distinct). reduce_sum: how per-device partial histograms and counts of a row
    split over devices combine (lax.psum over the mesh axis); None when the row is whole.
    """
    cand = dev > 0
    prefix, shift, _ = _radix_select(dev, cand, budget=budget, bits=bits, reduce_sum=reduce_sum)
    low = jnp.uint32((1 << shift) - 1)
    tau = jax.lax.bitcast_convert_type((prefix << shift) | low, jnp.float32)
    count = jnp.sum(cand, axis=1, dtype=jnp.int32)
    if reduce_sum is not None:
        count = reduce_sum(count)
    tau = jnp.where(count > budget, tau, -jnp.inf)
    return jnp.nextafter(tau, jnp.float32(jnp.inf))
