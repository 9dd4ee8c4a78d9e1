"""Does a forward pass fit the accelerator? An estimate from the H100 memory plan, told before compiling.

The plan (benchmarks/memory_plan.py --target h100: XLA's GPU buffer assignment of VGGT-1B at 518x392, camera +
depth + point heads) is linear in the frame count: the weights, plus bytes per frame that depend on the
compute dtype, the kept layers' storage and whether they live in host memory. `estimate_bytes` scales the
per-frame bytes by the tokens a frame has (other image sizes) and adds the params' own bytes; it is an
estimate (XLA's fusion and autotuning on the card differ slightly), good to a few percent at 518x392.

JAX preallocates 75% of a GPU by default (XLA_PYTHON_CLIENT_MEM_FRACTION); a run that needs more than that but
fits the card fails with an out-of-memory error deep inside XLA. `check_fits` compares the estimate with the
allocator's limit and raises `DeviceMemoryError` naming the fix: the fraction to set before jax starts (the
`httm-vggt` CLI sets `MEM_FRACTION` itself when the user has not), offloading the kept layers, or fewer frames.

Frames sharded over D devices (`httm_jax.parallel.sharding`) are planned per device: the weights (replicated),
S / D frames' bytes, and the merged keys / values that one global layer all-gathers from every device
(`httm_jax.parallel.comm.communication_bytes`). `plan_devices` is the rule of the run path for how many devices a
run takes: one, unless the user names a count or several accelerators are present and one device's plan does not
fit; then all of them. S must be a multiple of the count (every device holds S / D frames).
"""

from __future__ import annotations

import os

__all__ = ["MEM_FRACTION", "PLAN_TOKENS", "PER_FRAME_BYTES", "GPU_PLATFORMS", "DeviceMemoryError",
           "estimate_bytes", "gathered_bytes", "default_mem_fraction", "check_fits", "local_accelerators",
           "plan_devices"]

MEM_FRACTION = "0.92"   # of the card for JAX's allocator: leaves room for the CUDA context and cuDNN workspaces
PLAN_TOKENS = 1041      # tokens a frame at 518x392 (5 special + 28 x 37 patches): the plan's frames
GPU_PLATFORMS = ("gpu", "cuda", "rocm")

# Device bytes a frame (arguments + outputs + temporaries less the aliased images, less the weights) of
# VGGT-1B at 518x392, from the H100 buffer assignment of the pipeline's forward pass (no images echo, the batch
# donated; benchmarks/results/memory_plan_h100*.json, httm rows), keyed by (compute dtype, kept layers' storage,
# kept layers in host memory, MLP chunked: mlp_chunk_tokens set). The merge (dense / fastvggt / httm) moves it
# by ~1%: the kept layers, the residual stream and the outputs dominate.
PER_FRAME_BYTES = {
    ("bfloat16", "float32", False, False): 57_900_000,    # fp32 weights, MLP whole: 62.6 GB at 1000 frames
    ("bfloat16", "float32", False, True): 52_000_000,     # the defaults (MLP chunked), fp32 weights: 56.8 GB at 1000
    ("bfloat16", "bfloat16", False, True): 38_300_000,    # mlp_chunk_tokens=32768, bf16 weights: 40.7 GB at 1000
    # offloaded: the staged run (more frames than one DPT chunk: the aggregator one segment per program, the layers
    # on the host between them), 73.8 GB at 3000 frames; a one-program run keeps device copies (52.1 MB a frame)
    ("bfloat16", "bfloat16", True, True): 23_800_000,
}


class DeviceMemoryError(ValueError):
    """A run that the plan says does not fit the device (or the allocator's share of it)."""


def _tokens(config, height: int, width: int) -> int:
    p = config.patch_size
    return 1 + config.num_register_tokens + (height // p) * (width // p)


def _weights(params) -> int:
    import jax

    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(params))


def estimate_bytes(config, params, frames: int, height: int, width: int, devices: int = 1) -> int | None:
    """Estimated bytes on each device of VGGT(config).apply(params, images [1, frames, height, width, 3]) with the
    frames sharded over `devices` (1: one device's whole run); None for a configuration the plan has not
    measured (e.g. dtype float32). Sharded: the weights replicated, frames / devices frames' bytes and
    `gathered_bytes` (config.frame_axis is not read: `devices` says how the run is split)."""
    from httm_jax.ops.sharded import check_frames

    key = (config.dtype, getattr(config, "kept_layers_dtype", "float32"), bool(config.offload_kept_layers),
           getattr(config, "mlp_chunk_tokens", None) is not None)
    per_frame = PER_FRAME_BYTES.get(key)
    if per_frame is None:
        return None
    local = check_frames(frames, devices)
    scale = (config.embed_dim / 1024) * _tokens(config, height, width) / PLAN_TOKENS
    extra = gathered_bytes(config, frames, height, width, devices) if devices > 1 else 0
    return int(_weights(params) + local * per_frame * scale + extra)


def gathered_bytes(config, frames: int, height: int, width: int, devices: int) -> int:
    """The bytes a device receives into one global layer's all-gathers (and all-reduces) when the frames are
    sharded over `devices`: the result sizes of `communication_bytes`, the most of any layer (a layer without
    the merge, or with its own kept fractions, gathers more or less). Live one layer at a time."""
    import dataclasses

    from httm_jax.parallel.comm import communication_bytes
    from httm_jax.ops.config import merge_name

    p = config.patch_size
    most = 0
    for merge in {config.layer_merge(i) for i in range(config.depth)}:
        c = communication_bytes(dataclasses.replace(config, merge=merge), frames, height // p, width // p,
                                merge_name(merge), devices)
        most = max(most, c["all_gather_bytes"] + c["all_reduce_bytes"])
    return most


def default_mem_fraction() -> None:
    """Let JAX's allocator take MEM_FRACTION of the GPU instead of 75% unless the user chose: call before jax
    starts (the CLI does)."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", MEM_FRACTION)


def _allocator(limit: int | None, card: int | None) -> tuple[int | None, int | None]:
    """(bytes JAX's allocator may use, the card's bytes) of the first device; (None, None) off GPU."""
    if limit is None:
        import jax

        device = jax.devices()[0]
        if device.platform not in GPU_PLATFORMS:
            return None, None
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
        if limit is None:
            return None, None
        fraction = float(os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.75"))
        card = card or int(limit / fraction)
    return limit, card or limit


def check_fits(config, params, frames: int, height: int, width: int, *, devices: int = 1,
               limit: int | None = None, card: int | None = None) -> int | None:
    """Raise DeviceMemoryError when the estimate of each device (frames sharded over `devices`) exceeds the
    allocator's limit; returns the estimate (None off GPU: host memory has no plan). limit / card: the
    allocator's bytes and the card's (default: the first device's memory_stats(); tests pass them)."""
    limit, card = _allocator(limit, card)
    if limit is None:
        return None
    need = estimate_bytes(config, params, frames, height, width, devices)
    if need is None or need <= limit:
        return need
    gb = 1e9
    split = "" if devices == 1 else f" ({frames // devices} a device over {devices} devices)"
    what = (f"{frames} frames at {width}x{height}{split} need about {need / gb:.1f} GB on the device (memory-plan "
            f"estimate), more than the {limit / gb:.1f} GB JAX's allocator may use of this {card / gb:.1f} GB card")
    if need <= 0.95 * card:
        raise DeviceMemoryError(f"{what}: start with XLA_PYTHON_CLIENT_MEM_FRACTION="
                                f"{min(0.95, need / card + 0.03):.2f} (set before jax starts)")
    weights = _weights(params)
    fit = int((0.92 * card - weights) // ((need - weights) / (frames / devices)))
    hints = [] if config.offload_kept_layers else ["offload_kept_layers=True (the kept layers in host memory; "
                                                  "httm-vggt reconstruct --offload-kept-layers)"]
    if getattr(config, "kept_layers_dtype", "float32") == "float32":
        hints.append("kept_layers_dtype='bfloat16'")
    hints.append("fewer frames")
    fit_text = f"about {max(fit, 0)} frames fit" + ("" if devices == 1 else " a device")
    raise DeviceMemoryError(f"{what}: {fit_text}; use {', or '.join(hints)}")


def local_accelerators() -> int:
    """The GPUs among this process's devices (jax.local_devices())."""
    import jax

    return sum(d.platform in GPU_PLATFORMS for d in jax.local_devices())


def plan_devices(config, params, frames: int, height: int, width: int, devices: int | None = None, *,
                 local: int | None = None, accelerators: int | None = None, limit: int | None = None,
                 card: int | None = None) -> int:
    """How many devices a run of `frames` frames shards them over, checked before compiling.

    devices: a count to use (1: one device; up to the local devices, fake CPU devices included), or None: one
    device, unless more than one accelerator is present and one device's plan does not fit (`check_fits`),
    then every local accelerator. local / accelerators: this process's devices and GPUs (default: counted
    from jax.local_devices()); limit / card as check_fits. Raises ValueError naming the rule when frames is
    not a multiple of the count (every device holds frames / count frames; nothing is padded: a padded frame
    would take part in global attention and change the others), and DeviceMemoryError when the per-device plan
    does not fit.
    """
    import jax

    from httm_jax.utils.backend import check_int

    local = len(jax.local_devices()) if local is None else local
    accelerators = local_accelerators() if accelerators is None else accelerators
    reason = ""
    if devices is not None:
        check_int("devices", devices, 1)
        if devices > local:
            raise ValueError(f"devices={devices}: this process has {local} device(s); choose 1..{local}")
        n = devices
    else:
        n = 1
        if accelerators > 1:
            try:
                check_fits(config, params, frames, height, width, limit=limit, card=card)
            except DeviceMemoryError as e:
                n, reason = accelerators, f"one device does not hold them ({e})"
    if frames % n:
        fits = [d for d in range(1, n + 1) if frames % d == 0]
        lo, hi = frames - frames % n, frames + n - frames % n
        raise ValueError(f"{frames} frames do not split over {n} devices: frame sharding gives every device the same "
                         f"number of frames, so the frame count must be a multiple of the device count"
                         f"{'; ' + reason if reason else ''}. Use {lo or hi} or {hi} frames, or a device count "
                         f"that divides {frames} (--devices {' / '.join(map(str, fits))})")
    check_fits(config, params, frames, height, width, devices=n, limit=limit, card=card)
    return n
