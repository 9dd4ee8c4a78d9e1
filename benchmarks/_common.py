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


def setup_jax(precision: str | None = "highest", cache: bool = True) -> None:
    """Matmul precision (None: jax's default stays) and a persistent compile cache inside the work tree; call
    before the first jit."""
    import jax

    if precision is not None:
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


def _unavailable(*args, **kwargs):
    raise RuntimeError("this package is not installed (a stand-in was imported for the model classes)")


def _passthrough(it=None, *args, **kwargs):
    return it


# Imported at module level by the PyTorch reference model files (official VGGT, FastVGGT) but not used by
# their forward pass: huggingface_hub (a mixin base class), einops (track head modules), tqdm (FastVGGT's
# attention file). Module name -> the attributes its stand-in holds.
REFERENCE_STAND_INS = {
    "huggingface_hub": {"PyTorchModelHubMixin": type("PyTorchModelHubMixin", (), {})},
    "einops": {"rearrange": _unavailable, "repeat": _unavailable, "reduce": _unavailable},
    "tqdm": {"tqdm": _passthrough},
    "tqdm.std": {"tqdm": _passthrough},
}


def install_stand_ins(stand_ins: dict = REFERENCE_STAND_INS) -> list[str]:
    """Puts a stand-in module into sys.modules for each name in `stand_ins` that does not import (a dotted
    name also becomes an attribute of its parent, listed first). -> the names stood in for, in order."""
    import importlib
    import types

    done = []
    for name, attrs in stand_ins.items():
        try:
            importlib.import_module(name)
        except ImportError:
            stub = types.ModuleType(name)
            stub.__dict__.update(attrs)
            sys.modules[name] = stub
            if "." in name:
                parent, child = name.rsplit(".", 1)
                setattr(sys.modules[parent], child, stub)
            done.append(name)
    return done
