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
"""

from __future__ import annotations

import os

__all__ = ["MEM_FRACTION", "PLAN_TOKENS", "PER_FRAME_BYTES", "DeviceMemoryError", "estimate_bytes",
           "default_mem_fraction", "check_fits"]

MEM_FRACTION = "0.92"   # of the card for JAX's allocator: leaves room for the CUDA context and cuDNN workspaces
PLAN_TOKENS = 1041      # tokens a frame at 518x392 (5 special + 28 x 37 patches): the plan's frames

# Device bytes a frame (arguments + outputs + temporaries less the aliased images, less the weights) of
# VGGT-1B at 518x392, from the H100 buffer assignment of the pipeline's forward pass (no images echo, the batch
# donated; benchmarks/results/memory_plan_h100*.json, httm rows), keyed by (compute dtype, kept layers' storage,
# kept layers in host memory, MLP chunked: mlp_chunk_tokens set). The merge (dense / fastvggt / httm) moves it
# by ~1%: the kept layers, the residual stream and the outputs dominate.
PER_FRAME_BYTES = {
    ("bfloat16", "float32", False, False): 57_900_000,    # the defaults, fp32 weights: 62.6 GB at 1000 frames
    ("bfloat16", "bfloat16", False, True): 38_300_000,    # mlp_chunk_tokens=32768, bf16 weights: 40.7 GB at 1000
    ("bfloat16", "bfloat16", True, True): 52_100_000,     # offloaded: XLA keeps device copies (docs/MEMORY.md)
}


class DeviceMemoryError(ValueError):
    """A run that the plan says does not fit the device (or the allocator's share of it)."""


def _tokens(config, height: int, width: int) -> int:
    p = config.patch_size
    return 1 + config.num_register_tokens + (height // p) * (width // p)


def _weights(params) -> int:
    import jax

    return sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(params))


def estimate_bytes(config, params, frames: int, height: int, width: int) -> int | None:
    """Estimated device bytes of VGGT(config).apply(params, images [1, frames, height, width, 3]); None for a
    configuration the plan has not measured (e.g. dtype float32, or frames sharded over devices)."""
    if getattr(config, "frame_axis", None) is not None:  # frame-sharded: the plan is of one device's whole run
        return None
    key = (config.dtype, getattr(config, "kept_layers_dtype", "float32"), bool(config.offload_kept_layers),
           getattr(config, "mlp_chunk_tokens", None) is not None)
    per_frame = PER_FRAME_BYTES.get(key)
    if per_frame is None:
        return None
    scale = (config.embed_dim / 1024) * _tokens(config, height, width) / PLAN_TOKENS
    return int(_weights(params) + frames * per_frame * scale)


def default_mem_fraction() -> None:
    """Let JAX's allocator take MEM_FRACTION of the GPU instead of 75% unless the user chose: call before jax
    starts (the CLI does)."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", MEM_FRACTION)


def check_fits(config, params, frames: int, height: int, width: int, *, limit: int | None = None,
               card: int | None = None) -> int | None:
    """Raise DeviceMemoryError when the estimate exceeds the allocator's limit; returns the estimate (None off
    GPU: host memory has no plan). limit / card: the allocator's bytes and the card's (default: the first
    device's memory_stats(); tests pass them)."""
    if limit is None:
        import jax

        device = jax.devices()[0]
        if device.platform not in ("gpu", "cuda", "rocm"):
            return None
        stats = device.memory_stats() or {}
        limit = stats.get("bytes_limit")
        if limit is None:
            return None
        fraction = float(os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION", "0.75"))
        card = card or int(limit / fraction)
    need = estimate_bytes(config, params, frames, height, width)
    if need is None or need <= limit:
        return need
    gb = 1e9
    card = card or limit
    what = (f"{frames} frames at {width}x{height} need about {need / gb:.1f} GB on the device (memory-plan "
            f"estimate), more than the {limit / gb:.1f} GB JAX's allocator may use of this {card / gb:.1f} GB card")
    if need <= 0.95 * card:
        raise DeviceMemoryError(f"{what}: start with XLA_PYTHON_CLIENT_MEM_FRACTION="
                                f"{min(0.95, need / card + 0.03):.2f} (set before jax starts)")
    weights = _weights(params)
    fit = int((0.92 * card - weights) // ((need - weights) / frames))
    hints = [] if config.offload_kept_layers else ["offload_kept_layers=True (the kept layers in host memory)"]
    if getattr(config, "kept_layers_dtype", "float32") == "float32":
        hints.append("kept_layers_dtype='bfloat16'")
    hints.append("fewer frames")
    raise DeviceMemoryError(f"{what}: about {max(fit, 0)} frames fit; use {', or '.join(hints)}")
