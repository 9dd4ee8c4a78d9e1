"""`run.reconstruct(..., devices=N)` and `httm-vggt reconstruct --devices N`: the frames split over N devices
through the run path (run.forward.ShardedForward) give the one-device reconstruction.

Several devices need XLA_FLAGS before jax starts, so the checks run in a subprocess: this file run as a script
(`python tests/run/test_sharded_run.py --worker OUT.json CHECKPOINT WORKDIR`) with 2 fake CPU devices, writing
what it saw as JSON for the tests below. Params as a user gets them: `load_pretrained` of the converted tiny
checkpoint (on one device).

Tolerance (fp32, highest matmul precision): the sharded run sums attention over the keys in another order
(gathered keys come device-major) and XLA fuses differently, so every array of the reconstruction is within
1e-5 * its largest value of the one-device one (tests/parallel/test_sharding.py's bound for the model).
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
DEVICES = 2
# 6 frames of 56x70 (a 4x5 patch grid), DPT chunks of 2: 3 frames and 2 chunks (the last ragged) a device
FRAMES, HEIGHT, WIDTH, CHUNK = 6, 56, 70, 2
RTOL = 1e-5
ARRAYS = ("depth", "depth_conf", "world_points", "world_points_conf", "world_points_from_depth", "extrinsics",
          "intrinsics", "pose_enc")


def _rel_err(got, want) -> float:
    """max |got - want| / max |want| over the entries finite in want (0 when there are none)."""
    import numpy as np

    ok = np.isfinite(want)
    if not ok.any():
        return 0.0
    return float(np.max(np.abs(got[ok] - want[ok])) / max(float(np.max(np.abs(want[ok]))), 1e-30))


def _worker(out_path: str, checkpoint: str, workdir: str) -> None:
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # tests/: _jax_env
    from _jax_env import configure_jax

    jax = configure_jax(DEVICES)
    import dataclasses

    import numpy as np
    from PIL import Image

    from httm_jax import cli, run
    from httm_jax.ops.config import HTTMConfig
    from httm_jax.weights.load import load_pretrained

    model, params = load_pretrained(checkpoint)
    res: dict = {"devices": len(jax.devices()),
                 "param_devices": sorted({d.id for x in jax.tree_util.tree_leaves(params) for d in x.devices()})}
    rng = np.random.default_rng(3)
    images = rng.uniform(size=(FRAMES, HEIGHT, WIDTH, 3)).astype(np.float32)
    merge = HTTMConfig(spatial_block=8, temporal_block=3)          # one temporal group a device: as one device
    steps: dict = {}
    for name, cfg in (("dense", model.config), ("httm", dataclasses.replace(model.config, merge=merge))):
        recs = {}
        for n in (1, DEVICES):
            seen = []
            recs[n] = run.reconstruct(images, cfg, params, frames_chunk=CHUNK, devices=n,
                                      on_step=lambda stage, done, total, seen=seen: seen.append(stage))
            steps[f"{name}_{n}"] = seen
        # NaN where a frame's random-weights camera is unusable (run.decode): the same entries on both (nan_match),
        # the rest compared
        res[name] = {k: _rel_err(getattr(recs[DEVICES], k), getattr(recs[1], k)) for k in ARRAYS}
        res[name]["shapes_match"] = all(getattr(recs[DEVICES], k).shape == getattr(recs[1], k).shape for k in ARRAYS)
        res[name]["nan_match"] = all(np.array_equal(np.isnan(getattr(recs[DEVICES], k)), np.isnan(getattr(recs[1], k)))
                                     for k in ARRAYS)
    res["steps"] = steps
    res["default_devices_on_cpu"] = run.reconstruct(images[:2], model.config, params, on_step=None).num_frames
    errors = {}
    for label, kw in (("odd_frames", dict(images=images[:5], devices=2)), ("too_many", dict(images=images, devices=3))):
        try:
            run.reconstruct(kw["images"], model.config, params, devices=kw["devices"])
        except ValueError as e:
            errors[label] = str(e)
    res["errors"] = errors
    frames_dir = pathlib.Path(workdir) / "frames"
    frames_dir.mkdir(parents=True)
    for i in range(4):
        Image.fromarray((images[i] * 255).astype(np.uint8)).resize((140, 112)).save(frames_dir / f"{i:02d}.png")
    out = pathlib.Path(workdir) / "out"
    res["cli_rc"] = cli.main(["reconstruct", str(frames_dir), "--out", str(out), "--checkpoint", checkpoint,
                              "--devices", str(DEVICES), "--no-preview"])
    res["cli_files"] = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    res["cli_run"] = json.loads((out / "cameras.json").read_text())["run"] if out.is_dir() else {}
    res["cli_odd_rc"] = cli.main(["reconstruct", *[str(p) for p in sorted(frames_dir.iterdir())[:3]], "--out",
                                  str(pathlib.Path(workdir) / "odd"), "--checkpoint", checkpoint, "--devices", "2",
                                  "--quiet"])
    pathlib.Path(out_path).write_text(json.dumps(res, indent=1))


if __name__ == "__main__" and len(sys.argv) == 5 and sys.argv[1] == "--worker":
    sys.path.insert(0, str(ROOT))
    _worker(*sys.argv[2:5])
    sys.exit(0)


import pytest  # noqa: E402

pytestmark = pytest.mark.slow  # one worker subprocess with two fake devices


@pytest.fixture(scope="module")
def worker(tmp_path_factory, tiny_checkpoint):
    d = tmp_path_factory.mktemp("sharded_run")
    out = d / "result.json"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("XLA_FLAGS", None)
    proc = subprocess.run([sys.executable, __file__, "--worker", str(out), str(tiny_checkpoint), str(d / "work")],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"worker failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    res = json.loads(out.read_text())
    res["stderr"] = proc.stderr
    return res


@pytest.mark.parametrize("name", ["dense", "httm"])
def test_reconstruct_on_two_devices_equals_one(worker, name):
    assert worker["devices"] == DEVICES and worker["param_devices"] == [0]   # load_pretrained: one device
    got = worker[name]
    assert got.pop("shapes_match") and got.pop("nan_match")
    bad = {k: v for k, v in got.items() if not v <= RTOL}
    assert not bad, bad
    # one device runs in steps (more frames than a DPT chunk); sharded, the forward pass is one program
    assert worker["steps"][f"{name}_2"] == ["forward"]
    assert worker["steps"][f"{name}_1"][0] == "aggregator" and len(worker["steps"][f"{name}_1"]) > 2


def test_devices_are_checked_and_a_cpu_keeps_one_device(worker):
    assert worker["default_devices_on_cpu"] == 2                              # devices=None: one device, ran
    odd = worker["errors"]["odd_frames"]
    assert "5 frames do not split over 2 devices" in odd and "multiple of the device count" in odd
    assert "Use 4 or 6 frames" in odd and "--devices 1" in odd
    assert "devices=3: this process has 2 device(s)" in worker["errors"]["too_many"]


def test_cli_devices_two_runs_in_the_worker(worker):
    assert worker["cli_rc"] == 0, worker["stderr"][-3000:]
    assert "4 frames split over 2 devices (2 a device)" in worker["stderr"]
    assert {"predictions.npz", "points.ply", "cameras.json"} <= set(worker["cli_files"])
    assert worker["cli_run"]["devices"] == 2 and worker["cli_run"]["num_frames"] == 4
    assert worker["cli_odd_rc"] == 1
    assert "3 frames do not split over 2 devices" in worker["stderr"]
