"""The staged forward pass with the kept layers in host memory: the aggregator one segment per compiled program,
each layer the heads read leaving the device as the program that makes it ends, the heads reading them back
chunk by chunk.

Inside one program (`VGGTConfig.offload_kept_layers` under one jit) XLA turns each put to the host into an async
copy whose device source stays allocated while the rest of the program runs, so the device still holds the
layers (docs/MEMORY.md). Here a layer is the result of the segment program that makes it, placed in host memory
(`jax.memory.Space.Host`: "pinned_host" on a GPU, which the CPU backend also offers): its device copy lives only
from the layer's concatenation to the program's end, and no later program holds it. The programs are

    patch embed        the residual stream [S, P, C] (f32, donated) + the first frame of a chunk + the chunk's
                       images [1, c, H, W, 3] -> the stream with those frames' tokens written in (DINOv2 and
                       the special tokens are per frame: EMBED_FRAMES_CHUNK frames a call, the whole
                       sequence's images never on the device at once)
    aggregator a-b     one segment of `Aggregator.read_segments` (layers a .. b - 1, one merge setting): the
                       residual stream (donated) -> the residual stream after layer b - 1 and, when the heads
                       read layer b - 1, that layer [1, S, P, 2C] (kept_layers_dtype) in host memory; the
                       segment of the last layer also gives the camera tokens [1, S, 1, 2C]
    camera head        the camera tokens -> pose_enc [1, S, 9]
    depth / point head the four layers in host memory (arguments in the host memory kind) + the first frame of a
                       chunk + the chunk's images [1, chunk, H, W, 3] -> the chunk's map and confidence; the
                       program copies that chunk of each layer to the device (`KeptLayers(on_host=True)`)

and each head chunk's outputs go to numpy, so at any time the device holds the weights and one program's
arguments, outputs and temporaries. `offload_programs` builds the programs (abstract arguments, donations) for
any placement: `OffloadedSteps` compiles and runs them on the local device, and benchmarks/memory_plan.py
(`--staged-offload`) compiles the same list for a compile-only H100.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

import numpy as np

from httm_jax.run.steps import dpt_heads, step_reporter, stitch_chunks
from httm_jax.utils.chunks import chunk_starts

# frames a patch-embedding call embeds (at 518x392 its temporaries are about 15 MB a frame on an H100)
EMBED_FRAMES_CHUNK = 64


@dataclasses.dataclass(frozen=True)
class Program:
    """One compiled step of the staged offload: fn(*args) with `args` abstract (jax.ShapeDtypeStruct pytrees; a
    leaf with a host-memory sharding is an argument in host memory) and `donate` the argnums XLA may reuse.
    kind: "embed", "segment", "camera" or "head"; layers: a segment's [start, stop), keeps: whether it returns
    layer stop - 1; head: a head's name in the params ("depth_head", "point_head")."""

    name: str
    kind: str
    fn: Callable
    args: tuple
    donate: tuple[int, ...] = ()
    layers: tuple[int, int] = (0, 0)
    keeps: bool = False
    head: str = ""
    params: tuple[str, tuple[str, ...]] = ("", ())

    def weights(self, params):
        """The first argument of fn from the model's params {"params": ...} (or the inner tree): the params of
        the submodule it runs, only the entries it reads (e.g. a segment: the stacked blocks, no patch embed)."""
        p = params["params"] if "params" in params else params
        module, keys = self.params
        return {k: p[module][k] for k in keys} if keys else p[module]


def host_memory_kind(device=None) -> str:
    """The host memory kind of `device` (default the first one) the kept layers go to: "pinned_host" (GPUs, and
    the CPU backend of jax 0.10), else "unpinned_host"."""
    import jax

    device = jax.devices()[0] if device is None else device
    kinds = {m.kind for m in device.addressable_memories()}
    for kind in ("pinned_host", "unpinned_host"):
        if kind in kinds:
            return kind
    raise ValueError(f"device {device} has no host memory kind (it offers {sorted(kinds)}): the kept layers cannot "
                     "leave it; run without offload_kept_layers")


def _abstract(tree, sharding=None):
    import jax

    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), tree)


def offload_programs(config, params, batch, host_sharding) -> list[Program]:
    """The programs of the staged offload of VGGT(config) for batch [1, S, H, W, 3] (arrays or abstract),
    params {"params": ...} (or its inner tree), in the order they run; host_sharding: where the kept layers live
    (a Sharding of a host memory kind) as the heads' programs take them. The camera, depth and point heads only;
    each DPT head chunk is config.dpt_frames_chunk frames (at most S)."""
    import jax
    import jax.numpy as jnp

    from httm_jax.models.aggregator import Aggregator, embed
    from httm_jax.models.kept import KeptLayers
    from httm_jax.models.vggt import VGGT

    if config.enable_track:
        raise ValueError("the staged offload runs the camera, depth and point heads only (enable_track=False)")
    b, s, height, width = batch.shape[:4]
    if b != 1:
        raise ValueError(f"the staged offload takes one sequence (batch 1), got batch {b}")
    if config.frame_axis is not None:
        raise ValueError("the staged offload runs on one device (frame_axis=None)")
    chunk = min(int(config.dpt_frames_chunk), s)
    config = dataclasses.replace(config, dpt_frames_chunk=chunk)
    model = VGGT(config)
    agg = Aggregator(config, config.output_layers(), global_attention=config.global_attention())
    p = params["params"] if "params" in params else params
    images = _abstract(batch)
    embed_keys, block_keys = ("patch_embed", "camera_token", "register_token"), ("frame_blocks", "global_blocks")
    p_embed = {k: _abstract(p["aggregator"][k]) for k in embed_keys}
    p_blocks = {k: _abstract(p["aggregator"][k]) for k in block_keys}
    patch_hw = (height // config.patch_size, width // config.patch_size)
    tokens = jax.eval_shape(lambda pp, x: embed(config, pp, x), p_embed, images)
    read = set(config.output_layers())
    last = max(read)
    c = min(EMBED_FRAMES_CHUNK, s)

    def embed_fn(pp, stream, start, x):
        return jax.lax.dynamic_update_slice_in_dim(stream, embed(config, pp, x), start * b, axis=0)

    programs = [Program("patch embed", "embed", embed_fn,
                        (p_embed, tokens, jax.ShapeDtypeStruct((), jnp.int32),
                         jax.ShapeDtypeStruct((b, c, height, width, 3), batch.dtype)), donate=(1,),
                        params=("aggregator", embed_keys))]

    def segment_fn(start, stop):
        keeps, final = stop - 1 in read, stop - 1 == last

        def fn(pp, x):
            x, layer = agg.segment(pp["frame_blocks"], pp["global_blocks"], x, start, stop, (b, s), patch_hw)
            res = {"tokens": x}   # the last segment's too: aliased to the donated stream, the scan runs in place
            if keeps:   # the program's result in host memory: the device holds the layer only as it ends
                res["layer"] = jax.device_put(layer, jax.memory.Space.Host)
            if final and config.enable_camera:
                res["camera"] = layer[:, :, 0:1]       # token 0 of the last layer, [1, S, 1, 2C]
            return res

        return fn, keeps

    for start, stop in agg.read_segments():
        fn, keeps = segment_fn(start, stop)
        programs.append(Program(f"aggregator {start}-{stop - 1}", "segment", fn, (p_blocks, tokens), donate=(1,),
                                layers=(start, stop), keeps=keeps, params=("aggregator", block_keys)))
    layer = jax.eval_shape(lambda pp, x: agg.segment(pp["frame_blocks"], pp["global_blocks"], x, 0, 1, (b, s),
                                                     patch_hw)[1], p_blocks, tokens)
    if config.enable_camera:
        cam = jax.ShapeDtypeStruct((b, s, 1, layer.shape[-1]), layer.dtype)
        programs.append(Program("camera head", "camera",
                                lambda pp, t: model.apply({"params": {"camera_head": pp}}, t,
                                                          method=VGGT.camera)[-1],
                                (_abstract(p["camera_head"]), cam), params=("camera_head", ())))
    host_layer = jax.ShapeDtypeStruct(layer.shape, layer.dtype, sharding=host_sharding)
    chunk_images = jax.ShapeDtypeStruct((b, chunk, height, width, 3), batch.dtype)
    for name, method, hcfg, _ in dpt_heads(config):
        needed = tuple(sorted(set(hcfg.intermediate_layer_idx)))

        def head_fn(pp, layers, start, x, name=name, method=method, needed=needed):
            kept = KeptLayers(layers, on_host=True)
            tok = {i: kept.frames(i, start, chunk)[None] for i in needed}   # device copies of one chunk
            return model.apply({"params": {name: pp}}, tok, x, method=method)

        programs.append(Program(f"{name.replace('_', ' ')} chunk", "head", head_fn,
                                (_abstract(p[name]), {i: host_layer for i in needed},
                                 jax.ShapeDtypeStruct((), jnp.int32), chunk_images), head=name,
                                params=(name, ())))
    return programs


class OffloadedSteps:
    """The staged offload (`offload_programs`) compiled for the local device and run: same outputs as
    VGGT(config).apply(params, batch, return_images=False) for the camera, depth and point heads (pose_enc a
    device array; the per-frame maps numpy arrays, gathered chunk by chunk). `run.StagedForward` runs this when
    `config.offload_kept_layers` is set.

        steps = OffloadedSteps(config, params, batch)      # compiles every program
        out = steps(params, batch, on_step=lambda stage, done, total: ...)
    """

    def __init__(self, config, params, batch):
        import jax

        self.num_frames = batch.shape[1]
        self.chunk = min(int(config.dpt_frames_chunk), self.num_frames)
        device = jax.devices()[0]
        self.host = jax.sharding.SingleDeviceSharding(device, memory_kind=host_memory_kind(device))
        self.programs = offload_programs(config, params, batch, self.host)
        self.compiled = [jax.jit(pr.fn, donate_argnums=pr.donate).lower(*pr.args).compile() for pr in self.programs]
        self.heads = {name: keys for name, _, _, keys in dpt_heads(config)}
        self.last = max(config.output_layers())

    def steps(self) -> int:
        """Steps a call reports: the patch embedding, each aggregator segment, the camera head, each DPT chunk."""
        chunks = len(chunk_starts(self.num_frames, self.chunk))
        return sum(chunks if pr.kind == "head" else 1 for pr in self.programs)

    def _embed(self, fn, p_agg, batch):
        """The residual stream [S, P, C] on the device, embedded EMBED_FRAMES_CHUNK frames a call (utils.chunks:
        the ragged last chunk overlaps the one before and writes the same tokens again)."""
        import jax
        import jax.numpy as jnp

        c = self.programs[0].args[3].shape[1]
        stream = jnp.zeros(self.programs[0].args[1].shape, self.programs[0].args[1].dtype)
        for a in chunk_starts(self.num_frames, c):
            stream = fn(p_agg, stream, np.int32(a), batch[:, a:a + c])
        return jax.block_until_ready(stream)

    def __call__(self, params, batch, on_step: Optional[Callable[[str, int, int], None]] = None) -> dict:
        import jax

        p = params["params"] if "params" in params else params
        step = step_reporter(on_step, self.steps())

        out: dict[str, Any] = {}
        host: dict[int, Any] = {}
        tokens = camera = None
        s, chunk = self.num_frames, self.chunk
        starts = chunk_starts(s, chunk)
        for pr, fn in zip(self.programs, self.compiled):
            if pr.kind == "embed":
                tokens = self._embed(fn, pr.weights(p), batch)
            elif pr.kind == "segment":
                res = fn(pr.weights(p), tokens)                   # the residual stream is donated
                tokens, camera = res.get("tokens"), res.get("camera", camera)
                if "layer" in res:                                # a result in host memory
                    host[pr.layers[1] - 1] = jax.block_until_ready(res["layer"])
                res = None
                if pr.layers[1] - 1 == self.last:
                    tokens = None                                 # the heads do not read the stream
            elif pr.kind == "camera":
                out["pose_enc"] = jax.block_until_ready(fn(pr.weights(p), camera))
                camera = None
            else:
                layers, w = {i: host[i] for i in pr.args[1]}, pr.weights(p)
                maps = stitch_chunks(
                    lambda a: [np.asarray(r) for r in fn(w, layers, np.int32(a), batch[:, a:a + chunk])],
                    starts, chunk, np.concatenate,
                    lambda k: step(f"{pr.head.replace('_', ' ')} {k + 1}/{len(starts)}"))
                out.update(zip(self.heads[pr.head], maps))
                continue
            step(pr.name)
        return out
