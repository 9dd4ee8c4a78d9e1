"""Lower a function for an NVIDIA GPU on a machine without one (CPU-only jaxlib).

How it works (jax 0.10.2): an `AbstractMesh` carrying an `AbstractDevice(platform="cuda",
device_kind="NVIDIA H100 80GB HBM3")` is installed with `jax.sharding.use_abstract_mesh`; then
`jax.jit(fn).trace(*avals).lower(lowering_platforms=("cuda",))` lowers to StableHLO for CUDA without a
GPU client. The Pallas Triton rule builds the Triton (TTIR) module in Python and embeds it as MLIR
bytecode in a `__gpu$xla.gpu.triton` custom call, which XLA compiles on the GPU at compile time
(without a GPU it falls back to compute capability 9.0, i.e. H100).

jaxlib newer than 0.10.2 instead compiles Triton to PTX at lowering time through a handler that the
jax CUDA plugin registers, and emits a `triton_kernel_call_ffi` custom call: lowering there needs the
plugin (`pip install jax[cuda12]`), which `lower_for_gpu` reports in a clear error.

Deeper check done by hand (no GPU): `triton_modules` returns the TTIR text of every Pallas kernel of a
function; the `triton` wheel (3.6) compiles it for sm_90 on a CPU with
`triton.compile(path, target=GPUTarget("cuda", 90, 32), options={"num_warps": 4, "num_stages": 3})`.
"""

from __future__ import annotations

import contextlib

import jax

__all__ = ["H100_KIND", "TRITON_CALL_TARGETS", "gpu_abstract_mesh", "lower_for_gpu", "triton_call_count",
           "triton_modules", "lowering_compiles_triton"]

H100_KIND = "NVIDIA H100 80GB HBM3"
# Custom-call targets of a Pallas Triton kernel: jaxlib <= 0.10.2, then newer jaxlib.
TRITON_CALL_TARGETS = ("__gpu$xla.gpu.triton", "triton_kernel_call_ffi")


def gpu_abstract_mesh(device_kind: str = H100_KIND, platform: str = "cuda"):
    """A one-device AbstractMesh whose abstract device is a GPU of `device_kind` (no GPU needed)."""
    device = jax.sharding.AbstractDevice(device_kind=device_kind, num_cores=None, platform=platform)
    return jax.sharding.AbstractMesh((1,), ("x",), abstract_device=device)


def lowering_compiles_triton() -> bool:
    """True when this jaxlib compiles Triton kernels to PTX while lowering (jaxlib > 0.10.2)."""
    from jax._src.lib import version as jaxlib_version

    return tuple(jaxlib_version) > (0, 10, 2)


def lower_for_gpu(fn, *avals, device_kind: str = H100_KIND, platform: str = "cuda"):
    """jax.stages.Lowered of jax.jit(fn) for `platform` under an abstract GPU mesh.

    avals: jax.ShapeDtypeStruct (or arrays) of the positional arguments.
    """
    if lowering_compiles_triton():
        from jax._src.lib import triton

        if not triton.has_compilation_handler(platform):
            raise RuntimeError(
                "this jaxlib compiles Triton kernels while lowering and has no Triton compilation handler "
                f"for {platform!r}: install the jax CUDA plugin (pip install 'jax[cuda12]') to lower Pallas "
                "GPU kernels on a machine without a GPU")
    with jax.sharding.use_abstract_mesh(gpu_abstract_mesh(device_kind, platform)):
        return jax.jit(fn).trace(*avals).lower(lowering_platforms=(platform,))


def triton_call_count(module_text: str) -> int:
    """Number of Pallas Triton kernel calls in a lowered module's text."""
    return sum(module_text.count(f"@{target}(") for target in TRITON_CALL_TARGETS)


def triton_modules(fn, *avals, device_kind: str = H100_KIND) -> list[str]:
    """TTIR text (generic MLIR asm) of every Pallas Triton kernel that lowering `fn` for CUDA builds."""
    from jax._src.pallas.triton import pallas_call_registration as registration

    original = registration.lowering.lower_jaxpr_to_triton_module
    texts: list[str] = []

    def capture(*args, **kwargs):
        result = original(*args, **kwargs)
        texts.append(result.module.operation.get_asm(enable_debug_info=False))
        return result

    @contextlib.contextmanager
    def patched():
        registration.lowering.lower_jaxpr_to_triton_module = capture
        try:
            yield
        finally:
            registration.lowering.lower_jaxpr_to_triton_module = original

    with patched():
        lower_for_gpu(fn, *avals, device_kind=device_kind)
    return texts
