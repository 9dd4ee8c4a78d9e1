"""Shared helpers of the benchmark scripts: timing, tables, JSON, the machine's description."""

from __future__ import annotations

import os
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout without installing
    sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"
FRAMES = ROOT / "benchmarks" / "frames"

# timing, the machine's description and tables: one copy, in the package (what `httm-vggt bench` runs)
from httm_jax.run.bench import machine, print_table, time_fn  # noqa: E402,F401


def setup_jax(precision: str = "highest", cache: bool = True) -> None:
    """Matmul precision and a persistent compile cache inside the work tree; call before the first jit."""
    import jax

    jax.config.update("jax_default_matmul_precision", precision)
    if cache:
        jax.config.update("jax_compilation_cache_dir", str(ROOT / ".jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def write_result(obj: dict, path: str | os.PathLike | None, default_name: str) -> pathlib.Path:
    """Strict JSON at `path` (default: benchmarks/results/default_name; see httm_jax.io.jsonfile), announced."""
    from httm_jax.io.jsonfile import write_json

    p = write_json(obj, path or RESULTS / default_name, default_name)
    print(f"\nwrote {p}")
    return p
