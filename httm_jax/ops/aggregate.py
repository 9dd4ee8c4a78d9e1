"""HTTM steps 3-4: cluster aggregation and adaptive outlier filtering (XLA reference), docs/HTTM.md.

Block functions work on G flattened groups (batch * heads * blocks) of N slots:
    cluster_means(x, assign, valid, num_clusters) -> (means [G, K, E] f32, counts [G, K] f32)
    deviations(x, assign, valid, means, counts) -> dev [G, N] f32
    centroids_without_outliers(x, assign, valid, outlier, num_clusters) -> (means, counts)
The Pallas kernels in `httm_jax.kernels.aggregation` implement the same signatures; `aggregation_impl`
picks one of the two from `HTTMConfig.aggregation`.

`select_outliers` is the global quantile (BlockAggregateQuantile) over all heads and patch tokens of one
batch element under a static per-head capacity: exact (top_k) or a two-pass histogram approximation.
"""

from __future__ import annotations

import importlib
import math
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp

from httm_jax.ops.backend import targets_gpu

# ------------------------------------------------------------------------------------------ block functions


def _segment_ids(assign, valid, num_clusters):
    g, n = assign.shape
    ids = jnp.arange(g, dtype=jnp.int32)[:, None] * num_clusters + assign.astype(jnp.int32)
    return jnp.where(valid, ids, g * num_clusters).reshape(-1)  # invalid slots -> a dummy segment


def cluster_means(x, assign, valid, num_clusters: int):
    """Means and sizes of the clusters of G groups.

    x [G, N, E] any float dtype; assign [G, N] int32 in [0, K); valid [G, N] bool; K = num_clusters.
    Returns means [G, K, E] f32 (0 for an empty cluster) and counts [G, K] f32 (valid members only).
    One segment sum (scatter-add) of x in f32.
    """
    g, n, e = x.shape
    ids = _segment_ids(assign, valid, num_clusters)
    nseg = g * num_clusters + 1
    sums = jax.ops.segment_sum(x.astype(jnp.float32).reshape(g * n, e), ids, nseg)[:-1]
    counts = jax.ops.segment_sum(valid.reshape(-1).astype(jnp.float32), ids, nseg)[:-1]
    sums = sums.reshape(g, num_clusters, e)
    counts = counts.reshape(g, num_clusters)
    means = sums / jnp.maximum(counts, 1.0)[..., None]
    return means, counts


def deviations(x, assign, valid, means, counts):
    """dev [G, N] f32 = ||x - means[assign]||_2; 0 for invalid slots and for tokens alone in their cluster.

    x [G, N, E]; assign [G, N]; valid [G, N]; means [G, K, E]; counts [G, K].
    """
    c = jnp.take_along_axis(means, assign[..., None].astype(jnp.int32), axis=1)   # [G, N, E]
    size = jnp.take_along_axis(counts, assign.astype(jnp.int32), axis=1)
    dev = jnp.sqrt(jnp.sum(jnp.square(x.astype(jnp.float32) - c), axis=-1))
    return jnp.where(valid & (size > 1.0), dev, 0.0)


def centroids_without_outliers(x, assign, valid, outlier, num_clusters: int):
    """`cluster_means` over the members that are valid and not outliers ([G, N] bool `outlier`)."""
    return cluster_means(x, assign, valid & ~outlier, num_clusters)


# ------------------------------------------------------------------------------------------------ dispatch


_XLA = types.SimpleNamespace(cluster_means=cluster_means, deviations=deviations,
                             centroids_without_outliers=centroids_without_outliers, name="xla")


def aggregation_impl(aggregation: str):
    """The namespace (cluster_means, deviations, centroids_without_outliers) of config.aggregation:
    "xla" -> this module; "pallas" -> httm_jax.kernels.aggregation; "auto" -> the Pallas kernels on a GPU
    backend, else XLA."""
    if aggregation == "xla":
        return _XLA
    if aggregation in ("pallas", "auto"):
        if aggregation == "auto" and not targets_gpu():
            return _XLA
        from httm_jax.kernels import aggregation as mod  # noqa: PLC0415 (Pallas is imported only when chosen)

        return types.SimpleNamespace(cluster_means=mod.cluster_means, deviations=mod.deviations,
                                     centroids_without_outliers=mod.centroids_without_outliers,
                                     name="pallas")
    raise ValueError(f"aggregation={aggregation!r} is unknown: choose one of auto, xla, pallas")


# ---------------------------------------------------------------------------------------- outlier selection


class Outliers(NamedTuple):
    """Outliers of one call. slots [B, H, C] int32: slot index (into the per-head slot axis) of each of a
    head's C capacity entries; keep [B, H, C] bool: entry holds an outlier (largest deviations first);
    selected [B, H] int32: the head's share of the global budget; overflow [B, H] int32: of those, the ones
    beyond the capacity (they stay merged); tau [B] f32: the threshold (smallest selected deviation)."""

    slots: jnp.ndarray
    keep: jnp.ndarray
    selected: jnp.ndarray
    overflow: jnp.ndarray
    tau: jnp.ndarray


def outlier_budget(ratio: float, heads: int, num_patch: int) -> int:
    """Global budget per batch element: round(ratio * H * patch tokens) (half up)."""
    return int(math.floor(ratio * heads * num_patch + 0.5))


def outlier_capacity(budget: int, heads: int, factor: float, slots: int) -> int:
    """Per-head capacity: ceil(factor * budget / H), at most the head's slots (and the budget)."""
    if budget <= 0:
        return 0
    cap = int(math.ceil(factor * budget / heads - 1e-9))
    return max(1, min(cap, slots, budget))


def _histogram_threshold(dev, budget: int, bins: int = 2048, passes: int = 2, reduce_sum=None, reduce_max=None):
    """Approximate tau per row of dev [B, M] (non-candidates are -inf): `passes` histogram passes, each
    over the bin of the previous one ([0, max] first); tau = the lower edge of the finest bin at which the
    count of candidates >= that edge first reaches the budget (counting from the top).
    reduce_sum / reduce_max: combine the counts / the maximum over the shards of a row split across
    devices (e.g. lax.psum / lax.pmax over a mesh axis); default: the row is whole."""
    reduce_sum = reduce_sum or (lambda t: t)
    reduce_max = reduce_max or (lambda t: t)
    cand = jnp.isfinite(dev)
    top = reduce_max(jnp.max(jnp.where(cand, dev, 0.0), axis=-1))
    lo = jnp.zeros_like(top)
    hi = top * (1.0 + 1e-6) + 1e-30                                       # every candidate < hi

    def hist_row(bb, m):
        return jax.ops.segment_sum(m.astype(jnp.int32), bb, bins)

    for _ in range(passes):  # static, 2 passes
        width = (hi - lo) / bins
        inside = cand & (dev >= lo[:, None]) & (dev < hi[:, None])
        above = reduce_sum(jnp.sum(cand & (dev >= hi[:, None]), axis=-1))
        bi = jnp.clip(jnp.floor((dev - lo[:, None]) / width[:, None]), 0, bins - 1).astype(jnp.int32)
        hist = reduce_sum(jax.vmap(hist_row)(bi, inside))                 # [B, bins]
        from_top = jnp.cumsum(hist[:, ::-1], axis=-1)[:, ::-1] + above[:, None]   # count(dev >= edge_i)
        ok = from_top >= budget
        idx = jnp.where(ok.any(-1), bins - 1 - jnp.argmax(ok[:, ::-1], axis=-1), 0)
        lo = lo + idx * width
        hi = lo + width
    return lo


def histogram_tau():
    """The threshold function of quantile="histogram": (dev [B, M], -inf for non-candidates; budget) ->
    tau [B], selection dev >= tau. `httm_jax.kernels.quantile.histogram_threshold_ge` (radix histogram,
    exact with its default digits) when that module imports, else this module's two-pass 2048-bin
    approximation `_histogram_threshold`."""
    try:
        mod = importlib.import_module("httm_jax.kernels.quantile")
        return mod.histogram_threshold_ge
    except (ImportError, AttributeError):
        return _histogram_threshold


def select_outliers(dev, budget: int, capacity: int, quantile: str = "exact") -> Outliers:
    """Global outlier selection (BlockAggregateQuantile) with a static per-head capacity.

    dev [B, H, M] f32: deviations of every (head, slot) of a batch element; slots with dev <= 0 (padded,
    singletons) are never outliers. The budget largest deviations over all heads are the outliers (exact:
    top_k; ties broken by position), i.e. the ones above the (1 - ratio) quantile tau; "histogram" finds tau
    with histogram passes instead (`histogram_tau`; the fallback may select slightly more than the budget,
    the radix kernel of httm_jax.kernels.quantile at most the budget). Each head then
    keeps at most `capacity` of its selected slots (largest first); the rest are counted as overflow.
    """
    b, h, m = dev.shape
    if budget <= 0 or capacity <= 0:
        z = jnp.zeros((b, h, max(capacity, 0)), jnp.int32)
        zi = jnp.zeros((b, h), jnp.int32)
        return Outliers(z, z.astype(bool), zi, zi, jnp.full((b,), jnp.inf, jnp.float32))
    flat = jnp.where(dev > 0.0, dev, -jnp.inf).reshape(b, h * m)
    if quantile == "exact":
        vals, idx = jax.lax.top_k(flat, budget)                               # [B, budget]
        tau = vals[:, -1]
        sel = jnp.zeros((b, h * m), bool).at[jnp.arange(b)[:, None], idx].set(jnp.isfinite(vals))
    elif quantile == "histogram":
        tau = histogram_tau()(flat, budget)
        sel = jnp.isfinite(flat) & (flat >= tau[:, None])
    else:
        raise ValueError(f"quantile={quantile!r} is unknown: choose exact or histogram")
    sel = sel.reshape(b, h, m)
    score = jnp.where(sel, dev, -jnp.inf)
    top, slots = jax.lax.top_k(score, capacity)                               # [B, H, C]
    keep = jnp.isfinite(top)
    selected = jnp.sum(sel, axis=-1, dtype=jnp.int32)
    overflow = selected - jnp.sum(keep, axis=-1, dtype=jnp.int32)
    return Outliers(slots.astype(jnp.int32), keep, selected, overflow, tau)
