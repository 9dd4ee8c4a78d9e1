"""Which accelerator the program being traced targets: one answer for every GPU-only branch.

`targets_gpu()` is True when jax's default backend is a GPU (or the device set by `jax.default_device` is
one: a CPU reference run on a GPU machine sets a CPU device), or while tracing under an abstract mesh whose
device is a GPU (`httm_jax.aot.lowering.lower_for_gpu` lowers for an H100 on a CPU-only machine that way).
Every branch that differs on GPU (cuDNN attention, the padded HTTM attention, native Pallas kernels) asks
this function, so a CPU test that lowers for CUDA sees the same program a GPU would run.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_GPU_PLATFORMS = ("cuda", "rocm", "gpu")


def abstract_platform() -> str | None:
    """The platform of the abstract mesh in context ("cuda", "cpu", ...) or None outside one."""
    get = getattr(jax.sharding, "get_abstract_mesh", None)
    mesh = get() if get is not None else None
    device = getattr(mesh, "abstract_device", None)
    return getattr(device, "platform", None)


def targets_gpu() -> bool:
    """True when the program being traced is for a GPU (see the module docstring)."""
    platform = abstract_platform()
    if platform is not None:
        return platform in _GPU_PLATFORMS
    device = jax.config.jax_default_device  # `with jax.default_device(cpu):` on a GPU machine -> CPU program
    if device is not None:
        return getattr(device, "platform", str(device)) in _GPU_PLATFORMS
    return jax.default_backend() == "gpu"


def step_read(read, i, steps: int, shape, dtype):
    """read() -> an array of `shape` / `dtype` that reads part of a large loop-invariant operand, called in
    step i (traced) of a `steps`-step loop; half precision off GPU runs it under a `lax.cond` on `i < steps`
    (always true).

    XLA CPU has no half-precision dynamic slice or gather: it converts the whole operand (to f32; a
    bitcast-convert to uint16 is materialised as well) and the loop-invariant code motion hoists that
    full-size copy out of the loop. Inside a conditional branch the convert stays next to the read, fused
    with it, and reads only the part. On GPU (native bf16 reads; a conditional would cost a predicate read
    per step) read() runs as is."""
    if jnp.dtype(dtype) not in (jnp.bfloat16, jnp.float16) or targets_gpu():
        return read()
    return jax.lax.cond(i < steps, read, lambda: jnp.zeros(shape, dtype))


def check_int(name: str, value: int, lo: int = 1) -> None:
    """The project's one integer check (shared by ops/ and kernels/): a ValueError naming `name` unless value
    is a Python or numpy integer (never a bool) >= lo."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value < lo:
        raise ValueError(f"{name}={value!r} is invalid: it must be an integer >= {lo}")
