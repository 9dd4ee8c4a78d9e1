"""HTTM steps 3-4: cluster aggregation and adaptive outlier filtering (XLA reference), docs/HTTM.md.

Block functions work on G flattened groups (batch * heads * blocks) of N slots:
    cluster_means(x, assign, valid, num_clusters) -> (means [G, K, E] f32, counts [G, K] f32)
    deviations(x, assign, valid, means, counts) -> dev [G, N] f32
    centroids_without_outliers(x, assign, valid, outlier, num_clusters) -> (means, counts)
The Pallas kernels in `httm_jax.kernels.aggregation` implement the same signatures; `aggregation_impl`
picks one of the two from `HTTMConfig.aggregation`.

`select_outliers` is the global quantile (BlockAggregateQuantile) over all heads and patch tokens of one
batch element, with no per-head cap: exact (top_k) or the radix histogram of httm_jax.ops.quantile,
on one device or with the slot axis split over the devices of a mesh axis.
"""

from __future__ import annotations

import importlib
import math
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp

from httm_jax.utils.backend import targets_gpu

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
    """The outliers of one call (of one device's slots when the slot axis is split over devices).

    mask [B, H, M] bool: the (head, slot) is an outlier; count [B, H] int32: outliers per head (any split:
    one head may hold all of them); index [B, C] int32: the outliers as flat indices head * M + slot in
    ascending order (head-major, so every head's outliers are contiguous), H * M past the last one, with
    C = min(budget, H * M) (static); tau [B] f32: the threshold (the smallest selected deviation)."""

    mask: jnp.ndarray
    count: jnp.ndarray
    index: jnp.ndarray
    tau: jnp.ndarray


def outlier_budget(ratio: float, heads: int, num_patch: int) -> int:
    """Global budget per batch element: round(ratio * H * patch tokens) (half up)."""
    return int(math.floor(ratio * heads * num_patch + 0.5))


def _exact_selection(flat, budget: int, axis):
    """flat [B, N] (-inf: never) -> (sel [B, N] bool: the budget largest, ties by position; tau [B])."""
    b, n = flat.shape
    rows = jnp.arange(b)[:, None]
    kc = min(budget, n)
    vals, idx = jax.lax.top_k(flat, kc)                                       # this row's (shard's) best
    if axis is None:
        mine, tau = jnp.isfinite(vals), vals[:, -1]
    else:  # every device offers its best kc; the global top-budget of those is the selection
        every = jax.lax.all_gather(vals, axis, axis=1, tiled=True)            # [B, D * kc]
        top, pick = jax.lax.top_k(every, budget)
        chosen = jnp.zeros(every.shape, bool).at[rows, pick].set(jnp.isfinite(top))
        mine = jax.lax.dynamic_slice_in_dim(chosen, jax.lax.axis_index(axis) * kc, kc, axis=1)
        tau = top[:, -1]
    return jnp.zeros((b, n), bool).at[rows, idx].set(mine), tau


def select_outliers(dev, budget: int, quantile: str = "exact", *, axis: str | None = None) -> Outliers:
    """Global outlier selection (BlockAggregateQuantile, docs/HTTM.md step 4): no per-head cap.

    dev [B, H, M] f32: deviations of every (head, slot) of a batch element; slots with dev <= 0 (singletons)
    are never outliers. The `budget` largest deviations over all heads are the outliers, however they fall
    over the heads. "exact": top_k (ties broken by position); "histogram": the radix-histogram threshold of
    httm_jax.ops.quantile (exact for distinct values, at most the budget on ties).
    axis: None when dev holds every slot of the layer; inside shard_map, the mesh axis over which the slot
    axis M is split (each device passes its own slots; exact: every device offers its top min(budget, H*M)
    deviations, one all-gather; histogram: the histograms are summed with lax.psum). The selection equals
    the single-device one (up to ties at the threshold).
    """
    from httm_jax.ops import quantile as qt  # noqa: PLC0415

    b, h, m = dev.shape
    cap = min(budget, h * m)
    if cap <= 0:
        return Outliers(jnp.zeros((b, h, m), bool), jnp.zeros((b, h), jnp.int32),
                        jnp.zeros((b, 0), jnp.int32), jnp.full((b,), jnp.inf, jnp.float32))
    flat = jnp.where(dev > 0.0, dev, -jnp.inf).reshape(b, h * m)
    if quantile == "exact":
        sel, tau = _exact_selection(flat, budget, axis)
    elif quantile == "histogram":
        psum = None if axis is None else (lambda t: jax.lax.psum(t, axis))
        tau = qt.threshold_ge(flat, budget, reduce_sum=psum)
        sel = jnp.isfinite(flat) & (flat >= tau[:, None])
    else:
        raise ValueError(f"quantile={quantile!r} is unknown: choose exact or histogram")
    index = jax.vmap(lambda r: jnp.nonzero(r, size=cap, fill_value=h * m)[0])(sel).astype(jnp.int32)
    mask = sel.reshape(b, h, m)
    return Outliers(mask, jnp.sum(mask, axis=-1, dtype=jnp.int32), index, tau)
