"""Multi-process frame sharding (httm_jax.parallel.distributed): 2 processes x 2 CPU devices on 127.0.0.1 with JAX's
own distributed runtime (gloo collectives), equal to the single-device model on the tiny golden weights.

The workers are this file run as a script (`python tests/parallel/test_distributed.py --worker PID PORT DIR`); each
restores the orbax checkpoint with the replicated target sharding (`load_params`), feeds only its own frames
(8 frames, 2 a device, DPT chunks of 1 frame: 2 chunks a device) and writes its outputs (its own frames, and
every frame via the all-gather) to DIR/out_PID.npz.
The same workers then run the model with HTTM on every global block from the params `load_pretrained` puts on
the process's first device (`distributed_apply` replicates them over the processes' devices): 12 frames, 3 a
device in DPT chunks of 2 (the last one ragged); spatial_block 8 so the 4 x 5 patch grid of these small images
merges; temporal_block 4 >= 3 frames a device, which `shard_local_config` makes one temporal group per device.
They write its outputs of every frame; the test compares them with the single-device model under the same
per-device config.
Tolerance, both runs: as tests/parallel/test_sharding.py, max |sharded - single| <= 1e-5 * max |single| per output
(fp32, highest precision; only the summation order of attention over the gathered keys and of the global
outlier selection's inputs differs). HTTM's discrete choices (matching argmax, outlier top-k) could flip on a
near-tie between the two orders; the bound would catch a flip, and the test checks that HTTM changes the
outputs by far more than the bound (so it does merge).
"""

from __future__ import annotations

import os
import pathlib
import socket
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "tiny"
NUM_PROCESSES, DEVICES_PER_PROCESS, FRAMES = 2, 2, 8
DENSE_CHUNK, HTTM_CHUNK = 1, 2  # dpt_frames_chunk: 2 chunks a device in both runs
HEIGHT, WIDTH = 56, 70
RTOL = 1e-5
KEYS = ("pose_enc", "depth", "depth_conf")
HEADS = {"enable_track": False, "enable_point": False}  # the point head is the depth head's twin: skipped
HTTM_FRAMES = 12  # 3 frames a device


def _httm_merge():
    from httm_jax.ops.config import HTTMConfig

    return HTTMConfig(spatial_block=8, temporal_block=4)


def _worker(pid: int, port: int, folder: str) -> None:
    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # tests/: _jax_env
    from _jax_env import configure_jax

    jax = configure_jax(DEVICES_PER_PROCESS)
    import numpy as np

    from httm_jax.parallel import distributed as dist

    # a long heartbeat timeout: on a loaded 2-core machine a starved worker misses the default 100 s
    dist.initialize(f"127.0.0.1:{port}", NUM_PROCESSES, pid, heartbeat_timeout_seconds=900)
    mesh = dist.global_frame_mesh()
    images = np.load(os.path.join(folder, "images.npy"))
    model, params = dist.load_params(os.path.join(folder, "ckpt"), mesh,
                                     overrides=dict(HEADS, dpt_frames_chunk=DENSE_CHUNK))
    mine = dist.local_frames(FRAMES, mesh)
    out = dist.distributed_apply(model, params, images[:, mine], FRAMES, mesh, gather="none")
    local = dist.gather_outputs(out, FRAMES, mesh, gather="local")
    full = dist.gather_outputs(out, FRAMES, mesh, gather="all")
    try:
        dist.local_frames(FRAMES + 1, mesh)
        err = ""
    except ValueError as e:
        err = str(e)
    res = {"start": mine.start, "stop": mine.stop, "devices": len(jax.devices()),
           "local_devices": len(jax.local_devices()), "error": err}
    for k in KEYS:
        res["local_" + k] = local[k]
        res["all_" + k] = full[k]
    # HTTM across the processes, from the params load_pretrained puts on this process's first device
    from httm_jax.weights.load import load_pretrained

    httm, own = load_pretrained(os.path.join(folder, "ckpt"),
                                overrides=dict(HEADS, merge=_httm_merge(), dpt_frames_chunk=HTTM_CHUNK))
    res["own_param_devices"] = len({d for x in jax.tree_util.tree_leaves(own) for d in x.devices()})
    images_h = np.load(os.path.join(folder, "images_httm.npy"))
    mine_h = dist.local_frames(HTTM_FRAMES, mesh)
    out_h = dist.distributed_apply(httm, own, images_h[:, mine_h], HTTM_FRAMES, mesh, gather="all")
    for k in KEYS:
        res["httm_" + k] = out_h[k]
    np.savez(os.path.join(folder, f"out_{pid}.npz"), **res)
    jax.distributed.shutdown()


# ============================================================================================== test side


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_single_device(tmp_path):
    import jax
    import numpy as np
    import pytest
    from safetensors.numpy import load_file

    from httm_jax.weights.checkpoint import save_pretrained
    from httm_jax.models.vggt import VGGT, VGGTConfig
    from httm_jax.weights.config import read_config
    from httm_jax.weights.keys import from_torch_state_dict

    if not (FIXTURE / "weights.safetensors").exists():
        pytest.skip("tiny fixture weights are absent")
    cfg = read_config(FIXTURE / "config.json", **HEADS)
    sd = {k: v for k, v in load_file(str(FIXTURE / "weights.safetensors")).items()
          if not k.startswith(("track_head.", "point_head."))}
    params = from_torch_state_dict(sd, cfg)
    save_pretrained(tmp_path / "ckpt", params, cfg)
    images = np.asarray(jax.random.uniform(jax.random.PRNGKey(3), (1, FRAMES, HEIGHT, WIDTH, 3)), np.float32)
    np.save(tmp_path / "images.npy", images)
    images_h = np.asarray(jax.random.uniform(jax.random.PRNGKey(4), (1, HTTM_FRAMES, HEIGHT, WIDTH, 3)),
                          np.float32)
    np.save(tmp_path / "images_httm.npy", images_h)

    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen([sys.executable, __file__, "--worker", str(pid), str(port), str(tmp_path)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for pid in range(NUM_PROCESSES)]
    logs = []
    for p in procs:
        try:
            logs.append(p.communicate(timeout=900)[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
    for p, log in zip(procs, logs):
        assert p.returncode == 0, log[-3000:]

    import dataclasses

    ref = jax.jit(VGGT(dataclasses.replace(cfg, dpt_frames_chunk=DENSE_CHUNK)).apply)(params, images)
    per = FRAMES // NUM_PROCESSES
    for pid in range(NUM_PROCESSES):
        got = np.load(tmp_path / f"out_{pid}.npz")
        assert int(got["devices"]) == NUM_PROCESSES * DEVICES_PER_PROCESS
        assert int(got["local_devices"]) == DEVICES_PER_PROCESS
        assert (int(got["start"]), int(got["stop"])) == (pid * per, (pid + 1) * per)
        assert "cannot be split evenly over 2 processes" in str(got["error"])
        assert int(got["own_param_devices"]) == 1  # load_pretrained's params: one device of the process
        for k in KEYS:
            want = np.asarray(ref[k])
            scale = np.abs(want).max()
            full = got["all_" + k]
            assert full.shape == want.shape, (k, full.shape)
            assert np.abs(full - want).max() <= RTOL * scale, k
            local = got["local_" + k]
            np.testing.assert_array_equal(local, full[:, pid * per:(pid + 1) * per])

    # HTTM: every process gathered every frame; the single-device model with the per-device config
    from httm_jax.ops.sharded import shard_local_config

    devices = NUM_PROCESSES * DEVICES_PER_PROCESS
    assert HTTM_FRAMES // devices > HTTM_CHUNK and FRAMES // devices > DENSE_CHUNK  # several chunks a device
    single = dataclasses.replace(cfg, merge=shard_local_config(_httm_merge(), HTTM_FRAMES, devices),
                                 dpt_frames_chunk=HTTM_CHUNK)
    ref_h = jax.jit(VGGT(single).apply)(params, images_h)
    dense_h = jax.jit(VGGT(cfg).apply)(params, images_h)
    for pid in range(NUM_PROCESSES):
        got = np.load(tmp_path / f"out_{pid}.npz")
        for k in KEYS:
            want = np.asarray(ref_h[k])
            scale = np.abs(want).max()
            assert got["httm_" + k].shape == want.shape, (k, got["httm_" + k].shape)
            assert np.abs(got["httm_" + k] - want).max() <= RTOL * scale, k
    # HTTM merges here: it moves the outputs far beyond the bound (depth: the densest output)
    depth = np.asarray(ref_h["depth"])
    assert np.abs(depth - np.asarray(dense_h["depth"])).max() > 100 * RTOL * np.abs(depth).max()


def test_bad_process_arguments():
    import pytest

    from httm_jax.parallel import distributed as dist

    with pytest.raises(ValueError, match="process_id"):
        dist.initialize("127.0.0.1:1", 2, 2)
    with pytest.raises(ValueError, match="num_processes"):
        dist.initialize("127.0.0.1:1", 0, 0)


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--worker":
        _worker(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    else:
        raise SystemExit("usage: python tests/parallel/test_distributed.py --worker PID PORT DIR")
