"""Frame sharding over several processes (hosts) with JAX's own distributed runtime.

One program runs in every process (multi-controller JAX). `initialize` starts `jax.distributed` (on CPU it
also picks the gloo collectives); after it `jax.devices()` lists the devices of all processes and
`global_frame_mesh` puts them on one frame axis, process-major, so process p's devices hold one contiguous
range of frames (`local_frames`). Each process then

  * restores the params from a converted checkpoint with the target sharding (`load_params`: orbax reads
    only what this process's devices hold; the params are replicated over the frame axis, so every process
    reads every leaf once, for its own devices, and nothing of another process's);
  * feeds only its own frames (`global_images`: `jax.make_array_from_process_local_data`);
  * runs the same frame-sharded forward pass as one host (`httm_jax.parallel.sharding.sharded_forward_fn`: global
    attention gathers keys/values over the mesh, everything per frame stays on its device);
  * gets the outputs it asks for (`gather_outputs`): "local" (its own frames, numpy), "all" (every frame on
    every process: `multihost_utils.process_allgather`) or "none" (the global jax.Arrays as they are).

Launch (one command per process, same arguments except the process id):

    # on every host (process id 0 on the coordinator's host, 1, 2, ... elsewhere)
    from httm_jax.parallel import distributed as dist
    dist.initialize("10.0.0.1:1234", num_processes=2, process_id=PID)
    mesh = dist.global_frame_mesh()
    model, params = dist.load_params("vggt-1b-ckpt", mesh)
    mine = dist.local_frames(S, mesh)                      # this process's frames
    out = dist.distributed_apply(model, params, images[:, mine], S, mesh, gather="local")

The number of processes must divide the number of frames (and the mesh size must divide it too: see
`httm_jax.parallel.sharding.check_frames`); `local_frames` raises a ValueError naming the valid frame counts.
"""

from __future__ import annotations

from typing import Any, Optional

import jax
import numpy as np
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from httm_jax.parallel import sharding as sh

GATHER = ("local", "all", "none")


def initialize(coordinator_address: str, num_processes: int, process_id: int, *,
               local_device_ids: Optional[Any] = None, cpu_collectives: str = "gloo",
               initialization_timeout: int = 120, heartbeat_timeout_seconds: int = 100) -> None:
    """`jax.distributed.initialize` for this process; call it before any other jax call.

    cpu_collectives: the cross-process collectives of the CPU backend ("gloo" in jax 0.10 .. 0.12; "mpi"
    needs an MPI build); ignored on GPU (NCCL). heartbeat_timeout_seconds: how long a silent process counts
    as alive (raise it on an oversubscribed machine, where a starved process misses heartbeats). Raises
    ValueError on a process id outside 0..n-1.
    """
    if not (isinstance(num_processes, int) and num_processes >= 1):
        raise ValueError(f"num_processes={num_processes!r} is invalid: it must be an integer >= 1")
    if not (isinstance(process_id, int) and 0 <= process_id < num_processes):
        raise ValueError(f"process_id={process_id!r} is invalid: choose 0..{num_processes - 1}")
    if cpu_collectives:
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id, local_device_ids=local_device_ids,
                               initialization_timeout=initialization_timeout,
                               heartbeat_timeout_seconds=heartbeat_timeout_seconds)


def global_frame_mesh(axis: str = sh.DEFAULT_AXIS):
    """One 1-D frame mesh over the devices of all processes, process-major (each process's devices are
    consecutive on the axis, so it holds a contiguous range of frames)."""
    devs = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return sh.frame_mesh(devices=devs, axis=axis)


def local_frames(frames: int, mesh=None, axis: str = sh.DEFAULT_AXIS) -> slice:
    """The frames this process must feed: slice(start, stop) of the S frames.

    ValueError when the process count (or the mesh size) does not divide S."""
    mesh = global_frame_mesh(axis) if mesh is None else mesh
    nproc = jax.process_count()
    if frames % nproc:
        lo, hi = frames - frames % nproc, frames + nproc - frames % nproc
        raise ValueError(f"{frames} frames cannot be split evenly over {nproc} processes: every process feeds "
                         f"S / processes frames (use {lo} or {hi} frames)")
    per_dev = sh.check_frames(frames, mesh.shape[axis])
    devs = list(mesh.devices.reshape(-1))
    mine = [i for i, d in enumerate(devs) if d.process_index == jax.process_index()]
    if not mine or mine != list(range(mine[0], mine[-1] + 1)):
        raise ValueError("this process's devices are not one contiguous run of the frame mesh: build the mesh "
                         "with global_frame_mesh()")
    return slice(mine[0] * per_dev, (mine[-1] + 1) * per_dev)


def global_images(local_images, frames: int, mesh=None, axis: str = sh.DEFAULT_AXIS):
    """This process's frames [B, S_local, H, W, 3] -> the global frame-sharded images [B, S, H, W, 3]
    (no copy to other processes: `jax.make_array_from_process_local_data`)."""
    mesh = global_frame_mesh(axis) if mesh is None else mesh
    local_images = np.asarray(local_images)
    want = local_frames(frames, mesh, axis)
    if local_images.ndim != 5 or local_images.shape[1] != want.stop - want.start:
        raise ValueError(f"local images of shape {local_images.shape}: expected [B, {want.stop - want.start}, H, "
                         f"W, 3] (frames {want.start}..{want.stop - 1} of {frames} on process "
                         f"{jax.process_index()})")
    shape = (local_images.shape[0], frames) + local_images.shape[2:]
    return jax.make_array_from_process_local_data(NamedSharding(mesh, P(None, axis)), local_images, shape)


def load_params(path, mesh=None, *, dtype: Any = None, overrides: Optional[dict] = None,
                axis: str = sh.DEFAULT_AXIS):
    """(model, {"params": ...}) from any checkpoint name (httm_jax.load_pretrained: a hub repo id, a converted
    folder, a torch file), restored straight into the replicated
    sharding of the global mesh (each process reads the leaves for its own devices)."""
    from httm_jax.weights.load import load_pretrained  # noqa: PLC0415

    mesh = global_frame_mesh(axis) if mesh is None else mesh
    return load_pretrained(path, dtype=dtype, sharding=NamedSharding(mesh, P()), overrides=overrides)


def distributed_apply(model, params, local_images, frames: int, mesh=None, *, axis: str = sh.DEFAULT_AXIS,
                      gather: str = "local") -> dict:
    """The frame-sharded VGGT forward pass over all processes; every process calls it with its own frames
    (`local_frames`, images [B, S_local, H, W, 3]). params: as `load_params` restores them (replicated over
    the global mesh), or on this process's devices (`httm_jax.load_pretrained`: every process fills its own
    devices from them, see `httm_jax.parallel.sharding.replicate_params`). gather: "local" -> numpy outputs of this
    process's frames (read from its own shards; an output XLA left replicated is cut along its frame axis), "all" ->
    numpy outputs of every frame on every process (one all-gather per output), "none" -> the global
    jax.Arrays, frame-sharded over all processes."""
    if gather not in GATHER:
        raise ValueError(f"gather={gather!r} is unknown: choose one of {', '.join(GATHER)}")
    mesh = global_frame_mesh(axis) if mesh is None else mesh
    sh.shard_local_config(model.config.merge, frames, mesh.shape[axis])
    images = global_images(local_images, frames, mesh, axis)
    params = sh.replicate_params(params, mesh)
    fn = sh.sharded_forward_fn(model.config, mesh, axis)
    with jax.set_mesh(mesh):
        out = fn(params, images)
    return gather_outputs(out, frames, mesh, axis, gather)


def gather_outputs(out, frames: int, mesh=None, axis: str = sh.DEFAULT_AXIS, gather: str = "local"):
    """Outputs of `distributed_apply` as asked: see there."""
    if gather == "none":
        return out
    if gather == "all":
        from jax.experimental import multihost_utils  # noqa: PLC0415

        return jax.tree_util.tree_map(lambda x: np.asarray(multihost_utils.process_allgather(x, tiled=True)), out)
    mesh = global_frame_mesh(axis) if mesh is None else mesh
    mine = local_frames(frames, mesh, axis)
    return jax.tree_util.tree_map(lambda x: _local_part(x, mine, frames), out)


def _local_part(x, mine: slice, frames: int):
    """This process's frames of a global array: the dim it is sharded on (else the first dim of size S,
    else the whole array), from the addressable shards only (no communication)."""
    shards = x.addressable_shards
    cut = [i for i, sl in enumerate(shards[0].index) if (sl.start or 0, x.shape[i] if sl.stop is None else sl.stop)
           != (0, x.shape[i])]
    if not cut:  # replicated: every process holds it all
        data = np.asarray(shards[0].data)
        dims = [i for i, n in enumerate(x.shape) if n == frames]
        return np.take(data, np.arange(mine.start, mine.stop), axis=dims[0]) if dims else data
    dim = cut[0]
    shape = list(x.shape)
    shape[dim] = mine.stop - mine.start
    out = np.empty(shape, x.dtype)
    for sd in shards:
        sl = sd.index[dim]
        start = (sl.start or 0) - mine.start
        stop = (x.shape[dim] if sl.stop is None else sl.stop) - mine.start
        idx = [slice(None)] * x.ndim
        idx[dim] = slice(start, stop)
        out[tuple(idx)] = np.asarray(sd.data)
    return out
