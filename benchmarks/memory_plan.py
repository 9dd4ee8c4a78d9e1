"""Memory plan: peak device memory of the whole VGGT model per frame count, from XLA's buffer assignment.

Nothing is allocated: the model is lowered with abstract params (`abstract_params` cast to the run's
storage) and abstract images, compiled for the local backend (CPU here), and `compiled.memory_analysis()`
gives the arguments (weights + images), the outputs and the temporaries of the program. The named parts:

    weights        the parameter bytes (fp32 storage)
    kept layers    the layers the heads read, [S, P, 2C] each (not all live at the peak: see docs/MEMORY.md)
    attention      temporaries of one global-attention call alone ([1, H, S * P, E]; dense / fastvggt /
                   httm), compiled separately
    temp_other     temp - kept layers on the device (residual stream, q/k/v, MLP chunks, DPT chunks, ...)

The peak grows linearly in the frame count S at these sizes (no L x L buffer), so a least-squares line
through the measured S gives the extrapolation, and the largest S that fits `--budget-gb` (80 GB: one
H100 80 GB card less nothing; XLA GPU programs differ from CPU ones, so treat it as an estimate).

    python -m benchmarks.memory_plan --frames 2 4 8 --methods dense httm --dtypes bfloat16

The H100 plan (`--target h100`): the same program compiled by XLA's GPU compiler for the compile-only H100 of
httm_jax.aot.lowering (deviceless: the jax CUDA plugin and ptxas, no GPU): XLA's GPU buffer assignment,
what the card holds. Not in it: autotuned GEMM configs (defaults are used), the cuDNN workspace, CUB sort
scratch (a fallback sort is planned), the CUDA context. ~1-4 min of compile and ~3 GB RAM per VGGT-1B row.

    python -m benchmarks.memory_plan --target h100 --dtypes bfloat16 --params-dtype bfloat16 \
        --kept-layers-dtype bfloat16 --mlp-chunk-tokens 32768 --frames 100 1000 --offload both

Several H100s (`--topology 1x1x8`: 8 in one host, `2x1x8`: two hosts of 8): the frames sharded over the
compile-only cards (`VGGTConfig.frame_axis`, the weights replicated, HTTM's temporal block aligned to the
shards); every byte figure is one device's, and each row says what a global-attention layer moves, read
from the compiled HLO beside `httm_jax.parallel.comm`'s analytic bytes. Written to
results/memory_plan_h100_{topology}.json. `--frame-exchange ring` passes key / value blocks between the
devices instead of all-gathering them; `--heads camera` leaves out the depth and point heads.

    python -m benchmarks.memory_plan --target h100 --topology 1x1x8 --methods dense fastvggt httm \
        --dtypes bfloat16 --params-dtype bfloat16 --kept-layers-dtype bfloat16 --mlp-chunk-tokens 32768 \
        --frames 4000 8000 12000 16000

The staged offload (`--staged-offload`, target h100): `httm_jax.run.offload`'s programs (the patch embedding, the
aggregator one segment per program, the camera head, one DPT chunk of each head with the kept layers in host
memory), each compiled for the compile-only H100; the device peak is the most of any program (its arguments +
outputs + temporaries - aliased, plus the weights it does not take, which stay on the device), the kept layers
are held in host memory. Written to results/memory_plan_h100_staged_offload.json.

    python -m benchmarks.memory_plan --target h100 --staged-offload --methods httm --dtypes bfloat16 \
        --params-dtype bfloat16 --kept-layers-dtype bfloat16 --mlp-chunk-tokens 32768 --frames 2000 3000 4000

Other options:
    --attention-only --with-projection --methods none dense httm
                              one attention call with the block's qkv projection in the program (where
                              XLA CPU's bf16 GEMM keeps f32 copies of its input and output)
    --dpt-chunks 1,2,4,8,16   the plan per `dpt_frames_chunk` (one fit per chunk)
    --buffer-dumps 16=D1 32=D2  XLA's own allocation report (memory-usage-report of a program dumped with
                              XLA_FLAGS=--xla_dump_to=D) at two frame counts: what grows per frame, each
                              allocation named by its largest value
    --remat-check             whether `jax.checkpoint` around the aggregator's scanned block step changes
                              the program at all (inference: no backward pass), from the lowered StableHLO
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from benchmarks import _common as C
from httm_jax.ops.config import merge_config


def frame_sharded_config(cfg, frames: int, num_devices: int, axis: str = "frames"):
    """cfg with global attention frame-sharded over `axis` and, under HTTM, the temporal block nearest below
    its own that keeps the groups inside the shards (`aligned_temporal_block`: 30 -> 25 at 500 frames a
    device), the rule the sharded model enforces."""
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.ops.sharded import aligned_temporal_block, check_frames

    check_frames(frames, num_devices)
    merge = cfg.merge
    if isinstance(merge, HTTMConfig):
        merge = dataclasses.replace(merge, temporal_block=aligned_temporal_block(merge.temporal_block, frames,
                                                                                 num_devices))
    return dataclasses.replace(cfg, merge=merge, frame_axis=axis)


def collective_summary(hlo_text: str, cfg, frames: int, height: int, width: int, method: str,
                       num_devices: int) -> dict:
    """What one global-attention layer moves, read from the compiled program beside the analytic figure.

    hlo: the collectives of each scanned layer body (`comm.layer_collectives`: kind, result bytes on one
    device, shape), the distinct bodies only; hlo_layer_bytes: their result bytes by kind (one body, the
    largest); analytic: `comm.communication_bytes` (result bytes by kind, and what one device receives);
    other: the collectives outside the layer bodies (the camera head, XLA's resharding), counted once each,
    largest first."""
    from httm_jax.parallel import comm

    groups = comm.layer_collectives(hlo_text)
    bodies, seen = [], set()
    for group in groups:
        key = tuple((c["kind"], c["bytes"]) for c in group)
        if key not in seen:
            seen.add(key)
            bodies.append([{"kind": c["kind"], "bytes": c["bytes"], "shape": c["shape"]} for c in group])
    largest = max(bodies, key=lambda b: sum(c["bytes"] for c in b)) if bodies else []
    by_kind: dict[str, int] = {}
    for c in largest:
        by_kind[c["kind"]] = by_kind.get(c["kind"], 0) + c["bytes"]
    in_layers = {(c["computation"], c["op_name"], c["shape"]) for g in groups for c in g}
    other = [c for c in comm.hlo_collectives(hlo_text)
             if (c["computation"], c["op_name"], c["shape"]) not in in_layers]
    exchange = getattr(cfg, "frame_exchange", "all_gather")
    ana = comm.communication_bytes(cfg, frames, height // cfg.patch_size, width // cfg.patch_size, method,
                                   num_devices, exchange=exchange)
    received = comm.received_bytes(largest, num_devices)
    ring = {}
    if exchange == "ring":  # the permutes sit in the ring's step loop, which runs D - 1 times a layer
        steps = [g for g in comm.layer_collectives(hlo_text, loop_depth=2)
                 if all(c["kind"] == "collective-permute" for c in g)]
        step = max((sum(c["bytes"] for c in g) for g in steps), default=0)
        ring = {"hlo_ring_step_bytes": step, "ring_steps": ana["ring_steps"]}
        by_kind["collective-permute"] = step
        received += step * ana["ring_steps"]
        in_layers |= {(c["computation"], c["op_name"], c["shape"]) for g in steps for c in g}
        other = [c for c in other if (c["computation"], c["op_name"], c["shape"]) not in in_layers]
    return {"hlo_layer_bodies": bodies, "hlo_layer_bytes": by_kind, **ring,
            "hlo_layer_received_bytes": received,
            "analytic": {"collectives": [list(c) for c in ana["collectives"]],
                         "all_gather_bytes": ana["all_gather_bytes"], "all_reduce_bytes": ana["all_reduce_bytes"],
                         "permute_bytes": ana["permute_bytes"], "per_device_bytes": ana["per_device_bytes"],
                         **({"lower_bound_per_device_bytes": ana["lower_bound_per_device_bytes"]}
                            if "lower_bound_per_device_bytes" in ana else {})},
            "other": {"count": len(other), "bytes": sum(c["bytes"] for c in other),
                      "ops": [{"kind": c["kind"], "bytes": c["bytes"], "shape": c["shape"][:120],
                               "op_name": c["op_name"][-160:]}
                              for c in sorted(other, key=lambda c: -c["bytes"])]}}


def model_memory(frames: int, method: str, dtype: str, height: int, width: int, target: str = "cpu",
                 params_dtype: str | None = None, dump_dir: str | None = None, echo: bool = False,
                 topology: str | None = None, **overrides) -> dict:
    """Bytes of one whole-model forward pass (camera + depth + points heads) at `frames` frames.

    The program is httm_jax.run's one-step forward: `model.apply(params, images, return_images=False)` with
    the images donated (their buffer becomes `world_points`); echo=True measures a plain
    `jax.jit(model.apply)` instead (the `images` echo, nothing donated). total = arguments + outputs + temp less
    what aliases (the donated images). target "cpu": compiled for the local backend; "h100": for the
    compile-only H100 (XLA's GPU buffer assignment, httm_jax.aot.lowering.compile_for_h100). params_dtype:
    the weights' storage (None: fp32, as `load_pretrained` gives them unless told a dtype). dump_dir: keep
    XLA's dump there (buffer assignment). topology (target h100 only): compile for several H100s ("1x1x8",
    "2x1x8") with the frames sharded over them (`frame_sharded_config`; weights replicated): every byte figure
    is then one device's, and `collectives` says what a global-attention layer moves (`collective_summary`)."""
    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec as P

    from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params

    cfg = VGGTConfig(merge=merge_config(method), dtype=dtype, enable_track=False, **overrides)
    params = abstract_params(cfg)  # the unsharded config: the params do not depend on the frame sharding
    devices, axis = 1, "x"
    if topology is not None:
        from httm_jax.aot.lowering import topology_devices

        if target != "h100":
            raise ValueError(f"topology={topology!r} needs target='h100' (the compile-only H100s)")
        devices, axis = topology_devices(topology), "frames"
        cfg = frame_sharded_config(cfg, frames, devices, axis)
    if params_dtype is not None:
        params = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.dtype(params_dtype)), params)
    images = jax.ShapeDtypeStruct((1, frames, height, width, 3), jnp.float32)
    model = VGGT(cfg)
    if echo:
        fn, donate = (lambda p, x: model.apply(p, x)), ()  # noqa: E731
    else:
        from httm_jax.run import one_step_program

        fn, donate = one_step_program(model)
    t0 = time.perf_counter()
    host, extra = {}, {}
    if target == "h100":
        from httm_jax.aot.lowering import compile_for_h100

        sharded = {} if topology is None else {"topology": topology, "axis": axis, "in_specs": (None, P(None, axis))}
        program = compile_for_h100(fn, params, images, dump_dir=dump_dir, memory_only=True, donate_argnums=donate,
                                   **sharded)
        mem = program.memory
        arguments, outputs, temp, alias = mem["arguments"], mem["outputs"], mem["temp"], mem["alias"]
        host = {k: v for k, v in mem.items() if k.startswith("host_")}
        if topology is not None:
            extra = {"topology": topology, "devices": devices, "frames_per_device": frames // devices,
                     "temporal_block": getattr(cfg.merge, "temporal_block", None),
                     "collectives": collective_summary(program.text(), cfg, frames, height, width, method, devices)}
    elif target == "cpu":
        m = jax.jit(fn, donate_argnums=donate).lower(params, images).compile().memory_analysis()
        arguments, outputs, temp = m.argument_size_in_bytes, m.output_size_in_bytes, m.temp_size_in_bytes
        alias = m.alias_size_in_bytes
    else:
        raise ValueError(f"target={target!r}: choose cpu or h100")
    compile_s = time.perf_counter() - t0
    weights = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(params))
    p_tok = 1 + cfg.num_register_tokens + (height // cfg.patch_size) * (width // cfg.patch_size)
    kept_dtype = jnp.dtype(getattr(cfg, "kept_layers_dtype", "float32"))
    local = frames // devices
    kept = len(set(cfg.output_layers())) * local * p_tok * 2 * cfg.embed_dim * kept_dtype.itemsize
    kept_on_device = 0 if cfg.offload_kept_layers and target == "h100" else kept
    total = arguments + outputs + temp - alias
    return {
        "frames": frames, "method": method, "dtype": dtype, "target": target, "params_dtype": params_dtype or "float32",
        "program": "model.apply (images echo)" if echo else "return_images=False, images donated",
        "overrides": {k: str(v) for k, v in overrides.items()},
        "mlp_chunk_tokens": cfg.mlp_chunk_tokens, "kept_layers_dtype": cfg.kept_layers_dtype,
        "weights": weights, "images": local * height * width * 3 * 4, "arguments": arguments,
        "outputs": outputs, "temp": temp, "alias": alias, "kept_layers": kept,
        "kept_layers_on_device": kept_on_device, **host, "temp_other": temp - kept_on_device, "total": total,
        **extra, "compile_s": compile_s,
    }


def staged_offload_memory(frames: int, method: str, dtype: str, height: int, width: int,
                          params_dtype: str | None = None, dump_dir: str | None = None, only: str | None = None,
                          **overrides) -> dict:
    """XLA's H100 buffer assignment of every program of the staged offload (`httm_jax.run.offload.offload_programs`)
    of VGGT-1B (camera + depth + point heads) at `frames` frames, compiled one after the other.

    Per program: arguments / outputs / temp / alias (device) and host_* (the kept layers a head's program
    takes from host memory), `device` = arguments + outputs + temp - alias, and `resident` = that plus the
    weights the program does not take (they stay on the device between programs). The run's device peak is
    the largest `resident`; `host_kept_layers` the bytes the host holds (every layer the heads read). dump_dir:
    keep each program's XLA dump in dump_dir/<program> (its memory-usage-report names the temporaries). only:
    compile only the programs whose name contains it (e.g. "aggregator 5-11", for a dump)."""
    import os

    import jax
    import jax.numpy as jnp

    from httm_jax.aot.lowering import compile_for_h100, h100_sharding
    from httm_jax.models.vggt import VGGTConfig, abstract_params
    from httm_jax.run.offload import offload_programs

    cfg = VGGTConfig(merge=merge_config(method), dtype=dtype, enable_track=False, offload_kept_layers=True,
                     **overrides)
    params = abstract_params(cfg)
    if params_dtype is not None:
        params = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, jnp.dtype(params_dtype)), params)
    images = jax.ShapeDtypeStruct((1, frames, height, width, 3), jnp.float32)
    nbytes = lambda tree: sum(x.size * jnp.dtype(x.dtype).itemsize for x in jax.tree_util.tree_leaves(tree))  # noqa: E731
    weights = nbytes(params)
    rows, t_all = [], time.perf_counter()
    for pr in offload_programs(cfg, params, images, h100_sharding("pinned_host")):
        if only is not None and only not in pr.name:
            continue
        t0 = time.perf_counter()
        dump = None if dump_dir is None else os.path.join(dump_dir, pr.name.replace(" ", "_"))
        program = compile_for_h100(pr.fn, *pr.args, memory_only=True, donate_argnums=pr.donate, dump_dir=dump)
        mem = dict(program.memory)
        taken = nbytes(pr.args[0])  # every program's first argument is the weights of its submodule
        device = program.device_bytes
        if pr.kind == "head":
            # The compile-only H100 lists no memories, so a host-memory sharding of an argument is dropped: the
            # head's layers compile as device arguments. They are host arguments on the card (their chunk's
            # device copy, 4 layers x chunk frames, is then a temporary the fused reads do without here).
            on_host = nbytes(pr.args[1])
            if mem["host_arguments"] == 0 and mem["arguments"] >= on_host:
                mem["arguments"] -= on_host
                mem["host_arguments"] = on_host
                device -= on_host
        row = {"program": pr.name, "kind": pr.kind, **({"layers": list(pr.layers), "keeps_layer": pr.keeps}
                                                       if pr.kind == "segment" else {}),
               "arguments": mem["arguments"], "outputs": mem["outputs"], "temp": mem["temp"], "alias": mem["alias"],
               **{k: v for k, v in mem.items() if k.startswith("host_")},
               **({"layers_compiled_as_device_arguments": True} if pr.kind == "head" else {}),
               "weights_taken": taken, "device": device, "resident": device + weights - taken,
               "compile_s": time.perf_counter() - t0}
        rows.append(row)
        print(f"  {method:8s} S={frames:5d} {pr.name:22s} device {row['device'] / 1e9:6.2f} GB (+ other weights: "
              f"{row['resident'] / 1e9:6.2f})  args {row['arguments'] / 1e9:6.2f}  out {row['outputs'] / 1e9:6.2f}  "
              f"temp {row['temp'] / 1e9:6.2f}  host args {row['host_arguments'] / 1e9:6.2f}  "
              f"(compile {row['compile_s']:.0f} s)", flush=True)
    p_tok = 1 + cfg.num_register_tokens + (height // cfg.patch_size) * (width // cfg.patch_size)
    host_kept = (len(set(cfg.output_layers())) * frames * p_tok * 2 * cfg.embed_dim
                 * jnp.dtype(cfg.kept_layers_dtype).itemsize)
    worst = max(rows, key=lambda r: r["resident"])
    return {"frames": frames, "method": method, "dtype": dtype, "target": "h100", "program": "staged offload",
            "params_dtype": params_dtype or "float32", "overrides": {k: str(v) for k, v in overrides.items()},
            "mlp_chunk_tokens": cfg.mlp_chunk_tokens, "kept_layers_dtype": cfg.kept_layers_dtype,
            "dpt_frames_chunk": min(cfg.dpt_frames_chunk, frames), "weights": weights,
            "host_kept_layers": host_kept, "programs": rows, "peak": worst["resident"],
            "peak_program": worst["program"], "compile_s": time.perf_counter() - t_all}


def attention_memory(frames: int, method: str, dtype: str, patch_hw: tuple[int, int], heads: int = 16,
                     head_dim: int = 64, num_special: int = 5, projection: bool = False) -> dict:
    """Temporaries of one global-attention call [1, H, S * P, E] of `method` (P = num_special + rows * cols
    of patch_hw), next to its q/k/v bytes. q, k, v (and FastVGGT's similarity input x [1, S * P, H * E]
    f32, the block's LayerNorm output as the model hands it) are parameters of the measured program.

    projection=True: the program takes x [1, S * P, C] in `dtype` and the qkv kernel [C, 3C] instead and
    projects q, k, v itself, as a block does (method "none": the projection alone, q/k/v its outputs)."""
    if projection:
        return _projected_attention_memory(frames, method, dtype, patch_hw, heads, head_dim, num_special)
    import jax
    import jax.numpy as jnp

    from httm_jax.ops.merge import merge_attention

    cfg = merge_config(method)
    length = frames * (num_special + patch_hw[0] * patch_hw[1])
    sd = jax.ShapeDtypeStruct((1, heads, length, head_dim), jnp.dtype(dtype))
    xs = jax.ShapeDtypeStruct((1, length, heads * head_dim), jnp.float32)
    fn = lambda q, k, v, x: merge_attention(q, k, v, x, merge=cfg, num_frames=frames, patch_hw=patch_hw)  # noqa: E731
    t0 = time.perf_counter()
    m = jax.jit(fn).lower(sd, sd, sd, xs).compile().memory_analysis()
    qkv = 3 * sd.size * sd.dtype.itemsize
    return {"frames": frames, "method": method, "dtype": dtype, "qkv": qkv, "temp": m.temp_size_in_bytes,
            "temp_over_qkv": m.temp_size_in_bytes / qkv, "compile_s": time.perf_counter() - t0}


def _projected_attention_memory(frames, method, dtype, patch_hw, heads, head_dim, num_special) -> dict:
    import jax
    import jax.numpy as jnp

    from httm_jax.ops.merge import merge_attention

    cfg = None if method == "none" else merge_config(method)
    length, c = frames * (num_special + patch_hw[0] * patch_hw[1]), heads * head_dim
    dt = jnp.dtype(dtype)

    def fn(x, w):
        q, k, v = (x @ w).reshape(1, length, 3, heads, head_dim).transpose(2, 0, 3, 1, 4)
        if method == "none":
            return q, k, v
        out = merge_attention(q, k, v, x.astype(jnp.float32), merge=cfg, num_frames=frames, patch_hw=patch_hw)
        return out.transpose(0, 2, 1, 3).reshape(1, length, c)

    t0 = time.perf_counter()
    m = jax.jit(fn).lower(jax.ShapeDtypeStruct((1, length, c), dt),
                          jax.ShapeDtypeStruct((c, 3 * c), dt)).compile().memory_analysis()
    qkv = 3 * length * c * dt.itemsize
    return {"frames": frames, "method": method, "dtype": dtype, "qkv": qkv, "temp": m.temp_size_in_bytes,
            "temp_over_qkv": m.temp_size_in_bytes / qkv, "projection": True,
            "compile_s": time.perf_counter() - t0}


def _remat_shim():
    """A stand-in for `jax` inside httm_jax.models.aggregator whose lax.scan wraps the step in
    jax.checkpoint (the scanned frame + global block step); everything else is jax itself."""
    import types

    import jax

    lax = types.SimpleNamespace(**{k: getattr(jax.lax, k) for k in dir(jax.lax) if not k.startswith("__")})
    shim = types.SimpleNamespace(**{k: getattr(jax, k) for k in dir(jax) if not k.startswith("__")})
    shim.lax, shim.wrapped_scans = lax, 0

    def scan(f, init, xs, **kw):
        shim.wrapped_scans += 1
        return jax.lax.scan(jax.checkpoint(f), init, xs, **kw)

    lax.scan = scan
    return shim


def remat_check(frames: int, method: str, dtype: str, height: int, width: int) -> dict:
    """Lower the whole model with and without jax.checkpoint around the aggregator's scan step; equal
    StableHLO (up to the remat call's name) means equal XLA programs, hence equal peaks."""
    import re

    import jax
    import jax.numpy as jnp

    from httm_jax.models import aggregator
    from httm_jax.models.vggt import VGGT, VGGTConfig, abstract_params

    cfg = VGGTConfig(merge=merge_config(method), dtype=dtype, enable_track=False)
    params = abstract_params(cfg)
    images = jax.ShapeDtypeStruct((1, frames, height, width, 3), jnp.float32)
    texts, wrapped = {}, 0
    for remat in (False, True):
        saved = aggregator.jax
        aggregator.jax = shim = _remat_shim() if remat else saved
        try:
            texts[remat] = jax.jit(lambda p, x: VGGT(cfg).apply(p, x)).lower(params, images).as_text()
        finally:
            aggregator.jax = saved
        wrapped = shim.wrapped_scans if remat else wrapped
    norm = {k: re.sub(r"(checkpoint|remat)\w*", "", t) for k, t in texts.items()}
    return {"frames": frames, "method": method, "dtype": dtype, "stablehlo_equal": texts[False] == texts[True],
            "equal_up_to_names": norm[False] == norm[True], "wrapped_scans": wrapped, "optimization_barrier": "optimization_barrier" in
            texts[True], "chars": [len(texts[False]), len(texts[True])]}


def _dims_label(shape: str, frames: int, p_tok: int) -> str:
    """'f32[32,1041,2048]' -> 'f32[S,1041,2048]': S*P (P tokens a frame) is named anywhere; S and S*16
    (frames x heads) only before a token or image-row dim (1041, 392, 3), so that 16 heads or 256 channels
    at S = 16 stay numbers."""
    dt, dims = shape.split("[", 1)
    ds = [d for d in dims.rstrip("]").split(",") if d]
    out = []
    for i, d in enumerate(ds):
        d, nxt = int(d), (ds[i + 1] if i + 1 < len(ds) else "")
        if d == frames * p_tok:
            out.append("S*P")
        elif d == frames and nxt in (str(p_tok), "392", "518"):
            out.append("S")
        elif d == frames * 16 and nxt in (str(p_tok), "3"):
            out.append("S*16")
        else:
            out.append(str(d))
    return f"{dt}[{','.join(out)}]"


def buffer_report(dump_dir: str, frames: int, p_tok: int) -> list[dict]:
    """Allocations of the dumped whole-model program (XLA's memory-usage-report): size, and the values
    sharing it, labelled with S / S*P for the frame-dependent dims."""
    import glob
    import re

    files = sorted(glob.glob(f"{dump_dir}/*jit__lambda*memory-usage-report.txt"))
    if not files:
        raise FileNotFoundError(f"no memory-usage-report in {dump_dir}: the XLA dump did not run")
    rows = []
    for line in open(files[-1]):
        if line.lstrip().startswith("The rest"):  # end of the first section (the temporaries); then one
            break                                  # section per parameter / output allocation
        m = re.match(r"\s*[\d.]+\w+\(\s*\d+%\);\s*([\d.]+)(\w+);\s*\d+;\s*\d+;\s*(.*)", line)
        if not m:
            continue
        size = float(m.group(1)) * {"B": 1, "KiB": 2**10, "MiB": 2**20, "GiB": 2**30}[m.group(2)]
        values = [v.strip() for v in m.group(3).split(", ")]
        shapes = [v.split("×", 1)[-1] for v in values]
        labels = sorted({_dims_label(sh, frames, p_tok) for sh in shapes if "S" in _dims_label(sh, frames, p_tok)})
        rows.append({"bytes": size, "values": values, "per_frame_values": labels})
    return rows


def _value_bytes(shape: str) -> int:
    import math

    dt, dims = shape.split("[", 1)
    n = math.prod(int(d) for d in dims.rstrip("]").split(",") if d)
    return n * {"f32": 4, "bf16": 2, "u16": 2, "s32": 4, "u32": 4, "f16": 2, "pred": 1, "s8": 1, "u8": 1}.get(dt, 4)


def buffer_growth(pairs: list[str], height: int, width: int, p_tok: int = None) -> dict:
    """Per-frame growth between two dumped programs, grouped by each allocation's largest value (labelled
    with S / S*P). Prints the groups that grow, largest first."""
    from httm_jax.models.vggt import VGGTConfig

    cfg = VGGTConfig()
    p_tok = p_tok or 1 + cfg.num_register_tokens + (height // cfg.patch_size) * (width // cfg.patch_size)
    runs = {}
    for pair in pairs:
        s, d = pair.split("=", 1)
        groups = {}
        rows = buffer_report(d, int(s), p_tok)
        for r in rows:
            shapes = [v.split("×", 1)[-1] for v in r["values"]]
            big = max(shapes, key=_value_bytes)
            key = _dims_label(big, int(s), p_tok)
            groups[key] = groups.get(key, 0) + r["bytes"]
        runs[int(s)] = {"total_listed": sum(r["bytes"] for r in rows), "groups": groups, "allocations": rows}
    (s0, a), (s1, b) = sorted(runs.items())[:2]
    keys = set(a["groups"]) | set(b["groups"])
    growth = sorted(((k, (b["groups"].get(k, 0) - a["groups"].get(k, 0)) / (s1 - s0)) for k in keys),
                    key=lambda kv: -kv[1])
    print(f"allocations listed by XLA: {a['total_listed'] / 1e9:.2f} GB at S={s0}, {b['total_listed'] / 1e9:.2f} GB "
          f"at S={s1}: {(b['total_listed'] - a['total_listed']) / (s1 - s0) / 1e6:.1f} MB/frame")
    print("per-frame growth by the largest value of each allocation (S frames, P tokens a frame):")
    for k, g in growth:
        if abs(g) >= 0.5e6:
            print(f"  {k:28s} {g / 1e6:8.1f} MB/frame  (S={s0}: {a['groups'].get(k, 0) / 1e6:8.1f} MB, "
                  f"S={s1}: {b['groups'].get(k, 0) / 1e6:8.1f} MB)")
    return {"frames": [s0, s1], "p_tok": p_tok, "growth_bytes_per_frame": dict(growth),
            "runs": {str(k): {kk: vv for kk, vv in v.items()} for k, v in runs.items()}}


def fit(rows: list[dict], key: str = "total") -> tuple[float, float]:
    """Least-squares (intercept, bytes per frame) of rows[key] against rows["frames"]."""
    import numpy as np

    s = np.array([r["frames"] for r in rows], float)
    y = np.array([r[key] for r in rows], float)
    if len(s) == 1:
        return 0.0, float(y[0] / s[0])
    slope, icpt = np.polyfit(s, y, 1)
    return float(icpt), float(slope)


def max_frames(icpt: float, slope: float, budget: float) -> int:
    return int((budget - icpt) // slope) if slope > 0 else -1


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 4, 8])
    ap.add_argument("--methods", nargs="+", default=["dense", "fastvggt", "httm"],
                    help="dense / fastvggt / httm (and none with --with-projection)")
    ap.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    ap.add_argument("--height", type=int, default=392)
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--budget-gb", type=float, default=80.0)
    ap.add_argument("--attention-frames", type=int, nargs="*", default=[100],
                    help="frame counts of the separate one-call attention measurement")
    ap.add_argument("--kept-layers-dtype", default=None, help="VGGTConfig.kept_layers_dtype override")
    ap.add_argument("--dpt-frames-chunk", type=int, default=None)
    ap.add_argument("--mlp-chunk-tokens", type=int, default=None, help="VGGTConfig.mlp_chunk_tokens override")
    ap.add_argument("--dpt-chunks", default=None, help="comma list: the plan per dpt_frames_chunk")
    ap.add_argument("--buffer-dumps", nargs="*", default=None, help="FRAMES=DUMP_DIR pairs (see above)")
    ap.add_argument("--remat-check", action="store_true", help="does jax.checkpoint change the program?")
    ap.add_argument("--attention-only", action="store_true", help="only the one-call attention measurement")
    ap.add_argument("--with-projection", action="store_true",
                    help="the attention call measured with its qkv projection (as in a block; method 'none': "
                         "the projection alone)")
    ap.add_argument("--target", choices=("cpu", "h100"), default="cpu",
                    help="compile for the local backend or the compile-only H100 (XLA's GPU buffer assignment; "
                         "needs the jax CUDA plugin and ptxas: see httm_jax.aot.lowering)")
    ap.add_argument("--params-dtype", default=None, help="storage of the weights (default: fp32)")
    ap.add_argument("--offload", choices=("no", "yes", "both"), default="no",
                    help="offload_kept_layers: off, on, or a row of each")
    ap.add_argument("--echo", action="store_true",
                    help="measure jax.jit(model.apply) as is (images echo, nothing donated) instead of the "
                         "pipeline's program")
    ap.add_argument("--topology", default=None,
                    help="with --target h100: compile for several H100s with the frames sharded over them "
                         "('1x1x8': 8 in one host, '2x1x8': two hosts of 8); every figure is per device")
    ap.add_argument("--frame-exchange", choices=("all_gather", "ring"), default=None,
                    help="with --topology: VGGTConfig.frame_exchange (how global attention reaches every key)")
    ap.add_argument("--heads", choices=("all", "camera"), default="all",
                    help="camera: the depth and point heads off (the aggregator and the camera head only)")
    ap.add_argument("--staged-offload", action="store_true",
                    help="with --target h100: every program of the staged offload (run.offload: one aggregator "
                         "segment a program, the kept layers in host memory between them)")
    ap.add_argument("--rows", nargs="*", default=None, metavar="METHOD:FRAMES",
                    help="with --staged-offload: these rows in this order instead of every method x frame count")
    ap.add_argument("--program", default=None,
                    help="with --staged-offload: only the programs whose name contains this (with --dump-dir)")
    ap.add_argument("--dump-dir", default=None,
                    help="with --staged-offload: keep each program's XLA dump under DIR/<frames>_<method>/")
    ap.add_argument("--out", default=None,
                    help="JSON path (default: results/memory_plan_{target}[_{topology}].json)")
    args = ap.parse_args(argv)
    if args.topology is not None and args.target != "h100":
        ap.error("--topology needs --target h100 (the compile-only H100s)")
    if args.staged_offload and (args.target != "h100" or args.topology):
        ap.error("--staged-offload needs --target h100 and one device (no --topology)")
    suffix = f"_{args.topology}" if args.topology else "_staged_offload" if args.staged_offload else ""
    args.out = args.out or str(C.RESULTS / f"memory_plan_{args.target}{suffix}.json")
    C.setup_jax(cache=False)
    if args.staged_offload:
        return _staged_offload(args)
    if args.remat_check:
        res = {"remat": [remat_check(s, m, d, args.height, args.width) for s in args.frames for m in args.methods
                         for d in args.dtypes]}
        for r in res["remat"]:
            print(f"{r['method']:8s} {r['dtype']:8s} S={r['frames']}: jax.checkpoint around the scan step -> "
                  f"StableHLO identical: {r['stablehlo_equal']} (up to names: {r['equal_up_to_names']}); "
                  f"optimization_barrier: {r['optimization_barrier']}; scans wrapped: {r['wrapped_scans']}", flush=True)
        _write(res, args.out)
        return res
    if args.buffer_dumps is not None:
        res = buffer_growth(args.buffer_dumps, args.height, args.width)
        _write(res, args.out)
        return res
    base = {}
    if args.kept_layers_dtype:
        base["kept_layers_dtype"] = args.kept_layers_dtype
    if args.dpt_frames_chunk:
        base["dpt_frames_chunk"] = args.dpt_frames_chunk
    if args.mlp_chunk_tokens:
        base["mlp_chunk_tokens"] = args.mlp_chunk_tokens
    if args.frame_exchange:
        if args.topology is None:
            ap.error("--frame-exchange needs --topology (it is how frame-sharded attention exchanges keys)")
        base["frame_exchange"] = args.frame_exchange
    if args.heads == "camera":
        base.update(enable_depth=False, enable_point=False)
    chunks = [int(c) for c in args.dpt_chunks.split(",")] if args.dpt_chunks else [None]
    offloads = {"no": [False], "yes": [True], "both": [False, True]}[args.offload]
    gb = 1e9
    patch_hw = (args.height // 14, args.width // 14)
    result = {"machine": C.machine() if hasattr(C, "machine") else None, "height": args.height,
              "width": args.width, "budget_gb": args.budget_gb, "model": [], "attention": [], "plan": []}
    result["target"] = args.target
    if args.target == "h100":
        cards = "NVIDIA H100 80GB HBM3"
        if args.topology:
            from httm_jax.aot.lowering import topology_devices

            cards = (f"{topology_devices(args.topology)} {cards} (topology {args.topology}, frames sharded, "
                     "figures per device)")
            result["topology"] = args.topology
        result["machine"] = (f"compile-only {cards} (jax CUDA plugin, deviceless XLA GPU compile on "
                             f"{result['machine'] or 'this CPU machine'}); no autotuning, cuDNN workspace not included")
    for chunk in chunks:
        for off in offloads:
            overrides = dict(base, **({} if chunk is None else {"dpt_frames_chunk": chunk}),
                             **({"offload_kept_layers": True} if off else {}))
            _plan(args, overrides, result, patch_hw, gb, attention=chunk == chunks[0] and off == offloads[0])
        if len(chunks) > 1:
            print(f"dpt_frames_chunk={chunk} done", flush=True)
    print(f"wrote {args.out}")
    return result


def _plan(args, overrides: dict, result: dict, patch_hw, gb: float, attention: bool = True) -> None:
    """The whole-model rows, fits and (once) the attention rows of one set of VGGTConfig overrides."""
    for method in args.methods:
        for dtype in args.dtypes:
            rows = []
            for s in ([] if args.attention_only else args.frames):
                r = model_memory(s, method, dtype, args.height, args.width, target=args.target,
                                 params_dtype=args.params_dtype, echo=args.echo, topology=args.topology,
                                 **overrides)
                rows.append(r)
                result["model"].append(r)
                print(f"{method:8s} {dtype:8s} S={s:4d} total {r['total'] / gb:7.2f} GB  weights "
                      f"{r['weights'] / gb:5.2f}  kept {r['kept_layers'] / gb:6.2f}  temp {r['temp'] / gb:7.2f}  "
                      f"(compile {r['compile_s']:.0f} s)", flush=True)
                if "collectives" in r:
                    _print_collectives(r)
                _write(result, args.out)  # after every row: a run that dies keeps the rows it compiled
            if rows:
                icpt, slope = fit(rows)
                n = max_frames(icpt, slope, args.budget_gb * gb)
                result["plan"].append({"method": method, "dtype": dtype, "intercept": icpt,
                                       "bytes_per_frame": slope, "max_frames": n,
                                       "overrides": {k: str(v) for k, v in overrides.items()}})
                print(f"  -> {icpt / gb:.2f} GB + {slope / 1e6:.1f} MB/frame: max {n} frames in "
                      f"{args.budget_gb} GB", flush=True)
            for s in (args.attention_frames if attention and args.target == "cpu" else []):
                a = attention_memory(s, method, dtype, patch_hw, projection=args.with_projection)
                result["attention"].append(a)
                print(f"{method:8s} {dtype:8s} one global-attention call S={s}: temp {a['temp'] / gb:.3f} GB = "
                      f"{a['temp_over_qkv']:.2f} x q/k/v ({a['qkv'] / gb:.3f} GB; compile {a['compile_s']:.0f} s)",
                      flush=True)
            _write(result, args.out)  # the fit and the attention rows of this (method, dtype)


def _staged_offload(args) -> dict:
    """The --staged-offload rows (`staged_offload_memory`): every method x frame count, or the `--rows` pairs, in
    that order, each for every dtype; then their table. The JSON is rewritten after every row."""
    import os

    base = {k: v for k, v in (("kept_layers_dtype", args.kept_layers_dtype), ("dpt_frames_chunk", args.dpt_frames_chunk),
                              ("mlp_chunk_tokens", args.mlp_chunk_tokens)) if v}
    gb = 1e9
    result = {"machine": "compile-only NVIDIA H100 80GB HBM3 (jax CUDA plugin, deviceless XLA GPU compile on "
                         f"{C.machine()}); no autotuning, cuDNN workspace not included",
              "target": "h100", "height": args.height, "width": args.width, "budget_gb": args.budget_gb,
              "model": []}
    rows = ([(m, int(f)) for m, f in (pair.split(":") for pair in args.rows)] if args.rows
            else [(m, s) for m in args.methods for s in args.frames])
    for method, s in rows:
        for dtype in args.dtypes:
            dump = None if args.dump_dir is None else os.path.join(args.dump_dir, f"{s}_{method}")
            r = staged_offload_memory(s, method, dtype, args.height, args.width, params_dtype=args.params_dtype,
                                      dump_dir=dump, only=args.program, **base)
            r["fits_budget"] = r["peak"] <= args.budget_gb * gb
            result["model"].append(r)
            _write(result, args.out)
    print(f"{'method':8s} {'dtype':8s} {'frames':>6s} {'device peak':>12s} {'in program':22s} {'host (kept)':>12s}")
    for r in result["model"]:
        print(f"{r['method']:8s} {r['dtype']:8s} {r['frames']:6d} {r['peak'] / gb:9.2f} GB {r['peak_program']:22s} "
              f"{r['host_kept_layers'] / gb:9.2f} GB  {'fits' if r['fits_budget'] else 'over'} {args.budget_gb:.0f} GB")
    print(f"wrote {args.out}")
    return result


def _print_collectives(row: dict) -> None:
    """The per-device line of a sharded row: arguments / outputs / temp, and a layer's collectives (compiled
    HLO beside the analytic figure)."""
    gb, c = 1e9, row["collectives"]
    print(f"  per device ({row['devices']} devices, {row['frames_per_device']} frames each): arguments "
          f"{row['arguments'] / gb:.2f} GB  outputs {row['outputs'] / gb:.2f} GB  temp {row['temp'] / gb:.2f} GB",
          flush=True)
    hlo = ", ".join(f"{k} {v / 1e6:.2f} MB" for k, v in sorted(c["hlo_layer_bytes"].items())) or "none"
    ana = c["analytic"]
    permute = f", collective-permute {ana['permute_bytes'] / 1e6:.2f} MB a step" if ana["permute_bytes"] else ""
    print(f"  one layer's collectives (result bytes a device): HLO {hlo}; analytic all-gather "
          f"{ana['all_gather_bytes'] / 1e6:.2f} MB, all-reduce {ana['all_reduce_bytes'] / 1e6:.2f} MB{permute}; received "
          f"{c['hlo_layer_received_bytes'] / 1e6:.2f} MB (HLO) / {ana['per_device_bytes'] / 1e6:.2f} MB (analytic)",
          flush=True)


def _write(result: dict, path: str) -> None:
    """The results as signed strict JSON (io.jsonfile.write_json: ours to replace on the next run)."""
    from httm_jax.io.jsonfile import write_json

    write_json(result, path, what="benchmarks/memory_plan")


if __name__ == "__main__":
    main()
