"""Compiling once for every run of the same shapes: JAX's persistent compilation cache for the commands and
`run.reconstruct`, and a cache of the lowered programs in front of it, so that a second run of the same shapes
neither traces nor lowers the model and reads its executable from disk (VGGT-1B's forward pass is minutes of
XLA time at long sequences, and tracing it alone is seconds).

Where: $HTTM_JAX_COMPILE_CACHE if it names a folder, else `compile-cache/` in the project's cache folder
(httm_jax.weights.hub.cache_dir(): $HTTM_JAX_CACHE, else ~/.cache/httm_jax); the programs in its `programs/`.
Off: HTTM_JAX_COMPILE_CACHE=0 (or off / false / no), or `--no-compile-cache` on the command line (both
caches). A cache the user set up already (`jax_compilation_cache_dir`, JAX_COMPILATION_CACHE_DIR) is left as
it is; the programs still go to our folder.

The program cache (`compile_cached`): a program is `jax.export`ed once and stored under a key of everything
that decides its trace (the caller's key, e.g. the model config; the arguments' tree, shapes and dtypes; the
donated arguments; jax's and jaxlib's versions; the backend and device kind; jax's trace-time settings such
as the matmul precision; the package's version and the hash of its source). A hit deserialises it and
compiles `exported.call`, which the persistent cache then answers. The entry is the jax/jaxlib version's own
pickle of the `Exported` (nothing else ever reads it), behind a header with the key and the payload's
SHA-256; a damaged, foreign or unreadable entry warns once and is traced again and overwritten.

Two processes may share the folders: JAX names each executable by the hash of its program and writes it
whole; a program is written to a temporary file and renamed into place (os.replace), so a reader sees a
whole entry or none, and two writers of one key write the same program.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import pickle
import warnings
from collections.abc import Mapping
from typing import Any, Callable, Sequence

ENV = "HTTM_JAX_COMPILE_CACHE"
_OFF = {"0", "off", "false", "no", "none"}
PROGRAMS = "programs"
_MAGIC = b"HTTM_JAX_PROGRAM 1\n"
# custom-call targets the program may hold: Pallas (Triton, Mosaic GPU / TPU) and cuDNN kernels; export lists
# only targets with a stable serialisation, which a program read back by the same jax and jaxlib does not need
_CUSTOM_CALLS = ("__gpu$xla.gpu.triton", "triton_kernel_call", "triton_kernel_call_ffi", "mosaic_gpu",
                 "mosaic_gpu_v2", "tpu_custom_call", "__cudnn$fusion")

_state: dict[str, Any] = {"programs": None, "warned": set(), "source": None}


def cache_folder() -> pathlib.Path | None:
    """The folder this process would cache compiled programs in, or None when the cache is turned off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in _OFF:
        return None
    if value:
        return pathlib.Path(os.path.expanduser(value))
    from httm_jax.weights.hub import cache_dir

    return cache_dir() / "compile-cache"


def enable_compile_cache(enabled: bool = True) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache in `cache_folder()` (before the first compile; idempotent)
    and the program cache of `compile_cached` in its `programs/`, and return the folder of JAX's cache in use,
    or None when off (enabled=False, HTTM_JAX_COMPILE_CACHE=0) or when the folder cannot be created (then
    compiling simply is not cached). A cache dir the user set for JAX is kept (and returned)."""
    import jax

    folder = cache_folder() if enabled else None
    _state["programs"] = _make_folder(folder / PROGRAMS) if folder is not None else None
    current = jax.config.jax_compilation_cache_dir
    if current:
        return pathlib.Path(current)                         # the user's own cache (or ours, already set)
    if folder is None or _make_folder(folder) is None:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # every program of a run counts (the heads' steps compile in well under a second each)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def programs_folder() -> pathlib.Path | None:
    """Where `compile_cached` keeps programs in this process: set by `enable_compile_cache`; None (no program
    cache) before it, or when it turned the caches off."""
    return _state["programs"]


def compile_cached(fn: Callable, args: Sequence, *, key: Any, donate_argnums: tuple[int, ...] = (),
                   name: str = "program"):
    """`jax.jit(fn, donate_argnums=donate_argnums).lower(*args).compile()`, with the lowered program cached in
    `programs_folder()` (when on): a hit compiles the stored program without tracing fn. args: the example
    arguments (arrays or jax.ShapeDtypeStruct trees, on one device). key: what fn is, beyond its arguments'
    shapes (repr'd: e.g. the frozen model config and the flags fn closes over); name: the entry's file name
    prefix. A program on several devices, or one jax.export refuses, is compiled as it is (uncached). fn's trace
    must follow from key, the arguments and the package's source: a module constant patched at run time is
    not seen (tests that patch one compile without the program cache)."""
    import jax

    def traced():
        return jax.jit(fn, donate_argnums=donate_argnums).lower(*args).compile()

    folder = programs_folder()
    digest = program_key(key, args, donate_argnums) if folder is not None else None
    if digest is None:
        return traced()
    path = folder / f"{name}-{digest}.jaxprog"
    exported = _read_entry(path, digest)
    if exported is not None:
        try:
            return _compile_exported(exported, args, donate_argnums)
        except Exception as e:  # a stored program this jax cannot call: trace it again
            _warn_once(f"the cached program {path} does not load ({type(e).__name__}: {e}); tracing it again")
    exported = _export(fn, args)
    if exported is None:
        return traced()
    _write_entry(path, digest, exported)
    return _compile_exported(exported, args, donate_argnums)


def program_key(key: Any, args: Sequence, donate_argnums: tuple[int, ...] = ()) -> str | None:
    """SHA-256 (hex) of what decides the trace of fn(*args) (see the module docstring), or None when the
    program is not cached (arguments on several devices, or a trace-time setting without a stable spelling)."""
    import jax

    leaves, tree = jax.tree.flatten(tuple(args))
    specs = []
    for leaf in leaves:
        sharding = getattr(leaf, "sharding", None)
        if sharding is not None and len(getattr(sharding, "device_set", ())) > 1:
            return None
        specs.append((tuple(leaf.shape), str(leaf.dtype), bool(getattr(leaf, "weak_type", False))))
    context = _trace_context()
    if context is None:
        return None
    device = jax.devices()[0]
    parts = {
        "format": _MAGIC.decode().strip(), "key": repr(key), "tree": str(tree), "leaves": specs,
        "donate": list(donate_argnums), "jax": jax.__version__, "jaxlib": _jaxlib_version(),
        "backend": jax.default_backend(), "device": device.device_kind,
        "platform": str(getattr(device.client, "platform_version", "")), "context": context,
        "package": _source_hash(),
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=repr).encode()).hexdigest()


def _make_folder(folder: pathlib.Path) -> pathlib.Path | None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    return folder


def _warn_once(message: str) -> None:
    if message not in _state["warned"]:
        _state["warned"].add(message)
        warnings.warn(f"compile cache: {message}", RuntimeWarning, stacklevel=3)


def _jaxlib_version() -> str:
    try:
        import jaxlib

        return str(jaxlib.__version__)
    except (ImportError, AttributeError):
        return "unknown"


def _trace_context() -> list | None:
    """jax's settings that change a trace (the ones jit keys its own cache on), as plain values; None when
    one has no stable spelling (e.g. a mesh set around the call)."""
    import jax

    try:
        from jax._src import config as jax_config

        names, values = jax_config.trace_context_names(), jax_config.trace_context()
    except (ImportError, AttributeError, NotImplementedError):
        names = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
                 "jax_numpy_dtype_promotion", "jax_threefry_partitionable", "jax_use_shardy_partitioner",
                 "jax_softmax_custom_jvp", "jax_pallas_use_mosaic_gpu")
        values = tuple(getattr(jax.config, n, None) for n in names)
    if len(names) != len(values):
        return None
    out = []
    for n, v in zip(names, values):
        if n == "axis_env_state":
            v = getattr(v, "axis_sizes", v)
        plain = _plain(v)
        if plain is None and v is not None and v != ():
            return None
        out.append([n, plain])
    return out


def _plain(v):
    """v as a JSON-able value when it has a stable spelling, else None."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if hasattr(v, "value") and hasattr(type(v), "__members__"):   # an Enum
        return f"{type(v).__name__}.{v.name}"
    if isinstance(v, (tuple, list)):
        items = [_plain(x) for x in v]
        return None if any(x is None and y is not None for x, y in zip(items, v)) else items
    if isinstance(v, Mapping):
        items = {str(k): _plain(x) for k, x in v.items()}
        return None if any(items[str(k)] is None and x is not None for k, x in v.items()) else items
    return None


def _source_hash() -> str:
    """The package's version and the SHA-256 of its source files (computed once a process): a program traced
    by other code is another program."""
    if _state["source"] is None:
        import httm_jax

        root = pathlib.Path(httm_jax.__file__).resolve().parent
        h = hashlib.sha256(str(getattr(httm_jax, "__version__", "")).encode())
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
        _state["source"] = h.hexdigest()
    return _state["source"]


def _export(fn: Callable, args: Sequence):
    """jax.export of jit(fn) at args, or None (with one warning) when export refuses it."""
    import jax
    from jax import export

    custom = getattr(export.DisabledSafetyCheck, "custom_call", None)
    checks = [custom(t) for t in _CUSTOM_CALLS] if custom is not None else []
    try:
        return export.export(jax.jit(fn), disabled_checks=checks)(*args)
    except Exception as e:  # a program export cannot carry: compiled the usual way, uncached
        _warn_once(f"the program cannot be exported ({type(e).__name__}: {str(e)[:300]}); it is compiled "
                   "without the program cache")
        return None


def _compile_exported(exported, args: Sequence, donate_argnums: tuple[int, ...]):
    import jax

    return jax.jit(exported.call, donate_argnums=donate_argnums).lower(*args).compile()


def _read_entry(path: pathlib.Path, digest: str):
    """The Exported stored at path, or None: absent (no warning) or damaged / foreign (one warning)."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        _warn_once(f"cannot read the cached program {path} ({e}); tracing it again")
        return None
    try:
        if not blob.startswith(_MAGIC):
            raise ValueError("not a program entry")
        header_end = blob.index(b"\n", len(_MAGIC))
        header = json.loads(blob[len(_MAGIC):header_end])
        payload = blob[header_end + 1:]
        if header.get("key") != digest:
            raise ValueError("the entry is for another key")
        if hashlib.sha256(payload).hexdigest() != header.get("sha256"):
            raise ValueError("checksum mismatch")
        exported = pickle.loads(payload)
        from jax import export

        if not isinstance(exported, export.Exported):
            raise ValueError("not an exported program")
        return exported
    except Exception as e:  # damaged, truncated, or written by something else: trace again
        _warn_once(f"ignoring the damaged cached program {path} ({type(e).__name__}: {e}); tracing it again")
        return None


def _write_entry(path: pathlib.Path, digest: str, exported) -> None:
    """Store exported at path atomically (safety.atomic_file: a temporary beside it, renamed into place, removed
    on any failure or signal); a failure (disk full, read-only folder, an Exported that does not pickle) only
    costs the next run a trace."""
    from httm_jax.safety import atomic_file

    if any(f.name == "_get_vjp" for f in dataclasses.fields(exported)):
        exported = dataclasses.replace(exported, _get_vjp=None)   # a closure; the forward pass needs no VJP
    try:
        payload = pickle.dumps(exported, protocol=pickle.HIGHEST_PROTOCOL)
        header = json.dumps({"key": digest, "sha256": hashlib.sha256(payload).hexdigest()}).encode()
        with atomic_file(path) as tmp:
            tmp.write_bytes(_MAGIC + header + b"\n" + payload)
    except Exception as e:  # not cached this time
        _warn_once(f"cannot store the program in {path.parent} ({type(e).__name__}: {e})")
