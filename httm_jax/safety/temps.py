"""Temporary siblings of an output (`.NAME.httm-tmp-PID-X`), the registry of the live ones (removed by the
signal guard), removal that outlasts writer threads, and the cleanup of what a killed earlier run left.

Every temporary name carries the PID of the process that made it, so a later run can tell a leftover of a
dead process (removed) from the work of a live one (left alone). Names nest: removing `.ck.httm-tmp-7-ab`
renames it to `..ck.httm-tmp-7-ab.httm-trash-7-cd` first; both belong to destination `ck` and process 7.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re
import shutil
import threading
import time
import uuid
from typing import Optional

TMP_TAG, OLD_TAG, TRASH_TAG = "httm-tmp", "httm-old", "httm-trash"

_LOCK = threading.RLock()
_LIVE_TEMPS: dict[pathlib.Path, None] = {}
_BACKUPS: dict[pathlib.Path, pathlib.Path] = {}       # backup -> the destination it must return to
_ON_STOP: dict[object, object] = {}                     # key -> what the signal guard calls after the cleanup
_STOP_NOTES: list[str] = []                             # what those calls said the stopped run left

_STALE = re.compile(r"^\.(?P<name>.+)\.(?P<tag>httm-tmp|httm-old|httm-trash|tmp|old|partial)-(?:(?P<pid>\d+)-)?"
                    r"[0-9A-Za-z_]+$")


def temp_sibling(dst: str | os.PathLike, tag: str = TMP_TAG) -> pathlib.Path:
    """A fresh hidden sibling `.NAME.TAG-PID-XXXXXXXX` of dst (same filesystem: renames are atomic)."""
    dst = pathlib.Path(dst)
    return dst.parent / f".{dst.name}.{tag}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def parse_temp_name(name: str) -> Optional[tuple[str, str, Optional[int]]]:
    """A temporary's file name -> (destination name, outermost tag, pid), unwrapping nested temporaries
    (a trash folder of a temporary folder); None for any other name."""
    m = _STALE.match(name)
    if not m:
        return None
    tag, pid = m.group("tag"), m.group("pid")
    inner = m.group("name")
    while True:
        n = _STALE.match(inner)
        if not n:
            break
        pid = pid or n.group("pid")
        inner = n.group("name")
    return inner, tag, int(pid) if pid is not None else None


def display_path(path: str | os.PathLike) -> str:
    """The path a user asked for: a temporary sibling `.NAME.httm-tmp-PID-X` (and what lies below it) is
    shown as NAME, the destination it would have become."""
    parts = list(pathlib.Path(path).parts)
    for i, part in enumerate(parts):
        parsed = parse_temp_name(part)
        if parsed and parsed[1] == TMP_TAG:
            return str(pathlib.Path(*parts[:i], parsed[0]))
    return str(path)


def register(p: pathlib.Path) -> None:
    """Mark p as a live temporary of this process (the signal guard removes it)."""
    with _LOCK:
        _LIVE_TEMPS[p] = None


def unregister(p: pathlib.Path) -> None:
    with _LOCK:
        _LIVE_TEMPS.pop(p, None)


def on_stop(key: object, fn) -> None:
    """Have the signal guard call fn() after it removed the live temporaries (e.g. take back a new output
    folder that holds nothing yet); `off_stop(key)` when that is no longer wanted. A non-empty string fn()
    returns says what the stopped run left (`stop_notes`), in the guard's line instead of "nothing was
    written"."""
    with _LOCK:
        _ON_STOP[key] = fn


def off_stop(key: object) -> None:
    with _LOCK:
        _ON_STOP.pop(key, None)


def stop_notes() -> list[str]:
    """The notes the on_stop functions returned in the last cleanup_live (what a stopped run left)."""
    with _LOCK:
        return list(_STOP_NOTES)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(dst: str | os.PathLike) -> list[str]:
    """Remove temporaries of dst (folders and files, trash folders included) left by crashed earlier runs
    (their PID is gone); return notes for the user about the ones removed, restored and the ones we cannot
    attribute (named, left alone)."""
    dst = pathlib.Path(dst)
    parent = dst.parent if str(dst.parent) else pathlib.Path(".")
    notes: list[str] = []
    try:
        entries = list(os.scandir(parent))
    except OSError:
        return notes
    for ent in entries:
        parsed = parse_temp_name(ent.name)
        if not parsed or parsed[0] != dst.name:
            continue
        _, tag, pid = parsed
        p = parent / ent.name
        if pid is None:
            if ent.is_dir(follow_symlinks=False):
                notes.append(f"{p} is a temporary folder of an earlier run that did not finish; remove it if no "
                             "other httm_jax run is writing there")
            continue
        if pid == os.getpid() or _pid_alive(pid):
            continue
        if tag in (OLD_TAG, "old") and ent.is_dir(follow_symlinks=False) and not (dst.exists() or dst.is_symlink()):
            os.rename(p, dst)                         # the crash hit between the two renames of a swap
            notes.append(f"restored {dst} from {p.name}, left by an earlier run that was stopped mid-replace")
            continue
        remove_tree(p, settle=0.0)
        notes.append(f"removed {p.name}, a temporary left by an earlier run (process {pid}) that was killed")
    return notes


def remove_tree(p: str | os.PathLike, settle: float = 0.3, timeout: float = 10.0) -> None:
    """Remove a folder (or file) for good, also while writer threads that a library left running still add
    files: it is renamed to a trash sibling (named with our PID, so a later run can attribute it) and
    deleted, again and again, until neither it nor the trash has reappeared for `settle` seconds."""
    p = pathlib.Path(p)
    deadline = time.monotonic() + timeout
    quiet_since = None
    trashes: list[pathlib.Path] = []
    while True:
        if p.is_symlink() or p.is_file():
            with contextlib.suppress(OSError):
                p.unlink()
        elif p.exists():
            trash = temp_sibling(p, TRASH_TAG)
            try:
                os.rename(p, trash)
                trashes.append(trash)
            except OSError:
                trash = p
            shutil.rmtree(trash, ignore_errors=True)
        for t in trashes:
            if t.exists():
                shutil.rmtree(t, ignore_errors=True)
        if p.exists() or p.is_symlink() or any(t.exists() for t in trashes):
            quiet_since = None
        elif quiet_since is None:
            quiet_since = time.monotonic()
        if quiet_since is not None and time.monotonic() - quiet_since >= settle:
            return
        if time.monotonic() > deadline:
            return
        time.sleep(0.02)


def wait_threads(before: set[int], timeout: float = 10.0) -> None:
    """Join the non-daemon threads started since `before` (writer pools a library did not shut down)."""
    deadline = time.monotonic() + timeout
    for t in threading.enumerate():
        if t.ident in before or t is threading.current_thread() or t.daemon:
            continue
        t.join(max(0.0, deadline - time.monotonic()))


def cleanup_live() -> list[pathlib.Path]:
    """Restore every destination whose swap was cut short, remove every live temporary (returned), then run
    what on_stop registered."""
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
        _STOP_NOTES.clear()
        for key, fn in list(_ON_STOP.items()):
            with contextlib.suppress(Exception):
                note = fn()
                if isinstance(note, str) and note:
                    _STOP_NOTES.append(note)
            _ON_STOP.pop(key, None)
    return gone
