"""One prepared GPU run: environment, correctness on the GPU, the paper's latency table, the split of one
global layer, and the PyTorch originals side by side. `bash benchmarks/gpu_check.sh OUT_DIR [--budget-s 480]`
(= `python3 -m benchmarks.gpu_check OUT_DIR ...` from the repository root).

The run is a list of items in phases (plan.PLAN). Each phase is a subprocess (jax, or torch with one reference
package: the official VGGT and FastVGGT both call their package `vggt`), so each starts with the whole GPU and
a crash or a kill loses only the item in flight. Every item writes its result into OUT_DIR/gpu_check.json the
moment it ends; the log goes to OUT_DIR/gpu_check.log. An item starts only if its estimated H100 time fits the
budget left (else it is listed under "skipped" with the reason); a phase still running at the budget's end is
killed and what it measured stays in the JSON. Items run in the order of the value of their figures:

  env, weights, correctness (kernels, httm_attention, golden), latency at 100 frames (dense / fastvggt / httm),
  torch at 100 (official VGGT, FastVGGT), the 1000-frame layer split, latency at 300, torch at 300,
  latency at 1000 (httm, with the bf16 finite check; dense estimated; fastvggt), the tile sweep, the
  kept layers offloaded to host memory against on the device (httm, 100 frames: in one program, then staged
  through run.compile_forward), and last, in its own phase, the staged offload at 2400 frames, more than the
  device alone holds (`capacity:xl`, ~500 s: the default budget skips it; measure it alone with
  `--only capacity:xl --budget-s 560`).

All full-model rows use ONE safetensors file with the real VGGT-1B key layout (random values, written by the
`weights` item into --work-dir, not OUT_DIR). Our side loads it as a user does: converted once by
httm-vggt-convert, then `load_pretrained` (no sharding: the default device); the JSON's "placement" names the
devices of the params and of each latency row's outputs. The torch side reads the file by `load_state_dict`
and needs the reference sources: --refs DIR (default $HTTM_REFS) holding
vggt/ (facebookresearch/vggt), FastVGGT/ (mystorm16/FastVGGT) and optionally stubs/ (a torchvision stand-in).

`--smoke` runs every item that does not need a GPU on CPU with the tiny config (tests/fixtures/tiny) and tiny
shapes, the Pallas kernels in interpret mode: tests/benchmarks/test_gpu_check.py runs it, so a renamed argument or
import fails the test suite, not the GPU run.

OUT_DIR/gpu_check.json, by field:

  environment.jax         Python, jax / jaxlib, backend, device kind and count, `memory` (bytes_limit ...), CUDA
                          runtime / driver / cuDNN as jax sees them, triton / flax / chex / orbax / torch
                          versions, `nvidia_smi` (name, memory, driver, compute capability), `pallas_interpret`
  weights.file            the shared safetensors file: path, tensors (1,797), parameters, bytes, write time (or
                          `reused`)
  correctness.kernels     Pallas kernels (native on GPU) vs the XLA path, bf16 and fp32: max abs difference of
                          means, counts, deviations, means / counts without outliers; `ok` (counts exact, values
                          within 1e-2 bf16 / 1e-5 fp32)
  correctness.httm_attention
                          `httm_attention` on the GPU vs the same call on the CPU (`jax.default_device(cpu)`) on
                          the same inputs, fp32 and bf16: max abs, relative RMS, share of tokens off by > 1e-2;
                          `ok` (relative RMS <= 1e-4 fp32 / 2e-2 bf16)
  correctness.golden_tiny_fp32
                          the tiny golden model, fp32, highest matmul precision, vs the PyTorch golden outputs:
                          relative error per output (poses, depth, points, tracks) and the tests' tolerances
  correctness.bf16_finite_<method>_1000f
                          every output of the 1000-frame bf16 row is finite
  latency["<method>@<frames>"]
                          one whole-model row (VGGT-1B, random weights, bf16, 518x392, camera + depth + point
                          heads): `compile_s` (lower + compile), `runs_s` / `run_s` (min of the runs after
                          compiling), `compiled_memory` (XLA's temp / argument / output bytes of the program),
                          `device_memory_after` (`memory_stats()`; `peak_bytes_in_use` is the process's peak so
                          far), `outputs_finite`, `tokens`, `paper_a100_s`
  latency["dense@1000"]   `estimated: true`: httm model time - 24 x one httm global layer + 24 x one timed dense
                          global layer (`note`, `httm_layer`, `dense_layer`, `rest_of_model_s`)
  split                   one global layer at 1000 frames (H 16, P 1041, E 64, n_b 3840): `times_s` of matching,
                          aggregation (XLA and Pallas) and attention + unmerge,
                          `ratio_matching_aggregation_to_attention` (target <= 0.05), `pallas_vs_xla_output`,
                          `paper_a100_s`
  torch["<impl>@<frames>"]
                          the originals on the same card and weights file: `vggt` (official, fp32 weights + bf16
                          autocast), `fastvggt` (bf16 weights + autocast, merging from block 0, as its eval
                          scripts run it): `run_s`, `first_run_s`, `peak_memory_bytes`, `outputs_finite`, or
                          `error` (e.g. out of memory)
  offload["httm@<frames>"]
                          the kept layers in host memory inside one program (VGGTConfig.offload_kept_layers under
                          one jit) against the same httm model without it, bf16: `on_device` / `offloaded` (the
                          latency rows' timing fields + `device_memory_after`), `rel_diff` (max abs difference /
                          max abs of the on-device output: depth, world_points, pose_enc), `outputs_finite`
  offload["httm@<frames>"].staged
                          the staged host offload (run.offload.OffloadedSteps: one program per aggregator segment,
                          each kept layer in host memory between programs) as `run.compile_forward` gives it for
                          host images: `compile_s` (every step), `runs_s` / `run_s`, `step_s` (seconds per step of
                          the last run, a head's DPT chunks summed), `device_memory_after`, `rel_diff` against the
                          on-device row, `outputs_finite`, `program` (StagedForward) and `offloaded_steps`,
                          `programs` (per step: name, kind, `compiled_memory`, `resident` = its device arguments +
                          outputs + temp - alias + the weights it does not take, as benchmarks/memory_plan.py
                          counts them, the memory kind of the kept layer a segment returns / a head takes),
                          `resident_peak` / `resident_peak_program` (the step's own peak: `device_memory_after`
                          is the phase process's peak so far), `host_memory_kind`, `kept_layers_memory_kinds`,
                          `kept_layers_on_host` (every returned layer compiled into a host memory kind),
                          `dpt_frames_chunk`, `kept_layers_dtype`, `reference` (and `on_device` when that row
                          was timed by this item)
  capacity["httm@<frames>"]
                          the staged offload at more frames than the device alone holds (2400; bf16 weights and
                          kept layers, mlp_chunk_tokens 32768, as results/memory_plan_h100_staged_offload.json):
                          `ok`; then `compile_s`, `run_s` (one run), `step_s`, `outputs_finite`, `output_shapes`,
                          `device_memory_after` (its own process: `peak_bytes_in_use` is this item's peak), the
                          fields of `staged_programs` as above; or `failed_at` (compile / run), `out_of_memory`,
                          `error` (the text). Also `tokens`, `host_kept_layers` (bytes), `images_bytes`,
                          `device_memory_before`
  sweep.cluster_means     tile sweep of the cluster-sums kernel (block_k, block_n, warps, stages -> run_s)
  summary                 speed-ups of this run: merged vs jax dense, jax vs torch VGGT, jax httm vs torch
                          FastVGGT, the split ratio, `correctness ok`
  skipped, errors, done, item_wall_s, phases, rerun_skipped
                          items not run and why; failures (the run goes on); wall time per item; each phase
                          process's wall time, exit status and whether the budget killed it

The modules, by job: plan (items, estimates, shapes), orchestrate (command line, phase subprocesses, budget),
report (the shared JSON, the log, the summary), phase (one phase's item loop), weights (the shared weights
file, the model config, our converted checkpoint), jax_phase (the jax phase's shared state: weights,
timer, memory figures; env and weights items), jax_checks (correctness items), jax_timings (latency, dense
estimate, layer split, tile sweep, offload in one program and staged, capacity), torch_phase (the PyTorch originals).
"""

from benchmarks.gpu_check.orchestrate import main, parse_args
from benchmarks.gpu_check.plan import (ESTIMATE_S, JSON_NAME, LOG_NAME, PLAN, SCHEMA, SMOKE_PLAN,
                                       plan_items)
from benchmarks.gpu_check.weights import write_weights

__all__ = ["ESTIMATE_S", "JSON_NAME", "LOG_NAME", "PLAN", "SCHEMA", "SMOKE_PLAN", "main", "parse_args",
           "plan_items", "write_weights"]
