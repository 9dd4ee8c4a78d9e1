"""Lower and compile for an NVIDIA H100 on a machine without a GPU: the one place for both.

Compile (`compile_for_h100`): XLA's whole GPU pipeline and ptxas for sm_90a, without a GPU. The jax CUDA
plugin (`python3 -m pip install "jax[cuda12-local]"`, the plugin of the installed jax's version) gives
`jax.experimental.topologies.get_topology_desc(platform="cuda", target_config=TEXT, topology="1x1x1")`, TEXT
the H100 SXM's `GpuTargetConfigProto` (the package asset `assets/h100_sxm.txtpb`): a compile-only
"NVIDIA H100 80GB HBM3" device; topology="1x1x8" gives 8 of them in one host, "2x1x8" two hosts of 8 (16).
Abstract arguments placed on a mesh of them lower and compile as for the cards ("deviceless compilation"; the
CUDA toolkit's ptxas on PATH assembles the kernels), collectives over the mesh included. From the compiled
program (per device, for several):
`memory` (XLA's GPU buffer assignment: argument / output / temp bytes), and with `kernels=True` every kernel
launch (grid, threads, dynamic shared memory, from the thunk sequence XLA dumps) with its registers and spills
(ptxas -v on the dumped PTX), checked against the card's limits (`H100Limits`, from the same asset).
Not available without a GPU: autotuning (XLA's default GEMM configs are used, so GEMM temporaries can differ
from a GPU run's), the cuDNN workspace (outside the temp bytes), and any timing.

Lower (`lower_for_gpu`): StableHLO for CUDA under an `AbstractMesh` whose `AbstractDevice` is an H100 (no plugin
needed on jaxlib 0.10.2). The Pallas Triton rule embeds each kernel's Triton module in a `__gpu$xla.gpu.triton`
custom call; jaxlib newer than 0.10.2 compiles Triton to PTX while lowering instead (a `triton_kernel_call_ffi`
call), through a handler that the CUDA plugin registers.

Both trace with `ops.backend.targets_gpu()` True (the program a GPU runs: cuDNN attention, native Pallas kernels).
cuDNN attention (`jax.nn.dot_product_attention(implementation="cudnn")`) asks the loaded cuDNN for its version
while tracing (`jax._src.cudnn.fused_attention_stablehlo.check_cudnn_version`): without a GPU there is either no
cuDNN module (CPU jaxlib) or the plugin's, whose query raises "cuDNN not found". The version only gates rules
that do not apply to an H100 (compute capability 10.3, multi-head latent attention), so both entries state one
while they trace (`assumed_cudnn_version`) when the loaded cuDNN cannot answer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import os
import pathlib
import re
import shutil
import subprocess
import tempfile
import types

import jax
import numpy as np

__all__ = ["H100_KIND", "TRITON_CALL_TARGETS", "CUDNN_CALL_PREFIX", "CUDNN_VERSION_FOR_LOWERING",
           "gpu_abstract_mesh", "lower_for_gpu", "triton_call_count", "cudnn_call_count", "triton_modules",
           "lowering_compiles_triton", "assumed_cudnn_version", "cudnn_lowering_supported",
           "INSTALL_LINE", "H100_SPEC", "H100Limits", "KernelLaunch", "H100Program", "deviceless_compile_missing",
           "h100_target_config", "h100_limits", "topology_devices", "h100_mesh", "h100_sharding",
           "compile_for_h100", "kernel_table"]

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


def _loaded_cudnn_version(versions) -> int | None:
    """The cuDNN version `versions` (jax's cuda_versions module) reports, None when none is loaded."""
    if versions is None:
        return None
    try:
        return int(versions.cudnn_get_version())
    except Exception:  # noqa: BLE001 - the plugin without a cuDNN library raises RuntimeError("cuDNN not found")
        return None


@contextlib.contextmanager
def assumed_cudnn_version(version: int = CUDNN_VERSION_FOR_LOWERING):
    """While active, cuDNN attention traces with cuDNN `version` when no loaded cuDNN answers (a CPU-only
    jaxlib, or the CUDA plugin without a cuDNN library); a loaded cuDNN keeps answering for itself. Only for
    lowering and compiling: running such a program needs a GPU."""
    module = _fused_attention_module()
    if module is None or _loaded_cudnn_version(module.cuda_versions) is not None:
        yield
        return
    original = module.cuda_versions
    module.cuda_versions = types.SimpleNamespace(cudnn_get_version=lambda: int(version))
    try:
        yield
    finally:
        module.cuda_versions = original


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
    """Number of Pallas Triton kernel calls in a lowered module's text (StableHLO, or compiled HLO)."""
    return sum(module_text.count(f"@{target}(") + module_text.count(f'custom_call_target="{target}"')
               for target in TRITON_CALL_TARGETS)


def cudnn_call_count(module_text: str) -> int:
    """Number of cuDNN fused-attention calls in a lowered module's text (StableHLO, or compiled HLO)."""
    return module_text.count(f"@{CUDNN_CALL_PREFIX}") + module_text.count(f'custom_call_target="{CUDNN_CALL_PREFIX}')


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


# --- deviceless compilation for the H100 -------------------------------------------------------------------

H100_SPEC = pathlib.Path(__file__).resolve().parents[1] / "assets" / "h100_sxm.txtpb"
INSTALL_LINE = ('python3 -m pip install -e ".[aot]" (the jax CUDA plugin of the installed jax\'s version: jax[cuda12-local]) '
                "and put the CUDA toolkit's ptxas on PATH")
MAX_REGISTERS_PER_THREAD = 255  # every NVIDIA GPU since Kepler; not a GpuTargetConfigProto field


def deviceless_compile_missing() -> str | None:
    """Why `compile_for_h100` cannot run here (with the install line), or None when it can."""
    try:
        import jax_cuda12_plugin  # noqa: F401, PLC0415
    except ImportError:
        return f"the jax CUDA plugin is not installed: {INSTALL_LINE}"
    if shutil.which("ptxas") is None:
        return f"ptxas (CUDA toolkit) is not on PATH: {INSTALL_LINE}"
    return None


def h100_target_config() -> str:
    """The H100 SXM `GpuTargetConfigProto` text (package asset) that the compile-only device is made of."""
    return H100_SPEC.read_text()


def _spec_int(field: str) -> int:
    match = re.search(rf"^\s*{field}: (\d+)\s*$", h100_target_config(), re.MULTILINE)
    if match is None:
        raise ValueError(f"{H100_SPEC} has no {field}: restore the package asset")
    return int(match.group(1))


@dataclasses.dataclass(frozen=True)
class H100Limits:
    """Per-kernel limits of the card: shared memory per block (opt-in maximum), threads per block, registers
    per thread and per block."""

    shared_memory_per_block: int
    threads_per_block: int
    registers_per_thread: int
    registers_per_block: int
    device_memory: int


@functools.cache
def h100_limits() -> H100Limits:
    """The H100's limits, read from the target config (227 KiB shared memory per block, 1024 threads, 64 Ki
    registers per block, 80 GiB-class device memory) and 255 registers a thread."""
    return H100Limits(shared_memory_per_block=_spec_int("shared_memory_per_block_optin"),
                      threads_per_block=_spec_int("threads_per_block_limit"),
                      registers_per_thread=MAX_REGISTERS_PER_THREAD,
                      registers_per_block=_spec_int("registers_per_block_limit"),
                      device_memory=_spec_int("device_memory_size"))


SINGLE = "1x1x1"
TOPOLOGY_EXAMPLES = {"1x1x1": "one H100", "1x1x8": "8 H100s in one host", "2x1x8": "two hosts of 8 (16 devices)",
                     "1x8x1": "8 hosts of one"}


def topology_devices(topology: str) -> int:
    """Number of devices of a topology string "SLICESxHOSTSxDEVICES" ("1x1x8": 8, "2x1x8": 16); ValueError
    naming the form when `topology` is not one."""
    parts = topology.split("x") if isinstance(topology, str) else []
    if len(parts) != 3 or not all(p.isdigit() and int(p) > 0 for p in parts):
        examples = ", ".join(f"{k!r} ({v})" for k, v in TOPOLOGY_EXAMPLES.items())
        raise ValueError(f"topology={topology!r} is not of the form 'SLICESxHOSTSxDEVICES' with positive counts: "
                         f"use one of {examples}")
    return int(parts[0]) * int(parts[1]) * int(parts[2])


@functools.cache
def _h100_topology(topology: str = SINGLE):
    topology_devices(topology)
    missing = deviceless_compile_missing()
    if missing is not None:
        raise RuntimeError(f"cannot compile for an H100 without a GPU: {missing}")
    from jax.experimental import topologies  # noqa: PLC0415

    return topologies.get_topology_desc(platform="cuda", target_config=h100_target_config(), topology=topology)


def h100_mesh(topology: str = SINGLE, axis: str = "x") -> jax.sharding.Mesh:
    """A 1-D mesh named `axis` of the compile-only H100s of `topology` ("1x1x1": one card; "1x1x8": 8 in one
    host; "2x1x8": two hosts of 8, 16 devices), device-id order (host-major). The axis is Auto, as
    `httm_jax.parallel.sharding.frame_mesh`'s."""
    devices = _h100_topology(topology).devices
    return jax.sharding.Mesh(np.asarray(devices), (axis,), axis_types=(jax.sharding.AxisType.Auto,))


def h100_sharding(memory_kind: str | None = None, spec: jax.sharding.PartitionSpec | None = None,
                  mesh: jax.sharding.Mesh | None = None) -> jax.sharding.NamedSharding:
    """Placement on the compile-only H100s of `mesh` (default: the one-device mesh): `spec` (default
    replicated) in `memory_kind` (None: device memory; "pinned_host": the host's)."""
    return jax.sharding.NamedSharding(h100_mesh() if mesh is None else mesh,
                                      jax.sharding.PartitionSpec() if spec is None else spec,
                                      memory_kind=memory_kind)


@dataclasses.dataclass(frozen=True)
class KernelLaunch:
    """One kernel of a compiled H100 program: its launch (XLA's thunk sequence) and, from ptxas -v on its
    PTX, registers a thread and spilled bytes (None when ptxas did not report the kernel)."""

    name: str
    grid: tuple[int, int, int]
    threads: tuple[int, int, int]
    shared_memory: int
    registers: int | None = None
    spill_bytes: int | None = None

    @property
    def threads_per_block(self) -> int:
        return self.threads[0] * self.threads[1] * self.threads[2]

    @property
    def num_warps(self) -> int:
        return -(-self.threads_per_block // 32)

    def over_limits(self, limits: H100Limits | None = None) -> list[str]:
        """What in this launch exceeds the card (empty when it fits)."""
        lim = h100_limits() if limits is None else limits
        bad = []
        if self.shared_memory > lim.shared_memory_per_block:
            bad.append(f"{self.name}: {self.shared_memory} B shared memory > {lim.shared_memory_per_block} B a block")
        if self.threads_per_block > lim.threads_per_block:
            bad.append(f"{self.name}: {self.threads_per_block} threads > {lim.threads_per_block} a block")
        if self.registers is not None:
            if self.registers > lim.registers_per_thread:
                bad.append(f"{self.name}: {self.registers} registers > {lim.registers_per_thread} a thread")
            if self.spill_bytes:
                bad.append(f"{self.name}: spills {self.spill_bytes} B to local memory (needs more than "
                           f"{lim.registers_per_thread} registers a thread)")
            if self.registers * self.threads_per_block > lim.registers_per_block:
                bad.append(f"{self.name}: {self.registers} registers x {self.threads_per_block} threads > "
                           f"{lim.registers_per_block} a block")
        return bad


@dataclasses.dataclass(frozen=True)
class H100Program:
    """A program compiled for H100s: the jax Compiled, XLA's GPU buffer assignment in bytes of one device
    (arguments, outputs, temp, alias and their host_* twins), when asked for its kernel launches, and the
    topology it was compiled for."""

    compiled: object
    memory: dict
    kernels: tuple[KernelLaunch, ...] = ()
    topology: str = SINGLE

    @property
    def num_devices(self) -> int:
        """Devices the program runs on (its memory is each one's)."""
        return topology_devices(self.topology)

    @property
    def device_bytes(self) -> int:
        """Arguments + outputs + temporaries on the device (aliased bytes counted once)."""
        m = self.memory
        return m["arguments"] + m["outputs"] + m["temp"] - m["alias"]

    def over_limits(self, limits: H100Limits | None = None) -> list[str]:
        return [line for k in self.kernels for line in k.over_limits(limits)]

    def text(self) -> str:
        """The optimised HLO of the compiled program."""
        return self.compiled.as_text()


_LAUNCH = re.compile(r"(\S+) grid: \[(\d+), (\d+), (\d+)\] threads: \[(\d+), (\d+), (\d+)\]\s+"
                     r"shared_memory: (\d+) bytes")


def _launches(dump: pathlib.Path) -> list[tuple]:
    found, seen = [], set()
    for path in sorted(dump.glob("*thunk_sequence*.txt")):
        for m in _LAUNCH.finditer(path.read_text()):
            launch = (m.group(1), tuple(int(v) for v in m.group(2, 3, 4)), tuple(int(v) for v in m.group(5, 6, 7)),
                      int(m.group(8)))
            if launch not in seen:
                seen.add(launch)
                found.append(launch)
    return found


_PTXAS_ENTRY = re.compile(r"Compiling entry function '([^']+)'")
_PTXAS_SPILL = re.compile(r"(\d+) bytes spill stores, (\d+) bytes spill loads")
_PTXAS_REGS = re.compile(r"Used (\d+) registers")


def _ptx_arch() -> str:
    match = re.search(r'platform_version: "Compute Capability (\d+)\.(\d+)(a?)"', h100_target_config())
    return f"sm_{match.group(1)}{match.group(2)}{match.group(3)}" if match else "sm_90a"


def _registers(dump: pathlib.Path) -> dict[str, tuple[int, int]]:
    """{kernel: (registers a thread, spilled bytes)} from ptxas -v on every dumped PTX file."""
    out: dict[str, tuple[int, int]] = {}
    for ptx in sorted(dump.glob("*.ptx")):
        if ".entry" not in ptx.read_text():  # the constants-only module: no kernel
            continue
        run = subprocess.run(["ptxas", f"-arch={_ptx_arch()}", "-v", str(ptx), "-o", os.devnull],
                             capture_output=True, text=True, check=False)
        if run.returncode != 0:
            raise RuntimeError(f"ptxas rejected {ptx.name}: {run.stderr.strip()[-2000:]}")
        name, spill = None, 0
        for line in (run.stdout + run.stderr).splitlines():
            if (m := _PTXAS_ENTRY.search(line)) is not None:
                name, spill = m.group(1), 0
            elif (m := _PTXAS_SPILL.search(line)) is not None:
                spill = int(m.group(1)) + int(m.group(2))
            elif (m := _PTXAS_REGS.search(line)) is not None and name is not None:
                out[name] = (int(m.group(1)), spill)
    return out


def _place(aval, sharding):
    """aval as a ShapeDtypeStruct placed by `sharding`; a leaf already on a NamedSharding keeps its memory kind
    (pinned_host: the host memory of the same devices, same spec)."""
    if isinstance(aval, jax.ShapeDtypeStruct) and isinstance(getattr(aval, "sharding", None),
                                                             jax.sharding.NamedSharding):
        kind = aval.sharding.memory_kind
        if kind not in (None, "device"):
            sharding = jax.sharding.NamedSharding(sharding.mesh, sharding.spec, memory_kind=kind)
    return jax.ShapeDtypeStruct(aval.shape, aval.dtype, sharding=sharding)


def _is_spec(x) -> bool:
    return x is None or isinstance(x, jax.sharding.PartitionSpec)


def _placed_args(avals: tuple, in_specs, mesh: jax.sharding.Mesh) -> tuple:
    """Every leaf of `avals` placed on `mesh` by its entry of `in_specs` (one per positional argument, each a
    PartitionSpec, None for replicated, or a pytree prefix of them); in_specs None: all replicated."""
    if in_specs is None:
        in_specs = (None,) * len(avals)
    in_specs = tuple(in_specs)
    if len(in_specs) != len(avals):
        raise ValueError(f"in_specs has {len(in_specs)} entries for {len(avals)} positional arguments: give one "
                         "PartitionSpec (or None for replicated, or a pytree prefix of them) per argument")

    def place_arg(spec_tree, arg):
        def place_subtree(spec, subtree):
            sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec() if spec is None else spec)
            return jax.tree_util.tree_map(lambda a: _place(a, sharding), subtree)

        return jax.tree_util.tree_map(place_subtree, spec_tree, arg, is_leaf=_is_spec)

    return tuple(place_arg(spec, arg) for spec, arg in zip(in_specs, avals))


def _memory(compiled) -> dict:
    m = compiled.memory_analysis()
    names = ("argument", "output", "temp", "alias", "generated_code")
    out = {("arguments" if n == "argument" else "outputs" if n == "output" else n):
           int(getattr(m, f"{n}_size_in_bytes")) for n in names}
    out.update({f"host_{k}": int(getattr(m, f"host_{n}_size_in_bytes"))
                for k, n in (("arguments", "argument"), ("outputs", "output"), ("temp", "temp"))})
    return out


# XLA options of a memory-only compile: cheaper LLVM and ptxas passes, after the buffer assignment (unchanged)
MEMORY_ONLY_OPTIONS = {"xla_llvm_disable_expensive_passes": True, "xla_gpu_disable_gpuasm_optimizations": True}


def compile_for_h100(fn, *avals, kernels: bool = False, dump_dir: str | os.PathLike | None = None,
                     donate_argnums=(), memory_only: bool = False, topology: str = SINGLE, axis: str = "x",
                     in_specs=None) -> H100Program:
    """Compile jax.jit(fn) for H100 SXMs on this machine (no GPU: see the module docstring).

    avals: pytrees of jax.ShapeDtypeStruct (or arrays) of the positional arguments; each leaf is placed on the
    compile-only H100s (a leaf already on a "pinned_host" NamedSharding stays in host memory). topology: the
    devices ("1x1x1" one card, "1x1x8" 8 in one host, "2x1x8" two hosts of 8), a 1-D mesh named `axis`
    (`h100_mesh`) that is the context mesh while tracing and compiling (`jax.sharding.set_mesh`: shard_map and
    collectives over `axis` compile for those devices). in_specs: one PartitionSpec per positional argument
    (None: replicated; or a pytree prefix of specs), default all replicated. The program's memory is per
    device (an SPMD program: XLA's buffer assignment of one device).
    kernels=True also reports every kernel launch with its registers (XLA dumps the program into `dump_dir`, a
    temporary folder when None); dump_dir alone keeps XLA's dump (buffer assignment, HLO, PTX) there.
    memory_only: skip the expensive LLVM and ptxas optimisations (same buffer assignment; the kernels are not
    the production ones). The persistent compilation cache is bypassed: a cached program would dump nothing.
    """
    mesh = h100_mesh(topology, axis)
    placed = _placed_args(avals, in_specs, mesh)
    with jax.sharding.set_mesh(mesh), assumed_cudnn_version():
        lowered = jax.jit(fn, donate_argnums=donate_argnums).lower(*placed)
    with contextlib.ExitStack() as stack:
        dump = None
        if dump_dir is not None:
            dump = pathlib.Path(dump_dir)
            dump.mkdir(parents=True, exist_ok=True)
        elif kernels:
            dump = pathlib.Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="h100_dump_")))
        options = dict(MEMORY_ONLY_OPTIONS) if memory_only else {}
        if dump is not None:
            options["xla_dump_to"] = str(dump)
        cache = jax.config.jax_enable_compilation_cache
        jax.config.update("jax_enable_compilation_cache", False)
        try:
            compiled = lowered.compile(compiler_options=options)
        finally:
            jax.config.update("jax_enable_compilation_cache", cache)
        launches = ()
        if kernels:
            regs = _registers(dump)
            launches = tuple(KernelLaunch(name, grid, threads, smem, *regs.get(name, (None, None)))
                             for name, grid, threads, smem in _launches(dump))
    return H100Program(compiled=compiled, memory=_memory(compiled), kernels=launches, topology=topology)


def kernel_table(kernels, names=None) -> str:
    """A text table of kernel launches (grid, warps, shared memory, registers); names: only those kernels."""
    rows = [k for k in kernels if names is None or k.name in names]
    lines = [f"{'kernel':<34} {'grid':>18} {'warps':>5} {'smem B':>8} {'regs':>5} {'spill':>5}"]
    for k in rows:
        lines.append(f"{k.name[:34]:<34} {'x'.join(map(str, k.grid)):>18} {k.num_warps:>5} {k.shared_memory:>8} "
                     f"{k.registers if k.registers is not None else '-':>5} "
                     f"{k.spill_bytes if k.spill_bytes is not None else '-':>5}")
    return "\n".join(lines)
