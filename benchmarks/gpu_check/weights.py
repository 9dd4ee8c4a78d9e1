"""The weights both sides read: one safetensors file with the real VGGT-1B key layout (random values), the
architecture of the full-model rows, and our converted checkpoint of that file."""

from __future__ import annotations

import json
import math
import os
import pathlib
import subprocess
import sys
import time

from benchmarks.gpu_check.plan import FIXTURES, ROOT
from benchmarks.gpu_check.report import log


def work_dir(args) -> pathlib.Path:
    """Where the 5 GB weights file goes: never under OUT_DIR (which may be copied back from a GPU machine)."""
    import tempfile

    return pathlib.Path(args.work_dir) if args.work_dir else pathlib.Path(tempfile.gettempdir()) / "httm_gpu_check"


def weights_file(smoke: bool, work: pathlib.Path) -> pathlib.Path:
    """The one safetensors file both sides read (real checkpoint key layout)."""
    if smoke:
        return FIXTURES / "tiny" / "weights.safetensors"  # the tiny model's own file
    return work / "vggt1b_random.safetensors"


def model_config(smoke: bool):
    """The architecture of the full-model rows: VGGT-1B (tiny in the smoke run), no track head, bf16."""
    from httm_jax.models.vggt import VGGTConfig
    from httm_jax.weights.config import read_config

    common = dict(enable_track=False, dtype="bfloat16")
    if smoke:  # the tiny model with the camera head only: the smallest compile per row on a CPU
        return read_config(FIXTURES / "tiny" / "config.json", enable_depth=False,
                                              enable_point=False, **common)
    return VGGTConfig(**common)


def head_filter(cfg):
    """Keep-predicate of checkpoint keys for the heads `cfg` enables."""
    on = {"camera_head": cfg.enable_camera, "depth_head": cfg.enable_depth, "point_head": cfg.enable_point,
          "track_head": cfg.enable_track}
    return lambda name: on.get(name.split(".")[0], True)


def write_weights(path: pathlib.Path, shapes: dict | None = None) -> dict:
    """Random weights with the real VGGT-1B key layout (tests/fixtures/vggt_1b_keys.json, or `shapes`: key ->
    shape) -> one safetensors file (fp32, 5.03 GB), the one both sides read. Same values every time (seed 0):
    torch-layout weights N(0, 1/fan_in), norm scales 1, biases 0, LayerScale gammas 0.1, tokens N(0, 0.02)."""
    import numpy as np

    from httm_jax.weights.safetensors_io import write_safetensors_streaming

    log(f"writing {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    if shapes is None:
        shapes = json.loads((FIXTURES / "vggt_1b_keys.json").read_text())
    specs = [(k, np.float32, tuple(v)) for k, v in sorted(shapes.items())]
    rng = np.random.default_rng(0)

    def arrays():
        for name, _, shape in specs:
            leaf = name.rsplit(".", 1)[-1]
            if leaf == "bias" or leaf.endswith("_bias"):
                yield np.zeros(shape, np.float32)
            elif leaf == "gamma":
                yield np.full(shape, 0.1, np.float32)
            elif len(shape) >= 2 and leaf.endswith("weight"):  # torch [out, in, ...]: N(0, 1/fan_in)
                fan_in = int(np.prod(shape[1:]))
                yield rng.standard_normal(shape, dtype=np.float32) * np.float32(fan_in ** -0.5)
            elif leaf == "weight":  # norm scales
                yield np.ones(shape, np.float32)
            else:  # tokens, embeddings
                yield rng.standard_normal(shape, dtype=np.float32) * np.float32(0.02)

    t = time.time()
    tmp = path.with_suffix(".tmp")
    size = write_safetensors_streaming(tmp, specs, arrays(), metadata={"made_by": "benchmarks/gpu_check"})
    os.replace(tmp, path)
    return {"path": str(path), "tensors": len(specs), "bytes": size,
            "parameters": int(sum(math.prod(s) for _, _, s in specs)), "write_s": round(time.time() - t, 1)}


def ensure_weights_file(smoke: bool, work: pathlib.Path, rep) -> pathlib.Path:
    """The weights file, written first when a rerun with --only lands on a fresh machine."""
    path = weights_file(smoke, work)
    if not path.exists():
        rep.put("weights", "file", write_weights(path))
    return path


def converted_checkpoint(smoke: bool, work: pathlib.Path, rep) -> pathlib.Path:
    """Our checkpoint folder of the one safetensors file (the converter's CLI, httm-vggt-convert, as a user runs
    it; fp32 storage), in the work dir."""
    ckpt = work / ("tiny_ckpt" if smoke else "vggt1b_random_ckpt")
    if (ckpt / "config.json").exists():  # a rerun on a warm machine reuses the conversion
        return ckpt
    path = ensure_weights_file(smoke, work, rep)
    cmd = [sys.executable, "-m", "convert.cli", str(path), str(ckpt), "-q", "--force"]
    if smoke:  # the tiny architecture, every head (the file holds them all)
        from httm_jax.weights.config import read_config

        config = work / "tiny_config.json"
        config.parent.mkdir(parents=True, exist_ok=True)
        config.write_text(json.dumps(read_config(FIXTURES / "tiny" / "config.json").to_dict()))
        cmd += ["--config", str(config)]
    t = time.time()
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[2:])} failed: {run.stderr.strip()[-2000:]}")
    rep.put("weights", "checkpoint", {"path": str(ckpt), "convert_s": round(time.time() - t, 1)})
    return ckpt
