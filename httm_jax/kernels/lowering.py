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

cuDNN attention (`jax.nn.dot_product_attention(implementation="cudnn")`, jax 0.10.2 to 0.11.1 alike) asks
the loaded cuDNN for its version while tracing (`jax._src.cudnn.fused_attention_stablehlo.check_cudnn_version`,
which raises "cuDNN is not detected" on a CPU-only jaxlib) and has no public switch to skip that. The version
only gates rules that do not apply to an H100 (compute capability 10.3, multi-head latent attention), and
nothing else in the traced program depends on it, so `lower_for_gpu` states one while it lowers
(`CUDNN_VERSION_FOR_LOWERING`, see `assumed_cudnn_version`) when no cuDNN is loaded; with a real cuDNN
(a GPU jaxlib) the real version is used. `cudnn_lowering_supported()` says whether this jax lets it.

Deeper check done by hand (no GPU): `triton_modules` returns the TTIR text of every Pallas kernel of a
function; the `triton` wheel (3.6) compiles it for sm_90 on a CPU with
`triton.compile(path, target=GPUTarget("cuda", 90, 32), options={"num_warps": 4, "num_stages": 3})`.
"""

from __future__ import annotations

import contextlib
import types

import jax

__all__ = ["H100_KIND", "TRITON_CALL_TARGETS", "CUDNN_CALL_PREFIX", "CUDNN_VERSION_FOR_LOWERING",
           "gpu_abstract_mesh", "lower_for_gpu", "triton_call_count", "cudnn_call_count", "triton_modules",
           "lowering_compiles_triton", "assumed_cudnn_version", "cudnn_lowering_supported"]

H100_KIND = "NVIDIA H100 80GB HBM3"
# Custom-call targets of a Pallas Triton kernel: jaxlib <= 0.10.2, then newer jaxlib.
TRITON_CALL_TARGETS = ("__gpu$xla.gpu.triton", "triton_kernel_call_ffi")
# Custom-call targets of cuDNN fused attention start with this (e.g. "__cudnn$fmhaSoftmax").
CUDNN_CALL_PREFIX = "__cudnn$fmha"
# cuDNN version stated while lowering without cuDNN (9.10: what jax's CUDA 12 wheels ship with since 0.6).
CUDNN_VERSION_FOR_LOWERING = 91000


def _fused_attention_module():
    try:
        from jax._src.cudnn import fused_attention_stablehlo as module
    except ImportError:
        return None
    return module if hasattr(module, "cuda_versions") and hasattr(module, "check_cudnn_version") else None


def cudnn_lowering_supported() -> bool:
    """True when cuDNN attention can be lowered here: a cuDNN is loaded, or this jax's cuDNN version query is
    the one `assumed_cudnn_version` knows how to answer (jax 0.10.2 .. 0.11.x)."""
    return _fused_attention_module() is not None


@contextlib.contextmanager
def assumed_cudnn_version(version: int = CUDNN_VERSION_FOR_LOWERING):
    """While active, cuDNN attention traces with cuDNN `version` when no cuDNN library is loaded (CPU-only
    jaxlib); a loaded cuDNN keeps answering for itself. Only for lowering: running such a program needs a GPU."""
    module = _fused_attention_module()
    if module is None or module.cuda_versions is not None:
        yield
        return
    module.cuda_versions = types.SimpleNamespace(cudnn_get_version=lambda: int(version))
    try:
        yield
    finally:
        module.cuda_versions = None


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
    with jax.sharding.use_abstract_mesh(gpu_abstract_mesh(device_kind, platform)), assumed_cudnn_version():
        return jax.jit(fn).trace(*avals).lower(lowering_platforms=(platform,))


def triton_call_count(module_text: str) -> int:
    """Number of Pallas Triton kernel calls in a lowered module's text."""
    return sum(module_text.count(f"@{target}(") for target in TRITON_CALL_TARGETS)


def cudnn_call_count(module_text: str) -> int:
    """Number of cuDNN fused-attention calls in a lowered module's text."""
    return module_text.count(f"@{CUDNN_CALL_PREFIX}")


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
