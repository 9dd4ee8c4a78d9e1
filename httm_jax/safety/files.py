"""The one way a file output is written (JSON, HTML, PNG, PLY, npz, GLB, COLMAP, study and bench outputs):

- `check_output_file(dst, force=..., inputs=...)`, before any work: refuses a destination that is a folder,
  a symbolic link or not a regular file (a FIFO, a device), that is one of the command's inputs (compared
  with os.path.samefile) or lies in an input folder and is not ours, and an existing file that we did not
  write (even with --force); one of ours is replaced only with --force. It also probes that the folder can
  be written.
- `atomic_files(dst, ...)` / `atomic_file(dst)`: the writer writes temporaries beside the targets
  (`.NAME.httm-tmp-PID-X`, removed by the signal guard), renamed over them only when all are complete;
  on any failure the temporaries (and folders created for them) are removed and a failed write is one
  OutputWriteError naming the target.
- `write_output_file(dst, data, ...)`: both, for text or bytes.

"Ours" is a signature inside the file (`is_ours`): JSON objects carry "written_by": "httm_jax ..." (or are
benchmark results: "benchmark" and "machine" keys),
HTML pages a `<meta name="generator" content="httm_jax ...">`, PNG images a tEXt "Software" chunk
"httm_jax ...". Files inside our output folders (npz, PLY, GLB, COLMAP) are covered by the folder's marker
(httm_jax.safety.folders) and are written with atomic_file too.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import uuid
from typing import Any, Iterable, Iterator, Mapping, Union

from httm_jax.safety import temps
from httm_jax.safety.errors import OutputWriteError, UnsafeOutputError, write_error
from httm_jax.safety.strict_json import dumps_strict

SIGNATURE = "httm_jax"
PathLike = Union[str, os.PathLike]


# ------------------------------------------------------------------------------------------ signatures
def signed_json(obj: Mapping[str, Any], what: str, **kwargs: Any) -> str:
    """Strict JSON text of obj with our signature ("written_by": "httm_jax WHAT") first."""
    return dumps_strict({"written_by": f"{SIGNATURE} {what}", **{k: v for k, v in obj.items() if k != "written_by"}},
                        **kwargs)


def html_signature(what: str) -> str:
    """The <meta> tag that marks an HTML page as ours (put it in <head>)."""
    return f'<meta name="generator" content="{SIGNATURE} {what}">'


def png_metadata(what: str) -> dict[str, str]:
    """PNG text chunks that mark an image as ours (matplotlib savefig(metadata=...), PIL PngInfo)."""
    return {"Software": f"{SIGNATURE} {what}"}


def is_ours(path: PathLike) -> bool:
    """True when `path` is a regular file carrying our signature (see the module docstring)."""
    p = pathlib.Path(path)
    try:
        if p.is_symlink() or not p.is_file():
            return False
        suffix = p.suffix.lower()
        if suffix == ".json":
            if p.stat().st_size > 256 * 2**20:
                return False
            obj = json.loads(p.read_text())
            if not isinstance(obj, dict):
                return False
            return str(obj.get("written_by", "")).startswith(SIGNATURE)
        with open(p, "rb") as fh:
            head = fh.read(1 << 16)
        if suffix in (".html", ".htm"):
            return html_signature("").rstrip('">').encode() in head
        if suffix == ".png":
            return head.startswith(b"\x89PNG") and b"tEXtSoftware\x00" + SIGNATURE.encode() in head
    except (OSError, ValueError):
        return False
    return False


# ------------------------------------------------------------------------------------------ checks
def _resolved(p: PathLike) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(os.path.expanduser(os.fspath(p)))).resolve(strict=False)


def check_output_file(dst: PathLike, *, force: bool = False, inputs: Iterable[PathLike] = (),
                      flag: str = "--force", option: str = "", probe: bool = True,
                      frame_folders: Iterable[PathLike] = ()) -> pathlib.Path:
    """Refuse, before any work, a file destination we must not write (see the module docstring).

    option: the command-line option that named dst (e.g. "--json"), used in the messages; frame_folders:
    folders the command reads frames from (every file in them is read as a frame by the next run, so no
    output goes there). Returns dst. Raises UnsafeOutputError or OutputWriteError (the folder cannot be
    written).
    """
    out = pathlib.Path(dst)
    name = f"{option} {out}" if option else str(out)
    for folder in frame_folders:
        folder = pathlib.Path(folder)
        if folder.is_dir() and _resolved(out).parent == _resolved(folder):
            raise UnsafeOutputError(f"{name} lies in {folder}, the folder this command reads frames from (the next "
                                    f"run would read what it writes there as a frame): choose {option or 'a path'} "
                                    "outside it")
    if out.is_symlink():
        raise UnsafeOutputError(f"{name} is a symbolic link: refusing to replace it; give a real file path")
    if out.is_dir():
        raise UnsafeOutputError(f"{name} is a folder: give a file path (e.g. {out / 'NAME'}), not a folder")
    if out.exists() and not out.is_file():
        raise UnsafeOutputError(f"{name} exists and is not a regular file (a FIFO or device): refusing to write "
                                "it; choose another path")
    real = _resolved(out)
    inputs = [pathlib.Path(src) for src in inputs if pathlib.Path(src).exists()]
    for s in inputs:
        if out.exists() and os.path.samefile(out, s):
            raise UnsafeOutputError(f"{name} is the input {s} of this command: refusing to overwrite it; choose "
                                    "another path")
    for s in inputs:
        src = s
        if s.is_dir() and _resolved(s) in real.parents and out.exists() and not is_ours(out):
            raise UnsafeOutputError(f"{name} is part of the input {src} of this command: refusing to overwrite "
                                    "it; choose another path")
    if out.exists():
        if not is_ours(out):
            raise UnsafeOutputError(f"{name} exists and is not a file we wrote: refusing to replace it, even "
                                    f"with {flag}; choose another path")
        if not force:
            raise UnsafeOutputError(f"{name} exists: pass {flag} to replace it, or choose another path")
    if probe:
        probe_writable(real.parent)
    return out


def probe_writable(folder: pathlib.Path) -> None:
    """Create and remove a small probe file in `folder` (its nearest existing ancestor if it is missing)."""
    folder = pathlib.Path(folder)
    base = folder
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise UnsafeOutputError(f"{base} is not a folder: cannot create {folder}")
    probe = base / f".httm-probe-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        with open(probe, "wb") as fh:
            fh.write(b"x" * 4096)
            fh.flush()
            os.fsync(fh.fileno())
    except OSError as e:
        raise write_error(e, base) from None
    finally:
        with contextlib.suppress(OSError):
            probe.unlink()


# ------------------------------------------------------------------------------------------ writing
@contextlib.contextmanager
def atomic_files(*dsts: PathLike) -> Iterator[list[pathlib.Path]]:
    """Yield one temporary path beside each target; when the block ends they replace the targets (all
    written first); on any exception or signal they are removed, with any folder created for them, and an
    OSError becomes one OutputWriteError naming the target."""
    targets = [_resolved(d) for d in dsts]
    created: list[pathlib.Path] = []
    tmps: list[pathlib.Path] = []
    current = targets[0] if targets else pathlib.Path(".")
    try:
        for t in targets:
            current = t
            missing = [a for a in [t.parent, *t.parent.parents] if not a.exists()]
            for a in reversed(missing):
                a.mkdir()
                created.append(a)
            for note in temps.clean_stale(t):
                import warnings

                warnings.warn(note, stacklevel=3)
            tmp = temps.temp_sibling(t)
            temps.register(tmp)
            tmps.append(tmp)
        yield tmps
        with temps._LOCK:
            for tmp, t in zip(tmps, targets):
                current = t
                if not tmp.is_file():
                    raise OutputWriteError(0, f"writing {t} failed: the writer produced no file", str(t))
                os.replace(tmp, t)
                temps.unregister(tmp)
    except BaseException as e:
        with temps._LOCK:
            for tmp in tmps:
                with contextlib.suppress(OSError):
                    tmp.unlink()
                temps.unregister(tmp)
            for a in reversed(created):
                with contextlib.suppress(OSError):
                    a.rmdir()
        if isinstance(e, OSError) and not isinstance(e, OutputWriteError):
            raise write_error(e, _target_of(e, tmps, targets, current)) from None
        raise


def _target_of(e: OSError, tmps, targets, current) -> pathlib.Path:
    """The target whose temporary an OSError names (else the one being handled)."""
    fn = getattr(e, "filename", None)
    for tmp, t in zip(tmps, targets):
        if fn and os.fspath(fn) == os.fspath(tmp):
            return t
    return current


@contextlib.contextmanager
def atomic_file(dst: PathLike) -> Iterator[pathlib.Path]:
    """atomic_files for one target: yields the temporary path to write."""
    with atomic_files(dst) as (tmp,):
        yield tmp


def write_output_file(dst: PathLike, data: Union[str, bytes], *, force: bool = False,
                      inputs: Iterable[PathLike] = (), flag: str = "--force", option: str = "",
                      check: bool = True) -> pathlib.Path:
    """check_output_file (unless check=False: the caller checked before its work) then atomic_file."""
    if check:
        check_output_file(dst, force=force, inputs=inputs, flag=flag, option=option)
    with atomic_file(dst) as tmp:
        if isinstance(data, str):
            tmp.write_text(data, encoding="utf-8")
        else:
            tmp.write_bytes(data)
    return pathlib.Path(dst)
