"""Frame-sharded execution of VGGT over a 1-D device mesh (JAX SPMD; no communication layer of our own).

The frames (axis S of images [B, S, H, W, 3]) are split into D contiguous shards of S/D frames. The model
is the same `VGGT` as on one device, built with `VGGTConfig.frame_axis` set (`sharded_config`): everything
per frame (the DINO patch embed, the frame-attention blocks, every MLP) is left to XLA's propagation of the
frame sharding, the DPT heads run per shard inside shard_map (`VGGT.per_frame`), global attention runs
frame-sharded (`httm_jax.ops.sharded.frame_sharded_attention`: only k/v, merged under HTTM, are
all-gathered), and the camera head's trunk and the tracker (attention over the frames) are left to XLA.
What moves: `httm_jax.parallel.comm`. The rules for S, D and HTTM's temporal groups:
`httm_jax.ops.sharded` (re-exported here: check_frames, shard_local_config, aligned_temporal_block).

Use:
    mesh = frame_mesh()                                  # all devices, axis "frames"
    out = sharded_apply(model, params, images, mesh)     # outputs stay frame-sharded
The params may be anywhere (`httm_jax.load_pretrained` puts them on one device): `sharded_apply` replicates
them over the mesh (`replicate_params`; the last params it replicated are reused while they are alive, so a
loop over batches copies them once). Params loaded straight onto the mesh are used as they are:
    model, params = load_pretrained(path, sharding=NamedSharding(mesh, PartitionSpec()))
or, with the same outputs for B = 1 (sharded_apply also runs B > 1 one batch element at a time, which keeps
the aggregator's B*S reshapes frame-sharded):
    cfg = sharded_config(model.config)                   # frame_axis="frames"
    with jax.set_mesh(mesh):
        out = jax.jit(VGGT(cfg).apply)(params, shard_frames(images, mesh))
"""

from __future__ import annotations

import dataclasses
import functools
import weakref
from typing import Any, Optional, Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from httm_jax.models.vggt import VGGT, check_inputs
from httm_jax.ops.sharded import (DEFAULT_AXIS, aligned_temporal_block, check_frames, frame_sharded_attention,
                                  shard_local_config)

Array = jax.Array
__all__ = ["DEFAULT_AXIS", "frame_mesh", "shard_frames", "replicate_params", "sharded_config", "sharded_forward_fn",
           "sharded_apply", "check_frames", "shard_local_config", "aligned_temporal_block", "frame_sharded_attention"]


# ----------------------------------------------------------------------------------------------- mesh
def frame_mesh(num_devices: Optional[int] = None, axis: str = DEFAULT_AXIS,
               devices: Optional[Sequence[Any]] = None) -> Mesh:
    """1-D mesh of `num_devices` devices (default: all of `devices` or of jax.devices()) named `axis`.

    The axis is Auto (XLA propagates the frame sharding through the per-frame layers).
    """
    devs = list(jax.devices() if devices is None else devices)
    n = len(devs) if num_devices is None else num_devices
    if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= len(devs):
        raise ValueError(f"num_devices={num_devices!r} is invalid: choose 1..{len(devs)} (devices available: "
                         f"{len(devs)}; on CPU set XLA_FLAGS=--xla_force_host_platform_device_count=N before jax "
                         "starts to get N fake devices)")
    return Mesh(np.asarray(devs[:n]), (axis,), axis_types=(AxisType.Auto,))


def shard_frames(x: Array, mesh: Mesh, axis: str = DEFAULT_AXIS, frame_dim: int = 1) -> Array:
    """Place x with dimension `frame_dim` (S of [B, S, ...]) split over `axis`; other dims replicated."""
    spec = [None] * x.ndim
    spec[frame_dim] = axis
    check_frames(x.shape[frame_dim], mesh.shape[axis])
    return jax.device_put(x, NamedSharding(mesh, P(*spec)))


def replicate_params(params: Any, mesh: Mesh) -> Any:
    """params (any tree of arrays) with every leaf on `mesh`: a leaf already placed on the mesh (replicated,
    or sharded over it on purpose) is kept as it is, every other one is copied to all of the mesh's devices
    (replicated). With every leaf in place it copies nothing and returns `params` itself.

    The last tree it replicated is remembered while its leaves are alive: called again with the same leaves
    (a loop over batches with the params of `load_pretrained` on one device) it returns the same copies
    instead of copying again. Over several processes (`httm_jax.parallel.distributed`) every process fills its own
    devices from its own copy of the params (the processes must hold the same values, as after loading one
    checkpoint); nothing moves between processes.
    """
    leaves, treedef = jax.tree_util.tree_flatten(params)
    target = NamedSharding(mesh, P())
    move = [i for i, x in enumerate(leaves) if not _on_mesh(x, mesh, target)]
    if not move:
        return params
    key = (treedef, mesh, tuple(move))
    hit = _REPLICATED.get("last")
    if hit is not None and hit[0] == key and all(r() is leaves[i] for r, i in zip(hit[1], move)):
        placed = hit[2]
    else:
        _REPLICATED.clear()  # drop the previous copies before making new ones
        src = [leaves[i] for i in move]
        if target.is_fully_addressable:
            placed = jax.device_put(src, target)
        else:
            placed = [_replicate_from_host(x, target) for x in src]
        try:
            _REPLICATED["last"] = (key, [weakref.ref(x) for x in src], placed)
        except TypeError:  # a leaf without weak references (a Python scalar): not remembered
            pass
    out = list(leaves)
    for i, x in zip(move, placed):
        out[i] = x
    return jax.tree_util.tree_unflatten(treedef, out)


_REPLICATED: dict = {}


def _on_mesh(x: Any, mesh: Mesh, replicated: NamedSharding) -> bool:
    """x is a jax.Array placed on `mesh` (any NamedSharding of it, or replicated over its devices)."""
    if not isinstance(x, jax.Array):
        return False
    s = x.sharding
    if isinstance(s, NamedSharding) and s.mesh == mesh:
        return True
    return s.device_set == replicated.device_set and s.is_equivalent_to(replicated, x.ndim)


def _replicate_from_host(x: Any, target: NamedSharding) -> Array:
    """x replicated over a mesh that spans several processes: this process's devices get its own host copy
    (an array already spread over several processes is resharded by jax instead)."""
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return jax.device_put(x, target)
    host = np.asarray(x)
    return jax.make_array_from_callback(host.shape, target, lambda index: host[index])


# ------------------------------------------------------------------------------- sharded model
def sharded_config(config: Any, axis: str = DEFAULT_AXIS) -> Any:
    """`config` (a VGGTConfig) with global attention frame-sharded over mesh axis `axis`."""
    return dataclasses.replace(config, frame_axis=axis)


def sharded_forward_fn(config: Any, mesh: Mesh, axis: str = DEFAULT_AXIS):
    """The jitted forward(params, images, queries=None) that `sharded_apply` runs (cached per config and mesh).

    config: a VGGTConfig (frame_axis is set to `axis`). Call it (or `.lower(...)` it to inspect the HLO)
    under `with jax.set_mesh(mesh):` with images [B, S, H, W, 3] placed by `shard_frames`.
    """
    return _forward_fn(sharded_config(config, axis), mesh, axis)


@functools.lru_cache(maxsize=32)
def _forward_fn(config: Any, mesh: Mesh, axis: str):
    model = VGGT(config)

    def forward(params, images, queries=None):
        if images.shape[0] == 1:
            return model.apply(params, images, queries)

        def step(xs):  # one batch element at a time keeps B*S reshapes frame-sharded
            im, qu = xs
            out = model.apply(params, im[None], None if qu is None else qu[None])
            return jax.tree_util.tree_map(lambda t: t[0], out)

        return jax.lax.map(step, (images, queries))

    return jax.jit(forward)


def sharded_apply(model: Any, params: Any, images: Any, mesh: Optional[Mesh] = None,
                  query_points: Any = None, *, axis: Optional[str] = None) -> dict:
    """VGGT forward pass with the frames sharded over a 1-D mesh: the outputs of
    `model.apply(params, images, query_points)` (up to float reassociation), kept frame-sharded.

    model: a VGGT; params: its {"params": ...}, on any device (replicated over the mesh here when they are not
    on it: `replicate_params`); images [B, S, H, W, 3] or [S, H, W, 3] in [0, 1], S a multiple
    of the mesh size; query_points [B, N, 2] or [N, 2] (track head) or None. mesh: default `frame_mesh()`;
    axis: default the mesh's only axis. The aggregator runs in the global view with global attention
    frame-sharded (`frame_sharded_attention`); the DPT heads (depth, points, the track head's feature
    extractor) run per shard inside shard_map; the camera head and the tracker (attention over the frames)
    are left to XLA. Batch elements (B > 1) run one after the other.
    """
    mesh = frame_mesh() if mesh is None else mesh
    if axis is None:
        if len(mesh.axis_names) != 1:
            raise ValueError(f"mesh has axes {mesh.axis_names}: pass axis= naming the frame axis")
        axis = mesh.axis_names[0]
    cfg = model.config
    images, query_points = check_inputs(images, query_points, cfg.patch_size)
    shard_local_config(cfg.merge, images.shape[1], mesh.shape[axis])
    fn = sharded_forward_fn(cfg, mesh, axis)
    params = replicate_params(params, mesh)
    with jax.set_mesh(mesh):
        return fn(params, shard_frames(images, mesh, axis), query_points)
