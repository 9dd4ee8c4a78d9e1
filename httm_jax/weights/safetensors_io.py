"""Minimal safetensors reader/writer on numpy: the header alone, or one tensor at a time.

Format (https://huggingface.co/docs/safetensors): an 8-byte little-endian header length N, N bytes of JSON
{name: {"dtype", "shape", "data_offsets": [begin, end]}, "__metadata__": {str: str}}, then the data section;
offsets are relative to the start of the data section, tensors are little-endian, C-ordered.

Reading a tensor copies exactly its bytes from the file into a fresh array (no memory map), so converting a
checkpoint holds one source tensor at a time and the page cache is not counted in the process's memory.
Every problem with the file (too short, bad JSON, offsets that overlap or run past the end, unknown dtype) is
raised as `SafetensorsError`, which names the file.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
from typing import Iterable, Iterator, Mapping

import ml_dtypes
import numpy as np

_MAX_HEADER_BYTES = 100 * 2**20  # the reference implementation refuses headers above 100 MB as well

DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype("<f8"),
    "F32": np.dtype("<f4"),
    "F16": np.dtype("<f2"),
    "BF16": np.dtype(ml_dtypes.bfloat16),
    "I64": np.dtype("<i8"),
    "I32": np.dtype("<i4"),
    "I16": np.dtype("<i2"),
    "I8": np.dtype("i1"),
    "U64": np.dtype("<u8"),
    "U32": np.dtype("<u4"),
    "U16": np.dtype("<u2"),
    "U8": np.dtype("u1"),
    "BOOL": np.dtype("?"),
}
_CODES = {v: k for k, v in DTYPES.items()}


class SafetensorsError(ValueError):
    """The file is not a readable safetensors file (truncated, corrupt, unsupported); names the file."""


@dataclasses.dataclass(frozen=True)
class TensorInfo:
    """One header entry: dtype code ("F32", ...), shape, byte range [begin, end) in the data section."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    begin: int
    end: int

    @property
    def nbytes(self) -> int:
        return self.end - self.begin

    @property
    def size(self) -> int:
        return math.prod(self.shape)

    @property
    def np_dtype(self) -> np.dtype:
        return DTYPES[self.dtype]


@dataclasses.dataclass(frozen=True)
class Header:
    """A parsed header. `data_start`: file offset of the data section; `data_bytes`: bytes the header
    declares; `file_bytes`: bytes of the file on disk (shorter than data_start + data_bytes if truncated)."""

    path: str
    tensors: dict[str, TensorInfo]
    metadata: dict[str, str]
    data_start: int
    data_bytes: int
    file_bytes: int

    @property
    def truncated_by(self) -> int:
        """How many declared data bytes the file lacks (0 for a complete file)."""
        return max(0, self.data_start + self.data_bytes - self.file_bytes)

    def shapes(self) -> dict[str, tuple[int, ...]]:
        return {k: t.shape for k, t in self.tensors.items()}

    def require_complete(self) -> None:
        """Raise SafetensorsError if the data section is shorter than the header declares."""
        if self.truncated_by:
            raise SafetensorsError(
                f"{self.path}: truncated file: the header declares {self.data_bytes:,} bytes of tensor data but "
                f"the file holds only {self.file_bytes - self.data_start:,} after its header "
                f"({self.truncated_by:,} missing); re-download or re-export it")


def read_header(path: str | os.PathLike) -> Header:
    """Parse and validate the header of a safetensors file without reading any tensor data.

    Checks: the length prefix, the JSON, each entry's dtype, shape and byte range (its length must equal
    prod(shape) * itemsize), and that the ranges tile the data section without overlap. A data section
    shorter than declared is allowed here (see `Header.require_complete`), so a header-only file can be
    inspected.
    """
    path = os.fspath(path)
    try:
        file_bytes = os.path.getsize(path)
        with open(path, "rb") as f:
            prefix = f.read(8)
            if len(prefix) < 8:
                raise SafetensorsError(f"{path}: not a safetensors file: {file_bytes} bytes, shorter than the "
                                       "8-byte header length")
            (n,) = struct.unpack("<Q", prefix)
            if n > _MAX_HEADER_BYTES:
                raise SafetensorsError(f"{path}: not a safetensors file: header length {n:,} bytes is "
                                       "implausible (corrupt file, or another format?)")
            if 8 + n > file_bytes:
                raise SafetensorsError(f"{path}: truncated file: the header declares {n:,} bytes but the file "
                                       f"holds only {file_bytes - 8:,} after the length prefix")
            raw = f.read(n)
    except OSError as e:
        raise SafetensorsError(f"{path}: cannot read: {e.strerror or e}") from None
    try:
        obj = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SafetensorsError(f"{path}: corrupt header (not valid JSON: {e})") from None
    if not isinstance(obj, dict):
        raise SafetensorsError(f"{path}: corrupt header (a JSON object was expected)")
    metadata = obj.pop("__metadata__", None) or {}
    tensors: dict[str, TensorInfo] = {}
    for name, entry in obj.items():
        tensors[name] = _parse_entry(path, name, entry)
    ranges = sorted((t.begin, t.end, t.name) for t in tensors.values())
    pos = 0
    for begin, end, name in ranges:
        if begin != pos:
            what = "overlaps the previous tensor" if begin < pos else f"leaves a gap at byte {pos:,}"
            raise SafetensorsError(f"{path}: corrupt header: tensor {name!r} at bytes [{begin:,}, {end:,}) {what}")
        pos = end
    return Header(path, tensors, dict(metadata), 8 + n, pos, file_bytes)


def _parse_entry(path: str, name: str, entry) -> TensorInfo:
    def bad(why: str) -> SafetensorsError:
        return SafetensorsError(f"{path}: corrupt header entry {name!r}: {why}")

    if not isinstance(entry, dict):
        raise bad("not an object")
    dtype = entry.get("dtype")
    shape = entry.get("shape")
    offsets = entry.get("data_offsets")
    if dtype not in DTYPES:
        raise bad(f"dtype {dtype!r} is not supported (supported: {', '.join(DTYPES)})")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise bad(f"shape {shape!r} is not a list of non-negative integers")
    if (not isinstance(offsets, list) or len(offsets) != 2 or not all(isinstance(o, int) for o in offsets)
            or not 0 <= offsets[0] <= offsets[1]):
        raise bad(f"data_offsets {offsets!r} is not [begin, end] with 0 <= begin <= end")
    info = TensorInfo(name, dtype, tuple(shape), offsets[0], offsets[1])
    want = info.size * DTYPES[dtype].itemsize
    if info.nbytes != want:
        raise bad(f"{info.nbytes:,} bytes for shape {list(shape)} of {dtype}, which needs {want:,}")
    return info


def iter_tensors(header: Header, names: Iterable[str] | None = None, *,
                 reuse_buffer: bool = False) -> Iterator[tuple[str, np.ndarray]]:
    """Yield (name, array) one at a time, in file order unless `names` gives an order.

    Each array is a fresh, writable, C-ordered copy of the tensor's bytes (the previous one can be freed
    as soon as the caller drops it). reuse_buffer=True reads every tensor into one buffer the size of the
    largest instead, so each array is only valid until the next one is yielded (for consumers that copy it
    at once: no per-tensor allocations, hence no heap fragmentation between the output's buffers).
    Raises SafetensorsError naming the file if the data runs short.
    """
    header.require_complete()
    order = sorted(header.tensors.values(), key=lambda t: t.begin) if names is None else [
        header.tensors[k] for k in names]
    shared = np.empty(max((t.nbytes for t in order), default=0), np.uint8) if reuse_buffer else None
    try:
        with open(header.path, "rb", buffering=0) as f:
            for t in order:
                if shared is None:
                    arr = np.empty(t.shape, dtype=t.np_dtype)
                else:
                    arr = shared[:t.nbytes].view(t.np_dtype).reshape(t.shape)
                f.seek(header.data_start + t.begin)
                view = memoryview(arr.reshape(-1).view(np.uint8)) if t.nbytes else memoryview(b"")
                got = 0
                while got < t.nbytes:
                    k = f.readinto(view[got:])
                    if not k:
                        raise SafetensorsError(
                            f"{header.path}: truncated file: tensor {t.name!r} needs bytes "
                            f"[{t.begin:,}, {t.end:,}) of the data section, the file ended after {got:,} of them")
                    got += k
                yield t.name, arr
    except OSError as e:
        raise SafetensorsError(f"{header.path}: read error: {e.strerror or e}") from None


def write_safetensors(path: str | os.PathLike, tensors: Mapping[str, np.ndarray] | Iterable[tuple[str, np.ndarray]],
                      *, metadata: Mapping[str, str] | None = None) -> None:
    """Write arrays as a safetensors file (names sorted, as the reference writer does)."""
    items = sorted(dict(tensors).items())
    specs = [(k, np.dtype(v.dtype), tuple(v.shape)) for k, v in items]
    write_safetensors_streaming(path, specs, (np.asarray(v, order="C") for _, v in items), metadata=metadata)


def write_safetensors_streaming(path: str | os.PathLike, specs: Iterable[tuple[str, np.dtype, tuple[int, ...]]],
                                arrays: Iterable[np.ndarray], *, metadata: Mapping[str, str] | None = None) -> int:
    """Write a safetensors file from (name, dtype, shape) specs and then the arrays, lazily, in that order.

    Only the header is built up front, so a file larger than memory can be written one array at a time.
    Returns the file's size in bytes.
    """
    specs = list(specs)
    header: dict = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    pos = 0
    for name, dtype, shape in specs:
        dtype = np.dtype(dtype)
        if dtype not in _CODES:
            raise ValueError(f"dtype {dtype} of {name!r} has no safetensors code; use one of {list(DTYPES)}")
        n = math.prod(shape) * dtype.itemsize
        header[name] = {"dtype": _CODES[dtype], "shape": list(shape), "data_offsets": [pos, pos + n]}
        pos += n
    raw = json.dumps(header, separators=(",", ":")).encode("utf-8")
    raw += b" " * (-len(raw) % 8)  # align the data section to 8 bytes, as the reference writer does
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(raw)))
        f.write(raw)
        for (name, dtype, shape), arr in zip(specs, arrays, strict=True):
            arr = np.asarray(arr, order="C")
            if arr.dtype != np.dtype(dtype) or tuple(arr.shape) != tuple(shape):
                raise ValueError(f"{name!r}: got {arr.dtype}{list(arr.shape)}, the header says "
                                 f"{np.dtype(dtype)}{list(shape)}")
            f.write(memoryview(arr.reshape(-1).view(np.uint8)))
    return 8 + len(raw) + pos
