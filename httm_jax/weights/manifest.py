"""The manifest of a converted checkpoint (httm_checkpoint.json): its format tag, every leaf's path / shape /
dtype, the CRC-32 of every leaf and of config.json, and its own checksum; the one reader and writer of it."""

from __future__ import annotations

import json
import os
import pathlib
import zlib
from typing import Any, Mapping

import numpy as np

from httm_jax import safety
from httm_jax.weights.errors import CheckpointError, CorruptCheckpointError

FORMAT = "httm-jax-vggt-checkpoint/1"


MANIFEST_FILE = "httm_checkpoint.json"


CHECKSUM_ALGORITHM = "crc32"


def leaf_checksum(value: Any) -> str:
    """"crc32:xxxxxxxx" of a leaf's bytes in C order (its stored dtype); streams over the buffer."""
    a = np.ascontiguousarray(np.asarray(value)).reshape(-1)
    return f"{CHECKSUM_ALGORITHM}:{zlib.crc32(a.view(np.uint8)):08x}"


def json_checksum(obj: Any) -> str:
    """"crc32:xxxxxxxx" of the canonical JSON of obj (sorted keys, no spaces): a change of any value is
    found, re-indenting the file is not a change."""
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"))
    return f"{CHECKSUM_ALGORITHM}:{zlib.crc32(text.encode('utf-8')):08x}"


def manifest_checksum(manifest: Mapping[str, Any]) -> str:
    """The manifest's own checksum: json_checksum of it without the "manifest_checksum" field, so an edit
    of any field (the leaf list, the config checksum) is found."""
    return json_checksum({k: v for k, v in manifest.items() if k != "manifest_checksum"})


def dump_manifest(manifest: Mapping[str, Any]) -> str:
    """Strict JSON with one line per leaf in "leaves" and "checksums" (readable, diffable)."""
    per_leaf = [k for k in ("leaves", "checksums") if k in manifest]
    head = {k: v for k, v in manifest.items() if k not in per_leaf}
    dump = safety.dumps_strict
    parts = [f" {dump(k)}: {dump(v)}" for k, v in head.items()]
    for key in per_leaf:
        items = list(manifest[key].items())
        body = ",\n".join(f"  {dump(k)}: {dump(v)}" for k, v in items)
        parts.append(f" {dump(key)}: {{\n{body}\n }}" if items else f" {dump(key)}: {{}}")
    return "{\n" + ",\n".join(parts) + "\n}\n"


def read_manifest(path: str | os.PathLike) -> dict:
    folder = pathlib.Path(path)
    f = folder / MANIFEST_FILE
    if not f.is_file():
        raise CheckpointError(f"{folder}: no {MANIFEST_FILE}: not a checkpoint written by httm-vggt-convert, "
                              "or an incomplete copy of one")
    try:
        m = json.loads(f.read_text())
    except json.JSONDecodeError as e:
        raise CorruptCheckpointError(f"{f}: corrupt ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT or not isinstance(m.get("leaves"), dict):
        raise CheckpointError(f"{f}: unknown checkpoint format {m.get('format') if isinstance(m, dict) else m!r}; "
                              f"this version reads {FORMAT!r}")
    for field in ("config_checksum", "checksums", "manifest_checksum"):
        if field not in m:
            raise CheckpointError(f"{f} has no {field!r}: not a complete checkpoint of this format; re-convert it "
                                  "with httm-vggt-convert")
    if manifest_checksum(m) != m["manifest_checksum"]:
        raise CheckpointError(f"{f} does not match its own checksum: it was edited or damaged; re-convert the "
                              "checkpoint with httm-vggt-convert")
    return m


def manifest_or_none(folder: str | os.PathLike) -> dict | None:
    """The manifest of `folder` when it is one of this format (checked), else None: for callers asking
    whether a folder holds a checkpoint at all (the conversion cache)."""
    try:
        return read_manifest(folder)
    except (CheckpointError, OSError, ValueError):
        return None
