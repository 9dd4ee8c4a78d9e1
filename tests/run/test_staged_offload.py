"""The staged forward pass with the kept layers in host memory (run.offload, reached through run.StagedForward
with offload_kept_layers): the patch embedding a chunk of frames a call, the aggregator one segment per program,
each kept layer a result in host memory of the program that makes it, the DPT heads reading it back a chunk at a
time. Same outputs as the one-program forward pass on the tiny golden model (fp32, highest matmul precision,
CPU), dense and HTTM, at 5 frames in DPT chunks of 2 (three chunks, the last overlapping)."""
import dataclasses

import jax
import numpy as np
import pytest

from httm_jax import run as pipeline
from httm_jax.models.vggt import VGGT
from httm_jax.ops.config import HTTMConfig
from httm_jax.run.offload import OffloadedSteps, offload_programs
from httm_jax.weights.config import read_config

FRAMES, CHUNK = 5, 2


def _tiny(fixtures_dir, **overrides):
    from safetensors.numpy import load_file

    from httm_jax.weights.keys import from_torch_state_dict

    cfg = read_config(fixtures_dir / "tiny" / "config.json", enable_track=False, dpt_frames_chunk=CHUNK,
                      **overrides)
    sd = {k: v for k, v in load_file(str(fixtures_dir / "tiny" / "weights.safetensors")).items()
          if not k.startswith("track_head.")}
    return cfg, from_torch_state_dict(sd, cfg)


def _images():
    return np.asarray(jax.random.uniform(jax.random.PRNGKey(3), (1, FRAMES, 70, 98, 3)), np.float32)


@pytest.mark.slow
@pytest.mark.parametrize("merge", [None, HTTMConfig()], ids=["dense", "httm"])
def test_staged_offload_equals_the_one_program_forward(fixtures_dir, merge):
    cfg, params = _tiny(fixtures_dir, merge=merge)
    images = _images()
    ref = jax.jit(lambda p, x: VGGT(cfg).apply(p, x, return_images=False))(params, images)
    off = dataclasses.replace(cfg, offload_kept_layers=True)
    assert pipeline.runs_in_steps(off, FRAMES)
    forward = pipeline.compile_forward(off, params, images)
    assert isinstance(forward, pipeline.StagedForward)
    steps = []
    out = pipeline.run_forward(forward, params, images, on_step=lambda *a: steps.append(a))
    assert sorted(out) == ["depth", "depth_conf", "pose_enc", "world_points", "world_points_conf"]
    for k in out:
        assert np.shape(out[k]) == ref[k].shape, k
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(ref[k]), rtol=1e-5, atol=1e-6, err_msg=k)
    # patch embed, one step per aggregator segment (each ends at a layer the heads read), camera head, 3 chunks
    # of each DPT head
    segs = [s for s, _, _ in steps if s.startswith("aggregator")]
    assert steps[0][0] == "patch embed" and segs[-1] == f"aggregator {segs[-1].split()[1]}"
    assert [s for s, _, _ in steps[len(segs) + 1:]] == ["camera head", "depth head 1/3", "depth head 2/3",
                                                        "depth head 3/3", "point head 1/3", "point head 2/3",
                                                        "point head 3/3"]
    assert [d for _, d, _ in steps] == list(range(1, len(steps) + 1)) and steps[-1][2] == len(steps)
    ends = {int(s.split()[1].split("-")[1]) for s in segs}
    assert set(cfg.output_layers()) <= ends
    # each kept layer is a result in host memory of the segment program that makes it
    steps_ = forward._offloaded
    for pr, compiled in zip(steps_.programs, steps_.compiled):
        if pr.kind == "segment":
            kinds = {k: o.memory_kind for k, o in compiled.output_shardings.items()}
            assert (kinds.get("layer") == "pinned_host") == pr.keeps, (pr.name, kinds)
            assert kinds.get("tokens", "device") == "device" and kinds.get("camera", "device") == "device"


def test_the_kept_layers_leave_the_device_between_programs(fixtures_dir):
    """Every aggregator segment ends at a layer the heads read or a merge change; the DPT heads' programs take
    the layers as arguments in host memory; no segment program has an argument in host memory."""
    cfg, params = _tiny(fixtures_dir, merge=HTTMConfig(), offload_kept_layers=True)
    host = jax.sharding.SingleDeviceSharding(jax.devices()[0], memory_kind="pinned_host")
    programs = offload_programs(cfg, params, _images(), host)
    kinds = [p.kind for p in programs]
    assert kinds[0] == "embed" and kinds[-3:] == ["camera", "head", "head"]
    segs = [p for p in programs if p.kind == "segment"]
    assert segs[0].layers[0] == 0 and all(a.layers[1] == b.layers[0] for a, b in zip(segs, segs[1:]))
    assert {p.layers[1] - 1 for p in segs if p.keeps} == set(cfg.output_layers())
    assert all(p.donate == (1,) for p in segs)    # the residual stream, aliased to the next one
    for p in programs:
        kinds = {getattr(getattr(a, "sharding", None), "memory_kind", None) for a in jax.tree_util.tree_leaves(p.args)}
        assert ("pinned_host" in kinds) == (p.kind == "head"), p.name
    with pytest.raises(ValueError, match="enable_track=False"):
        offload_programs(dataclasses.replace(cfg, enable_track=True), params, _images(), host)
    with pytest.raises(ValueError, match="batch 1"):
        OffloadedSteps(cfg, params, np.concatenate([_images()] * 2))
