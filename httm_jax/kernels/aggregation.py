"""Pallas (Triton backend) kernels of HTTM's block aggregation with adaptive outlier filtering.

docs/HTTM.md steps 3-4, per merging block g (G = batch * heads * blocks, N tokens, K clusters, E features):

    pass 1: cluster means and counts of the valid members, then every token's deviation
            ||x - mean[assign]||_2 (0 for invalid slots and for tokens alone in their cluster);
    (XLA:   the global threshold over all heads; see httm_jax.ops.quantile and httm_jax.ops)
    pass 2: cluster means and counts without the outliers (valid & ~outlier members).

The XLA path in httm_jax.ops.aggregate is the reference; `cluster_means`, `deviations` and
`centroids_without_outliers` have its signatures and semantics (h-ops dispatches to them through
`aggregation_impl`; pass 1 is cluster_means then deviations, pass 2 centroids_without_outliers). These
three are the module's entries: variants without a measured win (a fused pass 1, k and v in one kernel,
centroids scattered straight into the attention's sets) were removed. Every entry takes `interpret`: None
(the default) runs the kernel natively on a GPU backend (or when traced under an abstract GPU mesh) and
in Pallas' interpreter elsewhere (CPU tests).

Kernels (two `pl.pallas_call`s, both with explicit `pltriton.CompilerParams`):
- `_sums_kernel`, grid (ceil(K / block_k), G): program (t, g) owns clusters [t*block_k, (t+1)*block_k)
  of block g and sweeps the block's tokens in tiles of block_n: one-hot [block_k, block_n] @ x tile
  [block_n, E] on the tensor cores with fp32 accumulation (member counts: one-hot @ ones). The one-hot
  is exact in bf16, so a bf16 x is summed exactly in fp32; an fp32 x is split into three bf16 parts
  (hi + mid + lo == x exactly) and summed with three bf16 dots (``f32_dot="bf16x3"``, fp32-exact
  products), or with one IEEE fp32 dot (``f32_dot="ieee"``, precision HIGHEST). Never TF32.
- `_dev_kernel`, grid (ceil(N / block_n), G): loads a token tile, gathers its clusters' means and
  counts by pointer-indexed loads (index refs, no jnp.take) and writes the L2 deviation.
Ragged N and K are masked (N = 3840, the paper's block size, is tiled by power-of-two tiles); E is
padded to a power of two >= 16 when it is not one (VGGT's head dim 64 needs no padding).
Results are deterministic: no atomics, a fixed summation order.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as pltriton

from httm_jax.utils.backend import check_int, targets_gpu

__all__ = [
    "cluster_means",
    "deviations",
    "centroids_without_outliers",
    "default_interpret",
]

_F32_DOTS = ("bf16x3", "ieee")


def default_interpret() -> bool:
    """True (use Pallas' interpreter) unless the traced program targets a GPU (the default backend, or an
    abstract GPU mesh: see httm_jax.aot.lowering)."""
    return not targets_gpu()


def _next_pow2(n: int) -> int:
    return 1 << max(0, int(n) - 1).bit_length()


def _resolve_interpret(interpret):
    return default_interpret() if interpret is None else bool(interpret)


def _check_pow2(name: str, value: int, lo: int = 16) -> None:
    if not isinstance(value, int) or value < lo or value & (value - 1):
        raise ValueError(f"{name}={value!r} is invalid: it must be a power of two >= {lo} (Triton tile size)")


def _check_inputs(x, assign, valid, fn: str) -> None:
    if x.ndim != 3:
        raise ValueError(f"{fn}: x must be [G, N, E], got shape {x.shape}")
    if x.dtype not in (jnp.float32, jnp.bfloat16, jnp.float16):
        raise ValueError(f"{fn}: x must be float32, bfloat16 or float16, got {x.dtype}")
    g, n, _ = x.shape
    if assign.shape != (g, n):
        raise ValueError(f"{fn}: assign must be [G, N] = {(g, n)}, got {assign.shape}")
    if valid.shape != (g, n):
        raise ValueError(f"{fn}: valid must be [G, N] = {(g, n)}, got {valid.shape}")
    if not jnp.issubdtype(assign.dtype, jnp.integer):
        raise ValueError(f"{fn}: assign must be an integer array, got {assign.dtype}")


def _pad_features(x: jax.Array) -> jax.Array:
    """[G, N, E] -> [G, N, Ep], Ep = max(16, next power of two of E) (zeros; no copy when E == Ep)."""
    e = x.shape[-1]
    ep = max(16, _next_pow2(e))
    if ep == e:
        return x
    return jnp.pad(x, ((0, 0), (0, 0), (0, ep - e)))


def _member_assign(assign: jax.Array, member: jax.Array) -> jax.Array:
    """[G, N] cluster id of every member, -1 for slots that take no part. Runs in XLA (one fusion)."""
    return jnp.where(member, assign.astype(jnp.int32), -1)


# ---------------------------------------------------------------------------------------------------
# Kernel 1: cluster sums -> means and counts.


def _split_bf16(x: jax.Array):
    """fp32 [T, E] -> three bf16 parts with hi + mid + lo == x exactly (normal range)."""
    hi = x.astype(jnp.bfloat16)
    r1 = x - hi.astype(jnp.float32)
    mid = r1.astype(jnp.bfloat16)
    lo = (r1 - mid.astype(jnp.float32)).astype(jnp.bfloat16)
    return hi, mid, lo


def _sums_kernel(*refs, nx, n, k, block_k, block_n, f32_dot):
    """Program (t, g): the sums of clusters [t*TK, (t+1)*TK) of block g, for nx inputs sharing one one-hot.

    refs: x_1..x_nx [N, Ep] (x dtype), a [N] int32 (-1: no member); then outputs: means_1..means_nx
    [K, Ep] f32 and counts [K] f32.
    """
    x_refs, a_ref = refs[:nx], refs[nx]
    out_refs, counts_ref = refs[nx + 1:2 * nx + 1], refs[2 * nx + 1]
    kt = pl.program_id(0)
    kid = kt * block_k + jnp.arange(block_k, dtype=jnp.int32)  # [TK] cluster ids of this program

    def body(t, carry):
        accs, cnt = carry
        start = t * block_n
        rows = start + jnp.arange(block_n, dtype=jnp.int32)
        rmask = rows < n
        a = pltriton.load(a_ref.at[pl.ds(start, block_n)], mask=rmask, other=-1)  # [TN]
        hit = kid[:, None] == a[None, :]  # [TK, TN]
        oh = hit.astype(jnp.bfloat16)  # exact
        new_accs = []
        for x_ref, acc in zip(x_refs, accs):
            xt = pltriton.load(x_ref.at[pl.ds(start, block_n), :], mask=rmask[:, None], other=0)  # [TN, Ep]
            if xt.dtype == jnp.float32 and f32_dot == "ieee":
                acc = acc + jax.lax.dot(hit.astype(jnp.float32), xt, precision=jax.lax.Precision.HIGHEST,
                                        preferred_element_type=jnp.float32)
            elif xt.dtype == jnp.float32:
                hi, mid, lo = _split_bf16(xt)
                # Smallest part first (a marginally smaller rounding error).
                acc = acc + jax.lax.dot(oh, lo, preferred_element_type=jnp.float32)
                acc = acc + jax.lax.dot(oh, mid, preferred_element_type=jnp.float32)
                acc = acc + jax.lax.dot(oh, hi, preferred_element_type=jnp.float32)
            else:
                acc = acc + jax.lax.dot(hit.astype(xt.dtype), xt, preferred_element_type=jnp.float32)
            new_accs.append(acc)
        # Counts on the tensor cores too: one-hot @ ones [TN, 16] (16 equal columns; exact in fp32). A
        # row reduction of the one-hot instead costs cross-thread shuffles and ~100 more registers.
        ones = jnp.ones((block_n, 16), jnp.bfloat16)
        cnt = cnt + jax.lax.dot(oh, ones, preferred_element_type=jnp.float32)
        return tuple(new_accs), cnt

    accs0 = tuple(jnp.zeros((block_k, x_ref.shape[-1]), jnp.float32) for x_ref in x_refs)
    cnt0 = jnp.zeros((block_k, 16), jnp.float32)
    accs, cnt = jax.lax.fori_loop(0, pl.cdiv(n, block_n), body, (accs0, cnt0))
    cnt = jnp.max(cnt, axis=1)  # [TK]: the columns are equal
    kmask = kid < k
    inv = 1.0 / jnp.maximum(cnt, 1.0)
    for acc, out_ref in zip(accs, out_refs):
        means = acc * inv[:, None]
        pltriton.store(out_ref.at[pl.ds(kt * block_k, block_k), :], means, mask=kmask[:, None])
    pltriton.store(counts_ref.at[pl.ds(kt * block_k, block_k)], cnt, mask=kmask)


def _cluster_sums_call(xs, a_eff, num_clusters, *, block_k, block_n, num_warps, num_stages, f32_dot,
                       interpret):
    """xs: tuple of [G, N, Ep_i], a_eff [G, N] int32 -> (tuple of means [G, K, Ep_i] f32, counts [G, K] f32)."""
    g, n, _ = xs[0].shape
    k, nx = num_clusters, len(xs)
    kernel = functools.partial(_sums_kernel, nx=nx, n=n, k=k, block_k=block_k, block_n=block_n,
                               f32_dot=f32_dot)
    x_specs = [pl.BlockSpec((None, n, x.shape[-1]), lambda t, i: (i, 0, 0)) for x in xs]
    in_specs = x_specs + [pl.BlockSpec((None, n), lambda t, i: (i, 0))]
    operands = (*xs, a_eff)
    out_shape = tuple(jax.ShapeDtypeStruct((g, k, x.shape[-1]), jnp.float32) for x in xs)
    out_specs = [pl.BlockSpec((None, k, x.shape[-1]), lambda t, i: (i, 0, 0)) for x in xs]
    out = pl.pallas_call(
        kernel,
        out_shape=(*out_shape, jax.ShapeDtypeStruct((g, k), jnp.float32)),
        # Cluster tiles vary fastest (CUDA's x): the programs of one block run side by side and share
        # its x through L2.
        grid=(pl.cdiv(k, block_k), g),
        in_specs=in_specs,
        out_specs=(*out_specs, pl.BlockSpec((None, k), lambda t, i: (i, 0))),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
        name="httm_cluster_sums",
    )(*operands)
    return tuple(out[:nx]), out[nx]


# ---------------------------------------------------------------------------------------------------
# Kernel 2: per-token deviation from its cluster's mean (pointer-indexed gathers).


def _dev_kernel(x_ref, a_ref, means_ref, counts_ref, dev_ref, *, n, k, block_n):
    # x_ref [N, Ep], a_ref [N] int32, means_ref [K, Ep] f32, counts_ref [K] f32 -> dev_ref [N] f32.
    t = pl.program_id(0)
    ep = x_ref.shape[-1]
    start = t * block_n
    rows = start + jnp.arange(block_n, dtype=jnp.int32)
    rmask = rows < n
    a = pltriton.load(a_ref.at[pl.ds(start, block_n)], mask=rmask, other=-1)  # [TN]
    member = (a >= 0) & (a < k)
    idx = jnp.where(member, a, 0)
    xt = pltriton.load(x_ref.at[pl.ds(start, block_n), :], mask=rmask[:, None], other=0)
    xt = xt.astype(jnp.float32)
    cols = jnp.arange(ep, dtype=jnp.int32)
    mean = pltriton.load(means_ref.at[idx[:, None], cols[None, :]], mask=member[:, None], other=0.0)
    cnt = pltriton.load(counts_ref.at[idx], mask=member, other=0.0)
    diff = xt - mean
    dev = jnp.sqrt(jnp.sum(diff * diff, axis=1))
    dev = jnp.where(member & (cnt > 1.0), dev, 0.0)
    pltriton.store(dev_ref.at[pl.ds(start, block_n)], dev, mask=rmask)


def _deviations_call(xp, a_eff, means, counts, *, block_n, num_warps, num_stages, interpret):
    """xp [G, N, Ep], a_eff [G, N] int32, means [G, K, Ep] f32, counts [G, K] f32 -> dev [G, N] f32."""
    g, n, ep = xp.shape
    k = means.shape[1]
    kernel = functools.partial(_dev_kernel, n=n, k=k, block_n=block_n)
    return pl.pallas_call(
        kernel,
        out_shape=jax.ShapeDtypeStruct((g, n), jnp.float32),
        # Token tiles vary fastest: the programs of one block share its means through L2.
        grid=(pl.cdiv(n, block_n), g),
        in_specs=[
            pl.BlockSpec((None, n, ep), lambda t, i: (i, 0, 0)),
            pl.BlockSpec((None, n), lambda t, i: (i, 0)),
            pl.BlockSpec((None, k, ep), lambda t, i: (i, 0, 0)),
            pl.BlockSpec((None, k), lambda t, i: (i, 0)),
        ],
        out_specs=pl.BlockSpec((None, n), lambda t, i: (i, 0)),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
        name="httm_deviations",
    )(xp, a_eff, means, counts)


# ---------------------------------------------------------------------------------------------------
# Public entries (signatures shared with httm_jax.ops.aggregate).


def _check_tiles(block_k, block_n, f32_dot):
    _check_pow2("block_k", block_k)
    _check_pow2("block_n", block_n)
    if f32_dot not in _F32_DOTS:
        raise ValueError(f"f32_dot={f32_dot!r} is unknown: choose one of {', '.join(_F32_DOTS)}")


def _check_k(num_clusters, fn):
    check_int(f"{fn}: num_clusters", num_clusters, 1)


@functools.partial(jax.jit, static_argnames=("num_clusters", "interpret", "block_k", "block_n",
                                             "num_warps", "num_stages", "f32_dot"))
def _means_impl(x, a_eff, *, num_clusters, interpret, block_k, block_n, num_warps, num_stages, f32_dot):
    e = x.shape[-1]
    (means,), counts = _cluster_sums_call(
        (_pad_features(x),), a_eff, num_clusters, block_k=block_k, block_n=block_n, num_warps=num_warps,
        num_stages=num_stages, f32_dot=f32_dot, interpret=interpret)
    return means[..., :e], counts


def cluster_means(x, assign, valid, num_clusters, *, interpret=None, block_k=64, block_n=64,
                  num_warps=4, num_stages=3, f32_dot="bf16x3"):
    """Cluster means and member counts of every merging block.

    x [G, N, E] (f32 or bf16), assign [G, N] int32 in [0, K), valid [G, N] bool; num_clusters = K (static).
    Returns means [G, K, E] f32 (0 for an empty cluster) and counts [G, K] f32 (valid members only).
    """
    _check_inputs(x, assign, valid, "cluster_means")
    _check_k(num_clusters, "cluster_means")
    _check_tiles(block_k, block_n, f32_dot)
    return _means_impl(x, _member_assign(assign, valid), num_clusters=num_clusters,
                       interpret=_resolve_interpret(interpret), block_k=block_k, block_n=block_n,
                       num_warps=num_warps, num_stages=num_stages, f32_dot=f32_dot)


@functools.partial(jax.jit, static_argnames=("interpret", "block_n", "num_warps", "num_stages"))
def _dev_impl(x, a_eff, means, counts, *, interpret, block_n, num_warps, num_stages):
    return _deviations_call(_pad_features(x), a_eff, _pad_features(means.astype(jnp.float32)),
                            counts.astype(jnp.float32), block_n=block_n, num_warps=num_warps,
                            num_stages=num_stages, interpret=interpret)


def deviations(x, assign, valid, means, counts, *, interpret=None, block_n=128, num_warps=4,
               num_stages=2):
    """Per-token deviation from its cluster mean.

    x [G, N, E], assign [G, N] int32, valid [G, N] bool, means [G, K, E] f32, counts [G, K].
    Returns dev [G, N] f32 = ||x - means[assign]||_2; 0 for invalid slots and for tokens alone in
    their cluster (count <= 1).
    """
    _check_inputs(x, assign, valid, "deviations")
    if means.ndim != 3 or means.shape[0] != x.shape[0] or means.shape[2] != x.shape[2]:
        raise ValueError(f"deviations: means must be [G, K, E] with G, E of x {x.shape}, got {means.shape}")
    if counts.shape != means.shape[:2]:
        raise ValueError(f"deviations: counts must be [G, K] = {means.shape[:2]}, got {counts.shape}")
    _check_pow2("block_n", block_n)
    return _dev_impl(x, _member_assign(assign, valid), means, counts,
                     interpret=_resolve_interpret(interpret), block_n=block_n, num_warps=num_warps,
                     num_stages=num_stages)


def centroids_without_outliers(x, assign, valid, outlier, num_clusters, *, interpret=None, **tiles):
    """Cluster means and counts over the members that are valid and not outliers.

    x [G, N, E], assign [G, N] int32, valid [G, N] bool, outlier [G, N] bool; num_clusters = K.
    Returns means [G, K, E] f32 (0 for a cluster emptied by the outliers) and counts [G, K] f32.
    """
    if outlier.shape != valid.shape:
        raise ValueError(f"centroids_without_outliers: outlier must be [G, N] = {valid.shape}, "
                         f"got {outlier.shape}")
    return cluster_means(x, assign, valid & ~outlier, num_clusters, interpret=interpret, **tiles)
