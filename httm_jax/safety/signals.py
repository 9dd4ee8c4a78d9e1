"""Clean exits on Ctrl-C / SIGTERM / SIGHUP (`install_signal_guard`), and keeping orbax's leftover asyncio
reports off the console after a fault we already reported in one line."""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from typing import Any, Callable, Optional

from httm_jax.safety.temps import cleanup_live, stop_notes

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
            kept = "; ".join(stop_notes()) or "nothing was written"
            msg = f"{prog}: stopped by {name}{' ' + detail if detail else ''}{left}; {kept}"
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


