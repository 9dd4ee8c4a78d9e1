"""Nothing lost, nothing half-written: output folders we may replace, atomic temporary folders that are
removed on any error or signal, clean exits on Ctrl-C / SIGTERM, write errors in one line, strict JSON.

Rules (both CLIs, `save_pretrained` and `write_reconstruction`):

- `check_output_target(dst, kind=..., force=..., inputs=...)` is called before any work. It refuses a
  destination that is the working folder or lies above it, that is, holds or lies above an input / source
  path, that is a file or a symlink, or that is a non-empty folder not written by us (no marker: a
  reconstruction or an evaluation folder holds `MARKER`, a checkpoint its `httm_checkpoint.json`). `--force` replaces only a folder
  of ours of the same kind. It also probes that the parent folder can be written.
- `atomic_dir(dst, ...)` yields a temporary sibling `.NAME.httm-tmp-PID-XXXXXXXX`; on success it replaces
  dst (the swap holds the cleanup lock, so a signal can never leave dst missing), on any exception it is
  removed, after waiting for writer threads that a library left running (orbax / tensorstore).
  Temporary folders of a crashed earlier run (their PID no longer alive) are removed when the next run
  writes the same destination; ones we cannot attribute are named in a warning.
- `install_signal_guard(prog)` (console entry points): SIGINT, SIGTERM and SIGHUP wake one watcher thread
  (through signal.set_wakeup_fd), which takes the cleanup lock, removes every live temporary folder,
  prints one line and leaves with `os._exit(128 + signum)`. No
  Python exception is raised inside XLA compilation or orbax's asyncio loops, and the interpreter is not
  finalised while XLA threads run (that is what crashed with SIGSEGV on Ctrl-C).
- `write_error(exc, path)` turns a failed write (ENOSPC, EROFS, EDQUOT, EACCES, also when a library wraps
  the OSError in its own exception or message) into one `OutputWriteError` line naming cause and path.
- `dumps_strict(obj)`: JSON with numpy values converted and non-finite floats written as null, never as
  the NaN / Infinity tokens strict parsers reject.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import math
import os
import pathlib
import re
import shutil
import signal
import sys
import threading
import time
import uuid
import warnings
from typing import Any, Callable, Iterable, Iterator, Optional

MARKER = ".httm-jax-output.json"          # in every reconstruction folder we write
CHECKPOINT_MANIFEST = "httm_checkpoint.json"  # = httm_jax.checkpoint.MANIFEST_FILE (kept here: no jax import)
CHECKPOINT_FORMAT_PREFIX = "httm-jax-vggt-checkpoint/"
KINDS = ("reconstruction", "checkpoint", "evaluation")  # evaluation: an `httm-vggt eval-dataset` folder
TMP_TAG, OLD_TAG = "httm-tmp", "httm-old"


class UnsafeOutputError(ValueError):
    """A destination we refuse to write or replace (it is not ours, or it holds inputs / the working folder)."""


class OutputWriteError(OSError):
    """Writing an output failed for a reason outside the program (disk full, read-only, ...); one line."""


# ------------------------------------------------------------------------------------------ ownership
def owner_kind(folder: str | os.PathLike) -> Optional[str]:
    """"reconstruction" / "checkpoint" when `folder` is recognisably one we wrote, else None."""
    f = pathlib.Path(folder)
    if f.is_symlink() or not f.is_dir():
        return None
    m = _read_json(f / MARKER)
    if isinstance(m, dict) and m.get("kind") in KINDS:
        return m["kind"]
    c = _read_json(f / CHECKPOINT_MANIFEST)
    if isinstance(c, dict) and str(c.get("format", "")).startswith(CHECKPOINT_FORMAT_PREFIX):
        return "checkpoint"
    cams = _read_json(f / "cameras.json")                  # reconstructions written before the marker
    if isinstance(cams, dict) and "convention" in cams and "frames" in cams and (f / "predictions.npz").is_file():
        return "reconstruction"
    return None


def _read_json(p: pathlib.Path) -> Any:
    try:
        if p.is_file() and p.stat().st_size < 64 * 2**20:
            return json.loads(p.read_text())
    except (OSError, ValueError):
        pass
    return None


def write_marker(folder: str | os.PathLike, kind: str, **info: Any) -> None:
    """Mark `folder` as written by us (`kind` in KINDS): what --force may replace later."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: choose one of {KINDS}")
    (pathlib.Path(folder) / MARKER).write_text(dumps_strict({"kind": kind, "tool": "httm_jax", **info}) + "\n")


def _resolved(p: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(os.path.expanduser(os.fspath(p)))).resolve(strict=False)


def _is_within(child: pathlib.Path, parent: pathlib.Path) -> bool:
    return child == parent or parent in child.parents


def check_output_target(dst: str | os.PathLike, *, kind: str, force: bool = False,
                        inputs: Iterable[str | os.PathLike] = (), flag: str = "--force",
                        probe: bool = True) -> pathlib.Path:
    """Refuse, before any work, a destination we must not write (see the module docstring).

    inputs: source / input paths (files or folders) that must survive. Returns dst as given (a Path).
    Raises UnsafeOutputError (refused) or OutputWriteError (the parent cannot be written).
    """
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: choose one of {KINDS}")
    out = pathlib.Path(dst)
    real = _resolved(out)
    cwd = _resolved(os.getcwd())
    if _is_within(cwd, real):
        what = "is the working folder" if real == cwd else f"holds the working folder {cwd}"
        raise UnsafeOutputError(f"{out} {what}: refusing to write a {kind} there (it would replace what the "
                                "folder holds); choose a new folder")
    for src in inputs:
        s = _resolved(src)
        if _is_within(s, real):
            rel = "is" if s == real else "holds"
            raise UnsafeOutputError(f"{out} {rel} the input {src}: refusing to write the {kind} there (it would "
                                    "replace the input); choose another folder")
    if out.is_symlink():
        raise UnsafeOutputError(f"{out} is a symbolic link: refusing to replace it; give a real folder path")
    if out.exists() and not out.is_dir():
        raise UnsafeOutputError(f"{out} exists and is a file, not a folder: refusing to replace it; choose "
                                "another destination")
    if out.is_dir() and _non_empty(out):
        ours = owner_kind(out)
        if ours != kind:
            whose = f"a {ours}, not a {kind}" if ours else "not one we wrote (no httm_jax marker)"
            raise UnsafeOutputError(f"{out} is not empty and is {whose}: refusing to replace it, even with "
                                    f"{flag}; choose a new or empty folder")
        if not force:
            raise UnsafeOutputError(f"{out} already holds a {kind}: pass {flag} to replace it, or choose another "
                                    "destination")
    if probe:
        probe_writable(real.parent)
    return out


def _non_empty(folder: pathlib.Path) -> bool:
    with os.scandir(folder) as it:
        return any(True for _ in it)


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


# ------------------------------------------------------------------------------------------ write errors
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


def display_path(path: str | os.PathLike) -> str:
    """The path a user asked for: a temporary sibling `.NAME.httm-tmp-PID-X` (and what lies below it) is
    shown as NAME, the destination it would have become."""
    parts = list(pathlib.Path(path).parts)
    for i, part in enumerate(parts):
        m = _STALE.match(part)
        if m and m.group("tag") == TMP_TAG:
            return str(pathlib.Path(*parts[:i], m.group("name")))
    return str(path)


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


# ------------------------------------------------------------------------------------------ live temporaries
_LOCK = threading.RLock()
_LIVE_TEMPS: dict[pathlib.Path, None] = {}
_BACKUPS: dict[pathlib.Path, pathlib.Path] = {}       # backup -> the destination it must return to


def temp_sibling(dst: str | os.PathLike, tag: str = TMP_TAG) -> pathlib.Path:
    """A fresh hidden sibling `.NAME.TAG-PID-XXXXXXXX` of dst (same filesystem: renames are atomic)."""
    dst = pathlib.Path(dst)
    return dst.parent / f".{dst.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


_STALE = re.compile(r"^\.(?P<name>.+)\.(?P<tag>httm-tmp|httm-old|tmp|old|partial)-(?:(?P<pid>\d+)-)?[0-9A-Za-z_]+$")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(dst: str | os.PathLike) -> list[str]:
    """Remove temporaries of dst left by crashed earlier runs (their PID is gone); return notes for the user
    about the ones removed, restored and the ones we cannot attribute (named, left alone)."""
    dst = pathlib.Path(dst)
    parent = dst.parent if str(dst.parent) else pathlib.Path(".")
    notes: list[str] = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return notes
    for ent in entries:
        m = _STALE.match(ent.name)
        if not m or m.group("name") != dst.name or not ent.is_dir(follow_symlinks=False):
            continue
        p = parent / ent.name
        pid = m.group("pid")
        if pid is None:
            notes.append(f"{p} is a temporary folder of an earlier run that did not finish; remove it if no other "
                         "httm_jax run is writing there")
            continue
        if int(pid) == os.getpid() or _pid_alive(int(pid)):
            continue
        if m.group("tag") in ("httm-old", "old") and not (dst.exists() or dst.is_symlink()):
            os.rename(p, dst)                         # the crash hit between the two renames of a swap
            notes.append(f"restored {dst} from {p.name}, left by an earlier run that was stopped mid-replace")
            continue
        remove_tree(p, settle=0.0)
        notes.append(f"removed {p.name}, a temporary folder left by an earlier run (process {pid}) that was killed")
    return notes


def remove_tree(p: str | os.PathLike, settle: float = 0.3, timeout: float = 10.0) -> None:
    """Remove a folder for good, also while writer threads that a library left running still add files:
    it is renamed away and deleted again until nothing has reappeared for `settle` seconds."""
    p = pathlib.Path(p)
    deadline = time.monotonic() + timeout
    quiet_since = None
    while True:
        if p.is_symlink() or p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
        elif p.exists():
            trash = p.parent / f".{p.name}.httm-trash-{uuid.uuid4().hex[:8]}"
            try:
                os.rename(p, trash)
            except OSError:
                trash = p
            shutil.rmtree(trash, ignore_errors=True)
        if p.exists() or p.is_symlink():
            quiet_since = None
        elif quiet_since is None:
            quiet_since = time.monotonic()
        if quiet_since is not None and time.monotonic() - quiet_since >= settle:
            return
        if time.monotonic() > deadline:
            return
        time.sleep(0.02)


def _wait_threads(before: set[int], timeout: float = 10.0) -> None:
    """Join the non-daemon threads started since `before` (writer pools a library did not shut down)."""
    deadline = time.monotonic() + timeout
    for t in threading.enumerate():
        if t.ident in before or t is threading.current_thread() or t.daemon:
            continue
        t.join(max(0.0, deadline - time.monotonic()))


@contextlib.contextmanager
def atomic_dir(dst: str | os.PathLike, *, kind: str, force: bool = False,
               inputs: Iterable[str | os.PathLike] = (), on_note: Optional[Callable[[str], None]] = None,
               marker: bool | None = None) -> Iterator[pathlib.Path]:
    """Yield a temporary folder beside dst; on success it replaces dst, on any exception (or signal, with
    install_signal_guard) it is removed and dst is untouched. marker: write MARKER into it (default: for
    reconstructions; a checkpoint's manifest is its marker)."""
    inputs = list(inputs)
    out = check_output_target(dst, kind=kind, force=force, inputs=inputs, probe=False)
    real = _resolved(out)
    real.parent.mkdir(parents=True, exist_ok=True)
    for note in clean_stale(real):
        (on_note or (lambda s: warnings.warn(s, stacklevel=3)))(note)
    tmp = temp_sibling(real)
    threads_before = {t.ident for t in threading.enumerate()}
    with _LOCK:
        try:
            tmp.mkdir()
        except OSError as e:
            raise write_error(e, tmp) from None
        _LIVE_TEMPS[tmp] = None
    try:
        if marker if marker is not None else kind == "reconstruction":
            write_marker(tmp, kind)
        yield tmp
        _replace(tmp, real, kind=kind, force=force, inputs=inputs)
    except BaseException:
        _wait_threads(threads_before)
        with _LOCK:
            remove_tree(tmp)
            _LIVE_TEMPS.pop(tmp, None)
        raise


def _replace(tmp: pathlib.Path, dst: pathlib.Path, *, kind: str, force: bool, inputs) -> None:
    with _LOCK:                               # the watcher thread cannot clean up half-way through a swap
        if dst.exists() or dst.is_symlink():
            if dst.is_dir() and not dst.is_symlink() and not _non_empty(dst):
                dst.rmdir()
            else:
                check_output_target(dst, kind=kind, force=force, inputs=inputs, probe=False)  # it may have changed
                old = temp_sibling(dst, OLD_TAG)
                os.rename(dst, old)
                _BACKUPS[old] = dst
                try:
                    os.rename(tmp, dst)
                except BaseException:
                    os.rename(old, dst)
                    _BACKUPS.pop(old, None)
                    raise
                _LIVE_TEMPS.pop(tmp, None)
                _BACKUPS.pop(old, None)
                _LIVE_TEMPS[old] = None
                remove_tree(old, settle=0.0)
                _LIVE_TEMPS.pop(old, None)
                return
        os.rename(tmp, dst)
        _LIVE_TEMPS.pop(tmp, None)


def cleanup_live() -> list[pathlib.Path]:
    """Restore every destination whose swap was cut short and remove every live temporary; returns them."""
    with _LOCK:
        for old, dst in list(_BACKUPS.items()):
            if not (dst.exists() or dst.is_symlink()):
                with contextlib.suppress(OSError):
                    os.rename(old, dst)
            _BACKUPS.pop(old, None)
        gone = list(_LIVE_TEMPS)
        for p in gone:
            remove_tree(p, settle=0.2, timeout=5.0)
            _LIVE_TEMPS.pop(p, None)
    return gone


# ------------------------------------------------------------------------------------------ signals
_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP")) if s is not None)
_guard_installed = False
_wakeup: Any = None


def install_signal_guard(prog: str, *, what: Callable[[], str] = lambda: "") -> bool:
    """Handle SIGINT / SIGTERM / SIGHUP in one watcher thread: clean up, print one line, os._exit(128 + n).

    Python's C-level handler writes each signal's number to a wakeup socket (signal.set_wakeup_fd) from
    whichever thread the kernel picked, at once, even while the main thread is inside XLA compilation; the
    watcher thread blocked on that socket then takes the cleanup lock, removes every live temporary, restores
    a destination whose swap was cut short, prints one line and leaves with os._exit: no exception is raised
    inside jax / orbax, and the interpreter is not finalised while XLA threads run. The Python-level
    handlers are no-ops (so the main thread does not unwind concurrently). Signals that are ignored (nohup,
    a background job of a non-interactive shell) stay ignored. Must be called from the main thread; returns
    False (nothing installed) elsewhere. `what()` may add what was going on.
    """
    global _guard_installed
    if _guard_installed:
        return True
    if threading.current_thread() is not threading.main_thread():
        return False
    import socket

    global _wakeup
    r, w = _wakeup = socket.socketpair()            # kept alive for the process's lifetime
    w.setblocking(False)
    signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)
    for sig in _SIGNALS:
        if signal.getsignal(sig) is not signal.SIG_IGN:
            signal.signal(sig, _noop_handler)

    def watch() -> None:
        while True:
            data = r.recv(1)
            if not data:
                return
            signum = data[0]
            if signum in _SIGNALS:
                break
        name = signal.Signals(signum).name
        try:
            removed = cleanup_live()
            detail = what()
            left = "; removed the partial output" if removed else ""
            msg = f"{prog}: stopped by {name}{' ' + detail if detail else ''}{left}; nothing was written"
            if sys.stderr is not None and sys.stderr.isatty():
                sys.stderr.write("\x1b[?25h\n")     # rich hid the cursor for its progress bar
            sys.stderr.write(msg + "\n")
            sys.stderr.flush()
            if sys.stdout is not None:
                with contextlib.suppress(Exception):
                    sys.stdout.flush()
        finally:
            os._exit(128 + signum)

    threading.Thread(target=watch, name="httm-signal-guard", daemon=True).start()
    _install_unraisable_filter()
    _guard_installed = True
    return True


def _noop_handler(signum, frame) -> None:
    """The watcher thread does the work (see install_signal_guard)."""


def _install_unraisable_filter() -> None:
    """Drop the "exception ignored" reports of orbax's asyncio machinery after a failed save / restore (an
    "Event loop is closed" RuntimeError from a writer thread, a read coroutine closed with its error): the
    fault itself was already reported in one line. Everything else goes to the usual hook."""
    previous = sys.unraisablehook

    def from_io_library(exc: Optional[BaseException]) -> bool:
        seen = set()
        while exc is not None and id(exc) not in seen:
            seen.add(id(exc))
            if isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc):
                return True
            tb = exc.__traceback__
            while tb is not None:
                f = tb.tb_frame.f_code.co_filename
                if "/orbax/" in f or "/tensorstore/" in f or f"{os.sep}asyncio{os.sep}" in f:
                    return True
                tb = tb.tb_next
            exc = exc.__cause__ or exc.__context__
        return False

    def hook(unraisable) -> None:
        if from_io_library(unraisable.exc_value):
            return
        previous(unraisable)

    sys.unraisablehook = hook


# ------------------------------------------------------------------------------------------ quiet libraries
class _OrbaxTaskNoise(logging.Filter):
    """Drops asyncio's "Task exception was never retrieved" records of orbax / tensorstore tasks: after a
    failed save or restore (reported by us in one line) the sibling tasks' errors are logged when they are
    garbage-collected, with a traceback each. Other asyncio records pass."""

    def filter(self, record: logging.LogRecord) -> bool:
        msg = str(record.msg)
        if "never retrieved" not in msg and "was destroyed but it is pending" not in msg:
            return True
        text = record.getMessage() + " " + repr(getattr(record, "args", ""))
        ctx = getattr(record, "exc_info", None)
        if ctx and ctx[2] is not None:
            tb = ctx[2]
            while tb is not None:
                text += " " + tb.tb_frame.f_code.co_filename
                tb = tb.tb_next
        return not ("orbax" in text or "tensorstore" in text or "TensorStore" in text)


_TASK_NOISE = _OrbaxTaskNoise()


def install_orbax_noise_filter() -> None:
    """Keep orbax's leftover-task reports off the console for good (idempotent); see _OrbaxTaskNoise."""
    lg = logging.getLogger("asyncio")
    if _TASK_NOISE not in lg.filters:
        lg.addFilter(_TASK_NOISE)


@contextlib.contextmanager
def quiet_async_logs():
    """Keep asyncio's "Task exception was never retrieved" dumps (orbax / tensorstore futures that failed
    after the first error) off the console while an expected fault is reported in one line."""
    install_orbax_noise_filter()
    lg = logging.getLogger("asyncio")
    old = lg.level
    lg.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        lg.setLevel(old)


# ------------------------------------------------------------------------------------------ strict JSON
def json_safe(obj: Any) -> Any:
    """numpy scalars / arrays -> Python; non-finite floats -> None; tuples -> lists; Paths -> str."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    tolist = getattr(obj, "tolist", None)                 # numpy arrays and scalars
    if tolist is not None:
        return json_safe(tolist())
    return str(obj)


def dumps_strict(obj: Any, **kwargs: Any) -> str:
    """json.dumps that never writes NaN / Infinity (they become null; see json_safe)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kwargs)


__all__ = ["MARKER", "UnsafeOutputError", "OutputWriteError", "owner_kind", "write_marker", "check_output_target",
           "probe_writable", "write_errno", "write_error", "display_path", "install_orbax_noise_filter", "temp_sibling", "clean_stale", "remove_tree",
           "atomic_dir", "cleanup_live", "install_signal_guard", "quiet_async_logs", "json_safe", "dumps_strict"]
