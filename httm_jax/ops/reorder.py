"""HTTM step 1: the static temporal reordering of a global-attention sequence (docs/HTTM.md).

A sequence holds S frames of P tokens, frame-major; the first `num_special_tokens` tokens of every frame are
special (camera, registers) and never merge. The Np = P - num_special patch tokens of a frame (row-major)
form spatial blocks of n_s consecutive tokens (the last one shorter); frames form temporal groups of n_t
consecutive frames (the last one shorter; n_t is clipped to S). Merging block (g, j) holds spatial block j of
every frame of group g, frame-major inside. Blocks are numbered g-major: block = g * num_spatial + j.

Everything here is numpy, computed once per (S, P, n_s, n_t, num_special) and cached:
- `temporal_reorder_index` returns the explicit index arrays (the reference layout, used by tests and by the
  plain-numpy reference);
- `block_classes` splits the blocks into at most four classes of equal shape (full / last temporal group x
  full / last spatial block). The jitted ops move tokens into and out of a class with slices, reshapes and
  transposes only (`to_blocks`, `from_blocks`): no gather of the whole sequence and no padded slots.
- `chunk_box` / `read_box` / `take_box` / `stack_box` stream a class through a `lax.map` over boxes of
  (rows, groups, spatial blocks): each step reads its blocks straight from the [R, L, F] sequence with one
  dynamic slice, so no reordered copy of the whole sequence (nor an f32 copy of it) is ever live (half
  precision on CPU: `step_read`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from httm_jax.ops.config import check_int
from httm_jax.utils.backend import step_read, targets_gpu

# f32 bytes of the block data of one streamed step (`chunk_box`): small enough that the temporaries of a
# step are a rounding error next to q/k/v at thousands of frames, large enough that the steps stay few (on
# GPU every step is a few kernel launches).
CHUNK_BYTES_CPU = 32 * 2**20
CHUNK_BYTES_GPU = 512 * 2**20


class TemporalReorder(NamedTuple):
    """The static reordering of one (num_frames, tokens_per_frame, config) shape. All arrays are numpy.

    perm [L]: reordered position i holds original token perm[i]; order = the special tokens (frame-major),
        then the real slots of blocks 0, 1, ... (each frame-major).
    inverse [L]: inverse permutation (perm[inverse[p]] == p).
    special [S * num_special]: original positions of the special tokens (frame-major).
    blocks [num_blocks, n_b]: original position of every block slot; a block's real tokens fill its first
        slots frame-major (slot = t * s_j + i for frame t of the group and token i of the spatial block),
        padded slots hold 0.
    valid [num_blocks, n_b]: the slot holds a real token.
    frame0 [num_blocks, n_b]: the slot holds a token of frame 0 (only blocks of temporal group 0).
    block_frames / block_width / block_size [num_blocks]: frames in the block's group, tokens of its
        spatial block, and real tokens (= block_frames * block_width).
    """

    num_frames: int
    tokens_per_frame: int
    num_special: int
    spatial_block: int
    temporal_block: int
    num_groups: int
    num_spatial: int
    perm: np.ndarray
    inverse: np.ndarray
    special: np.ndarray
    blocks: np.ndarray
    valid: np.ndarray
    frame0: np.ndarray
    block_frames: np.ndarray
    block_width: np.ndarray
    block_size: np.ndarray

    @property
    def num_blocks(self) -> int:
        return self.num_groups * self.num_spatial

    @property
    def block_slots(self) -> int:
        """n_b = n_s * n_t with n_t clipped to S (and n_s to the patch tokens of a frame)."""
        return self.blocks.shape[1]

    @property
    def num_patch(self) -> int:
        """Patch tokens of the whole sequence, S * (P - num_special)."""
        return self.num_frames * (self.tokens_per_frame - self.num_special)


class BlockClass(NamedTuple):
    """Blocks of equal shape: frames [frame_start, frame_start + groups * frames) and patch tokens
    [token_start, token_start + spatial * width) of every frame (patch-token units, specials excluded).

    block_ids [groups * spatial]: global block numbers, in the class's own order (g-major).
    """

    frame_start: int
    groups: int
    frames: int
    token_start: int
    spatial: int
    width: int
    block_ids: np.ndarray

    @property
    def num_blocks(self) -> int:
        return self.groups * self.spatial

    @property
    def size(self) -> int:
        """Tokens per block (no padding inside a class)."""
        return self.frames * self.width


def _readonly(*arrays):
    for a in arrays:
        a.setflags(write=False)


def _check_shape(num_frames, tokens_per_frame, num_special):
    for name, val in (("num_frames", num_frames), ("tokens_per_frame", tokens_per_frame)):
        check_int(name, val, 1)
    if tokens_per_frame <= num_special:
        raise ValueError(
            f"tokens_per_frame={tokens_per_frame} leaves no patch token after the {num_special} special "
            "tokens of a frame: pass the tokens per frame including the special tokens"
        )


@functools.lru_cache(maxsize=64)
def _reorder(num_frames: int, tokens_per_frame: int, n_s: int, n_t: int, nsp: int) -> TemporalReorder:
    s_, p_ = num_frames, tokens_per_frame
    n_patch = p_ - nsp
    n_s = min(n_s, n_patch)
    n_t = min(n_t, s_)
    num_spatial = -(-n_patch // n_s)
    num_groups = -(-s_ // n_t)
    n_b = n_s * n_t

    g = np.arange(num_groups)
    j = np.arange(num_spatial)
    frames = np.minimum(n_t, s_ - g * n_t)                      # [G]
    width = np.minimum(n_s, n_patch - j * n_s)                  # [J]
    block_frames = np.repeat(frames, num_spatial)
    block_width = np.tile(width, num_groups)
    block_size = block_frames * block_width
    first_frame = np.repeat(g * n_t, num_spatial)
    first_token = np.tile(j * n_s, num_groups)

    # slot p of block b: frame t = p // width_b, token i = p % width_b (frame-major, compact).
    slot = np.arange(n_b)[None, :]
    t = slot // block_width[:, None]
    i = slot % block_width[:, None]
    valid = slot < block_size[:, None]
    frame = first_frame[:, None] + t
    pos = frame * p_ + nsp + first_token[:, None] + i
    blocks = np.where(valid, pos, 0).astype(np.int64)
    frame0 = valid & (frame == 0)

    special = (np.arange(s_)[:, None] * p_ + np.arange(nsp)[None, :]).reshape(-1).astype(np.int64)
    perm = np.concatenate([special, blocks[valid]])
    inverse = np.empty_like(perm)
    inverse[perm] = np.arange(perm.size)
    assert perm.size == s_ * p_
    _readonly(perm, inverse, special, blocks, valid, frame0, block_frames, block_width, block_size)
    return TemporalReorder(
        num_frames=s_, tokens_per_frame=p_, num_special=nsp, spatial_block=n_s, temporal_block=n_t,
        num_groups=num_groups, num_spatial=num_spatial, perm=perm, inverse=inverse, special=special,
        blocks=blocks, valid=valid, frame0=frame0, block_frames=block_frames, block_width=block_width,
        block_size=block_size,
    )


def temporal_reorder_index(num_frames: int, tokens_per_frame: int, config) -> TemporalReorder:
    """The static reordering of S = num_frames frames of P = tokens_per_frame tokens (specials included).

    config: an HTTMConfig (uses spatial_block, temporal_block, num_special_tokens). n_t is clipped to S and
    n_s to the patch tokens of a frame. Cached; the returned arrays are read-only numpy.
    """
    nsp = config.num_special_tokens
    _check_shape(num_frames, tokens_per_frame, nsp)
    return _reorder(int(num_frames), int(tokens_per_frame), config.spatial_block, config.temporal_block, nsp)


@functools.lru_cache(maxsize=64)
def _classes(num_frames: int, n_patch: int, n_s: int, n_t: int) -> tuple[BlockClass, ...]:
    num_spatial = -(-n_patch // n_s)
    full_g, last_t = divmod(num_frames, n_t)
    full_j, last_w = divmod(n_patch, n_s)
    g_parts = [(0, full_g, n_t)] if full_g else []
    if last_t:
        g_parts.append((full_g, 1, last_t))
    j_parts = [(0, full_j, n_s)] if full_j else []
    if last_w:
        j_parts.append((full_j, 1, last_w))
    out = []
    for g0, ng, t in g_parts:
        for j0, nj, w in j_parts:
            ids = ((g0 + np.arange(ng))[:, None] * num_spatial + (j0 + np.arange(nj))[None, :]).reshape(-1)
            _readonly(ids)
            out.append(BlockClass(frame_start=g0 * n_t, groups=ng, frames=t, token_start=j0 * n_s,
                                  spatial=nj, width=w, block_ids=ids))
    return tuple(out)


def block_classes(ri: TemporalReorder) -> tuple[BlockClass, ...]:
    """The blocks of `ri` split into at most 4 classes of equal block shape (no padding), g-major."""
    return _classes(ri.num_frames, ri.tokens_per_frame - ri.num_special, ri.spatial_block, ri.temporal_block)


# ----------------------------------------------------------------------------------------------- jitted moves


def to_blocks(x, ri: TemporalReorder, cls: BlockClass):
    """x [..., L, F] (original order) -> [..., cls.num_blocks, cls.size, F]: the class's blocks, frame-major.

    Slices, a reshape and a transpose only.
    """
    lead, f = x.shape[:-2], x.shape[-1]
    nl = len(lead)
    x = x.reshape(*lead, ri.num_frames, ri.tokens_per_frame, f)
    f0, nf = cls.frame_start, cls.groups * cls.frames
    t0, nt = ri.num_special + cls.token_start, cls.spatial * cls.width
    x = x[..., f0:f0 + nf, t0:t0 + nt, :]
    x = x.reshape(*lead, cls.groups, cls.frames, cls.spatial, cls.width, f)
    ax = list(range(nl))
    x = x.transpose(*ax, nl, nl + 2, nl + 1, nl + 3, nl + 4)
    return x.reshape(*lead, cls.num_blocks, cls.size, f)


def specials(x, ri: TemporalReorder):
    """x [..., L, F] -> [..., S * num_special, F] (frame-major)."""
    lead, f = x.shape[:-2], x.shape[-1]
    x = x.reshape(*lead, ri.num_frames, ri.tokens_per_frame, f)[..., :ri.num_special, :]
    return x.reshape(*lead, ri.num_frames * ri.num_special, f)


def from_blocks(parts, special, ri: TemporalReorder):
    """Inverse of `to_blocks` + `specials`: parts = one [..., nb_c, size_c, F] array per class (in
    `block_classes(ri)` order), special [..., S * num_special, F] -> [..., L, F] in the original order."""
    classes = block_classes(ri)
    lead, f = special.shape[:-2], special.shape[-1]
    nl = len(lead)
    grids = {}
    for cls, y in zip(classes, parts):
        y = y.reshape(*lead, cls.groups, cls.spatial, cls.frames, cls.width, f)
        ax = list(range(nl))
        y = y.transpose(*ax, nl, nl + 2, nl + 1, nl + 3, nl + 4)
        grids[(cls.frame_start, cls.token_start)] = y.reshape(
            *lead, cls.groups * cls.frames, cls.spatial * cls.width, f)
    sp = special.reshape(*lead, ri.num_frames, ri.num_special, f)
    rows = []
    f_starts = sorted({c.frame_start for c in classes})
    for fs in f_starts:
        cols = [grids[(fs, ts)] for ts in sorted({c.token_start for c in classes if c.frame_start == fs})]
        rows.append(jnp.concatenate(cols, axis=-2) if len(cols) > 1 else cols[0])
    patches = jnp.concatenate(rows, axis=-3) if len(rows) > 1 else rows[0]
    out = jnp.concatenate([sp, patches], axis=-2) if ri.num_special else patches
    return out.reshape(*lead, ri.num_frames * ri.tokens_per_frame, f)


def class_positions(ri: TemporalReorder, cls: BlockClass) -> np.ndarray:
    """Original positions of the class's slots [nb_c, size_c] (numpy; == ri.blocks[cls.block_ids] cut to size)."""
    return ri.blocks[cls.block_ids, :cls.size]


# ------------------------------------------------------------- 2D spatial tiles (a candidate beyond the paper)


@functools.lru_cache(maxsize=64)
def tile_order(rows: int, cols: int, tile: tuple[int, int]) -> np.ndarray:
    """Patch order [rows * cols] that makes every run of th * tw consecutive patches a th x tw rectangle of
    the patch grid: position i of the new order holds row-major patch order[i] (numpy, read-only).

    The full tiles come first (tile-major, row-major inside a tile), then the bottom strip (rows below the
    last full tile row, column-major, so a run is a narrow full-height column block), then the right strip
    (columns right of the last full tile column, row-major). Runs of the two strips are compact but not
    rectangles of the tile's shape.
    """
    th, tw = min(tile[0], rows), min(tile[1], cols)
    grid = np.arange(rows * cols, dtype=np.int64).reshape(rows, cols)
    r0, c0 = (rows // th) * th, (cols // tw) * tw
    full = grid[:r0, :c0].reshape(rows // th, th, cols // tw, tw).transpose(0, 2, 1, 3).reshape(-1)
    bottom = grid[r0:, :].T.reshape(-1)
    right = grid[:r0, c0:].reshape(-1)
    order = np.concatenate([full, bottom, right])
    assert order.size == rows * cols
    order.setflags(write=False)
    return order


def check_tile_grid(patch_hw, num_patch: int) -> tuple[int, int]:
    """(rows, cols) of a frame's patch grid, checked against the patch tokens of a frame."""
    if patch_hw is None:
        raise ValueError("spatial_tile needs the patch grid: pass patch_hw=(rows, cols) to httm_attention "
                         "(the model passes it; or use spatial_tile=None)")
    rows, cols = (int(x) for x in patch_hw)
    if rows * cols != num_patch:
        raise ValueError(f"patch_hw={tuple(patch_hw)} holds {rows * cols} patches but a frame has {num_patch} "
                         "patch tokens (tokens per frame minus num_special_tokens)")
    return rows, cols


def permute_patches(x, order: np.ndarray, num_frames: int, num_special: int):
    """x [..., L, F] -> the same with the patch tokens of every frame in `order` (one static gather; the
    special tokens stay first)."""
    lead, f = x.shape[:-2], x.shape[-1]
    y = x.reshape(*lead, num_frames, -1, f)
    p = jnp.take(y[..., num_special:, :], jnp.asarray(order), axis=-2)
    y = jnp.concatenate([y[..., :num_special, :], p], axis=-2) if num_special else p
    return y.reshape(*lead, -1, f)


def sequence_inverse(order: np.ndarray, num_frames: int, num_special: int) -> np.ndarray:
    """[L] index: original token p sits at position inverse[p] of the `permute_patches` sequence."""
    p_ = order.size + num_special
    inv = np.empty(order.size, np.int64)
    inv[order] = np.arange(order.size)
    frame = np.concatenate([np.arange(num_special), num_special + inv])
    out = (np.arange(num_frames)[:, None] * p_ + frame[None, :]).reshape(-1)
    return out.astype(np.int32)


# ------------------------------------------------------------------------------------------ streamed boxes


class Box(NamedTuple):
    """A `lax.map` over a grid [R, G, J] of blocks (R rows = batch * heads, G groups, J spatial blocks of a
    class) in steps of r x g x j blocks (each dividing its axis); step i covers box (i // (ng * nj),
    (i // nj) % ng, i % nj)."""

    rows: int
    groups: int
    spatial: int
    r: int
    g: int
    j: int

    @property
    def steps(self) -> int:
        return (self.rows // self.r) * (self.groups // self.g) * (self.spatial // self.j)

    @property
    def blocks(self) -> int:
        """Blocks of one step (r * g * j)."""
        return self.r * self.g * self.j


def _divisor(n: int, limit: int) -> int:
    """Largest divisor of n that is <= limit (>= 1)."""
    for d in range(max(1, min(n, limit)), 0, -1):
        if n % d == 0:
            return d
    return 1


def chunk_bytes() -> int:
    """Default f32 bytes of a streamed step's blocks (CHUNK_BYTES_GPU when targeting a GPU)."""
    return CHUNK_BYTES_GPU if targets_gpu() else CHUNK_BYTES_CPU


def chunk_box(rows: int, groups: int, spatial: int, block_bytes: int, max_bytes: int | None = None) -> Box:
    """Steps over a [rows, groups, spatial] grid of blocks of `block_bytes` each, about max_bytes a step:
    whole (row, all groups) slabs when they fit, else groups of one row, else spatial blocks of one group."""
    max_bytes = chunk_bytes() if max_bytes is None else max_bytes
    nmax = max(1, max_bytes // max(1, block_bytes))
    if groups * spatial <= nmax:
        return Box(rows, groups, spatial, _divisor(rows, nmax // (groups * spatial)), groups, spatial)
    if spatial <= nmax:
        return Box(rows, groups, spatial, 1, _divisor(groups, nmax // spatial), spatial)
    return Box(rows, groups, spatial, 1, 1, _divisor(spatial, nmax))


def _start(box: Box, i):
    ng, nj = box.groups // box.g, box.spatial // box.j
    return (i // (ng * nj)) * box.r, ((i // nj) % ng) * box.g, (i % nj) * box.j


def _step_slice(x, starts, sizes, i, steps: int):
    """lax.dynamic_slice(x, starts, sizes) in step i of a `steps`-step loop (see `step_read`)."""
    return step_read(lambda: jax.lax.dynamic_slice(x, starts, sizes), i, steps, sizes, x.dtype)


def read_box(x, ri: TemporalReorder, cls: BlockClass, box: Box, i):
    """Blocks of step i (traced) of class `cls`, read from x [R, L, F] (original order) with one dynamic
    slice -> [box.blocks, cls.size, F], in the order of `to_blocks(x, ri, cls)` within the box.

    Half precision: see `step_read` (no full-size copy of x on CPU)."""
    rows, f = x.shape[0], x.shape[-1]
    x = x.reshape(rows, ri.num_frames, ri.tokens_per_frame, f)
    r0, g0, j0 = _start(box, i)
    t, w = cls.frames, cls.width
    zero = jnp.zeros((), jnp.int32)
    y = _step_slice(x, (r0, cls.frame_start + g0 * t, ri.num_special + cls.token_start + j0 * w, zero),
                    (box.r, box.g * t, box.j * w, f), i, box.steps)
    return y.reshape(box.r, box.g, t, box.j, w, f).transpose(0, 1, 3, 2, 4, 5).reshape(box.blocks, t * w, f)


def take_box(a, box: Box, i):
    """Entries of step i of a grid array a [R or 1, G, J, ...] -> [box.blocks, ...] (an R of 1 is shared
    by every row: per-block static tables). Half precision: see `step_read`."""
    r0, g0, j0 = _start(box, i)
    shared = a.shape[0] == 1
    starts = (0 if shared else r0, g0, j0) + (0,) * (a.ndim - 3)
    sizes = (1 if shared else box.r, box.g, box.j) + a.shape[3:]
    y = _step_slice(a, starts, sizes, i, box.steps)
    return jnp.broadcast_to(y, (box.r, box.g, box.j) + a.shape[3:]).reshape(box.blocks, *a.shape[3:])


def stack_box(y, box: Box):
    """Outputs of all steps y [steps, box.blocks, ...] -> [R, G * J, ...] in class block order."""
    rest = y.shape[2:]
    nr, ng, nj = box.rows // box.r, box.groups // box.g, box.spatial // box.j
    y = y.reshape(nr, ng, nj, box.r, box.g, box.j, *rest)
    k = len(rest)
    y = y.transpose(0, 3, 1, 4, 2, 5, *range(6, 6 + k))
    return y.reshape(box.rows, box.groups * box.spatial, *rest)


def map_box(fn, box: Box):
    """lax.map of fn(i) over the steps of `box`; every output leaf [box.blocks, ...] is stacked back to
    [R, G * J, ...] (class block order)."""
    out = jax.lax.map(fn, jnp.arange(box.steps, dtype=jnp.int32))
    return jax.tree_util.tree_map(lambda y: stack_box(y, box), out)
