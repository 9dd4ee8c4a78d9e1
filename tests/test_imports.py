"""The layering of the package: no import cycle, and every import points down (docs/ARCHITECTURE.md).

Layers, bottom to top (a module may import its own layer and the layers below it, never above):
  0  httm_jax.utils, httm_jax.safety                  numpy / stdlib helpers, the accelerator query (utils.backend)
  1  httm_jax.kernels                                 Pallas kernels
  2  httm_jax.ops                                     pure HTTM / attention ops (dispatch to the kernels)
  3  httm_jax.models, httm_jax.aot                    the Flax port of VGGT; the deviceless GPU compile
  4  httm_jax.weights, httm_jax.io                    checkpoints in and out; files a reconstruction is written to
  5  httm_jax.parallel                                frame mesh, sharded / distributed forward, memory plans
  6  httm_jax.run                                     frames in, one compile-and-run path, the Reconstruction
  7  httm_jax.eval                                    datasets, protocols, eval-dataset, study
  8  httm_jax.cli, httm_jax (the package's lazy names)  the `httm-vggt` command
  9  convert                                          `httm-vggt-convert`: imports httm_jax, never imported by it
The graph holds every `import` in the source, module level or inside a function, so a deferred import
cannot hide an upward arrow.
"""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("httm_jax", "convert")
LAYER_OF_PREFIX = (
    ("httm_jax.utils", 0), ("httm_jax.safety", 0),
    ("httm_jax.kernels", 1),
    ("httm_jax.ops", 2),
    ("httm_jax.models", 3), ("httm_jax.aot", 3),
    ("httm_jax.weights", 4), ("httm_jax.io", 4),
    ("httm_jax.parallel", 5),
    ("httm_jax.run", 6),
    ("httm_jax.eval", 7),
    ("httm_jax.cli", 8),
    ("convert", 9),
)


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def _resolve(name: str, modules: dict) -> str | None:
    """The project module `name` refers to (a module, or the package of an imported attribute)."""
    while name and name not in modules:
        name = name.rpartition(".")[0]
    return name or None


def _imports(mod: str, path: pathlib.Path, modules: dict) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    found = set()
    for node in ast.walk(tree):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = mod.split(".") if is_pkg else mod.split(".")[:-1]
                anchor = anchor[:len(anchor) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            names = [f"{base}.{a.name}" for a in node.names] + [base]
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None)) ==
              "import_module" and node.args and isinstance(node.args[0], ast.Constant)):
            names = [str(node.args[0].value)]
        for name in names:
            target = _resolve(name, modules)
            if target and target != mod:
                found.add(target)
    return found


def _graph():
    modules = _modules()
    return modules, {m: _imports(m, p, modules) for m, p in modules.items()}


def _layer(mod: str) -> int:
    if mod == "httm_jax":
        return 8
    for prefix, layer in LAYER_OF_PREFIX:
        if mod == prefix or mod.startswith(prefix + "."):
            return layer
    raise AssertionError(f"{mod} is in no layer: add its package to LAYER_OF_PREFIX")


def _is_package_edge(src: str, dst: str) -> bool:
    """An import of a package's own __init__ by one of its modules (e.g. `from httm_jax.ops import aggregate`
    resolves to the package first): not an arrow between modules."""
    return src.startswith(dst + ".")


def test_no_import_cycle():
    _, graph = _graph()
    edges = {m: {d for d in ds if not _is_package_edge(m, d)} for m, ds in graph.items()}
    state, stack = {}, []

    def visit(m):
        state[m] = "open"
        stack.append(m)
        for d in sorted(edges[m]):
            if state.get(d) == "open":
                cycle = stack[stack.index(d):] + [d]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if d not in state:
                visit(d)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m)


def test_every_import_points_down():
    _, graph = _graph()
    upward = [f"{m} (layer {_layer(m)}) imports {d} (layer {_layer(d)})"
              for m, ds in sorted(graph.items()) for d in sorted(ds)
              if _layer(d) > _layer(m) and not _is_package_edge(m, d)]
    assert not upward, "imports that point up:\n" + "\n".join(upward)


def test_every_module_has_a_layer():
    modules, _ = _graph()
    for m in modules:
        _layer(m)


def test_convert_is_imported_by_nothing_in_httm_jax():
    _, graph = _graph()
    bad = [(m, d) for m, ds in graph.items() for d in ds if m.startswith("httm_jax") and d.startswith("convert")]
    assert not bad, bad


def test_ops_and_kernels_never_import_models():
    _, graph = _graph()
    bad = [(m, d) for m, ds in graph.items() for d in ds
           if m.startswith(("httm_jax.ops", "httm_jax.kernels")) and d.startswith("httm_jax.models")]
    assert not bad, bad


@pytest.mark.slow
def test_every_module_imports_in_a_fresh_interpreter_bottom_up():
    """Import every module, lowest layer first (each in its own fresh interpreter would cost seconds apiece;
    one interpreter importing bottom-up fails the same way on a cycle that bites at import time)."""
    modules, graph = _graph()
    order = sorted(modules, key=lambda m: (_layer(m), m.count("."), m))
    script = "import importlib\nfor m in %r:\n    importlib.import_module(m)\n" % (order,)
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"},
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
