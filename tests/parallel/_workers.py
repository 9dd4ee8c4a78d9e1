"""The fake-device worker processes of the multi-device tests (test_sharding.py, test_ring.py).

A CPU jax fakes several devices only when XLA_FLAGS says so before jax starts, and the pytest process has
already started jax with one. So a test runs its own file as a script in a subprocess (`run_worker`:
`python FILE FLAG OUT.json ARGS...`); the script hands FLAG to its worker function (`serve`), which sets jax
up with the fake devices (`worker_jax`), runs its cases and writes the results as JSON for the tests to
assert on. This module imports no jax: a worker imports it only after `worker_jax` has set the device count.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
from typing import Callable

ROOT = pathlib.Path(__file__).resolve().parents[2]


def worker_jax(num_devices: int):
    """In a worker, before anything imports jax: jax set up as in every test process (tests/_jax_env.py: CPU,
    fp32 at the highest matmul precision) with `num_devices` fake CPU devices. Returns the jax module."""
    tests = str(ROOT / "tests")
    if tests not in sys.path:
        sys.path.insert(0, tests)
    from _jax_env import configure_jax

    return configure_jax(num_devices)


def serve(workers: dict[str, Callable[..., None]]) -> None:
    """The script side of a test file (call it under `if __name__ == "__main__":`): `FILE FLAG OUT ARGS...`
    runs workers[FLAG](OUT, *ARGS) with the repository root on the path and exits; an unknown FLAG is an
    error naming the known ones."""
    if len(sys.argv) < 3 or sys.argv[1] not in workers:
        raise SystemExit(f"usage: python {sys.argv[0]} {{{' | '.join(workers)}}} OUT.json [ARGS...]")
    sys.path.insert(0, str(ROOT))
    workers[sys.argv[1]](*sys.argv[2:])
    sys.exit(0)


def run_worker(script: str, flag: str, out: pathlib.Path, *args: str, timeout_s: float) -> dict:
    """Run `script FLAG OUT ARGS...` in a subprocess from the repository root (on its PYTHONPATH, so this
    checkout is imported; no inherited XLA_FLAGS, the worker sets its own) and return the JSON it wrote to
    `out`; a failed worker fails the test with the tail of its output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, script, flag, str(out), *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout_s)
    assert proc.returncode == 0, (f"{pathlib.Path(script).name} {flag} failed:\n{proc.stdout[-3000:]}\n"
                                  f"{proc.stderr[-6000:]}")
    return json.loads(pathlib.Path(out).read_text())
