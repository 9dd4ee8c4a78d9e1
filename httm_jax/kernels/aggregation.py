"""Pallas (Triton backend) kernels of HTTM's block aggregation with adaptive outlier filtering.

HTTM_SPEC steps 3-4, per merging block g (G = batch * heads * blocks, N tokens, K clusters, E features):

    pass 1: cluster means and counts of the valid members, then every token's deviation
            ||x - mean[assign]||_2 (0 for invalid slots and for tokens alone in their cluster);
    (XLA:   the global threshold over all heads; see httm_jax.kernels.quantile and httm_jax.ops)
    pass 2: cluster means and counts without the outliers (valid & ~outlier members).

The XLA path in httm_jax.ops.aggregate is the reference; the functions here have identical
signatures and semantics. Every entry takes `interpret`: None (the default) runs the kernel
natively on a GPU backend and in Pallas' interpreter elsewhere (CPU tests).

Kernels (two `pl.pallas_call`s, both with explicit `pltriton.CompilerParams`):
- `_sums_kernel`, grid (ceil(K / block_k), G): program (t, g) owns clusters [t*block_k, (t+1)*block_k)
  of block g and sweeps the block's tokens in tiles of block_n: one-hot [block_k, block_n] @ x tile
  [block_n, E] on the tensor cores with fp32 accumulation. The one-hot is exact in bf16, so a bf16 x is
  summed exactly in fp32; an fp32 x is split into three bf16 parts (hi + mid + lo == x exactly) and
  summed with three bf16 dots (``f32_dot="bf16x3"``, fp32-exact products), or with one IEEE fp32 dot
  (``f32_dot="ieee"``, precision HIGHEST). Never TF32.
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

__all__ = [
    "cluster_means",
    "deviations",
    "centroids_without_outliers",
    "pass1",
    "pass2",
    "default_interpret",
]

_F32_DOTS = ("bf16x3", "ieee")


def _abstract_gpu_platform() -> bool:
    """True while tracing under an abstract mesh whose device is a GPU (lowering for one without it)."""
    get = getattr(jax.sharding, "get_abstract_mesh", None)
    device = getattr(get(), "abstract_device", None) if get is not None else None
    return getattr(device, "platform", None) in ("cuda", "rocm", "gpu")


def default_interpret() -> bool:
    """True (use Pallas' interpreter) unless the default JAX backend is a GPU or the code is traced under
    an abstract GPU mesh (see httm_jax.kernels.lowering)."""
    if _abstract_gpu_platform():
        return False
    return jax.default_backend() != "gpu"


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


def _sums_kernel(x_ref, a_ref, means_ref, counts_ref, *, n, k, block_k, block_n, f32_dot):
    # x_ref [N, Ep] (x dtype), a_ref [N] int32 (-1: no member); means_ref [K, Ep] f32, counts_ref [K] f32.
    kt = pl.program_id(0)
    kid = kt * block_k + jnp.arange(block_k, dtype=jnp.int32)  # [TK] cluster ids of this program
    ep = x_ref.shape[-1]
    x_is_f32 = x_ref.dtype == jnp.float32

    def body(t, carry):
        acc, cnt = carry
        start = t * block_n
        rows = start + jnp.arange(block_n, dtype=jnp.int32)
        rmask = rows < n
        a = pltriton.load(a_ref.at[pl.ds(start, block_n)], mask=rmask, other=-1)  # [TN]
        xt = pltriton.load(x_ref.at[pl.ds(start, block_n), :], mask=rmask[:, None], other=0)  # [TN, Ep]
        hit = kid[:, None] == a[None, :]  # [TK, TN]
        if x_is_f32 and f32_dot == "ieee":
            oh = hit.astype(jnp.float32)
            acc = acc + jax.lax.dot(oh, xt, precision=jax.lax.Precision.HIGHEST,
                                    preferred_element_type=jnp.float32)
        elif x_is_f32:
            oh = hit.astype(jnp.bfloat16)
            hi, mid, lo = _split_bf16(xt)
            # Smallest part first (a marginally smaller rounding error).
            acc = acc + jax.lax.dot(oh, lo, preferred_element_type=jnp.float32)
            acc = acc + jax.lax.dot(oh, mid, preferred_element_type=jnp.float32)
            acc = acc + jax.lax.dot(oh, hi, preferred_element_type=jnp.float32)
        else:
            oh = hit.astype(xt.dtype)
            acc = acc + jax.lax.dot(oh, xt, preferred_element_type=jnp.float32)
        # Counts on the tensor cores too: one-hot @ ones [TN, 16] (16 equal columns; exact in fp32). A
        # row reduction of the one-hot instead costs cross-thread shuffles and ~100 more registers.
        ones = jnp.ones((block_n, 16), jnp.bfloat16)
        cnt = cnt + jax.lax.dot(hit.astype(jnp.bfloat16), ones, preferred_element_type=jnp.float32)
        return acc, cnt

    acc0 = jnp.zeros((block_k, ep), jnp.float32)
    cnt0 = jnp.zeros((block_k, 16), jnp.float32)
    acc, cnt = jax.lax.fori_loop(0, pl.cdiv(n, block_n), body, (acc0, cnt0))
    cnt = jnp.max(cnt, axis=1)  # [TK]: the columns are equal
    means = acc / jnp.maximum(cnt, 1.0)[:, None]
    kmask = kid < k
    pltriton.store(means_ref.at[pl.ds(kt * block_k, block_k), :], means, mask=kmask[:, None])
    pltriton.store(counts_ref.at[pl.ds(kt * block_k, block_k)], cnt, mask=kmask)


def _cluster_sums_call(xp, a_eff, num_clusters, *, block_k, block_n, num_warps, num_stages, f32_dot,
                       interpret):
    """xp [G, N, Ep], a_eff [G, N] int32 -> means [G, K, Ep] f32, counts [G, K] f32."""
    g, n, ep = xp.shape
    k = num_clusters
    kernel = functools.partial(_sums_kernel, n=n, k=k, block_k=block_k, block_n=block_n, f32_dot=f32_dot)
    return pl.pallas_call(
        kernel,
        out_shape=(jax.ShapeDtypeStruct((g, k, ep), jnp.float32),
                   jax.ShapeDtypeStruct((g, k), jnp.float32)),
        # Cluster tiles vary fastest (CUDA's x): the programs of one block run side by side and share
        # its x through L2.
        grid=(pl.cdiv(k, block_k), g),
        in_specs=[
            pl.BlockSpec((None, n, ep), lambda t, i: (i, 0, 0)),
            pl.BlockSpec((None, n), lambda t, i: (i, 0)),
        ],
        out_specs=(
            pl.BlockSpec((None, k, ep), lambda t, i: (i, 0, 0)),
            pl.BlockSpec((None, k), lambda t, i: (i, 0)),
        ),
        compiler_params=pltriton.CompilerParams(num_warps=num_warps, num_stages=num_stages),
        interpret=interpret,
        name="httm_cluster_sums",
    )(xp, a_eff)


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
    if not isinstance(num_clusters, int) or isinstance(num_clusters, bool) or num_clusters < 1:
        raise ValueError(f"{fn}: num_clusters={num_clusters!r} must be a static integer >= 1")


@functools.partial(jax.jit, static_argnames=("num_clusters", "interpret", "block_k", "block_n",
                                             "num_warps", "num_stages", "f32_dot"))
def _means_impl(x, a_eff, *, num_clusters, interpret, block_k, block_n, num_warps, num_stages, f32_dot):
    e = x.shape[-1]
    means, counts = _cluster_sums_call(
        _pad_features(x), a_eff, num_clusters, block_k=block_k, block_n=block_n, num_warps=num_warps,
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


def pass1(x, assign, valid, num_clusters, *, interpret=None, block_k=64, block_n=64, dev_block_n=128,
          num_warps=4, num_stages=3, f32_dot="bf16x3"):
    """Pass 1 of the aggregation: (means [G, K, E] f32, counts [G, K] f32, dev [G, N] f32).

    Two kernels back to back (cluster sums, then the deviation gather); x is read twice, which at the
    paper's shapes costs far less than the one-hot matmul.
    """
    _check_inputs(x, assign, valid, "pass1")
    _check_k(num_clusters, "pass1")
    _check_tiles(block_k, block_n, f32_dot)
    _check_pow2("dev_block_n", dev_block_n)
    return _pass1_impl(x, _member_assign(assign, valid), num_clusters=num_clusters,
                       interpret=_resolve_interpret(interpret), block_k=block_k, block_n=block_n,
                       dev_block_n=dev_block_n, num_warps=num_warps, num_stages=num_stages,
                       f32_dot=f32_dot)


@functools.partial(jax.jit, static_argnames=("num_clusters", "interpret", "block_k", "block_n",
                                             "dev_block_n", "num_warps", "num_stages", "f32_dot"))
def _pass1_impl(x, a_eff, *, num_clusters, interpret, block_k, block_n, dev_block_n, num_warps,
                num_stages, f32_dot):
    e = x.shape[-1]
    xp = _pad_features(x)
    means, counts = _cluster_sums_call(
        xp, a_eff, num_clusters, block_k=block_k, block_n=block_n, num_warps=num_warps,
        num_stages=num_stages, f32_dot=f32_dot, interpret=interpret)
    dev = _deviations_call(xp, a_eff, means, counts, block_n=dev_block_n, num_warps=num_warps,
                           num_stages=2, interpret=interpret)
    return means[..., :e], counts, dev


def pass2(x, assign, valid, outlier, num_clusters, *, interpret=None, **tiles):
    """Pass 2 of the aggregation: centroids and counts without the outliers (see
    centroids_without_outliers)."""
    return centroids_without_outliers(x, assign, valid, outlier, num_clusters, interpret=interpret,
                                      **tiles)

