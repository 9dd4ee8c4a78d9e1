"""The two errors of an output: refused before any work (UnsafeOutputError) and a write that failed for a
reason outside the program (OutputWriteError: disk full, read-only, ...), each one line naming the path the
user asked for (never our temporary)."""

from __future__ import annotations

import errno
import os
from typing import Optional

from httm_jax.safety.temps import display_path


class UnsafeOutputError(ValueError):
    """A destination we refuse to write or replace (it is not ours, or it holds inputs / the working folder)."""


class OutputWriteError(OSError):
    """Writing an output failed for a reason outside the program (disk full, read-only, ...); one line."""


_ERRNO_TEXT = {errno.ENOSPC: "no space left on device", errno.EROFS: "read-only file system",
               errno.EDQUOT: "disk quota exceeded", errno.EACCES: "permission denied",
               errno.EPERM: "operation not permitted", errno.EFBIG: "file too large"}
_TEXT_ERRNO = {"no space left on device": errno.ENOSPC, "read-only file system": errno.EROFS,
               "disk quota exceeded": errno.EDQUOT, "permission denied": errno.EACCES}


def write_errno(exc: BaseException) -> Optional[int]:
    """The errno behind a failed write: from an OSError anywhere in the cause / context chain, or from
    the message a library (tensorstore, zarr) wrapped it in. None when it is not a known write fault."""
    seen = set()
    e: Optional[BaseException] = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in _ERRNO_TEXT:
            return e.errno
        text = str(e).lower()
        for needle, code in _TEXT_ERRNO.items():
            if needle in text:
                return code
        e = e.__cause__ or e.__context__
    return None


def write_error(exc: BaseException, path: str | os.PathLike) -> OutputWriteError:
    """One-line OutputWriteError naming the cause (ENOSPC, ...) and the path being written (the
    destination, not our temporary folder)."""
    path = display_path(path)
    code = write_errno(exc)
    if code is None:
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        return OutputWriteError(errno.EIO, f"writing {path} failed ({type(exc).__name__}: {first})", str(path))
    hint = {errno.ENOSPC: "free some space or choose another destination",
            errno.EDQUOT: "free some space or choose another destination",
            errno.EROFS: "choose a writable destination", errno.EACCES: "choose a folder you can write",
            errno.EPERM: "choose a folder you can write"}.get(code, "")
    return OutputWriteError(code, f"{_ERRNO_TEXT[code]} while writing {path}" + (f"; {hint}" if hint else ""),
                            str(path))
