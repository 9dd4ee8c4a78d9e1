"""Torch checkpoints as streams of numpy tensors: safetensors (numpy only) or .pt (lazy torch import).

    src = open_source("model.safetensors")
    src.shapes()                   # {torch key: shape}, from the header alone
    for key, arr in src.iter_tensors():   # one tensor at a time
        ...

Every unreadable, truncated or corrupt file raises SourceError naming the file.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pathlib
from typing import Any, Iterator, Mapping

import numpy as np

import httm_jax.weights.safetensors_io as st
from httm_jax.utils.errors import first_line as _first_line

TORCH_EXTRA_HINT = 'pip install "httm-jax[torch]"'
_PT_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")


class SourceError(ValueError):
    """A source checkpoint that cannot be read; the message names the file."""


@dataclasses.dataclass(frozen=True)
class TensorMeta:
    shape: tuple[int, ...]
    dtype: str  # safetensors code ("F32", "BF16", ...) or torch dtype name


class Source:
    """Common interface: path, format, tensors (key -> TensorMeta), iter_tensors(), require_complete()."""

    path: pathlib.Path
    format: str
    tensors: dict[str, TensorMeta]

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: m.shape for k, m in self.tensors.items()}

    @property
    def num_parameters(self) -> int:
        return sum(math.prod(m.shape) for m in self.tensors.values())

    @property
    def nbytes(self) -> int:
        raise NotImplementedError

    def dtype_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for m in self.tensors.values():
            out[m.dtype] = out.get(m.dtype, 0) + 1
        return out

    def problems(self) -> list[str]:
        """Data-section problems found without reading the data (e.g. truncation); empty if none."""
        return []

    def require_complete(self) -> None:
        pass

    def iter_tensors(self, *, reuse_buffer: bool = False) -> Iterator[tuple[str, np.ndarray]]:
        """(key, array) one at a time; reuse_buffer=True: each array is valid only until the next."""
        raise NotImplementedError


class SafetensorsSource(Source):
    format = "safetensors"

    def __init__(self, path: pathlib.Path):
        self.path = path
        try:
            self.header = st.read_header(path)
        except st.SafetensorsError as e:
            raise SourceError(str(e)) from None
        self.tensors = {k: TensorMeta(t.shape, t.dtype) for k, t in self.header.tensors.items()}

    @property
    def nbytes(self) -> int:
        return self.header.data_bytes

    def problems(self) -> list[str]:
        if self.header.truncated_by:
            return [f"the data section is {self.header.truncated_by:,} bytes shorter than the header declares "
                    f"(truncated file): converting it will fail"]
        return []

    def require_complete(self) -> None:
        try:
            self.header.require_complete()
        except st.SafetensorsError as e:
            raise SourceError(str(e)) from None

    def iter_tensors(self, *, reuse_buffer: bool = False) -> Iterator[tuple[str, np.ndarray]]:
        try:
            yield from st.iter_tensors(self.header, reuse_buffer=reuse_buffer)
        except st.SafetensorsError as e:
            raise SourceError(str(e)) from None


def _import_torch():
    try:
        import torch
    except ImportError:
        raise SourceError(f"reading .pt checkpoints needs PyTorch, which is not installed: {TORCH_EXTRA_HINT} "
                          "(or convert the .safetensors file, which needs no torch)") from None
    return torch


class TorchSource(Source):
    """A torch.save'd state dict (optionally under "model" / "state_dict"), memory-mapped, weights only."""

    format = "torch"

    def __init__(self, path: pathlib.Path):
        self.path = path
        torch = _import_torch()
        self._mmapped = True
        try:
            try:
                obj = torch.load(str(path), map_location="cpu", mmap=True, weights_only=True)
            except RuntimeError as e:  # legacy (non-zip) serialisation cannot be memory-mapped
                if "mmap" not in str(e):
                    raise
                self._mmapped = False
                obj = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises RuntimeError / pickle / zip errors for bad files
            raise SourceError(f"{path}: cannot read as a torch checkpoint ({type(e).__name__}: "
                              f"{_first_line(e)}); the file is truncated or corrupt, or not a state dict") from None
        sd = _unwrap_state_dict(obj)
        if sd is None:
            raise SourceError(f"{path}: not a state dict (a mapping of names to tensors); found "
                              f"{type(obj).__name__}" + (f" with keys {sorted(obj)[:8]}" if isinstance(obj, Mapping)
                                                         else ""))
        self._sd = sd
        self.tensors = {k: TensorMeta(tuple(v.shape), str(v.dtype).replace("torch.", "")) for k, v in sd.items()}

    @property
    def nbytes(self) -> int:
        return sum(v.numel() * v.element_size() for v in self._sd.values())

    def iter_tensors(self, *, reuse_buffer: bool = False) -> Iterator[tuple[str, np.ndarray]]:
        """Views of the memory-mapped tensors (the converter copies each into the output)."""
        torch = _import_torch()
        for k, v in self._sd.items():
            try:
                t = v.detach()
                if t.dtype == torch.bfloat16:
                    import ml_dtypes

                    arr = t.contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
                else:
                    arr = t.contiguous().numpy()
            except (RuntimeError, TypeError) as e:
                raise SourceError(f"{self.path}: tensor {k!r} ({v.dtype}) cannot be read as numpy: "
                                  f"{_first_line(e)}") from None
            yield k, arr
            del arr
            if self._mmapped:
                _drop_pages(t)


def _drop_pages(t) -> None:
    """Tell the kernel we are done with a memory-mapped tensor's pages (MADV_DONTNEED; Linux only).

    The file's pages otherwise stay resident and counted in the process's RSS until the whole mapping goes,
    so converting a .pt would peak at the checkpoint's size on top of the output's. Reading such a page
    again just faults it back in from the file (we never write to them), so this is safe.
    """
    global _MADVISE
    if _MADVISE is None:
        try:
            import ctypes
            import sys

            if not sys.platform.startswith("linux"):
                raise OSError
            libc = ctypes.CDLL(None, use_errno=True)
            libc.madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
            _MADVISE = (libc.madvise, os.sysconf("SC_PAGE_SIZE"))
        except (OSError, AttributeError, ValueError):
            _MADVISE = False
    if not _MADVISE:
        return
    madvise, page = _MADVISE
    try:
        storage = t.untyped_storage()
        start, n = storage.data_ptr(), storage.nbytes()
    except (RuntimeError, AttributeError):
        return
    lo = -(-start // page) * page  # only whole pages inside this storage
    hi = (start + n) // page * page
    if hi > lo:
        madvise(lo, hi - lo, 4)  # MADV_DONTNEED


_MADVISE = None


def _unwrap_state_dict(obj: Any) -> dict | None:
    def is_sd(d: Any) -> bool:
        return isinstance(d, Mapping) and bool(d) and all(hasattr(v, "shape") and hasattr(v, "dtype")
                                                         for v in d.values())

    if is_sd(obj):
        return dict(obj)
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict", "model_state_dict"):
            if is_sd(obj.get(key)):
                return dict(obj[key])
    return None


def open_source(path: str | os.PathLike) -> Source:
    """Open a checkpoint by its suffix: .safetensors, or .pt/.pth/.bin/.ckpt (torch)."""
    p = pathlib.Path(path)
    if not p.exists():
        raise SourceError(f"{p}: no such file")
    if p.is_dir():
        raise SourceError(f"{p} is a folder: pass the checkpoint file (e.g. {p / 'model.safetensors'})")
    if p.suffix == ".safetensors":
        return SafetensorsSource(p)
    if p.suffix in _PT_SUFFIXES:
        return TorchSource(p)
    with open(p, "rb") as f:  # unknown suffix: sniff (zip magic -> torch; otherwise try safetensors)
        magic = f.read(4)
    if magic == b"PK\x03\x04":
        return TorchSource(p)
    return SafetensorsSource(p)
