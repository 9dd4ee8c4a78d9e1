"""Saving and loading converted VGGT checkpoints (orbax), with the model config stored beside the params.

A checkpoint is a folder:

    DST/
      config.json           VGGTConfig.to_dict()
      httm_checkpoint.json  format tag, every leaf's path / shape / dtype, parameter count, provenance
      params/               an orbax PyTree checkpoint of {"params": ...} (one zarr array per leaf)

    model, params = httm_jax.load_pretrained("vggt_1b")     # params on CPU, in the stored dtype
    out = jax.jit(model.apply)(params, images)

`save_pretrained` writes such a folder atomically (a temporary folder next to DST, renamed at the end);
`load_pretrained` rebuilds the target tree from the saved config (`abstract_params`), checks it against the
stored leaf list and restores every leaf onto the requested sharding and dtype.

Integrity: the manifest records a CRC-32 of every leaf's stored bytes ("checksums"), computed while
converting (streaming over each leaf: no extra memory) and verified by `load_pretrained` (verify=True, the
default; it costs one pass over the bytes). A zero-filled or corrupted chunk is then a CheckpointError naming the leaf.

Memory: saving writes numpy leaves in place (no deepcopy), without OCDBT and without compression (both
buffer data in memory), so a save needs little more than the params themselves (see `_save_handler`).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import math
import os
import pathlib
from typing import Any, Callable, Mapping

import numpy as np
from flax.traverse_util import flatten_dict as flatten_tree, unflatten_dict as unflatten_tree

from httm_jax import safety
from httm_jax.utils.errors import first_line as _first_line
from httm_jax.weights.config import CONFIG_FILE, config_from_dict
from httm_jax.weights.errors import CheckpointError, ConfigError, CorruptCheckpointError
from httm_jax.weights.manifest import (FORMAT, MANIFEST_FILE, dump_manifest, json_checksum, leaf_checksum,
                                       manifest_checksum, read_manifest)
PARAMS_DIR = "params"


def _as_variables(tree: Mapping[str, Any]) -> dict:
    """Accept {"params": tree} or the bare params tree; return {"params": tree}."""
    if set(tree) == {"params"}:
        return dict(tree)
    return {"params": tree}


def _dtype_name(dt: Any) -> str:
    return np.dtype(dt).name


def resolve_dtype(dtype: Any) -> np.dtype | None:
    """None | "float32" | "bfloat16" | "float16" | a numpy/jax dtype -> numpy dtype (None stays None)."""
    if dtype is None:
        return None
    import ml_dtypes

    names = {"float32": np.float32, "fp32": np.float32, "bfloat16": ml_dtypes.bfloat16, "bf16": ml_dtypes.bfloat16,
             "float16": np.float16, "fp16": np.float16}
    if isinstance(dtype, str):
        if dtype not in names:
            raise ValueError(f"dtype {dtype!r} is not supported: choose float32, bfloat16 or float16")
        return np.dtype(names[dtype])
    dt = np.dtype(dtype)
    if dt not in {np.dtype(v) for v in names.values()}:
        raise ValueError(f"dtype {dt} is not supported: choose float32, bfloat16 or float16")
    return dt


# ------------------------------------------------------------------------------------------------ orbax
@contextlib.contextmanager
def _quiet_absl():
    """Silence orbax's absl chatter (INFO .. ERROR) for the duration of a save or restore: failures are
    raised to the caller, which reports them in one line."""
    try:
        from absl import logging as absl_logging
    except ImportError:  # pragma: no cover
        yield
        return
    old = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.FATAL)        # orbax logs each failed write future with its traceback
    py_old = logging.getLogger("absl").level                # at ERROR; the caller reports the fault in one line
    logging.getLogger("absl").setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        absl_logging.set_verbosity(old)
        logging.getLogger("absl").setLevel(py_old)


def _save_handler():
    """A PyTreeCheckpointHandler that writes each numpy leaf as its own uncompressed zarr array, in place.

    deepcopy_host_arrays=False: orbax would otherwise copy every leaf before writing (2x memory);
    use_ocdbt=False: OCDBT buffers the whole checkpoint in memory until it commits;
    use_compression=False: compressing large leaves concurrently holds big buffers for little less disk on fp32
    weights, and is slower.
    Options an orbax version lacks are dropped one by one (same format, more memory).
    """
    import orbax.checkpoint as ocp

    registry = None
    try:
        from orbax.checkpoint import type_handlers as th

        import jax

        registry = th.create_type_handler_registry((np.ndarray, th.NumpyHandler(deepcopy_host_arrays=False)),
                                                   (jax.Array, th.ArrayHandler()))  # e.g. params from model.init
    except (TypeError, AttributeError, ImportError):
        pass
    options = {"type_handler_registry": registry, "use_ocdbt": False, "use_compression": False}
    if registry is None:
        del options["type_handler_registry"]
    for drop in ((), ("use_compression",), ("use_compression", "type_handler_registry")):
        try:
            return ocp.PyTreeCheckpointHandler(**{k: v for k, v in options.items() if k not in drop})
        except TypeError:
            continue
    return ocp.PyTreeCheckpointHandler()


def _orbax_save(directory: pathlib.Path, variables: Mapping[str, Any]) -> None:
    """orbax save; a failed write (disk full, read-only, ...) becomes one OutputWriteError naming the path."""
    import orbax.checkpoint as ocp

    with _quiet_absl(), safety.quiet_async_logs():
        ckptr = ocp.Checkpointer(_save_handler())
        try:
            ckptr.save(directory, args=ocp.args.PyTreeSave(variables))
        except Exception as e:      # tensorstore / asyncio wrap the OSError in their own types and messages
            if safety.write_errno(e) is not None or isinstance(e, OSError):
                raise safety.write_error(e, directory.parent) from None
            raise
        finally:
            if hasattr(ckptr, "close"):
                with contextlib.suppress(Exception):
                    ckptr.close()


_RESTORE_GROUP_BYTES = 256 * 2**20


def _orbax_restore(directory: pathlib.Path, target: Mapping[tuple[str, ...], Any],
                   restore_args: Mapping[tuple[str, ...], Any],
                   on_group: Callable[[dict], dict] | None = None) -> dict[tuple[str, ...], Any]:
    """Restore the leaves of a flat target, a group of ~_RESTORE_GROUP_BYTES at a time.

    One restore of the whole tree reads every leaf into host buffers before they become jax.Arrays
    (measured peak ~1.5x the params on CPU); partial restores bound that overhead to about one group.
    on_group(flat leaves of one group) -> the leaves to keep (checksum verification, casts).
    """
    import inspect

    import orbax.checkpoint as ocp

    partial = ({"partial_restore": True} if "partial_restore" in inspect.signature(ocp.args.PyTreeRestore).parameters
               else {"transforms": {}})  # orbax < 0.11: an empty transforms dict restores a subset
    groups: list[list[tuple[str, ...]]] = [[]]
    size = 0
    for p, leaf in target.items():
        n = math.prod(leaf.shape) * np.dtype(leaf.dtype).itemsize
        if groups[-1] and size + n > _RESTORE_GROUP_BYTES:
            groups.append([])
            size = 0
        groups[-1].append(p)
        size += n
    out: dict[tuple[str, ...], Any] = {}
    with _quiet_absl(), safety.quiet_async_logs():
        ckptr = ocp.Checkpointer(ocp.PyTreeCheckpointHandler())
        try:
            for group in groups:
                item = unflatten_tree({p: target[p] for p in group})
                args = unflatten_tree({p: restore_args[p] for p in group})
                got = ckptr.restore(directory, args=ocp.args.PyTreeRestore(item=item, restore_args=args, **partial))
                flat = flatten_tree(got)
                del got
                out.update(on_group(flat) if on_group is not None else flat)
                del flat
        finally:
            if hasattr(ckptr, "close"):
                with contextlib.suppress(Exception):
                    ckptr.close()
    return out


# ------------------------------------------------------------------------------------------------ save
def manifest_of(variables: Mapping[str, Any]) -> dict[str, list]:
    """{"params/a/b/kernel": [shape, dtype name]} for every leaf (leaves with .shape and .dtype)."""
    return {"/".join(p): [list(map(int, v.shape)), _dtype_name(v.dtype)]
            for p, v in sorted(flatten_tree(_as_variables(variables)).items())}


def temp_path_for(dst: pathlib.Path) -> pathlib.Path:
    """A fresh hidden sibling of dst, on the same filesystem so the final rename is atomic."""
    return safety.temp_sibling(dst)


def write_checkpoint_folder(folder: str | os.PathLike, variables: Mapping[str, Any], config: Any,
                            *, extra: Mapping[str, Any] | None = None) -> None:
    """Write params, config and manifest into an empty or absent folder (not atomic: see save_pretrained)."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    variables = _as_variables(variables)
    variables = {"params": unflatten_tree({p: np.asarray(v) if not _is_jax_array(v) else v
                                       for p, v in flatten_tree(variables["params"]).items()})}
    leaves = manifest_of(variables)
    not_float = sorted(k for k, (_, d) in leaves.items() if not _is_float_name(d))
    if not_float:
        raise ValueError(f"{len(not_float)} params are not floating point, e.g. {not_float[:3]} "
                         f"({leaves[not_float[0]][1]}): VGGT weights are float32 / bfloat16 / float16")
    checksums = {"/".join(p): leaf_checksum(v) for p, v in sorted(flatten_tree(variables).items())}
    n_params = sum(math.prod(s) for s, _ in leaves.values())
    dtypes = sorted({d for _, d in leaves.values()})
    _orbax_save((folder / PARAMS_DIR).absolute(), variables)
    config_text = safety.dumps_strict(config.to_dict(), indent=1) + "\n"
    safety.write_output_file(folder / CONFIG_FILE, config_text, check=False)
    manifest = {"format": FORMAT, "parameters": n_params, "dtype": dtypes[0] if len(dtypes) == 1 else dtypes,
                **dict(extra or {}), "config_checksum": json_checksum(json.loads(config_text)), "leaves": leaves,
                "checksums": checksums}
    manifest["manifest_checksum"] = manifest_checksum(manifest)
    safety.write_output_file(folder / MANIFEST_FILE, dump_manifest(manifest), check=False)


def _is_jax_array(v: Any) -> bool:
    return type(v).__module__.startswith("jax")


def save_pretrained(path: str | os.PathLike, variables: Mapping[str, Any], config: Any, *, force: bool = False,
                    extra: Mapping[str, Any] | None = None) -> pathlib.Path:
    """Write `variables` ({"params": ...} of VGGT(config)) and `config` as a checkpoint folder at `path`.

    Atomic: everything goes to a temporary sibling folder, renamed to `path` at the end; on any error the
    temporary folder is removed and `path` is untouched. An existing `path` is refused unless force=True
    (then it is replaced only once the new checkpoint is complete).
    """
    dst = pathlib.Path(path)
    with atomic_folder(dst, force=force) as tmp:
        write_checkpoint_folder(tmp, variables, config, extra=extra)
    return dst


def check_destination(dst: str | os.PathLike, *, force: bool = False, inputs=(), flag: str = "--force"
                      ) -> pathlib.Path:
    """Refuse, before any work, a checkpoint destination we must not write (httm_jax.safety rules: only a
    checkpoint of ours is replaced, and only with force; never the working folder or one holding a source).
    Raises safety.UnsafeOutputError (a ValueError) or FileNotFoundError (the parent folder is missing)."""
    dst = pathlib.Path(dst)
    if not _parent(dst).is_dir():
        raise FileNotFoundError(f"the folder {_parent(dst)} that should hold {dst.name} does not exist")
    return safety.check_output_target(dst, kind="checkpoint", force=force, inputs=inputs, flag=flag)


def _parent(p: pathlib.Path) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(p)).parent


@contextlib.contextmanager
def atomic_folder(dst: pathlib.Path, *, force: bool = False, inputs=()):
    """Yield a temporary folder next to dst; on success it replaces dst, on error or signal it is removed
    (httm_jax.safety.atomic_dir; the destination is checked first with check_destination)."""
    check_destination(dst, force=force, inputs=inputs)
    with safety.atomic_dir(dst, kind="checkpoint", force=force, inputs=inputs) as tmp:
        yield tmp


# ------------------------------------------------------------------------------------------------ load
def stored_config(path: str | os.PathLike):
    """The VGGTConfig stored in a checkpoint folder, checked against the checksum its manifest recorded at
    conversion (an edited config would load without a word and change the outputs)."""
    folder = pathlib.Path(path)
    _require_folder(folder)
    f = folder / CONFIG_FILE
    if not f.is_file():
        raise CheckpointError(f"{folder}: no {CONFIG_FILE}: not a checkpoint written by httm-vggt-convert "
                              "(convert the torch checkpoint with `httm-vggt-convert SRC DST`)")
    try:
        stored = json.loads(f.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{f}: not a valid VGGT config: {e}") from None
    if json_checksum(stored) != read_manifest(folder)["config_checksum"]:
        raise CheckpointError(f"{f} does not match the checksum recorded at conversion: it was edited or damaged; "
                              "restore it, pass a config change as load_pretrained(..., overrides={...}), or "
                              "re-convert the checkpoint with httm-vggt-convert")
    try:
        return config_from_dict(stored, f)
    except ConfigError as e:
        raise CheckpointError(str(e)) from None


def _require_folder(folder: pathlib.Path) -> None:
    if not folder.exists():
        raise FileNotFoundError(f"no checkpoint at {folder}: convert one with `httm-vggt-convert SRC {folder}`")
    if not folder.is_dir():
        hint = ""
        if folder.suffix in (".safetensors", ".pt", ".pth", ".bin"):
            hint = f": this is a torch checkpoint; convert it first with `httm-vggt-convert {folder} DST`"
        raise CheckpointError(f"{folder} is a file, not a checkpoint folder{hint}")


@functools.lru_cache(maxsize=4)
def abstract_target(config: Any) -> dict:
    """abstract_params(config), cached: configs are frozen (hashable) and the tree is never mutated."""
    from httm_jax.models.vggt import abstract_params

    return abstract_params(config)


def check_leaves(folder: Any, stored: Mapping[str, list], abstract: Mapping[str, Any], *,
                 allow_unused: bool = False) -> None:
    """Raise CheckpointError listing every leaf missing from, unexpected in, or mis-shaped in the stored tree.

    allow_unused: stored leaves the model does not use are fine (a config override disabled some heads).
    """
    want = {"/".join(p): tuple(v.shape) for p, v in flatten_tree(abstract).items()}
    have = {k: tuple(v[0]) for k, v in stored.items()}
    missing = sorted(set(want) - set(have))
    unexpected = [] if allow_unused else sorted(set(have) - set(want))
    misshaped = sorted(f"{k}: stored {list(have[k])} vs model {list(want[k])}"
                       for k in set(want) & set(have) if want[k] != have[k])
    if missing or unexpected or misshaped:
        lines = [f"{folder}: the stored params do not fit the {'overridden' if allow_unused else 'stored'} config:"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
            if items:
                lines.append(f"  {len(items)} {title}:")
                lines.extend(f"    {k}" for k in items)
        lines.append("  fix: re-convert the checkpoint with this version of httm_jax (httm-vggt-convert --force)")
        raise CheckpointError("\n".join(lines))


def default_device():
    """The device a jitted program runs on by default: the `jax.default_device` in force (a Device, or a
    platform name such as "cpu"), else this process's first device (a GPU on a GPU machine)."""
    import jax

    device = jax.config.jax_default_device
    if device is None:
        return jax.local_devices()[0]
    if isinstance(device, str):
        return jax.local_devices(backend=device)[0]
    return device


def _shardings_for(abstract: Mapping[str, Any], sharding: Any) -> dict[tuple[str, ...], Any]:
    import jax

    flat = flatten_tree(abstract)
    if sharding is None:
        s = jax.sharding.SingleDeviceSharding(default_device())
        return {p: s for p in flat}
    if isinstance(sharding, jax.sharding.Sharding):
        return {p: sharding for p in flat}
    if callable(sharding) and not isinstance(sharding, Mapping):
        return {p: sharding("/".join(p), v) for p, v in flat.items()}
    if isinstance(sharding, Mapping):
        given = flatten_tree(_as_variables(sharding))
        missing = sorted("/".join(p) for p in flat if p not in given)
        if missing:
            raise ValueError(f"the sharding tree lacks {len(missing)} leaves of the params tree, e.g. "
                             f"{missing[:5]}; pass one Sharding for all leaves, or a tree matching the params")
        return {p: given[p] for p in flat}
    raise ValueError(f"sharding must be None, a jax.sharding.Sharding, a tree of them matching the params, or a "
                     f"callable (path, ShapeDtypeStruct) -> Sharding; got {type(sharding).__name__}")


def apply_overrides(folder: Any, config: Any, overrides: Mapping[str, Any]) -> Any:
    """dataclasses.replace(config, **overrides), or a ValueError naming the override(s) that conflict with
    the stored config (and why), not a derived field the user never wrote."""
    import dataclasses

    try:
        return dataclasses.replace(config, **overrides)
    except (ValueError, TypeError) as e:
        culprits = []
        for k, v in overrides.items():
            try:
                dataclasses.replace(config, **{k: v})
            except (ValueError, TypeError):
                culprits.append(f"{k}={v!r}")
        named = ", ".join(culprits) if culprits else ", ".join(f"{k}={v!r}" for k, v in overrides.items())
        raise ValueError(f"override {named} conflicts with the config stored in {folder} ({_first_line(e)}); "
                         "fields that change the architecture (depth, embed_dim, ...) cannot be overridden: "
                         "leave them out or convert a matching checkpoint") from None


def load_folder(path: str | os.PathLike, *, dtype: Any = None, sharding: Any = None,
                    overrides: Mapping[str, Any] | None = None, verify: bool = True) -> tuple[Any, dict]:
    """Load a converted checkpoint folder -> (VGGT(config), {"params": ...}) ready for `jax.jit(model.apply)`.

    dtype: None keeps the stored dtype; "float32" / "bfloat16" / a dtype casts every floating leaf while
      restoring (the model's compute dtype stays the config's: see VGGTConfig.dtype).
    sharding: None puts every leaf on the default device (`default_device()`: the `jax.default_device` in
      force, else the first device: the GPU on a GPU machine, where `jax.jit(model.apply)` runs); a
      jax.sharding.Sharding is used for every leaf; or a tree of Shardings matching the params, or a callable (leaf path "params/a/b", ShapeDtypeStruct)
      -> Sharding.
    overrides: VGGTConfig fields to change, e.g. {"merge": HTTMConfig(...)} for merged global attention,
      {"dtype": "bfloat16"} for bf16 compute, {"enable_track": False} to skip a head (its params are then
      not read). Fields that change param shapes (embed_dim, depth, ...) fail the leaf check.
    verify: check every restored leaf against the CRC-32 recorded at conversion (one pass over the bytes,
      one pass over the bytes).
    Raises FileNotFoundError (no folder), CheckpointError (not a checkpoint, corrupt data, stored tree that
    does not fit its config).
    """
    import jax
    import jax.numpy as jnp
    import orbax.checkpoint as ocp

    from httm_jax.models.vggt import VGGT

    folder = pathlib.Path(path)
    config = stored_config(folder)
    if overrides:
        import dataclasses

        known = {f.name for f in dataclasses.fields(config)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise ValueError(f"overrides {bad} are not VGGTConfig fields; known: {sorted(known)}")
        config = apply_overrides(folder, config, overrides)
    manifest = read_manifest(folder)
    params_dir = (folder / PARAMS_DIR).absolute()
    if not params_dir.is_dir():
        raise CorruptCheckpointError(f"{folder}: no {PARAMS_DIR}/ folder: an incomplete checkpoint; re-convert it")
    abstract = _as_variables(abstract_target(config))
    stored = manifest["leaves"]
    check_leaves(folder, stored, abstract, allow_unused=bool(overrides))
    want_dtype = resolve_dtype(dtype)
    shardings = _shardings_for(abstract, sharding)
    flat = flatten_tree(abstract)
    sums = manifest.get("checksums") if verify else None
    sums = sums if isinstance(sums, dict) else None
    target, restore_args, casts = {}, {}, {}
    for p, leaf in flat.items():
        key = "/".join(p)
        stored_dt = np.dtype(_stored_dtype(stored[key][1]))
        if not jnp.issubdtype(stored_dt, jnp.floating):
            raise CheckpointError(f"{folder}: leaf {key} is stored as {stored_dt}, not floating point: "
                                  "not a VGGT checkpoint of ours; re-convert it with httm-vggt-convert")
        dt = want_dtype if want_dtype is not None else stored_dt
        rdt = stored_dt if sums is not None else dt           # verify the stored bytes, then cast
        tp, shape, sharding_p = p, tuple(leaf.shape), shardings[p]
        target[tp] = jax.ShapeDtypeStruct(shape, dt, sharding=sharding_p)
        if rdt != dt:
            casts[tp] = dt
        restore_args[tp] = ocp.ArrayRestoreArgs(sharding=sharding_p, global_shape=shape, dtype=rdt)

    def check_group(group: dict) -> dict:
        if sums is None:
            return group
        bad = []
        for p, v in group.items():
            key = "/".join(p)
            if key in sums and getattr(v, "is_fully_addressable", True) and leaf_checksum(v) != sums[key]:
                bad.append(key)
        if bad:
            raise CorruptCheckpointError(f"{folder}: {len(bad)} leaves do not match the checksums recorded at "
                                         f"conversion, e.g. {bad[:3]}: the checkpoint data is corrupt (a "
                                         "damaged or zero-filled chunk); re-convert it with httm-vggt-convert")
        return {p: (v.astype(casts[p]) if p in casts else v) for p, v in group.items()}

    try:
        got = _orbax_restore(params_dir, target, restore_args, on_group=check_group)
    except CheckpointError:
        raise
    except Exception as e:  # orbax / tensorstore raise many types; name the folder and keep the cause
        raise CorruptCheckpointError(f"{folder}: cannot restore the params ({type(e).__name__}: "
                                     f"{_first_line(e)}); the checkpoint is corrupt or incomplete: re-convert it "
                                     "with httm-vggt-convert") from e
    for p, t in target.items():
        v = got.get(p)
        if v is None or tuple(v.shape) != t.shape or v.dtype != t.dtype:
            raise CheckpointError(f"{folder}: restored leaf {'/'.join(p)} is "
                                  f"{None if v is None else (v.dtype, tuple(v.shape))}, expected {t.dtype}{t.shape}")
    return VGGT(config), {"params": unflatten_tree(got)["params"]}


def _is_float_name(name: str) -> bool:
    """A dtype name of floating point data (numpy's float kinds and ml_dtypes' bfloat16 / float8_*)."""
    return name.startswith(("float", "bfloat")) or np.dtype(_stored_dtype(name)).kind == "f"


def _stored_dtype(name: str) -> Any:
    if name == "bfloat16":
        import ml_dtypes

        return ml_dtypes.bfloat16
    return name

