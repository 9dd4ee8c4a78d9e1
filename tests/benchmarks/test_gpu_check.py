"""The prepared GPU run (benchmarks/gpu_check/) in its CPU smoke mode: every item that does not need a GPU
runs with the tiny config, so a renamed argument or import fails here, not on the day a GPU is lent.

The torch side runs when torch and the reference sources are at hand ($HTTM_REFS); else it is skipped
with a reason, which the test checks instead.
"""

import json
import os
import pathlib
import subprocess

import pytest

from benchmarks import gpu_check

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _plan_items():
    return gpu_check.plan_items()


def test_wrapper_script_is_valid_bash():
    script = ROOT / "benchmarks" / "gpu_check.sh"
    subprocess.run(["bash", "-n", str(script)], check=True)
    assert "-m benchmarks.gpu_check" in script.read_text()


def test_plan_items_have_handlers_and_estimates():
    args = gpu_check.parse_args(["/tmp/x", "--budget-s", "480"])
    assert args.budget_s == 480 and not args.smoke
    from benchmarks.gpu_check import jax_phase

    kinds = {"jax": set(jax_phase.KINDS), "torch-vggt": {"torch"}, "torch-fastvggt": {"torch"}}
    for runtime, items in gpu_check.PLAN:
        assert {it.split(":")[0] for it in items} <= kinds[runtime], (runtime, items)
    for item in _plan_items():
        assert item in gpu_check.ESTIMATE_S, item
    smoke = set(gpu_check.plan_items(gpu_check.SMOKE_PLAN))
    assert smoke <= set(_plan_items())
    # the most valuable figures first: correctness, then the 100-frame rows and the torch side at 100
    order = _plan_items()
    assert order.index("golden") < order.index("latency:dense:small") < order.index("torch:vggt:small")
    assert order.index("torch:vggt:small") < order.index("latency:httm:large")
    # the capacity row runs last, alone in its phase (the whole GPU; it cannot take time from an earlier item)
    assert gpu_check.PLAN[-1] == ("jax", ["capacity:xl"]) and order[-1] == "capacity:xl"
    assert order.index("offload:small") < order.index("staged:small")


def test_capacity_frames_need_the_staged_offload():
    # both scales run the staged path (frames > one DPT chunk), and the GPU's capacity row is past the ~2050
    # frames the device alone holds (httm, bf16)
    from benchmarks.gpu_check.plan import GPU, SMOKE

    assert GPU.frames["xl"] > 2050 and GPU.frames["small"] > GPU.dpt_chunk.get("small", 8)
    for slot in ("small", "xl"):
        assert SMOKE.frames[slot] > SMOKE.dpt_chunk[slot]
    assert SMOKE.frames["xl"] % SMOKE.dpt_chunk["xl"]  # a ragged last chunk


def test_step_times_sum_a_heads_chunks():
    from benchmarks.gpu_check.jax_timings import _out_of_memory, _step_times

    marks = [("patch embed", 1.0), ("aggregator 0-4", 3.0), ("depth head 1/2", 3.5), ("depth head 2/2", 4.5)]
    assert _step_times(marks) == {"patch embed": 1.0, "aggregator 0-4": 2.0, "depth head": 1.5}
    assert _out_of_memory(RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1 bytes"))
    assert not _out_of_memory(ValueError("bad shape"))


def test_budget_guard_skips_everything_when_no_time_is_left(tmp_path):
    out = tmp_path / "out"
    rc = gpu_check.main([str(out), "--smoke", "--budget-s", "0", "--only", "env,kernels,torch:vggt:small"])
    data = json.loads((out / gpu_check.JSON_NAME).read_text())
    skipped = {s["item"]: s["reason"] for s in data["skipped"]}
    assert {"env", "kernels", "torch:vggt:small"} <= skipped.keys()
    assert all(skipped[i].startswith("budget") for i in ("env", "kernels", "torch:vggt:small"))
    assert rc == 0 and not data["errors"]


@pytest.mark.slow
def test_smoke_run(tmp_path):
    out = tmp_path / "out"
    argv = [str(out), "--smoke", "--work-dir", str(tmp_path / "work")]
    refs = os.environ.get("HTTM_REFS")
    if refs:
        argv += ["--refs", refs]
    rc = gpu_check.main(argv)
    data = json.loads((out / gpu_check.JSON_NAME).read_text())
    assert (out / gpu_check.LOG_NAME).stat().st_size > 0
    assert rc == 0 and not data["errors"], data["errors"]
    assert data["schema"] == gpu_check.SCHEMA and data["smoke"] is True
    assert data["environment"]["jax"]["backend"] == "cpu"
    corr = data["correctness"]
    for key in ("kernels", "httm_attention", "golden_tiny_fp32", "bf16_finite_httm_3f"):
        assert corr[key]["ok"] is True, (key, corr[key])
    assert corr["kernels"]["interpret"] is True
    for method in ("dense", "fastvggt", "httm"):
        row = data["latency"][f"{method}@2"]
        assert row["run_s"] > 0 and row["compile_s"] > 0 and row["outputs_finite"]
        assert row["compiled_memory"]["temp_size_in_bytes"] >= 0
    # the weights come through load_pretrained (converted checkpoint) onto the default device, and so do outputs
    placed = data["placement"]
    assert placed["params"]["devices"] == [placed["params"]["default_device"]]
    assert all(placed[f"outputs:{m}@2"]["devices"] == placed["params"]["devices"] for m in ("dense", "httm"))
    assert data["latency"]["dense@3"]["estimated"] is True and "note" in data["latency"]["dense@3"]
    split = data["split"]
    assert set(split["times_s"]) == {"matching", "aggregation_xla", "aggregation_pallas", "attention"}
    assert split["ratio_matching_aggregation_to_attention"] > 0
    off = data["offload"]["httm@2"]
    assert off["outputs_finite"] and max(off["rel_diff"].values()) == 0.0  # CPU: one memory space
    assert off["offloaded"]["run_s"] > 0 and off["on_device"]["compiled_memory"]["temp_size_in_bytes"] >= 0
    assert set(off["rel_diff"]) == {"depth", "world_points", "pose_enc"}
    # the staged offload through run.compile_forward: its steps, the kept layers in host memory, same outputs
    st = off["staged"]
    assert st["program"] == "StagedForward" and st["offloaded_steps"] and st["kept_layers_on_host"]
    assert st["run_s"] > 0 and st["compile_s"] > 0 and st["outputs_finite"]
    assert max(st["rel_diff"].values()) < 1e-3, st["rel_diff"]
    assert st["reference"].startswith("on_device row of this entry")
    assert {"patch embed", "camera head", "depth head", "point head"} <= set(st["step_s"])
    assert st["resident_peak"] == max(r["resident"] for r in st["programs"]) > 0
    kinds = {r["kind"] for r in st["programs"]}
    assert kinds == {"embed", "segment", "camera", "head"}
    assert all(r["layers_memory_kind"] == [st["host_memory_kind"]] for r in st["programs"] if r["kind"] == "head")
    cap = data["capacity"]["httm@5"]
    assert cap["ok"] and cap["outputs_finite"] and cap["run_s"] > 0 and cap["kept_layers_on_host"]
    assert cap["params_dtype"] == cap["kept_layers_dtype"] == "bfloat16" and cap["dpt_frames_chunk"] == 2
    assert cap["output_shapes"]["depth"][:2] == [1, 5]
    # every plan item either ran or says why not
    done = set(data["done"])
    skipped = {s["item"]: s["reason"] for s in data["skipped"]}
    for item in _plan_items():
        assert item in done or item in skipped, item
    assert "torch:fastvggt:small" in skipped
    torch_row = data.get("torch", {}).get("vggt@2")
    if torch_row is None:
        assert "torch:vggt:small" in skipped, "the torch row neither ran nor said why"
    else:
        assert torch_row["run_s"] > 0 and torch_row["outputs_finite"]
    assert isinstance(data["summary"], dict)


@pytest.mark.slow
@pytest.mark.parametrize("item", ["latency:httm:small"])
def test_only_runs_the_named_items(tmp_path, item):
    # `--only` selects items by name (used to rerun one figure on a GPU); unknown names run nothing
    out = tmp_path / "out"
    rc = gpu_check.main([str(out), "--smoke", "--only", "nothing-by-this-name"])
    data = json.loads((out / gpu_check.JSON_NAME).read_text())
    assert rc == 0 and data["phases"] == [] and item not in data.get("done", [])
    # an earlier run's folder is never overwritten: only --only adds to it
    with pytest.raises(SystemExit, match="exists"):
        gpu_check.main([str(out), "--smoke"])
    assert gpu_check.main([str(out), "--smoke", "--only", "weights"]) == 0
    data = json.loads((out / gpu_check.JSON_NAME).read_text())
    assert data["reruns"][0]["only"] == ["weights"] and "weights" in data["done"]


def test_stand_ins_only_for_modules_that_do_not_import(monkeypatch):
    # the PyTorch reference files import packages their forward does not use: absent ones get a stand-in
    import sys

    from benchmarks._common import install_stand_ins

    for name in ("httm_absent_pkg", "httm_absent_pkg.sub"):  # removed again after the test
        monkeypatch.setitem(sys.modules, name, None)
        del sys.modules[name]
    marker = object()
    done = install_stand_ins({"json": {"x": marker}, "httm_absent_pkg": {"x": marker},
                              "httm_absent_pkg.sub": {"y": marker}})
    assert done == ["httm_absent_pkg", "httm_absent_pkg.sub"]
    assert not hasattr(sys.modules["json"], "x")
    import httm_absent_pkg

    assert httm_absent_pkg.x is marker and httm_absent_pkg.sub.y is marker


def test_weights_file_follows_the_checkpoint_layout(tmp_path):
    # the writer of the one file both sides read, on a slice of the real VGGT-1B keys
    import numpy as np

    from httm_jax.weights.safetensors_io import iter_tensors, read_header

    keys = json.loads((ROOT / "tests" / "fixtures" / "vggt_1b_keys.json").read_text())
    pick = ["aggregator.camera_token", "aggregator.frame_blocks.0.attn.qkv.weight",
            "aggregator.frame_blocks.0.attn.qkv.bias", "aggregator.frame_blocks.0.ls1.gamma",
            "aggregator.frame_blocks.0.norm1.weight", "depth_head.scratch.output_conv1.weight"]
    shapes = {k: keys[k] for k in pick}
    info = gpu_check.write_weights(tmp_path / "w.safetensors", shapes)
    assert info["tensors"] == len(pick)
    got = dict(iter_tensors(read_header(tmp_path / "w.safetensors")))
    assert {k: list(v.shape) for k, v in got.items()} == shapes
    assert all(v.dtype == np.float32 for v in got.values())
    assert not got["aggregator.frame_blocks.0.attn.qkv.bias"].any()
    assert np.all(got["aggregator.frame_blocks.0.ls1.gamma"] == np.float32(0.1))
    assert np.all(got["aggregator.frame_blocks.0.norm1.weight"] == 1)
    qkv = got["aggregator.frame_blocks.0.attn.qkv.weight"]
    assert abs(float(qkv.std()) * 1024 ** 0.5 - 1) < 0.05
