"""load_pretrained without a sharding puts the params on the default device: the `jax.default_device` in force,
else the first device (the GPU of a GPU machine), where `jax.jit(model.apply)(params, images)` then runs.

Two devices need XLA_FLAGS before jax starts, so the checks run in a subprocess: this file run as a script
(`python tests/weights/test_checkpoint_placement.py --worker CKPT OUT.json`) with 2 fake CPU devices, the second set as
the default device for part of it; it writes the devices it saw as JSON for the tests below.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _worker(ckpt: str, out: str) -> None:
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # tests/: _jax_env
    from _jax_env import configure_jax

    jax = configure_jax(num_devices=2)
    import jax.numpy as jnp

    from httm_jax.weights.checkpoint import default_device
    from httm_jax.weights.load import load_pretrained

    def devices(tree):
        return sorted({d.id for leaf in jax.tree_util.tree_leaves(tree) for d in leaf.devices()})

    res = {"devices": len(jax.devices()), "default": default_device().id}
    _, params = load_pretrained(ckpt, verify=False)
    res["params_plain"] = devices(params)
    second = jax.devices()[1]
    with jax.default_device(second):
        res["default_in_context"] = default_device().id
        model, params = load_pretrained(ckpt, verify=False)
        res["params_in_context"] = devices(params)
        images = jnp.zeros((1, 2, 70, 98, 3), jnp.float32)
        out_tree = jax.jit(model.apply)(params, images)
        res["outputs_in_context"] = devices(out_tree)
    explicit = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    with jax.default_device(second):
        _, params = load_pretrained(ckpt, sharding=explicit, verify=False)
    res["params_explicit"] = devices(params)
    with jax.default_device("cpu"):
        res["default_platform_name"] = default_device().id
    pathlib.Path(out).write_text(json.dumps(res))


if __name__ == "__main__" and len(sys.argv) == 4 and sys.argv[1] == "--worker":
    sys.path.insert(0, str(ROOT))
    _worker(sys.argv[2], sys.argv[3])
    sys.exit(0)


import pytest  # noqa: E402

pytestmark = pytest.mark.slow  # one worker subprocess with two fake devices


@pytest.fixture(scope="module")
def seen(tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("placement") / "result.json"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, __file__, "--worker", str(tiny_checkpoint), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"placement worker failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return json.loads(out.read_text())


def test_params_land_on_the_first_device_by_default(seen):
    assert seen["devices"] == 2
    assert seen["default"] == 0 and seen["params_plain"] == [0]


def test_params_follow_the_default_device_in_force(seen):
    assert seen["default_in_context"] == 1
    assert seen["params_in_context"] == [1]
    assert seen["outputs_in_context"] == [1]       # the jitted forward runs where the params are


def test_an_explicit_sharding_wins(seen):
    assert seen["params_explicit"] == [0]


def test_a_platform_name_as_default_device(seen):
    assert seen["default_platform_name"] == 0
