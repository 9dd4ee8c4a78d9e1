"""`load_pretrained`: the one loader of VGGT weights, for every name a checkpoint goes by.

    model, params = httm_jax.load_pretrained("facebook/VGGT-1B")                 # download once, convert once
    model, params = httm_jax.load_pretrained("facebook/VGGT-1B", revision=COMMIT)  # pinned
    model, params = httm_jax.load_pretrained("vggt_1b")                          # a folder from httm-vggt-convert
    model, params = httm_jax.load_pretrained("model.safetensors")                # a torch file, converted once

Which is which: httm_jax.weights.hub.parse_name. A converted folder is loaded as it is
(httm_jax.weights.checkpoint.load_folder); a torch file, a snapshot folder (model.safetensors / model.pt +
config.json) or a hub repo is converted into the cache once per key (httm_jax.weights.cache) and loaded
from there. Every command that takes --checkpoint resolves it here.
"""

from __future__ import annotations

import os
import pathlib
import warnings
from typing import Any, Callable, Mapping

from httm_jax.weights import cache
from httm_jax.weights.checkpoint import load_folder
from httm_jax.weights.config import CONFIG_FILE, read_config
from httm_jax.weights.errors import CheckpointError, CorruptCheckpointError
from httm_jax.weights.hub import (HUB_PREFIX, KNOWN_REPOS, WEIGHTS_FILES, _TORCH_SUFFIXES, HubError, is_repo_id,
                                  parse_name, resolve_hub)
from httm_jax.weights.manifest import MANIFEST_FILE


def _local_source(path: pathlib.Path) -> tuple[pathlib.Path | None, pathlib.Path | None]:
    """(weights, config.json or None) of a local torch file or a folder holding model.safetensors / model.pt
    (a snapshot, e.g. `hf download --local-dir`); (None, None): any other folder, read as a converted one
    (httm_jax.weights.checkpoint names what it lacks)."""
    if path.is_dir():
        if not (path / MANIFEST_FILE).is_file():
            for name in WEIGHTS_FILES:
                if (path / name).is_file():
                    cfg = path / CONFIG_FILE
                    return path / name, (cfg if cfg.is_file() else None)
        return None, None
    if path.suffix.lower() not in _TORCH_SUFFIXES:
        raise CheckpointError(f"{path} is a file but not a torch checkpoint ({', '.join(_TORCH_SUFFIXES)}); "
                                   "pass a converted folder, a .safetensors / .pt file or a hub repo id")
    return path, None


def resolve(name_or_path: str | os.PathLike, *, revision: str | None = None, token: Any = None,
            local_files_only: bool = False, dtype: Any = None, config: Any = None,
            progress: bool = True) -> cache.Resolved:
    """A converted checkpoint folder for any name (see the module docstring): a converted folder as it is;
    a torch file, a snapshot folder or a hub repo converted into cache_dir() once per key.

    config: the architecture of a torch file or repo (a VGGTConfig, a dict or a JSON path); default: the
    repo's / snapshot folder's config.json, else VGGT-1B. dtype: the dtype to be loaded (bfloat16 is stored
    as bfloat16, everything else as float32).
    """
    if isinstance(name_or_path, str) and not name_or_path.strip():
        raise ValueError("the checkpoint name is empty: pass a hub repo id (ORG/NAME, e.g. "
                         f"{KNOWN_REPOS[0]}), a converted checkpoint folder or a .safetensors / .pt file")
    name = parse_name(name_or_path)
    label = str(name_or_path)
    want = None if config is None else read_config(config, where="config=")
    stored = cache.stored_dtype(dtype)
    if name.kind == "hub":
        if revision is not None and name.revision is not None and revision != name.revision:
            raise ValueError(f"{label} names revision {name.revision!r} but revision={revision!r} was passed; "
                             "give one")
        try:
            files = resolve_hub(name.repo_id, revision=revision or name.revision, token=token,
                                local_files_only=local_files_only, progress=progress, need_config=want is None)
        except HubError as e:
            if isinstance(name_or_path, str) and name_or_path.startswith(HUB_PREFIX):
                raise
            raise HubError(f"{e}\n(read as a hub repo id: there is no local file or folder {label!r} here)"
                           ) from None
        cfg = want if want is not None else read_config(files.config)
        key = cache.hub_key(files, cfg, stored)
        source = files.weights
        label = f"{files.repo_id}@{files.commit[:12]}"
    else:
        path = name.path
        if revision is not None or token is not None:
            raise ValueError(f"{label} is a local path: revision= and token= apply to hub repo ids only")
        if not (path.exists() or path.is_symlink()):
            hint = (f"; for the hub write ORG/NAME, e.g. {KNOWN_REPOS[0]}" if "/" not in str(path) else
                    "; it is not a hub repo id either (ORG/NAME)")
            raise FileNotFoundError(f"no checkpoint at {path}: no such file or folder{hint}; or convert a torch "
                                    f"checkpoint there with `httm-vggt-convert SRC {path}`")
        source, cfg_file = _local_source(path)
        if source is None and path.is_dir() and not (path / MANIFEST_FILE).is_file() and isinstance(
                name_or_path, str) and is_repo_id(name_or_path.partition("@")[0]):
            raise CheckpointError(f"{label} is a local folder, which wins over the hub repo of that name, but it holds "
                                  f"neither a converted checkpoint ({MANIFEST_FILE}, {CONFIG_FILE}) nor "
                                  f"{' / '.join(WEIGHTS_FILES)}: for the hub repo write hf://{label}; for a "
                                  f"local checkpoint convert one there (httm-vggt-convert SRC {label})")
        if source is None:
            if want is not None:
                raise ValueError(f"{label} is a converted checkpoint with its own config: config= applies to torch "
                                 "files and hub repos (change fields with overrides=)")
            return cache.Resolved(path, label)
        cfg = want if want is not None else read_config(cfg_file)
        key = cache.file_key(source, cfg, stored)
    entry = cache.entry_for(key)
    if not cache.entry_matches(entry, key):
        cache.convert_into(entry, key, source, cfg, stored, label=label, progress=progress)
    return cache.Resolved(entry, label, source, cfg, stored, key)


def load_pretrained(name_or_path: str | os.PathLike, *, dtype: Any = None, sharding: Any = None,
                    overrides: Mapping[str, Any] | None = None, verify: bool = True, revision: str | None = None,
                    token: Any = None, local_files_only: bool = False, config: Any = None,
                    progress: bool = True, on_note: Callable[[str], None] | None = None) -> tuple[Any, dict]:
    """(VGGT(config), {"params": ...}) from a hub repo id, a converted folder, or a torch file.

    name_or_path: "facebook/VGGT-1B" (or any repo laid out like it; "ORG/NAME@REV" pins a revision),
      a folder written by httm-vggt-convert, a .safetensors / .pt file, or a folder holding model.safetensors
      (+ config.json), e.g. from `hf download --local-dir` (the rule for names in the module docstring).
    revision: branch, tag or commit of a hub repo (default "main"); token: a hub token (default: HF_TOKEN or
      `hf auth login`'s); local_files_only (or HF_HUB_OFFLINE=1): the hub cache only, no network.
    config: the architecture of a torch file or repo (VGGTConfig, dict or JSON path; default: its
      config.json, else VGGT-1B). progress: huggingface_hub's download bar and a conversion bar (stderr).
    dtype, sharding, overrides, verify: as httm_jax.weights.checkpoint.load_folder (the loader of the converted
      folder). A cached conversion whose checksums fail is converted again (on_note is told; default: a
      warning).
    Raises HubError (the hub: gated, offline with nothing cached, no weights file, ...), ConfigError (a
    config.json we cannot map), FileNotFoundError, CheckpointError, httm_jax.safety.OutputWriteError
    (the cache cannot be written: full disk, read-only).
    """
    r = resolve(name_or_path, revision=revision, token=token, local_files_only=local_files_only, dtype=dtype,
                config=config, progress=progress)
    return load_resolved(r, dtype=dtype, sharding=sharding, overrides=overrides, verify=verify, progress=progress,
                         on_note=on_note)


def load_resolved(r: cache.Resolved, *, progress: bool = True, on_note: Callable[[str], None] | None = None,
                  **kw: Any) -> tuple[Any, dict]:
    """load_folder(r.folder, **kw); a cached conversion whose data is damaged is
    converted again (on_note is told; default: a warning) and loaded once more."""
    try:
        return load_folder(r.folder, **kw)
    except CorruptCheckpointError as e:
        if not r.cached:
            raise
        note = (f"the cached conversion of {r.label} at {r.folder} is damaged ({str(e).splitlines()[0][:200]}); "
                "converting it again")
        (on_note or (lambda s: warnings.warn(s, stacklevel=3)))(note)
        return load_folder(cache.rebuild(r, progress=progress).folder, **kw)


__all__ = ["resolve", "load_pretrained", "load_resolved"]
