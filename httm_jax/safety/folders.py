"""Output folders (a reconstruction, a checkpoint): which ones we may replace, and the atomic write.

- `check_output_target(dst, kind=..., force=..., inputs=...)` is called before any work. It refuses a
  destination that is the working folder or lies above it, that is, holds or lies above an input / source
  path, that is a file or a symlink, or that is a non-empty folder not written by us (no marker: a
  reconstruction holds `MARKER`, a checkpoint its `httm_checkpoint.json`). `--force` replaces only a folder
  of ours of the same kind, and only when it holds nothing but what we wrote there (the marker lists it; a
  file the user added is named in the refusal). It also probes that the parent folder can be written.
- `atomic_dir(dst, ...)` yields a temporary sibling `.NAME.httm-tmp-PID-XXXXXXXX`; on success the marker
  records what it holds and it replaces dst (the swap holds the cleanup lock, so a signal can never leave
  dst missing); on any exception it is removed, after waiting for writer threads that a library left
  running (orbax / tensorstore). Temporaries of a crashed earlier run (their PID no longer alive) are
  removed when the next run writes the same destination; ones we cannot attribute are named in a warning.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import threading
import warnings
from typing import Any, Callable, Iterable, Iterator, Optional

from httm_jax.safety import temps
from httm_jax.safety.errors import UnsafeOutputError, write_error
from httm_jax.safety.files import is_ours, probe_writable
from httm_jax.safety.strict_json import dumps_strict

MARKER = ".httm-jax-output.json"          # in every reconstruction folder we write
CHECKPOINT_MANIFEST = "httm_checkpoint.json"  # = httm_jax.weights.checkpoint.MANIFEST_FILE (kept here: no jax import)
CHECKPOINT_FORMAT_PREFIX = "httm-jax-vggt-checkpoint/"
KINDS = ("reconstruction", "checkpoint", "evaluation")  # evaluation: an `httm-vggt eval-dataset` folder
# What a folder of each kind may hold when its marker does not list its entries (an evaluation folder grows
# scene by scene; a checkpoint's manifest is its marker).
KNOWN_ENTRIES = {
    "reconstruction": frozenset({MARKER, "predictions.npz", "points.ply", "cameras.json", "preview.png", "sparse",
                                 "images", "scene.glb", "viewer.html"}),
    "checkpoint": frozenset({MARKER, "config.json", CHECKPOINT_MANIFEST, "params"}),
    "evaluation": frozenset({MARKER, "results.json", "table.md", "runs"}),   # runs/: one marked folder a scene
}


# ------------------------------------------------------------------------------------------ ownership
def owner_kind(folder: str | os.PathLike) -> Optional[str]:
    """A kind of KINDS when `folder` is recognisably one we wrote, else None."""
    f = pathlib.Path(folder)
    if f.is_symlink() or not f.is_dir():
        return None
    m = _read_json(f / MARKER)
    if isinstance(m, dict) and m.get("kind") in KINDS:
        return m["kind"]
    c = _read_json(f / CHECKPOINT_MANIFEST)
    if isinstance(c, dict) and str(c.get("format", "")).startswith(CHECKPOINT_FORMAT_PREFIX):
        return "checkpoint"
    return None


def foreign_entries(folder: str | os.PathLike, kind: str) -> list[str]:
    """Names in a folder of ours that we did not write there: not listed in its marker (or, without a list,
    not among KNOWN_ENTRIES), and not a file carrying our signature (httm_jax.safety.files.is_ours)."""
    f = pathlib.Path(folder)
    m = _read_json(f / MARKER)
    listed = m.get("entries") if isinstance(m, dict) else None
    ours = set(listed) | {MARKER} if isinstance(listed, list) else set(KNOWN_ENTRIES[kind])
    return sorted(n for n in os.listdir(f) if n not in ours and not is_ours(f / n))


def _read_json(p: pathlib.Path) -> Any:
    try:
        if p.is_file() and p.stat().st_size < 64 * 2**20:
            return json.loads(p.read_text())
    except (OSError, ValueError):
        pass
    return None


def write_marker(folder: str | os.PathLike, kind: str, entries: Optional[Iterable[str]] = None,
                 **info: Any) -> None:
    """Mark `folder` as written by us (`kind` in KINDS): what --force may replace later. entries: the names
    we wrote there (all of them: anything else found later is the user's)."""
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: choose one of {KINDS}")
    if entries is not None:
        info["entries"] = sorted(set(entries) | {MARKER})
    (pathlib.Path(folder) / MARKER).write_text(dumps_strict({"kind": kind, "tool": "httm_jax", **info}) + "\n")


def _resolved(p: str | os.PathLike) -> pathlib.Path:
    return pathlib.Path(os.path.abspath(os.path.expanduser(os.fspath(p)))).resolve(strict=False)


def _is_within(child: pathlib.Path, parent: pathlib.Path) -> bool:
    return child == parent or parent in child.parents


def check_output_target(dst: str | os.PathLike, *, kind: str, force: bool = False,
                        inputs: Iterable[str | os.PathLike] = (), flag: str = "--force",
                        probe: bool = True) -> pathlib.Path:
    """Refuse, before any work, a destination folder we must not write (see the module docstring).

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
        foreign = foreign_entries(out, kind)
        if foreign:
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise UnsafeOutputError(f"{out} is a {kind} of ours but also holds {shown}, which we did not write: "
                                    f"refusing to replace it, even with {flag} (it would delete them); move "
                                    "them out or choose another folder")
    if probe:
        probe_writable(real.parent)
    return out


def _non_empty(folder: pathlib.Path) -> bool:
    with os.scandir(folder) as it:
        return any(True for _ in it)


# ------------------------------------------------------------------------------------------ atomic folder
@contextlib.contextmanager
def atomic_dir(dst: str | os.PathLike, *, kind: str, force: bool = False,
               inputs: Iterable[str | os.PathLike] = (), on_note: Optional[Callable[[str], None]] = None,
               marker: bool | None = None) -> Iterator[pathlib.Path]:
    """Yield a temporary folder beside dst; on success it replaces dst, on any exception (or signal, with
    install_signal_guard) it is removed and dst is untouched. marker: write MARKER into it (default: for
    reconstructions; a checkpoint's manifest is its marker), listing at the end every entry written."""
    inputs = list(inputs)
    out = check_output_target(dst, kind=kind, force=force, inputs=inputs, probe=False)
    real = _resolved(out)
    real.parent.mkdir(parents=True, exist_ok=True)
    for note in temps.clean_stale(real):
        (on_note or (lambda s: warnings.warn(s, stacklevel=3)))(note)
    tmp = temps.temp_sibling(real)
    threads_before = {t.ident for t in threading.enumerate()}
    with temps._LOCK:
        try:
            tmp.mkdir()
        except OSError as e:
            raise write_error(e, tmp) from None
        temps.register(tmp)
    with_marker = marker if marker is not None else kind == "reconstruction"
    try:
        if with_marker:
            write_marker(tmp, kind)
        yield tmp
        if with_marker:
            write_marker(tmp, kind, entries=os.listdir(tmp))
        _replace(tmp, real, kind=kind, force=force, inputs=inputs)
    except BaseException:
        temps.wait_threads(threads_before)
        with temps._LOCK:
            temps.remove_tree(tmp)
            temps.unregister(tmp)
        raise


def _replace(tmp: pathlib.Path, dst: pathlib.Path, *, kind: str, force: bool, inputs) -> None:
    with temps._LOCK:                         # the watcher thread cannot clean up half-way through a swap
        if dst.exists() or dst.is_symlink():
            if dst.is_dir() and not dst.is_symlink() and not _non_empty(dst):
                dst.rmdir()
            else:
                check_output_target(dst, kind=kind, force=force, inputs=inputs, probe=False)  # it may have changed
                old = temps.temp_sibling(dst, temps.OLD_TAG)
                os.rename(dst, old)
                temps._BACKUPS[old] = dst
                try:
                    os.rename(tmp, dst)
                except BaseException:
                    os.rename(old, dst)
                    temps._BACKUPS.pop(old, None)
                    raise
                temps.unregister(tmp)
                temps._BACKUPS.pop(old, None)
                temps.register(old)
                temps.remove_tree(old, settle=0.0)
                temps.unregister(old)
                return
        os.rename(tmp, dst)
        temps.unregister(tmp)
