"""The one compile-and-run path of VGGT's forward pass: `compile_forward` (one executable, or `StagedForward`
when the sequence needs more than one DPT chunk: the aggregator, the camera head and each DPT chunk compiled
as steps that report progress; the same outputs; or, given a frame mesh, `ShardedForward`: the frames split
over its devices) and `run_forward`."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import numpy as np

from httm_jax.run.compile_cache import compile_cached
from httm_jax.run.steps import dpt_heads, step_reporter, stitch_chunks
from httm_jax.utils.chunks import chunk_starts, num_chunks


def runs_in_steps(config, num_frames: int) -> bool:
    """The rule for running the forward pass in steps (StagedForward): the sequence needs more than one DPT chunk,
    so that a long run reports where it is and the first chunk gives an ETA (the outputs are the same)."""
    return num_frames > config.dpt_frames_chunk


def compile_forward(config, params, batch, *, mesh=None, return_stats: bool = False):
    """Compile VGGT(config)'s forward pass for batch [1, S, H, W, 3] (a host array) -> forward(params, batch,
    on_step=None) -> the outputs of `VGGT.apply(..., return_images=False)`: a StagedForward when `runs_in_steps`,
    else one executable (on_step then sees one step, ("forward", 1, 1)). mesh: a 1-D frame mesh
    (`httm_jax.parallel.sharding.frame_mesh`) of more than one device: a ShardedForward, the frames split over
    it (S a multiple of its size). return_stats: the outputs carry the merge's statistics too (`merge_stats`;
    one executable on one device, whatever the length). The one executable and the staged steps go through
    `run.compile_cache.compile_cached`: once `enable_compile_cache` is on, a second run of the same shapes
    neither traces nor lowers the model (the sharded program and the host-offload steps are compiled anew)."""
    from httm_jax.models.vggt import VGGT

    if mesh is not None and mesh.size > 1:
        if return_stats:
            raise ValueError("compile_forward: return_stats is for one device (mesh=None)")
        return ShardedForward(config, params, batch, mesh)
    if runs_in_steps(config, batch.shape[1]) and not return_stats:
        return StagedForward(config, params, batch)
    fn, donate = one_step_program(VGGT(config), return_stats=return_stats)
    return _OneStep(compile_cached(fn, (params, batch), key=(config, return_stats), donate_argnums=donate,
                                   name="forward"))


def compile_tracks(config, params, batch, query_points):
    """Compile VGGT(config)'s forward pass with the track head for batch [1, S, H, W, 3] and query points
    [1, N, 2] (host arrays) -> track(params, batch, query_points) -> the outputs of
    `VGGT.apply(params, batch, query_points, return_images=False)` (track, vis, conf and the heads the config
    enables), waited for. One executable serves every call of these shapes (through the program cache, as
    compile_forward's)."""
    import jax

    from httm_jax.models.vggt import VGGT

    model = VGGT(config)

    def fn(p, x, q):
        return model.apply(p, x, q, return_images=False)

    compiled = compile_cached(fn, (params, batch, query_points), key=(config, "tracks"), name="tracks")

    def track(p, x, q):
        check_batch(x)
        return jax.block_until_ready(compiled(p, x, q))

    return track


def one_step_program(model, *, return_stats: bool = False) -> tuple[Callable, tuple[int, ...]]:
    """The one-step forward pass of `compile_forward` (and of benchmarks/memory_plan.py): fn(params, batch) ->
    outputs without the `images` echo (the caller has the frames), and the argnums to donate: the batch (host
    data, transferred for each call), whose device copy becomes `world_points`, the one output of its shape and
    dtype (nothing when the point head is off)."""
    def fn(p, x):
        return model.apply(p, x, return_images=False, return_stats=return_stats)

    return fn, ((1,) if model.config.enable_point else ())


def check_batch(batch) -> None:
    """The image checks model.apply makes eagerly (NaN / Inf, [0, 1], float dtype), made on the concrete
    batch [B, S, H, W, 3] before a compiled forward pass, where the traced model cannot make them."""
    from httm_jax.models.vggt import _check_image_values

    _check_image_values(np.asarray(batch))


class _OneStep:
    """A compiled whole forward pass with the on_step interface of StagedForward."""

    def __init__(self, compiled):
        self.compiled = compiled

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax

        check_batch(batch)
        out = jax.block_until_ready(self.compiled(params, batch))
        if on_step is not None:
            on_step("forward", 1, 1)
        return out


class ShardedForward:
    """VGGT(config)'s forward pass with the frames split over a 1-D mesh: `parallel.sharding.sharded_apply`'s
    program for one sequence (`sharded_config`: global attention frame-sharded, the DPT heads per shard in
    their chunks), without the images echo and with the batch donated as `one_step_program` does, compiled
    once. The params are replicated over the mesh (`replicate_params`: copied once, reused while alive); the
    outputs come back frame-sharded (np.asarray gathers them). The same outputs as one device up to float
    reassociation, and HTTM's temporal groups formed per shard (`shard_local_config` says when a
    temporal_block straddles shards). One step: on_step sees ("forward", 1, 1).

        forward = ShardedForward(config, params, batch, frame_mesh(2))
        out = forward(params, batch)
    """

    def __init__(self, config, params, batch, mesh):
        import jax
        from jax.sharding import NamedSharding
        from jax.sharding import PartitionSpec as P

        from httm_jax.models.vggt import VGGT
        from httm_jax.parallel.sharding import replicate_params, sharded_config
        from httm_jax.ops.sharded import check_frames, shard_local_config

        if len(mesh.axis_names) != 1:
            raise ValueError(f"ShardedForward takes a 1-D frame mesh (parallel.sharding.frame_mesh); got axes "
                             f"{mesh.axis_names}")
        b, frames = batch.shape[:2]
        if b != 1:
            raise ValueError(f"ShardedForward takes one sequence (batch 1), got batch {b}")
        if config.enable_track:
            raise ValueError("ShardedForward runs the camera, depth and point heads only (enable_track=False)")
        self.mesh, self.axis = mesh, mesh.axis_names[0]
        check_frames(frames, mesh.size)
        shard_local_config(config.merge, frames, mesh.size)   # HTTM's groups inside the shards, or its error
        self.config = sharded_config(config, self.axis)
        fn, donate = one_step_program(VGGT(self.config))
        self.frames_sharding = NamedSharding(mesh, P(None, self.axis))
        images = jax.ShapeDtypeStruct(batch.shape, batch.dtype, sharding=self.frames_sharding)
        with jax.set_mesh(mesh):
            self.compiled = jax.jit(fn, donate_argnums=donate).lower(replicate_params(params, mesh), images).compile()

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax

        from httm_jax.parallel.sharding import replicate_params

        check_batch(batch)
        params = replicate_params(params, self.mesh)
        with jax.set_mesh(self.mesh):
            out = jax.block_until_ready(self.compiled(params, jax.device_put(batch, self.frames_sharding)))
        if on_step is not None:
            on_step("forward", 1, 1)
        return out


def run_forward(forward, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
    """One forward pass of a `compile_forward` result, waited for (so that timings are real); both kinds of
    result check the batch first (check_batch)."""
    return forward(params, batch, on_step=on_step)


class StagedForward:
    """VGGT(config)'s forward pass run as its own steps (`VGGT.aggregate`, `VGGT.camera`, `VGGT.depth` /
    `VGGT.points`), each compiled separately, so that a long sequence reports where it is: the aggregator, the
    camera head, then the depth and point heads `config.dpt_frames_chunk` frames at a time. Same outputs as
    VGGT(config).apply(..., return_images=False): the DPT heads see every frame on its own, and the chunks
    follow utils.chunks as DPTHead._chunked's do (the ragged last one overlaps the previous one).

    With `config.offload_kept_layers` the aggregator runs one segment per program and each kept layer goes to
    host memory between programs (`run.offload.OffloadedSteps`: the device holds no kept layer; the per-frame
    maps come back as numpy arrays).

        staged = StagedForward(config, params, batch)      # compiles every step
        out = staged(params, batch, on_step=lambda stage, done, total: ...)
    """

    def __init__(self, config, params, batch):
        import jax

        from httm_jax.models.vggt import VGGT

        if config.enable_track:
            raise ValueError("StagedForward runs the camera, depth and point heads only (enable_track=False)")
        b, self.num_frames = batch.shape[:2]
        if b != 1:
            raise ValueError(f"StagedForward takes one sequence (batch 1), got batch {b}")
        self.chunk = min(int(config.dpt_frames_chunk), self.num_frames)
        self.config = config = dataclasses.replace(config, dpt_frames_chunk=self.chunk)
        self._offloaded = None
        if config.offload_kept_layers:
            from httm_jax.run.offload import OffloadedSteps

            self._offloaded = OffloadedSteps(config, params, batch)
            return
        self.model = model = VGGT(config)
        p = params["params"] if "params" in params else params

        def step(name, method, *args):
            """A model step that reads only its submodule's params, compiled for args through the program
            cache (a second run of these shapes does not trace it)."""
            return compile_cached(lambda pp, *a: model.apply({"params": {name: pp}}, *a, method=method), args,
                                  key=(config, name, method.__name__), name=f"step-{name}")

        self._agg = step("aggregator", VGGT.aggregate, p["aggregator"], batch)
        kept = self._agg.out_info             # the kept layers' shapes, from the executable (no second trace)
        layer_shape, dtype = kept.layer_shape(), kept.dtype
        if config.enable_camera:
            self._cam = step("camera_head", VGGT.camera, p["camera_head"],
                             jax.ShapeDtypeStruct((*layer_shape[:2], 1, layer_shape[3]), dtype))
        chunk_tokens = {k: jax.ShapeDtypeStruct((1, self.chunk, *layer_shape[2:]), dtype) for k in kept}
        chunk_images = jax.ShapeDtypeStruct((1, self.chunk, *batch.shape[2:]), batch.dtype)
        self._heads = {}
        for name, method, hcfg, keys in dpt_heads(config):
            layers = hcfg.intermediate_layer_idx
            needed = {k: chunk_tokens[k] for k in layers}
            self._heads[name] = (step(name, method, p[name], needed, chunk_images), keys, layers)

    def steps(self) -> int:
        """Number of steps a call reports: aggregator, camera head, then each DPT chunk of each head (offloaded:
        the patch embedding and each aggregator segment instead of the aggregator)."""
        if self._offloaded is not None:
            return self._offloaded.steps()
        n_chunks = num_chunks(self.num_frames, self.chunk)
        return 1 + int(self.config.enable_camera) + n_chunks * len(self._heads)

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax
        import jax.numpy as jnp

        check_batch(batch)
        if self._offloaded is not None:
            return self._offloaded(params, batch, on_step)
        p = params["params"] if "params" in params else params
        step = step_reporter(on_step, self.steps())

        tokens = jax.block_until_ready(self._agg(p["aggregator"], batch))
        step("aggregator")
        out: dict[str, Any] = {}
        if self.config.enable_camera:
            poses = self._cam(p["camera_head"], self.model.camera_tokens(tokens))
            out["pose_enc"] = jax.block_until_ready(poses[-1])
            step("camera head")
        s, chunk = self.num_frames, self.chunk
        starts = chunk_starts(s, chunk)
        for name, (fn, keys, layers) in self._heads.items():
            def run_chunk(a, fn=fn, name=name, layers=layers):
                tok = {i: tokens.frames(i, a, chunk)[None] for i in layers}  # batch 1: frames a .. a + chunk
                return jax.block_until_ready(fn(p[name], tok, batch[:, a:a + chunk]))

            maps = stitch_chunks(run_chunk, starts, chunk, jnp.concatenate,
                                 lambda k, name=name: step(f"{name.replace('_', ' ')} {k + 1}/{len(starts)}"))
            out.update(zip(keys, maps))
        return out
