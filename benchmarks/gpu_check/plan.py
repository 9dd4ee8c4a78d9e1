"""What the run measures and in which order: the items by phase, their H100 time estimates, the shapes of
the GPU run and of the CPU smoke run, the paper's A100 figures, and the output file names."""

from __future__ import annotations

import dataclasses
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures"
JSON_NAME, LOG_NAME = "gpu_check.json", "gpu_check.log"
SCHEMA = 1

# (phase runtime, items). Rough H100 seconds per item (compile included) for the budget guard.
# Order = value: correctness, the 100-frame table and its torch side (the headline speed-up), the layer split,
# the 1000-frame HTTM row (also the bf16 finite check and the 1000-frame memory plan) with dense estimated,
# then the 300-frame rows, torch at 300, FastVGGT at 1000, the tile sweep, the offload rows at 100 frames, and
# last the staged offload at 2400 frames (its own phase: it cannot take time from an earlier item). A 480 s
# budget on an H100 is expected to end around the 300-frame rows: rerun the skipped items with --only (the run
# prints the line; capacity:xl alone needs --budget-s 560).
PLAN = [
    ("jax", ["env", "weights", "kernels", "httm_attention", "golden",
             "latency:dense:small", "latency:fastvggt:small", "latency:httm:small"]),
    ("torch-vggt", ["torch:vggt:small"]),
    ("torch-fastvggt", ["torch:fastvggt:small"]),
    ("jax", ["split:large", "latency:httm:large", "dense_estimate:large",
             "latency:dense:mid", "latency:httm:mid", "latency:fastvggt:mid"]),
    ("torch-vggt", ["torch:vggt:mid"]),
    ("torch-fastvggt", ["torch:fastvggt:mid"]),
    ("jax", ["latency:fastvggt:large", "sweep:large", "offload:small", "staged:small"]),
    ("jax", ["capacity:xl"]),   # its own process: the whole GPU, nothing of the earlier items left on it
]
ESTIMATE_S = {
    "env": 2, "weights": 60, "kernels": 10, "httm_attention": 15, "golden": 25,
    "latency:dense:small": 40, "latency:fastvggt:small": 40, "latency:httm:small": 40,
    "torch:vggt:small": 40, "torch:fastvggt:small": 35, "split:large": 35,
    "latency:httm:large": 120, "dense_estimate:large": 40,
    "latency:dense:mid": 80, "latency:httm:mid": 50, "latency:fastvggt:mid": 55,
    "torch:vggt:mid": 75, "torch:fastvggt:mid": 45,
    "latency:fastvggt:large": 150, "sweep:large": 20, "offload:small": 90,
    # the staged offload at 100 frames: its 8 programs compiled (the aggregator as 4 segment programs, each its own
    # scan, where the whole model compiles one) + 2 runs + the on-device row when offload:small did not run here
    "staged:small": 120,
    # the staged offload at 2400 frames (frames["xl"]): run = the paper's httm at 1000 frames (102.8 s, A100)
    # x 2.4 ** 1.53 (the paper's own growth from 300 to 1000 frames: 16.3 -> 102.8 s) / 1.2 (H100 over A100, as
    # the 1000-frame row's estimate takes it) = 327 s; + its 8 programs compiled (270-320 s for 2000-3000 frames
    # in the compile-only H100 plan on the 2-core VM, taken as half that on the GPU host) + 5.9 GB of images
    # made and ~120 GB of host <-> device copies of the kept layers = about 500 s. The default 480 s budget
    # skips it; run it alone: --only capacity:xl --budget-s 560.
    "capacity:xl": 500,
}
PHASE_START_S = {"jax": 12, "torch-vggt": 10, "torch-fastvggt": 10}  # imports, params, CUDA start
# The smoke run: the same items in fewer processes, without those that only repeat code at another size.
SMOKE_PLAN = [
    ("jax", ["env", "weights", "kernels", "httm_attention", "golden", "latency:dense:small",
             "latency:fastvggt:small", "latency:httm:small", "split:large", "latency:httm:large",
             "dense_estimate:large", "offload:small", "staged:small", "capacity:xl"]),
    ("torch-vggt", ["torch:vggt:small"]),
    ("torch-fastvggt", ["torch:fastvggt:small"]),
]


def plan_items(plan=None) -> list[str]:
    """The items of a plan (default: the GPU run's), in the order they run."""
    return [it for _, items in (PLAN if plan is None else plan) for it in items]


@dataclasses.dataclass(frozen=True)
class Scale:
    """Shapes of one run: the GPU run (VGGT-1B) or the CPU smoke run (tiny config)."""

    frames: dict            # "small" / "mid" / "large" / "xl" (the capacity item) -> frames
    height: int
    width: int
    layer: tuple            # split: (heads, tokens per frame, head dim)
    httm_block: tuple       # (spatial_block, temporal_block) of the split
    attention: tuple        # httm_attention check: (heads, frames, tokens per frame, head dim)
    kernels: tuple          # kernel check: (blocks, tokens, clusters, features)
    repeat_below_s: float   # a row whose first run is shorter is timed once more
    golden_track: bool
    dpt_chunk: dict         # slot -> dpt_frames_chunk of the staged offload's rows (absent: the model's, 8);
                            # the staged offload runs when the frames are more than one chunk


# xl: more frames than the device alone holds (about 2050, httm, bf16; the staged offload about 3250:
# results/memory_plan_h100_staged_offload.json)
GPU = Scale(frames={"small": 100, "mid": 300, "large": 1000, "xl": 2400}, height=392, width=518,
            layer=(16, 1041, 64), httm_block=(128, 30), attention=(16, 8, 1041, 64), kernels=(64, 3840, 512, 64),
            repeat_below_s=20.0, golden_track=True, dpt_chunk={})
SMOKE = Scale(frames={"small": 2, "mid": 3, "large": 3, "xl": 5}, height=28, width=42, layer=(2, 29, 16),
              httm_block=(16, 2), attention=(2, 3, 29, 16), kernels=(2, 48, 8, 16), repeat_below_s=0.0,
              golden_track=False, dpt_chunk={"small": 1, "xl": 2})   # xl: chunks at 0, 2, 3 (the ragged last)
SMOKE_SKIP = {"sweep:large": "smoke: tile timings in Pallas' interpreter mean nothing"}
PAPER_A100_S = {"small": {"dense": 9.1, "fastvggt": 4.5, "httm": 4.3},
                "mid": {"dense": 60.7, "fastvggt": 22.4, "httm": 16.3},
                "large": {"dense": 724.6, "fastvggt": 175.2, "httm": 102.8},
                "layer_split": {"matching": 0.12, "aggregation": 0.41, "attention": 2.95}}
