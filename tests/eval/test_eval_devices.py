"""eval-dataset --devices 2 on fake CPU devices: the rule of docs/EVAL_SCANNET.md ("a sharded run gives the
numbers of one device under the protocol's method config") measured on the tiny model.

- the forward pass (httm_jax.eval.runner.forward) of 4 frames over 2 devices equals one device for dense, and
  for HTTM when a device's 2 frames are a multiple of the temporal block (1, 2); with a block that does not
  divide them (3, 4: the sharded path forms one group per device, one device one group of 3 or 4) the
  predictions differ by percents, which is why eval-dataset refuses those;
- `httm-vggt eval-dataset nrgbd --devices 2` writes the rows of --devices 1 (dense), and refuses HTTM's.

jax reads the device count when it starts and the test process already started it with one device, so the
work runs in a subprocess: this file run as a script with 2 fake CPU devices (as tests/parallel does).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
DEVICES = 2
FRAMES = 4


def _worker(out_path: str, checkpoint: str, data: str) -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from _jax_env import configure_jax

    configure_jax(DEVICES)
    import contextlib
    import io

    import numpy as np

    from httm_jax.cli import main
    from httm_jax.eval import runner
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.run import frames_from_array

    res: dict = {"forward": {}}
    config, params = runner.load_model(checkpoint, "float32")
    rng = np.random.default_rng(0)
    frames = frames_from_array((rng.uniform(size=(FRAMES, 126, 168, 3)) * 255).astype(np.uint8),
                               [str(i) for i in range(FRAMES)])
    cases = {"dense": None, **{f"httm block {n}": HTTMConfig(spatial_block=16, temporal_block=n) for n in (1, 2, 3, 4)}}
    for name, merge in cases.items():
        m = runner.Method(name, merge, name)
        one, _ = runner.forward(frames, config, params, m, devices=1)
        # beside the rule: the sharded path itself (ShardedForward) runs blocks 3 and 4, one group per device
        two, info = runner.forward(frames, config, params, m, devices=DEVICES) if merge is None or \
            (FRAMES // DEVICES) % merge.temporal_block == 0 else _sharded_anyway(frames, config, params, m)
        res["forward"][name] = {k: float(np.max(np.abs(getattr(one, k) - getattr(two, k)))
                                         / np.max(np.abs(getattr(one, k))))
                                for k in ("world_points", "depth", "extrinsics")}
    base = ["eval-dataset", "nrgbd", "--root", data, "--checkpoint", checkpoint, "--kf", "2", "--max-points", "3000",
            "--quiet"]
    res["rc"], res["rows"] = {}, {}
    for devices in (1, DEVICES):
        out = pathlib.Path(out_path).parent / f"ev{devices}"
        res["rc"][devices] = main(base + ["--method", "dense", "--out", str(out), "--devices", str(devices)])
        (row,) = json.loads((out / "results.json").read_text())["runs"][0]["scenes"]
        res["rows"][devices] = row
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        res["rc"]["httm"] = main(base + ["--method", "httm", "--out", str(pathlib.Path(out_path).parent / "evh"),
                                         "--devices", str(DEVICES)])
    res["httm_err"] = err.getvalue()
    pathlib.Path(out_path).write_text(json.dumps(res, indent=1))


def _sharded_anyway(frames, config, params, m):
    """runner.forward without its check_devices: the sharded path's own output for a block it accepts."""
    import dataclasses

    import jax

    from httm_jax.parallel.sharding import frame_mesh
    from httm_jax.run import compile_forward, decode, run_forward

    cfg = dataclasses.replace(config, merge=m.merge, enable_track=False)
    batch = frames.images[None]
    compiled = compile_forward(cfg, params, batch, mesh=frame_mesh(DEVICES, devices=jax.local_devices()))
    return decode(run_forward(compiled, params, batch), frames), {}


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--worker":
    sys.path.insert(0, str(ROOT))
    _worker(*sys.argv[2:])
    sys.exit(0)


# ============================================================================================ pytest side

import pytest  # noqa: E402

from test_eval_protocol import make_nrgbd  # noqa: E402


@pytest.fixture(scope="module")
def worker(tmp_path_factory, tiny_checkpoint):
    d = tmp_path_factory.mktemp("devices")
    data = make_nrgbd(d / "nrgbd", frames=8, nan_frames=())          # --kf 2: 4 keyframes, 2 a device
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, __file__, "--worker", str(d / "result.json"), str(tiny_checkpoint),
                           str(data)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, f"devices worker failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    return json.loads((d / "result.json").read_text())


@pytest.mark.slow
def test_sharded_forward_equals_one_device_exactly_when_the_block_divides_a_device_frames(worker):
    f = worker["forward"]
    for name in ("dense", "httm block 1", "httm block 2"):
        assert max(f[name].values()) < 1e-4, (name, f[name])
    for name in ("httm block 3", "httm block 4"):                     # one group per device: other numbers
        assert max(f[name].values()) > 1e-3, (name, f[name])


@pytest.mark.slow
def test_eval_dataset_on_two_devices_writes_the_one_device_rows(worker):
    assert worker["rc"] == {"1": 0, "2": 0, "httm": 1}, worker["rc"]
    one, two = worker["rows"]["1"], worker["rows"]["2"]
    assert one["devices"] == 1 and two["devices"] == 2 and one["frames"] == two["frames"] == 4
    for kind in ("points", "depth"):
        assert (kind in one) == (kind in two), kind
        for k in ("acc", "comp", "nc") if kind in one else ():
            assert two[kind][k] == pytest.approx(one[kind][k], rel=1e-3, abs=1e-6), (kind, k)
    if "poses" in one:
        for k in ("ate", "are"):
            assert two["poses"]["corrected"][k] == pytest.approx(one["poses"]["corrected"][k], rel=1e-3, abs=1e-6)
    err = " ".join(worker["httm_err"].split())
    assert "kitchen: --devices 2 would change the HTTM (q 0.2, kv 0.3) method" in err, err
    assert "are 2 a device" in err and "multiple of 60" in err, err
