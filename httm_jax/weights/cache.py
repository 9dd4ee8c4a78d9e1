"""The cache of converted checkpoints: one folder per key (the source's identity, the stored dtype, the
config and the converter version), converted under a lock per key into a temporary folder renamed into
place when complete.

Where (`hub.cache_dir()`): $HTTM_JAX_CACHE, else $XDG_CACHE_HOME/httm_jax, else ~/.cache/httm_jax. A hub
source is keyed by repo, resolved commit, weights file and its hash (the blob's sha256 that names it in the
hub cache); a local torch file by its real path, size and modification time. So the next load of the same
revision reads only the cache, a new commit converts again, and an entry whose checksums fail
(httm_jax.weights.checkpoint) is converted again (`rebuild`). Two processes never leave a half-written
entry; a full disk or a signal leaves nothing behind.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import pathlib
import re
from typing import Any, Mapping

from httm_jax import safety
from httm_jax.weights.checkpoint import resolve_dtype
from httm_jax.weights.hub import HubFiles, cache_dir
from httm_jax.weights.manifest import FORMAT, MANIFEST_FILE


@dataclasses.dataclass(frozen=True)
class Resolved:
    """A converted checkpoint folder ready for httm_jax.weights.checkpoint.load_pretrained, and where it came from.

    source: the torch file it was converted from (None: a folder converted by the user); cached: it lives
    in cache_dir() (ours to rebuild); key: the cache key recorded in its manifest ("cache_key")."""

    folder: pathlib.Path
    label: str
    source: pathlib.Path | None = None
    config: Any = None
    dtype: str = "float32"
    key: Mapping[str, Any] | None = None

    @property
    def cached(self) -> bool:
        return self.key is not None


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


def _safe(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", s)[:80] or "_"


def stored_dtype(dtype: Any) -> str:
    """The dtype a conversion stores: bfloat16 when bf16 is asked for (half the disk), else float32
    (other dtypes are cast while loading)."""
    dt = resolve_dtype(dtype)
    return "bfloat16" if dt is not None and dt.name == "bfloat16" else "float32"


def entry_matches(folder: pathlib.Path, key: Mapping[str, Any]) -> bool:
    try:
        m = json.loads((folder / MANIFEST_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(m, dict) and m.get("format") == FORMAT and m.get("cache_key") == key


def _identity(folder: pathlib.Path) -> tuple | None:
    try:
        st = os.stat(folder / MANIFEST_FILE)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns


@contextlib.contextmanager
def _lock(entry: pathlib.Path):
    """One converter per cache key at a time (across processes): a file lock in cache_dir()/.locks."""
    from filelock import FileLock

    locks = cache_dir() / ".locks"
    try:
        locks.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise _cache_write_error(e, locks) from None
    with FileLock(str(locks / (_safe(entry.parent.name) + "--" + entry.name + ".lock"))):
        yield


def _cache_write_error(exc: BaseException, path: pathlib.Path) -> safety.OutputWriteError:
    e = exc if isinstance(exc, safety.OutputWriteError) else safety.write_error(exc, path)
    return safety.OutputWriteError(e.errno, f"{e.strerror} (the converted-checkpoint cache: set HTTM_JAX_CACHE "
                                   "to a folder with room, ~5 GB for VGGT-1B in float32; nothing was left "
                                   "behind)", e.filename)


def conversion_progress(enabled: bool = True, *, label: str = "converting", dst: Any = None):
    """(callbacks for convert_checkpoint, stop()): a rich bar on stderr over the tensors converted."""
    if not enabled:
        return {}, lambda: None
    from rich.console import Console
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeElapsedColumn

    console = Console(stderr=True, highlight=False, soft_wrap=True)
    progress = Progress(TextColumn("{task.description}"), BarColumn(),
                        TextColumn("{task.fields[done]:,}/{task.fields[count]:,} tensors"), DownloadColumn(),
                        TimeElapsedColumn(), console=console)
    state: dict[str, Any] = {}

    def on_start(n, nbytes):
        state["task"] = progress.add_task(label, total=max(nbytes, 1), done=0, count=n)
        progress.start()

    def on_tensor(key, arr):
        t = progress.tasks[0]
        progress.update(state["task"], advance=arr.nbytes, done=t.fields["done"] + 1)

    def on_save():
        progress.update(state["task"], description="converted")
        progress.stop()
        console.print(f"writing the orbax checkpoint{' to ' + str(dst) if dst else ''} ...")

    return {"on_start": on_start, "on_tensor": on_tensor, "on_save": on_save}, progress.stop


def convert_into(entry: pathlib.Path, key: Mapping[str, Any], source: pathlib.Path, config: Any, dtype: str,
                  *, label: str, progress: bool, stale: tuple | None = None) -> None:
    """Convert source into the cache entry under the key's lock; a valid entry another process finished
    meanwhile is kept (unless it is the damaged one we saw: `stale`). A source that cannot be read is a
    SourceError naming `label` (the repo) and the file."""
    from httm_jax.weights.convert import SourceError, convert_checkpoint

    with _lock(entry):
        if entry_matches(entry, key) and (stale is None or _identity(entry) != stale):
            return
        try:
            entry.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise _cache_write_error(e, entry.parent) from None
        if entry.exists() or entry.is_symlink():
            safety.remove_tree(entry, settle=0.0)       # the cache is ours: a damaged or stale entry goes
        callbacks, stop = conversion_progress(progress, label=f"converting {source.name}")
        try:
            convert_checkpoint(source, entry, config=config, dtype=dtype, extra={"cache_key": dict(key)},
                               **callbacks)
        except safety.OutputWriteError as e:
            raise _cache_write_error(e, entry) from None
        except SourceError as e:
            raise SourceError(f"{label}: {source.name} ({source}): {e}") from None
        finally:
            stop()


def hub_key(files: HubFiles, config: Any, dtype: str) -> dict:
    from httm_jax.weights.convert import CONVERTER_VERSION

    return {"source": {"repo": files.repo_id, "commit": files.commit, "file": files.filename,
                       "file_hash": files.file_hash},
            "dtype": dtype, "config": _digest(config.to_dict())[:16], "converter_version": CONVERTER_VERSION}


def file_key(path: pathlib.Path, config: Any, dtype: str) -> dict:
    from httm_jax.weights.convert import CONVERTER_VERSION

    real = pathlib.Path(os.path.realpath(path))
    st = os.stat(real)
    return {"source": {"path": str(real), "size": st.st_size, "mtime_ns": st.st_mtime_ns},
            "dtype": dtype, "config": _digest(config.to_dict())[:16], "converter_version": CONVERTER_VERSION}


def entry_for(key: Mapping[str, Any]) -> pathlib.Path:
    src = key["source"]
    h = _digest(key)[:12]
    if "repo" in src:
        return (cache_dir() / "checkpoints" / ("models--" + src["repo"].replace("/", "--"))
                / f"{src['commit'][:12]}-{key['dtype']}-{h}")
    return (cache_dir() / "checkpoints" / ("files--" + _safe(pathlib.Path(src["path"]).stem))
            / f"{_digest(src['path'])[:8]}-{key['dtype']}-{h}")


def rebuild(r: Resolved, *, progress: bool = True) -> Resolved:
    """Convert a cached entry again (its data failed the checksums)."""
    convert_into(r.folder, r.key, r.source, r.config, r.dtype, label=r.label, progress=progress,
                  stale=_identity(r.folder))
    return r
