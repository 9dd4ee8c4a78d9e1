"""JAX's persistent compilation cache for the commands and `run.reconstruct`: the second run of the same shapes
reads its executables from disk instead of compiling them again (VGGT-1B's forward pass is minutes of XLA time).

Where: $HTTM_JAX_COMPILE_CACHE if it names a folder, else `compile-cache/` in the project's cache folder
(httm_jax.weights.hub.cache_dir(): $HTTM_JAX_CACHE, else ~/.cache/httm_jax). Off: HTTM_JAX_COMPILE_CACHE=0
(or off / false / no), or `--no-compile-cache` on the command line. A cache the user set up already
(`jax_compilation_cache_dir`, JAX_COMPILATION_CACHE_DIR) is left as it is. Two processes may share the folder:
JAX names each entry by the hash of its program and writes it whole, and a damaged entry is compiled again.
"""

from __future__ import annotations

import os
import pathlib

ENV = "HTTM_JAX_COMPILE_CACHE"
_OFF = {"0", "off", "false", "no", "none"}


def cache_folder() -> pathlib.Path | None:
    """The folder this process would cache compiled programs in, or None when the cache is turned off."""
    value = os.environ.get(ENV, "").strip()
    if value.lower() in _OFF:
        return None
    if value:
        return pathlib.Path(os.path.expanduser(value))
    from httm_jax.weights.hub import cache_dir

    return cache_dir() / "compile-cache"


def enable_compile_cache(enabled: bool = True) -> pathlib.Path | None:
    """Turn on JAX's persistent compilation cache in `cache_folder()` (before the first compile; idempotent)
    and return the folder in use, or None when off (enabled=False, HTTM_JAX_COMPILE_CACHE=0) or when the
    folder cannot be created (then compiling simply is not cached)."""
    import jax

    current = jax.config.jax_compilation_cache_dir
    if current:
        return pathlib.Path(current)                         # the user's own cache (or ours, already set)
    folder = cache_folder() if enabled else None
    if folder is None:
        return None
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    # every program of a run counts (the heads' steps compile in well under a second each)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder
