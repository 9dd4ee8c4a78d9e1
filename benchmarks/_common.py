"""Shared helpers of the benchmark scripts: timing, tables, JSON, the machine's description."""

from __future__ import annotations

import json
import os
import pathlib
import platform
import statistics
import sys
import time
from typing import Any, Callable, Sequence

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout without installing
    sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"
FRAMES = ROOT / "benchmarks" / "frames"


def setup_jax(precision: str = "highest", cache: bool = True) -> None:
    """Matmul precision and a persistent compile cache inside the work tree; call before the first jit."""
    import jax

    jax.config.update("jax_default_matmul_precision", precision)
    if cache:
        jax.config.update("jax_compilation_cache_dir", str(ROOT / ".jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def block(x: Any) -> Any:
    import jax

    return jax.block_until_ready(x)


def time_fn(fn: Callable[[], Any], repeats: int = 3, warmup: int = 1) -> dict:
    """Median / min wall time of `fn()` (which must return jax arrays), after `warmup` calls."""
    first = None
    for i in range(warmup):
        t0 = time.perf_counter()
        block(fn())
        if i == 0:
            first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        block(fn())
        times.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(times), "min_s": min(times), "repeats": repeats,
            "first_call_s": first}


def machine() -> dict:
    import jax

    dev = jax.devices()[0]
    return {
        "backend": jax.default_backend(),
        "device": getattr(dev, "device_kind", str(dev)),
        "num_devices": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
    }


def print_table(rows: Sequence[dict], columns: Sequence[str], title: str = "") -> None:
    if title:
        print(f"\n{title}")
    cells = [[_fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(x[i]) for x in cells)) if cells else len(c) for i, c in enumerate(columns)]
    print("  ".join(c.rjust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for x in cells:
        print("  ".join(v.rjust(w) for v, w in zip(x, widths)))


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def write_json(obj: dict, path: str | os.PathLike | None, default_name: str) -> pathlib.Path:
    p = pathlib.Path(path) if path else RESULTS / default_name
    if p.suffix != ".json":
        p = p / default_name
    p.parent.mkdir(parents=True, exist_ok=True)
    from httm_jax.safety import dumps_strict   # strict JSON: non-finite numbers become null

    p.write_text(dumps_strict(obj, indent=1))
    print(f"\nwrote {p}")
    return p
