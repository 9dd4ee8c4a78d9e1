"""Torch VGGT checkpoint -> httm_jax checkpoint folder (orbax params + config), streaming, atomic.

    from httm_jax.weights.convert import convert_checkpoint, check_checkpoint
    report = check_checkpoint("model.safetensors")                  # header only
    summary = convert_checkpoint("model.safetensors", "vggt_1b", dtype="bfloat16")

Peak memory is about the output's size: tensors are read one at a time, each laid out and cast into its
place in the output tree right away, and the tree is written without further copies.
"""

from __future__ import annotations

import dataclasses

import math
import os
import pathlib
import time
from typing import Any, Callable, Mapping

import numpy as np

import httm_jax.weights.checkpoint as ckpt
import httm_jax.weights.keys as weights
from httm_jax.weights.config import read_config
from httm_jax.weights.sources import Source, SourceError, open_source

# The version of what a conversion writes (key mapping, layout, manifest): part of the key of every cached
# conversion (httm_jax.weights.hub), so a change here converts hub checkpoints again. Bump it when the output of
# convert_checkpoint for the same input changes.
CONVERTER_VERSION = 1


@dataclasses.dataclass
class CheckReport:
    """Coverage of a source checkpoint against a model config (from the header alone)."""

    source: str
    format: str
    tensors: int
    parameters: int
    nbytes: int
    dtypes: dict[str, int]
    expected_leaves: int
    expected_parameters: int
    error: weights.CheckpointMismatchError | None
    problems: list[str]

    @property
    def ok(self) -> bool:
        return self.error is None


abstract_target = ckpt.abstract_target


def expected_counts(target: Mapping[str, Any]) -> tuple[int, int]:
    """(leaves, parameters) of a target params tree (a stacked leaf holds several torch tensors)."""
    import jax

    leaves = jax.tree_util.tree_leaves(target)
    return len(leaves), sum(math.prod(leaf.shape) for leaf in leaves)


def check_checkpoint(src: str | os.PathLike | Source, config: Any = None) -> CheckReport:
    """Read only the header of `src` and map every key onto VGGT(config)'s params (default VGGT-1B)."""
    source = src if isinstance(src, Source) else open_source(src)
    config = read_config(config, where="config=")
    target = abstract_target(config)
    error = None
    try:
        weights.key_mapping(target, source.shapes())
    except weights.CheckpointMismatchError as e:
        error = e
    n_leaves, n_params = expected_counts(target)
    return CheckReport(str(source.path), source.format, len(source.tensors), source.num_parameters, source.nbytes,
                       source.dtype_counts(), n_leaves, n_params, error, source.problems())


@dataclasses.dataclass
class Summary:
    source: str
    destination: str
    tensors: int
    parameters: int
    bytes_read: int
    bytes_written: int
    dtype: str
    seconds: float
    peak_rss_bytes: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _peak_rss() -> int:
    try:
        import resource

        return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024
    except (ImportError, OSError):  # pragma: no cover - non-POSIX
        return 0


def convert_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, *, config: Any = None,
                       dtype: str = "float32", force: bool = False,
                       on_start: Callable[[int, int], None] | None = None,
                       on_tensor: Callable[[str, np.ndarray], None] | None = None,
                       on_save: Callable[[], None] | None = None,
                       extra: Mapping[str, Any] | None = None) -> Summary:
    """Convert a torch checkpoint file into a checkpoint folder at dst (see httm_jax.weights.checkpoint).

    config: VGGTConfig (default VGGT-1B); dtype: "float32" | "bfloat16" for the stored params.
    Callbacks: on_start(n_tensors, n_bytes), on_tensor(key, array) after each tensor, on_save() before the
    orbax write. extra: more manifest entries (httm_jax.weights.hub records a cached conversion's key there).
    Raises SourceError (unreadable / truncated / corrupt source), CheckpointMismatchError (keys or shapes
    that do not fit the config, all listed), httm_jax.safety.UnsafeOutputError (a dst we may not
    replace: not a checkpoint of ours, ours without force, holding src, the working folder). On any
    error nothing is left at dst (an existing dst is only replaced once the new checkpoint is complete).
    """
    t0 = time.perf_counter()
    config = read_config(config, where="config=")
    out_dtype = ckpt.resolve_dtype(dtype)
    if out_dtype is None or out_dtype.name not in ("float32", "bfloat16"):
        raise ValueError(f"dtype {dtype!r}: choose float32 or bfloat16")
    dst = pathlib.Path(dst)
    ckpt.check_destination(dst, force=force, inputs=[src])      # before any work: only our checkpoints go
    source = open_source(src)
    source.require_complete()
    require_float_tensors(source)
    mapping = weights.key_mapping(abstract_target(config), source.shapes())
    if on_start is not None:
        on_start(len(source.tensors), source.nbytes)
    with ckpt.atomic_folder(dst, force=force, inputs=[src]) as tmp:
        # convert_tensors copies each tensor into its output leaf at once, so one read buffer serves all
        non_finite: list[tuple[str, int]] = []
        tree = weights.convert_tensors(_finite_checked(source.iter_tensors(reuse_buffer=True), non_finite),
                                       mapping, dtype=out_dtype, on_tensor=on_tensor)
        if non_finite:
            names = ", ".join(f"{k} ({n:,} values)" for k, n in non_finite[:5])
            more = f" and {len(non_finite) - 5} more" if len(non_finite) > 5 else ""
            raise SourceError(f"{src}: {len(non_finite)} tensors hold NaN or Inf values: {names}{more}; the "
                              "checkpoint is damaged (or was saved after training diverged): nothing was written")
        variables = {"params": tree}
        n_params = sum(math.prod(np.shape(v)) for v in _leaves(tree))
        n_bytes = sum(v.nbytes for v in _leaves(tree))
        if on_save is not None:
            on_save()
        meta = {"source": {"file": os.path.basename(str(src)), "format": source.format,
                           "tensors": len(source.tensors), "bytes": source.nbytes},
                "converter": "httm-vggt-convert", "converter_version": CONVERTER_VERSION, **dict(extra or {})}
        ckpt.write_checkpoint_folder(tmp, variables, config, extra=meta)
        del variables, tree
    return Summary(str(src), str(dst), len(source.tensors), n_params, source.nbytes, n_bytes, out_dtype.name,
                   time.perf_counter() - t0, _peak_rss())


def require_float_tensors(source: Source) -> None:
    """Refuse integer / bool tensors (VGGT weights are floating point; a silent cast would hide a wrong file)."""
    from httm_jax.weights.report import is_float_dtype

    bad = sorted((k, m.dtype) for k, m in source.tensors.items() if not is_float_dtype(m.dtype))
    if bad:
        names = ", ".join(f"{k} ({d})" for k, d in bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise SourceError(f"{source.path}: {len(bad)} tensors are not floating point: {names}; VGGT weights are "
                          "float32 / bfloat16 / float16 (is this the right file?)")


def _finite_checked(tensors, bad: list):
    """Pass (key, array) pairs through, noting (key, count) of every tensor with NaN / Inf values."""
    for key, arr in tensors:
        finite = np.count_nonzero(np.isfinite(arr))
        if finite != arr.size:
            bad.append((key, int(arr.size - finite)))
        yield key, arr


def _leaves(tree: Mapping[str, Any]):
    for v in tree.values():
        if isinstance(v, Mapping):
            yield from _leaves(v)
        else:
            yield v


__all__ = ["CONVERTER_VERSION", "CheckReport", "Summary", "SourceError", "check_checkpoint", "convert_checkpoint"]
