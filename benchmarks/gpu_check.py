"""One prepared GPU run: environment, correctness on the GPU, the paper's latency table, the split of one
global layer, and the PyTorch originals side by side. `bash benchmarks/gpu_check.sh OUT_DIR [--budget-s 480]`.

The run is a list of items in phases (PLAN below). Each phase is a subprocess (jax, or torch with one reference
package: the official VGGT and FastVGGT both call their package `vggt`), so each starts with the whole GPU and
a crash or a kill loses only the item in flight. Every item writes its result into OUT_DIR/gpu_check.json the
moment it ends; the log goes to OUT_DIR/gpu_check.log. An item starts only if its estimated H100 time fits the
budget left (else it is listed under "skipped" with the reason); a phase still running at the budget's end is
killed and what it measured stays in the JSON. Items run in the order of the value of their figures:

  env, weights, correctness (kernels, httm_attention, golden), latency at 100 frames (dense / fastvggt / httm),
  torch at 100 (official VGGT, FastVGGT), the 1000-frame layer split, latency at 300, torch at 300,
  latency at 1000 (httm, with the bf16 finite check; dense estimated; fastvggt), the tile sweep, and the
  kept layers offloaded to host memory against on the device (httm, 100 frames).

All full-model rows use ONE safetensors file with the real VGGT-1B key layout (random values, written by the
`weights` item into --work-dir, not OUT_DIR). Our side loads it as a user does: converted once by
httm-vggt-convert, then `load_pretrained` (no sharding: the default device); the JSON's "placement" names the
devices of the params and of each latency row's outputs. The torch side reads the file by `load_state_dict`
and needs the reference sources: --refs DIR (default $HTTM_REFS) holding
vggt/ (facebookresearch/vggt), FastVGGT/ (mystorm16/FastVGGT) and optionally stubs/ (a torchvision stand-in).

`--smoke` runs every item that does not need a GPU on CPU with the tiny config (tests/fixtures/tiny) and tiny
shapes, the Pallas kernels in interpret mode: tests/pipeline/test_gpu_check.py runs it, so a renamed argument or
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
  sweep.cluster_means     tile sweep of the cluster-sums kernel (block_k, block_n, warps, stages -> run_s)
  summary                 speed-ups of this run: merged vs jax dense, jax vs torch VGGT, jax httm vs torch
                          FastVGGT, the split ratio, `correctness ok`
  skipped, errors, done, item_wall_s, phases, rerun_skipped
                          items not run and why; failures (the run goes on); wall time per item; each phase
                          process's wall time, exit status and whether the budget killed it
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import pathlib
import platform
import subprocess
import sys
import time
import traceback

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
FIXTURES = ROOT / "tests" / "fixtures"
JSON_NAME, LOG_NAME = "gpu_check.json", "gpu_check.log"
SCHEMA = 1

# (phase runtime, items). Rough H100 seconds per item (compile included) for the budget guard.
# Order = value: correctness, the 100-frame table and its torch side (the headline speed-up), the layer split,
# the 1000-frame HTTM row (also the bf16 finite check and the 1000-frame memory plan) with dense estimated,
# then the 300-frame rows, torch at 300, FastVGGT at 1000, the tile sweep. A 480 s budget on an H100 is
# expected to end around the 300-frame rows: rerun the skipped items with --only (the run prints the line).
PLAN = [
    ("jax", ["env", "weights", "kernels", "httm_attention", "golden",
             "latency:dense:small", "latency:fastvggt:small", "latency:httm:small"]),
    ("torch-vggt", ["torch:vggt:small"]),
    ("torch-fastvggt", ["torch:fastvggt:small"]),
    ("jax", ["split:large", "latency:httm:large", "dense_estimate:large",
             "latency:dense:mid", "latency:httm:mid", "latency:fastvggt:mid"]),
    ("torch-vggt", ["torch:vggt:mid"]),
    ("torch-fastvggt", ["torch:fastvggt:mid"]),
    ("jax", ["latency:fastvggt:large", "sweep:large", "offload:small"]),
]
ESTIMATE_S = {
    "env": 2, "weights": 60, "kernels": 10, "httm_attention": 15, "golden": 25,
    "latency:dense:small": 40, "latency:fastvggt:small": 40, "latency:httm:small": 40,
    "torch:vggt:small": 40, "torch:fastvggt:small": 35, "split:large": 35,
    "latency:httm:large": 120, "dense_estimate:large": 40,
    "latency:dense:mid": 80, "latency:httm:mid": 50, "latency:fastvggt:mid": 55,
    "torch:vggt:mid": 75, "torch:fastvggt:mid": 45,
    "latency:fastvggt:large": 150, "sweep:large": 20, "offload:small": 90,
}
PHASE_START_S = {"jax": 12, "torch-vggt": 10, "torch-fastvggt": 10}  # imports, params, CUDA start
# The smoke run: the same items in fewer processes, without those that only repeat code at another size.
SMOKE_PLAN = [
    ("jax", ["env", "weights", "kernels", "httm_attention", "golden", "latency:dense:small",
             "latency:fastvggt:small", "latency:httm:small", "split:large", "latency:httm:large",
             "dense_estimate:large", "offload:small"]),
    ("torch-vggt", ["torch:vggt:small"]),
    ("torch-fastvggt", ["torch:fastvggt:small"]),
]


@dataclasses.dataclass(frozen=True)
class Scale:
    """Shapes of one run: the GPU run (VGGT-1B) or the CPU smoke run (tiny config)."""

    frames: dict            # "small" / "mid" / "large" -> frames
    height: int
    width: int
    layer: tuple            # split: (heads, tokens per frame, head dim)
    httm_block: tuple       # (spatial_block, temporal_block) of the split
    attention: tuple        # httm_attention check: (heads, frames, tokens per frame, head dim)
    kernels: tuple          # kernel check: (blocks, tokens, clusters, features)
    repeat_below_s: float   # a row whose first run is shorter is timed once more
    golden_track: bool


GPU = Scale(frames={"small": 100, "mid": 300, "large": 1000}, height=392, width=518, layer=(16, 1041, 64),
            httm_block=(128, 30), attention=(16, 8, 1041, 64), kernels=(64, 3840, 512, 64), repeat_below_s=20.0,
            golden_track=True)
SMOKE = Scale(frames={"small": 2, "mid": 3, "large": 3}, height=28, width=42, layer=(2, 29, 16),
              httm_block=(16, 2), attention=(2, 3, 29, 16), kernels=(2, 48, 8, 16), repeat_below_s=0.0,
              golden_track=False)
SMOKE_SKIP = {"sweep:large": "smoke: tile timings in Pallas' interpreter mean nothing"}
PAPER_A100_S = {"small": {"dense": 9.1, "fastvggt": 4.5, "httm": 4.3},
                "mid": {"dense": 60.7, "fastvggt": 22.4, "httm": 16.3},
                "large": {"dense": 724.6, "fastvggt": 175.2, "httm": 102.8},
                "layer_split": {"matching": 0.12, "aggregation": 0.41, "attention": 2.95}}


# ------------------------------------------------------------------------------------------------- JSON


class Report:
    """OUT_DIR/gpu_check.json, rewritten (atomically) after every change."""

    def __init__(self, out: pathlib.Path):
        self.path = out / JSON_NAME
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {}

    def save(self):
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.data, indent=1, default=_jsonable))
        os.replace(tmp, self.path)

    def reload(self):
        self.data = json.loads(self.path.read_text()) if self.path.exists() else {}

    def put(self, section: str, key: str, value):
        self.reload()
        self.data.setdefault(section, {})[key] = value
        self.save()

    def skip(self, item: str, reason: str):
        self.reload()
        self.data.setdefault("skipped", []).append({"item": item, "reason": reason})
        self.save()


def _jsonable(x):
    try:
        import numpy as np

        if isinstance(x, np.generic):
            return x.item()
        if isinstance(x, np.ndarray):
            return x.tolist()
    except ImportError:
        pass
    return str(x)


_LOG = []  # the orchestrator's open log file (phases print to the pipe it copies into the log)


def log(msg: str):
    line = f"[{time.strftime('%H:%M:%S')}] {msg}"
    print(line, flush=True)
    for f in _LOG:
        f.write(line + "\n")
        f.flush()


# ------------------------------------------------------------------------------------------- orchestrator


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", help="folder for gpu_check.json and gpu_check.log (created)")
    p.add_argument("--budget-s", type=float, default=480.0, help="wall-clock budget of the whole run")
    p.add_argument("--smoke", action="store_true", help="CPU, tiny config and shapes (the test suite's run)")
    p.add_argument("--refs", default=os.environ.get("HTTM_REFS"),
                   help="folder with vggt/, FastVGGT/ (and stubs/) reference sources (default $HTTM_REFS)")
    p.add_argument("--work-dir", default=None,
                   help="folder for the shared safetensors weights (default $TMPDIR/httm_gpu_check)")
    p.add_argument("--only", default=None, help="comma-separated items to run (default: the whole plan)")
    p.add_argument("--phase", default=None, help=argparse.SUPPRESS)      # internal: run one phase
    p.add_argument("--items", default="", help=argparse.SUPPRESS)
    p.add_argument("--deadline", type=float, default=None, help=argparse.SUPPRESS)
    return p.parse_args(argv)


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
    if smoke:  # the tiny model with the camera head only: a few seconds of compile per row on a CPU
        return read_config(FIXTURES / "tiny" / "config.json", enable_depth=False,
                                              enable_point=False, **common)
    return VGGTConfig(**common)


def devices_of(tree) -> list[str]:
    """The devices holding a pytree's arrays (e.g. ["cuda:0"])."""
    import jax

    return sorted({str(d) for leaf in jax.tree_util.tree_leaves(tree) if hasattr(leaf, "devices")
                   for d in leaf.devices()})


def head_filter(cfg):
    """Keep-predicate of checkpoint keys for the heads `cfg` enables."""
    on = {"camera_head": cfg.enable_camera, "depth_head": cfg.enable_depth, "point_head": cfg.enable_point,
          "track_head": cfg.enable_track}
    return lambda name: on.get(name.split(".")[0], True)


def work_dir(args) -> pathlib.Path:
    """Where the 5 GB weights file goes: never under OUT_DIR (which may be copied back from a GPU machine)."""
    import tempfile

    return pathlib.Path(args.work_dir) if args.work_dir else pathlib.Path(tempfile.gettempdir()) / "httm_gpu_check"


def orchestrate(args) -> int:
    out = pathlib.Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    deadline = t0 + args.budget_s
    only = set(args.only.split(",")) if args.only else None
    rep = Report(out)
    if rep.data and only is None:
        raise SystemExit(f"{rep.path} exists: give a new OUT_DIR, or --only ITEMS to add items to this run")
    if rep.data:  # --only into an earlier run's folder: add to it (a new row replaces the same row)
        rep.data.setdefault("reruns", []).append({"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ"),
                                                  "only": sorted(only), "budget_s": args.budget_s})
        rep.data["skipped"] = [s_ for s_ in rep.data.get("skipped", []) if s_["item"] not in only]
        rep.data["done"] = [d_ for d_ in rep.data.get("done", []) if d_ not in only]
    else:
        rep.data = {"schema": SCHEMA, "smoke": args.smoke, "budget_s": args.budget_s,
                    "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)),
                    "plan": [it for _, items in PLAN for it in items], "refs": args.refs,
                    "paper_a100_s": PAPER_A100_S, "skipped": [], "errors": {}, "phases": []}
    rep.save()
    logf = open(out / LOG_NAME, "a")
    _LOG.append(logf)
    failed = False
    plan = SMOKE_PLAN if args.smoke else PLAN
    if args.smoke:
        ran = {it for _, items in SMOKE_PLAN for it in items}
        for it in rep.data["plan"]:
            if it not in ran and (only is None or it in only):
                reason = SMOKE_SKIP.get(it, "smoke: runs the same code as a smoke item at another size")
                rep.data["skipped"].append({"item": it, "reason": reason})
        rep.save()
    for runtime, items in plan:
        items = [it for it in items if only is None or it in only]
        if not items:
            continue
        left = deadline - time.time()
        if left < PHASE_START_S[runtime] + min(ESTIMATE_S.get(it, 0) for it in items) and not args.smoke:
            for it in items:
                rep.skip(it, f"budget: {left:.0f} s left before the phase started")
            continue
        cmd = [sys.executable, str(pathlib.Path(__file__).resolve()), str(out), "--phase", runtime,
               "--items", ",".join(items), "--deadline", str(deadline), "--work-dir", str(work_dir(args))]
        if args.smoke:
            cmd.append("--smoke")
        if args.refs:
            cmd += ["--refs", args.refs]
        log(f"phase {runtime}: {', '.join(items)}  ({left:.0f} s of budget left)")
        t = time.time()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        killed = False
        import threading

        def pump():
            for line in proc.stdout:
                sys.stdout.write(line)
                logf.write(line)
                logf.flush()

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        try:
            proc.wait(timeout=max(1.0, deadline - time.time() + (60 if args.smoke else 5)))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            killed = True
        reader.join(timeout=5)
        rep.reload()
        rep.data["phases"].append({"runtime": runtime, "items": items, "wall_s": round(time.time() - t, 1),
                                   "returncode": proc.returncode, "killed_at_budget": killed})
        if killed:
            done = set(rep.data.get("done", []))
            for it in items:
                if it not in done:
                    rep.data["skipped"].append({"item": it, "reason": "budget: phase killed at the deadline"})
        elif proc.returncode != 0:
            failed = True
            rep.data["errors"].setdefault(f"phase {runtime}", f"exit status {proc.returncode} (see the log)")
        rep.save()
    rep.reload()
    rep.data["elapsed_s"] = round(time.time() - t0, 1)
    rep.data["summary"] = summarize(rep.data)
    budget_cut = [s_["item"] for s_ in rep.data["skipped"] if s_["reason"].startswith("budget")]
    if budget_cut:
        rep.data["rerun_skipped"] = (f"bash benchmarks/gpu_check.sh {out} --only {','.join(budget_cut)}")
        log(f"skipped for the budget; to measure them: {rep.data['rerun_skipped']}")
    rep.save()
    log(f"wrote {rep.path} ({rep.data['elapsed_s']:.0f} s); summary: {json.dumps(rep.data['summary'])}")
    _LOG.remove(logf)
    logf.close()
    return 1 if (failed or rep.data.get("errors")) else 0


def summarize(d: dict) -> dict:
    """Headline ratios from the rows present (speed-ups are time ratios measured in this run)."""
    s: dict = {}
    lat = {(r["method"], r["slot"]): r for r in d.get("latency", {}).values() if "run_s" in r}
    tor = {(r["impl"], r["slot"]): r for r in d.get("torch", {}).values() if "run_s" in r}
    for slot in ("small", "mid", "large"):
        dense = lat.get(("dense", slot))
        frames = next((r["frames"] for (m, sl), r in lat.items() if sl == slot), None)
        if frames is None:
            continue
        tag = f"{frames}f"
        if dense:
            for m in ("fastvggt", "httm"):
                if (m, slot) in lat:
                    est = " (dense estimated)" if dense.get("estimated") else ""
                    s[f"{tag} {m} vs jax dense{est}"] = dense["run_s"] / lat[(m, slot)]["run_s"]
        tv = tor.get(("vggt", slot))
        if tv:
            for m in ("dense", "fastvggt", "httm"):
                if (m, slot) in lat:
                    s[f"{tag} jax {m} vs torch VGGT"] = tv["run_s"] / lat[(m, slot)]["run_s"]
        tf = tor.get(("fastvggt", slot))
        if tf and ("httm", slot) in lat:
            s[f"{tag} jax httm vs torch FastVGGT"] = tf["run_s"] / lat[("httm", slot)]["run_s"]
    split = d.get("split", {})
    if "ratio_matching_aggregation_to_attention" in split:
        s["layer split (matching + aggregation) / attention"] = split["ratio_matching_aggregation_to_attention"]
        s["layer split target <= 0.05 met"] = split["ratio_matching_aggregation_to_attention"] <= 0.05
    corr = d.get("correctness", {})
    s["correctness ok"] = all(v.get("ok", False) for v in corr.values() if isinstance(v, dict)) if corr else None
    return s


# ----------------------------------------------------------------------------------------------- phases


class Phase:
    """Runs items of one phase in this process; results go straight into the JSON."""

    def __init__(self, args):
        self.args = args
        self.smoke = args.smoke
        self.scale = SMOKE if args.smoke else GPU
        self.out = pathlib.Path(args.out_dir)
        self.rep = Report(self.out)
        self.deadline = args.deadline or (time.time() + args.budget_s)
        self.work = work_dir(args)
        self.work.mkdir(parents=True, exist_ok=True)

    def left(self) -> float:
        return self.deadline - time.time()

    def run(self, items, handlers) -> int:
        errors = 0
        for item in items:
            kind = item.split(":")[0]
            if self.smoke and item in SMOKE_SKIP:
                self.rep.skip(item, SMOKE_SKIP[item])
                continue
            need = 0 if self.smoke else ESTIMATE_S.get(item, 10)
            if self.left() < need:
                self.rep.skip(item, f"budget: needs ~{need} s on an H100, {self.left():.0f} s left")
                log(f"skip {item}: budget")
                continue
            log(f"item {item}")
            t = time.time()
            try:
                reason = handlers[kind](item)
                if isinstance(reason, str):  # an item that cannot run here says why
                    self.rep.skip(item, reason)
                    log(f"skip {item}: {reason}")
            except Exception as err:  # recorded; the phase goes on with the next item
                traceback.print_exc()
                errors += 1
                self.rep.reload()
                self.rep.data.setdefault("errors", {})[item] = f"{type(err).__name__}: {err}"[:3000]
                self.rep.save()
            self.rep.reload()
            self.rep.data.setdefault("done", []).append(item)
            self.rep.data.setdefault("item_wall_s", {})[item] = round(time.time() - t, 2)
            self.rep.save()
        return 1 if errors else 0


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.phase is None:
        return orchestrate(args)
    items = [it for it in args.items.split(",") if it]
    if args.phase == "jax":
        return JaxPhase(args).run(items)
    if args.phase in ("torch-vggt", "torch-fastvggt"):
        return TorchPhase(args, args.phase.split("-")[1]).run(items)
    raise SystemExit(f"unknown phase {args.phase!r}")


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
    size = write_safetensors_streaming(tmp, specs, arrays(), metadata={"made_by": "benchmarks/gpu_check.py"})
    os.replace(tmp, path)
    return {"path": str(path), "tensors": len(specs), "bytes": size,
            "parameters": int(sum(math.prod(s) for _, _, s in specs)), "write_s": round(time.time() - t, 1)}


# --------------------------------------------------------------------------------------------- jax side


class JaxPhase(Phase):
    def __init__(self, args):
        super().__init__(args)
        if self.smoke:
            os.environ["JAX_PLATFORMS"] = "cpu"
        import jax

        jax.config.update("jax_compilation_cache_dir", str(ROOT / ".jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)
        self.jax = jax
        self._params = None
        self._base = None

    def run(self, items):
        handlers = {"env": self.env, "weights": self.weights, "kernels": self.kernels,
                    "httm_attention": self.httm_attention, "golden": self.golden, "latency": self.latency,
                    "dense_estimate": self.dense_estimate, "split": self.split, "sweep": self.sweep,
                    "offload": self.offload}
        return super().run(items, handlers)

    # ---------------------------------------------------------------- helpers
    def base_config(self):
        return model_config(self.smoke)

    def weights_file(self) -> pathlib.Path:
        return weights_file(self.smoke, self.work)

    def checkpoint(self) -> pathlib.Path:
        """Our checkpoint folder of the one safetensors file (the converter's CLI, httm-vggt-convert, as a user runs
        it; fp32 storage), in the work dir."""
        ckpt = self.work / ("tiny_ckpt" if self.smoke else "vggt1b_random_ckpt")
        if (ckpt / "config.json").exists():  # a rerun on a warm machine reuses the conversion
            return ckpt
        path = self.weights_file()
        if not path.exists():  # a rerun with --only on a fresh machine: write it first
            self.rep.put("weights", "file", write_weights(path))
        cmd = [sys.executable, "-m", "convert.cli", str(path), str(ckpt), "-q", "--force"]
        if self.smoke:  # the tiny architecture, every head (the file holds them all)
            from httm_jax.models.vggt import VGGTConfig
            from httm_jax.weights.config import read_config

            config = self.work / "tiny_config.json"
            config.parent.mkdir(parents=True, exist_ok=True)
            config.write_text(json.dumps(read_config(FIXTURES / "tiny" / "config.json").to_dict()))
            cmd += ["--config", str(config)]
        t = time.time()
        run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
        if run.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd[2:])} failed: {run.stderr.strip()[-2000:]}")
        self.rep.put("weights", "checkpoint", {"path": str(ckpt), "convert_s": round(time.time() - t, 1)})
        return ckpt

    def params(self):
        """{"params": ...} of the base config, loaded as a user loads them: `load_pretrained` of the converted
        checkpoint with the run's overrides (no sharding: the default device), cached per phase."""
        if self._params is None:
            from httm_jax.weights.load import load_pretrained

            cfg = self.base_config()
            ckpt = self.checkpoint()
            t = time.time()
            overrides = {k: getattr(cfg, k) for k in ("enable_camera", "enable_depth", "enable_point",
                                                      "enable_track", "dtype")}
            model, self._params = load_pretrained(ckpt, overrides=overrides)
            self._base = dataclasses.replace(model.config, merge=None)
            self.rep.put("placement", "params", {"devices": devices_of(self._params),
                                                 "default_device": str(self.jax.devices()[0])})
            log(f"params from {ckpt.name} (load_pretrained): {time.time() - t:.1f} s on {devices_of(self._params)}")
        return self._params

    def device_memory(self) -> dict:
        stats = self.jax.devices()[0].memory_stats() or {}
        return {k: stats[k] for k in ("peak_bytes_in_use", "bytes_in_use", "bytes_limit") if k in stats}

    @staticmethod
    def compiled_memory(compiled) -> dict:
        try:
            m = compiled.memory_analysis()
        except Exception:  # not every backend reports it
            return {}
        keys = ("temp_size_in_bytes", "argument_size_in_bytes", "output_size_in_bytes",
                "generated_code_size_in_bytes", "host_temp_size_in_bytes")
        return {k: int(getattr(m, k)) for k in keys if m is not None and hasattr(m, k)}

    def timed(self, fn, *args):
        """AOT compile, then one run (and a second when the first is short). -> (out, record)."""
        jax = self.jax
        t = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        rec = {"compile_s": time.perf_counter() - t, "compiled_memory": self.compiled_memory(compiled)}
        t = time.perf_counter()
        out = jax.block_until_ready(compiled(*args))
        runs = [time.perf_counter() - t]
        if runs[0] < self.scale.repeat_below_s or self.smoke:
            t = time.perf_counter()
            out = jax.block_until_ready(compiled(*args))
            runs.append(time.perf_counter() - t)
        rec["runs_s"] = runs
        rec["run_s"] = min(runs)
        return out, rec

    # ---------------------------------------------------------------- items
    def env(self, item):
        jax = self.jax
        import jaxlib

        dev = jax.devices()[0]
        env = {"python": platform.python_version(), "platform": platform.platform(), "jax": jax.__version__,
               "jaxlib": jaxlib.__version__, "backend": jax.default_backend(), "device_kind": dev.device_kind,
               "device_count": jax.device_count(), "cpu_count": os.cpu_count(),
               "memory": self.device_memory()}
        try:
            from jax._src.lib import cuda_versions

            if cuda_versions is not None:
                env["cuda_runtime"] = cuda_versions.cuda_runtime_get_version()
                env["cudnn"] = cuda_versions.cudnn_get_version()
                env["cuda_driver"] = cuda_versions.cuda_driver_get_version()
        except Exception as err:
            env["cuda_versions_error"] = str(err)
        for mod in ("triton", "flax", "chex", "orbax.checkpoint", "torch", "numpy"):
            try:
                m = __import__(mod, fromlist=["_"])
                env[mod] = getattr(m, "__version__", "?")
            except Exception:
                env[mod] = None
        try:
            q = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version,compute_cap",
                                "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
            env["nvidia_smi"] = q.stdout.strip() or q.stderr.strip()
        except (OSError, subprocess.SubprocessError) as err:
            env["nvidia_smi"] = f"unavailable: {err}"
        env["pallas_interpret"] = not jax.default_backend() == "gpu"
        self.rep.put("environment", "jax", env)
        log(json.dumps(env))

    def weights(self, item):
        path = self.weights_file()
        if self.smoke:
            self.rep.put("weights", "file", {"path": str(path), "note": "smoke: the tiny fixture's weights"})
        elif path.exists():  # same seed, same values: a rerun on a warm machine reuses the file
            self.rep.put("weights", "file", {"path": str(path), "bytes": path.stat().st_size, "reused": True})
        else:
            self.rep.put("weights", "file", write_weights(path))
        self.checkpoint()  # converted once here: the rows load it with load_pretrained



    def kernels(self, item):
        """Pallas kernels (native on a GPU, interpreter elsewhere) against the XLA path, bf16 and fp32."""
        jax = self.jax
        import jax.numpy as jnp

        from httm_jax.kernels import aggregation as kagg
        from httm_jax.ops import aggregate as xagg

        g, n, k, e = self.scale.kernels
        res = {"shape": {"G": g, "N": n, "K": k, "E": e}, "interpret": kagg.default_interpret()}
        ok = True
        for dt in ("bfloat16", "float32"):
            kx, ka, kv, ko = jax.random.split(jax.random.PRNGKey(1), 4)
            x = jax.random.normal(kx, (g, n, e), jnp.float32).astype(dt)
            a = jax.random.randint(ka, (g, n), 0, k, jnp.int32)
            valid = jax.random.uniform(kv, (g, n)) > 0.05
            outl = jax.random.uniform(ko, (g, n)) > 0.9

            def both(impl, x, a, valid, outl):
                means, counts = impl.cluster_means(x, a, valid, k)
                dev = impl.deviations(x, a, valid, means, counts)
                m2, c2 = impl.centroids_without_outliers(x, a, valid, outl, k)
                return means, counts, dev, m2, c2

            got = jax.jit(lambda *xs: both(kagg, *xs))(x, a, valid, outl)
            want = jax.jit(lambda *xs: both(xagg, *xs))(x, a, valid, outl)
            names = ("means", "counts", "deviations", "means_without_outliers", "counts_without_outliers")
            diffs = {nm: float(jnp.max(jnp.abs(jnp.asarray(gg, jnp.float32) - jnp.asarray(ww, jnp.float32))))
                     for nm, gg, ww in zip(names, got, want)}
            tol = 1e-2 if dt == "bfloat16" else 1e-5
            row_ok = all(d <= (0 if "counts" in nm else tol) for nm, d in diffs.items())
            res[dt] = {"max_abs_diff": diffs, "tolerance": tol, "ok": row_ok}
            ok &= row_ok
        res["ok"] = bool(ok)
        self.rep.put("correctness", "kernels", res)
        log(f"kernels: {json.dumps(res)}")

    def httm_attention(self, item):
        """httm_attention on the default device (GPU path) against the same call on the CPU (CPU path)."""
        jax = self.jax
        import jax.numpy as jnp
        import numpy as np

        from httm_jax.ops import HTTMConfig, httm_attention

        h, s, p, e = self.scale.attention
        cpu = jax.devices("cpu")[0]
        cfg = HTTMConfig(spatial_block=self.scale.httm_block[0], temporal_block=min(self.scale.httm_block[1], s))
        res = {"shape": {"H": h, "S": s, "P": p, "E": e}, "gpu_device": str(jax.devices()[0]),
               "same_device": jax.devices()[0].platform == "cpu"}
        ok = True
        for dt in ("float32",) if self.smoke else ("float32", "bfloat16"):
            keys = jax.random.split(jax.random.PRNGKey(2), 4)
            base = np.asarray(jax.random.normal(keys[0], (3, 1, h, 1, p, e)))
            noise = np.asarray(jax.random.normal(keys[1], (3, 1, h, s, p, e)))
            qkv = (base + 0.5 * noise).reshape(3, 1, h, s * p, e).astype(np.float32)
            qkv = [jnp.asarray(x).astype(dt) for x in qkv]
            fn = jax.jit(lambda q, k, v: httm_attention(q, k, v, num_frames=s, config=cfg))
            with jax.default_matmul_precision("highest"):
                got = np.asarray(jax.block_until_ready(fn(*qkv)), np.float32)
                with jax.default_device(cpu):
                    ref = np.asarray(fn(*[jax.device_put(x, cpu) for x in qkv]), np.float32)
            err = np.abs(got - ref)
            rel_rms = float(np.sqrt(np.mean(err ** 2) / np.mean(ref ** 2)))
            tol = 2e-2 if dt == "bfloat16" else 1e-4
            row = {"max_abs_diff": float(err.max()), "rel_rms_diff": rel_rms,
                   "frac_tokens_diff_gt_1e-2": float(np.mean(err.max(-1) > 1e-2)), "tolerance_rel_rms": tol,
                   "finite": bool(np.isfinite(got).all()), "ok": bool(rel_rms <= tol and np.isfinite(got).all())}
            res[dt] = row
            ok &= row["ok"]
        res["ok"] = bool(ok)
        self.rep.put("correctness", "httm_attention", res)
        log(f"httm_attention: {json.dumps(res)}")

    def golden(self, item):
        """The tiny golden model in fp32, highest matmul precision, against the PyTorch golden outputs."""
        jax = self.jax
        import numpy as np

        from httm_jax.models.vggt import VGGT, VGGTConfig
        from httm_jax.weights.config import read_config
        from httm_jax.weights.safetensors_io import iter_tensors, read_header
        from httm_jax.weights.keys import from_torch_state_dict

        track = full = self.scale.golden_track  # smoke: camera head only (compile time)
        cfg = read_config(FIXTURES / "tiny" / "config.json", enable_track=track,
                                             enable_depth=full, enable_point=full)
        header = read_header(FIXTURES / "tiny" / "weights.safetensors")
        names = [n for n in header.tensors if head_filter(cfg)(n)]
        params = from_torch_state_dict(dict(iter_tensors(header, names)), cfg)
        case = np.load(FIXTURES / "tiny" / "case_crop.npz")
        images = np.moveaxis(case["images"], 2, -1)
        with jax.default_matmul_precision("highest"):
            if track:
                out = jax.jit(VGGT(cfg).apply)(params, images, case["query_points"])
            else:
                out = jax.jit(VGGT(cfg).apply)(params, images)
        tol = {"pose_enc": 1e-5}
        if full:
            tol.update({"depth": 1e-4, "depth_conf": 1e-4, "world_points": 1e-4, "world_points_conf": 1e-4})
        if track:
            tol.update({"track": 1e-4, "vis": 1e-4, "conf": 1e-4})
        rel = {k: float(np.abs(np.asarray(out[k]) - case[k]).max() / np.abs(case[k]).max()) for k in tol}
        res = {"relative_error": rel, "tolerance": tol, "tracks": track,
               "ok": all(rel[k] < tol[k] for k in tol)}
        self.rep.put("correctness", "golden_tiny_fp32", res)
        log(f"golden: {json.dumps(res)}")

    def latency(self, item):
        """One row of the latency table: the whole model (camera + depth + point heads), bf16."""
        jax = self.jax
        import jax.numpy as jnp

        from httm_jax.models.vggt import VGGT

        _, method, slot = item.split(":")
        frames = self.scale.frames[slot]
        params = self.params()
        from httm_jax.ops.config import merge_config

        cfg = dataclasses.replace(self._base, merge=merge_config(method))
        images = jax.random.uniform(jax.random.PRNGKey(frames), (1, frames, self.scale.height, self.scale.width, 3))
        out, rec = self.timed(VGGT(cfg).apply, params, images)
        finite = all(bool(jnp.all(jnp.isfinite(v))) for k, v in out.items()
                     if k != "images" and hasattr(v, "dtype"))
        rec["output_devices"] = devices_of(out)
        self.rep.put("placement", f"outputs:{method}@{frames}", {"devices": rec["output_devices"]})
        del out
        p = 1 + cfg.num_register_tokens + (self.scale.height // 14) * (self.scale.width // 14)
        rec.update({"method": method, "slot": slot, "frames": frames, "tokens": frames * p,
                    "height": self.scale.height, "width": self.scale.width, "dtype": cfg.dtype,
                    "outputs_finite": finite, "device_memory_after": self.device_memory(),
                    "paper_a100_s": None if self.smoke else PAPER_A100_S[slot].get(method)})
        self.rep.put("latency", f"{method}@{frames}", rec)
        if slot == "large":
            self.rep.put("correctness", f"bf16_finite_{method}_{frames}f",
                         {"ok": finite, "note": "outputs of the timed latency row"})
        log(f"latency {method}@{frames}: {rec['run_s']:.3f} s (compile {rec['compile_s']:.1f} s), finite={finite}")

    def offload(self, item):
        """VGGTConfig(offload_kept_layers=True) against the same httm model without it, bf16: XLA's memory
        figures of both programs (device and host temporaries), one run each, outputs compared."""
        jax = self.jax
        import jax.numpy as jnp
        import numpy as np

        from httm_jax.models.vggt import VGGT
        from httm_jax.ops.config import HTTMConfig

        frames = self.scale.frames[item.split(":")[1]]
        params = self.params()
        images = jax.random.uniform(jax.random.PRNGKey(frames), (1, frames, self.scale.height, self.scale.width, 3))
        outs, recs = {}, {}
        for off in (False, True):
            cfg = dataclasses.replace(self._base, merge=HTTMConfig(), offload_kept_layers=off)
            out, rec = self.timed(VGGT(cfg).apply, params, images)
            outs[off] = {k: np.asarray(v, np.float32) for k, v in out.items() if k in ("depth", "world_points",
                                                                                       "pose_enc")}
            del out
            rec["device_memory_after"] = self.device_memory()
            recs["offloaded" if off else "on_device"] = rec
        diff = {k: float(np.abs(outs[True][k] - outs[False][k]).max() / max(np.abs(outs[False][k]).max(), 1e-6))
                for k in outs[False]}
        finite = all(bool(np.isfinite(v).all()) for o in outs.values() for v in o.values())
        self.rep.put("offload", f"httm@{frames}", {"frames": frames, "dtype": self._base.dtype, **recs,
                                                   "rel_diff": diff, "outputs_finite": finite})
        t = {k: r["compiled_memory"].get("temp_size_in_bytes", 0) / 1e9 for k, r in recs.items()}
        log(f"offload httm@{frames}: device temporaries {t['on_device']:.2f} -> {t['offloaded']:.2f} GB, "
            f"run {recs['on_device']['run_s']:.2f} -> {recs['offloaded']['run_s']:.2f} s, rel diff {diff}")

    def global_layer(self, method: str, frames: int):
        """A jitted single global-attention call (merge_attention) at the model's length, and its inputs."""
        jax = self.jax
        import jax.numpy as jnp

        from httm_jax.ops.merge import merge_attention

        cfg = self._base or self.base_config()
        hp, wp = self.scale.height // 14, self.scale.width // 14
        p = 1 + cfg.num_register_tokens + hp * wp
        heads, e = cfg.num_heads, cfg.embed_dim // cfg.num_heads
        keys = jax.random.split(jax.random.PRNGKey(1), 4)
        shape = (1, heads, frames * p, e)
        q, k, v = (jax.random.normal(kk, shape, jnp.bfloat16) for kk in keys[:3])
        x = jax.random.normal(keys[3], (1, frames * p, cfg.embed_dim), jnp.bfloat16)
        from httm_jax.ops.config import merge_config

        m = merge_config(method)
        fn = lambda q, k, v, x: merge_attention(q, k, v, x, merge=m, num_frames=frames, patch_hw=(hp, wp))  # noqa: E731
        return fn, (q, k, v, x)

    def dense_estimate(self, item):
        """Dense at the large slot, estimated: httm model - depth x httm layer + depth x one timed dense layer."""
        frames = self.scale.frames["large"]
        self.rep.reload()
        row = self.rep.data.get("latency", {}).get(f"httm@{frames}")
        if not row or "run_s" not in row:
            return f"needs the latency:httm:large row, which did not run"
        depth = (self._base or self.base_config()).depth
        fn, args = self.global_layer("httm", frames)
        _, t_httm = self.timed(fn, *args)
        del args
        fn, args = self.global_layer("dense", frames)
        _, t_dense = self.timed(fn, *args)
        del args
        rest = row["run_s"] - depth * t_httm["run_s"]
        est = rest + depth * t_dense["run_s"]
        rec = {"method": "dense", "slot": "large", "frames": frames, "run_s": est, "estimated": True,
               "rest_of_model_s": rest, "reliable": rest > 0,
               "note": (f"estimated: httm model ({row['run_s']:.3g} s) minus {depth} x its global attention "
                        f"({t_httm['run_s']:.3g} s) plus {depth} x one timed dense global attention "
                        f"({t_dense['run_s']:.3g} s)"),
               "httm_layer": t_httm, "dense_layer": t_dense,
               "paper_a100_s": None if self.smoke else PAPER_A100_S["large"]["dense"]}
        self.rep.put("latency", f"dense@{frames}", rec)
        log(f"dense@{frames} estimated {est:.2f} s")

    def split(self, item):
        """One global layer at the large slot: matching / aggregation (XLA, Pallas) / attention + unmerge."""
        jax = self.jax
        import jax.numpy as jnp

        from httm_jax.ops import HTTMConfig
        from httm_jax.ops import httm

        frames = self.scale.frames["large"]
        h, p, e = self.scale.layer
        nsb, ntb = self.scale.httm_block
        cfg = {a: HTTMConfig(spatial_block=nsb, temporal_block=ntb, aggregation=a) for a in ("xla", "pallas")}

        @jax.jit
        def build(key):  # tokens = per-(head, position) base + frame-scaled noise: meaningful clusters
            kb, kn, ks = jax.random.split(key, 3)
            base = jax.random.normal(kb, (3, 1, h, 1, p, e), jnp.float32)
            scale = 0.2 + 0.6 * jax.random.uniform(ks, (1, 1, 1, frames, 1, 1))
            noise = jax.random.normal(kn, (3, 1, h, frames, p, e), jnp.float32)
            return (base + scale * noise).reshape(3, 1, h, frames * p, e).astype(jnp.bfloat16)

        qkv = build(jax.random.PRNGKey(3))
        q, k, v = qkv[0], qkv[1], qkv[2]
        del qkv
        res = {"shape": {"B": 1, "H": h, "S": frames, "P": p, "E": e, "n_s": nsb, "n_t": ntb}}
        m, res["matching"] = self.timed(lambda q, k: httm.httm_match(q, k, num_frames=frames, config=cfg["xla"]), q, k)
        self.rep.put("split", "matching", res["matching"])
        merged = {}
        for a in ("xla", "pallas"):
            merged[a], res[f"aggregation_{a}"] = self.timed(
                lambda q, k, v, m, c=cfg[a]: httm.httm_aggregate(q, k, v, m, num_frames=frames, config=c), q, k, v, m)
            self.rep.put("split", f"aggregation_{a}", res[f"aggregation_{a}"])
        outs = {}
        attend = lambda mg: httm.httm_attend(mg, num_frames=frames, config=cfg["xla"])  # noqa: E731
        outs["xla"], res["attention"] = self.timed(attend, merged["xla"])
        outs["pallas"] = jax.block_until_ready(jax.jit(attend)(merged["pallas"]))
        err = jnp.abs(outs["xla"].astype(jnp.float32) - outs["pallas"].astype(jnp.float32))
        ref = outs["xla"].astype(jnp.float32)
        agree = {"max_abs_diff": float(jnp.max(err)),
                 "rel_rms_diff": float(jnp.sqrt(jnp.mean(err ** 2) / jnp.mean(ref ** 2)))}
        t = {key: res[key]["run_s"] for key in ("matching", "aggregation_xla", "aggregation_pallas", "attention")}
        self.rep.reload()
        self.rep.data.setdefault("split", {}).update({
            "shape": res["shape"], "attention": res["attention"], "pallas_vs_xla_output": agree,
            "times_s": t, "paper_a100_s": PAPER_A100_S["layer_split"],
            "ratio_matching_aggregation_to_attention": (t["matching"] + t["aggregation_pallas"]) / t["attention"],
            "ratio_with_xla_aggregation": (t["matching"] + t["aggregation_xla"]) / t["attention"],
            "target": "(matching + aggregation[pallas]) / attention <= 0.05"})
        self.rep.save()
        log(f"split: {json.dumps(t)}")

    def sweep(self, item):
        """Tile sweep of the cluster-sums kernel on the largest class of the large-slot layer (GPU only)."""
        if self.jax.default_backend() != "gpu":
            return "no GPU: tile timings in Pallas' interpreter mean nothing"
        jax = self.jax
        import jax.numpy as jnp

        from httm_jax.kernels import aggregation as kagg

        h, p, e = self.scale.layer
        g, n, k = h * 306, 3840, 512
        x = jax.random.normal(jax.random.PRNGKey(4), (g, n, e), jnp.bfloat16)
        a = jax.random.randint(jax.random.PRNGKey(5), (g, n), 0, k, jnp.int32)
        valid = jnp.ones((g, n), bool)
        rows = []
        for bk, bn, nw, ns in [(64, 64, 4, 3), (64, 128, 4, 3), (128, 64, 8, 3), (64, 64, 8, 3), (32, 64, 4, 3)]:
            if self.left() < 10:
                break
            try:
                _, rec = self.timed(lambda x, a, vv: kagg.cluster_means(
                    x, a, vv, k, block_k=bk, block_n=bn, num_warps=nw, num_stages=ns), x, a, valid)
                rows.append({"block_k": bk, "block_n": bn, "num_warps": nw, "num_stages": ns, "run_s": rec["run_s"]})
            except Exception as err:
                rows.append({"block_k": bk, "block_n": bn, "num_warps": nw, "num_stages": ns, "error": str(err)[:300]})
            self.rep.put("sweep", "cluster_means", {"shape": {"G": g, "N": n, "K": k, "E": e}, "rows": rows})


# ------------------------------------------------------------------------------------------- torch side


class TorchPhase(Phase):
    """The PyTorch originals (official VGGT with bf16 autocast; FastVGGT as its repository runs it)."""

    def __init__(self, args, impl: str):
        super().__init__(args)
        self.impl = impl

    def run(self, items):
        return super().run(items, {"torch": self.row})

    def available(self) -> str | None:
        try:
            import torch  # noqa: F401
        except ImportError:
            return "torch is not installed"
        if not self.args.refs:
            return "no reference sources: pass --refs or set HTTM_REFS (folder with vggt/ and FastVGGT/)"
        sub = {"vggt": "vggt", "fastvggt": "FastVGGT"}[self.impl]
        root = pathlib.Path(self.args.refs) / sub
        if not (root / "vggt" / "models" / "vggt.py").exists():
            return f"{root} does not hold the {sub} sources (vggt/models/vggt.py)"
        if self.impl == "fastvggt" and self.smoke:
            return ("smoke: FastVGGT's fork fixes the VGGT-1B architecture (ViT-L patch embed, layers 4/11/17/23) "
                    "and calls torch.cuda.synchronize: it needs a GPU")
        return None

    def import_refs(self):
        refs = pathlib.Path(self.args.refs)
        root = refs / {"vggt": "vggt", "fastvggt": "FastVGGT"}[self.impl]
        sys.path.insert(0, str(root))
        try:
            import torchvision  # noqa: F401
        except ImportError:
            if (refs / "stubs").is_dir():
                sys.path.insert(0, str(refs / "stubs"))
        import importlib
        import types

        def unavailable(*a, **k):
            raise RuntimeError("this package is not installed (a stand-in was imported for the model classes)")

        # Imported at module level by the reference model files but not used by the forward we time:
        # huggingface_hub (a mixin base class), einops (track head modules), tqdm (FastVGGT's attention file).
        stand_ins = {"huggingface_hub": {"PyTorchModelHubMixin": type("PyTorchModelHubMixin", (), {})},
                     "einops": {"rearrange": unavailable, "repeat": unavailable, "reduce": unavailable},
                     "tqdm": {"tqdm": lambda it=None, *a, **k: it}, "tqdm.std": {"tqdm": lambda it=None, *a, **k: it}}
        for name, attrs in stand_ins.items():
            try:
                importlib.import_module(name)
            except ImportError:
                stub = types.ModuleType(name)
                stub.__dict__.update(attrs)
                sys.modules[name] = stub
                if "." in name:
                    setattr(sys.modules[name.split(".")[0]], name.split(".")[1], stub)
                self.rep.reload()
                self.rep.data.setdefault("torch_stand_ins", [])
                if name not in self.rep.data["torch_stand_ins"]:
                    self.rep.data["torch_stand_ins"].append(name)
                self.rep.save()

    def build(self, cfg):
        """The reference model for our VGGTConfig (VGGT-1B: the reference constructor itself)."""
        import torch

        from vggt.models.vggt import VGGT as TorchVGGT

        heads = dict(enable_camera=cfg.enable_camera, enable_point=cfg.enable_point, enable_depth=cfg.enable_depth,
                     enable_track=False)
        if self.impl == "fastvggt":
            return TorchVGGT(merging=0, **heads)
        from httm_jax.models.vggt import VGGTConfig

        if cfg == VGGTConfig(enable_track=False, dtype=cfg.dtype):
            return TorchVGGT(**heads)
        # another architecture (the smoke run's tiny config): the same classes, sized by the config
        from functools import partial

        from vggt.heads.camera_head import CameraHead
        from vggt.heads.dpt_head import DPTHead
        from vggt.layers.block import Block
        from vggt.layers.attention import MemEffAttention
        from vggt.layers.vision_transformer import DinoVisionTransformer
        from vggt.models.aggregator import Aggregator

        m = TorchVGGT.__new__(TorchVGGT)
        torch.nn.Module.__init__(m)
        m.aggregator = Aggregator(img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=cfg.embed_dim,
                                  depth=cfg.depth, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio,
                                  num_register_tokens=cfg.num_register_tokens, qk_norm=cfg.qk_norm,
                                  rope_freq=cfg.rope_freq, init_values=cfg.init_values, patch_embed="conv")
        d = cfg.dino
        m.aggregator.patch_embed = DinoVisionTransformer(
            img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=d.embed_dim, depth=d.depth,
            num_heads=d.num_heads, mlp_ratio=d.mlp_ratio, block_fn=partial(Block, attn_class=MemEffAttention),
            num_register_tokens=d.num_register_tokens, interpolate_antialias=d.interpolate_antialias,
            interpolate_offset=d.interpolate_offset, block_chunks=0, init_values=d.init_values)
        c = cfg.camera_head
        m.camera_head = CameraHead(dim_in=c.dim_in, trunk_depth=c.trunk_depth, num_heads=c.num_heads,
                                   mlp_ratio=c.mlp_ratio, init_values=c.init_values) if cfg.enable_camera else None
        p = cfg.dpt
        dpt = dict(dim_in=p.dim_in, patch_size=cfg.patch_size, features=p.features, out_channels=list(p.out_channels),
                   intermediate_layer_idx=list(p.intermediate_layer_idx))
        m.depth_head = (DPTHead(output_dim=2, activation="exp", conf_activation="expp1", **dpt)
                        if cfg.enable_depth else None)
        m.point_head = (DPTHead(output_dim=4, activation="inv_log", conf_activation="expp1", **dpt)
                        if cfg.enable_point else None)
        m.track_head = None
        return m

    def row(self, item):
        reason = self.available()
        if reason:
            return reason
        self.import_refs()
        import numpy as np
        import torch

        from httm_jax.weights.safetensors_io import iter_tensors, read_header

        _, impl, slot = item.split(":")
        frames = self.scale.frames[slot]
        cuda = torch.cuda.is_available()
        device = torch.device("cuda" if cuda else "cpu")
        cfg = model_config(self.smoke)
        path = weights_file(self.smoke, self.work)
        if not path.exists():
            self.rep.put("weights", "file", write_weights(path))
        t = time.time()
        with torch.device(device):  # random init on the GPU: seconds instead of a minute on the CPU
            model = self.build(cfg)
        header = read_header(path)
        names = [n for n in header.tensors if head_filter(cfg)(n)]
        sd = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in iter_tensors(header, names)}
        missing, unexpected = model.load_state_dict(sd, strict=False)
        if missing or unexpected:
            raise RuntimeError(f"{impl}: the weights file does not fit the model: missing {missing[:5]} "
                               f"({len(missing)}), unexpected {unexpected[:5]} ({len(unexpected)})")
        del sd
        model = model.to(device).eval()
        if impl == "fastvggt":
            model = model.to(torch.bfloat16)  # as FastVGGT's eval scripts run it
            model.update_patch_dimensions(self.scale.width // 14, self.scale.height // 14)
        load_s = time.time() - t
        gen = torch.Generator(device="cpu").manual_seed(frames)
        images = torch.rand((1, frames, 3, self.scale.height, self.scale.width), generator=gen).to(device)
        rec = {"impl": impl, "slot": slot, "frames": frames, "height": self.scale.height, "width": self.scale.width,
               "device": torch.cuda.get_device_name() if cuda else "cpu", "torch": torch.__version__,
               "precision": "bf16 weights + bf16 autocast" if impl == "fastvggt" else "fp32 weights + bf16 autocast",
               "build_and_load_s": round(load_s, 1), "same_weights_file": str(path)}

        def forward():
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16):
                out = model(images)
            if cuda:
                torch.cuda.synchronize()
            return out

        try:
            if cuda:
                torch.cuda.reset_peak_memory_stats()
            runs = []
            for i in range(2):
                t = time.perf_counter()
                out = forward()
                runs.append(time.perf_counter() - t)
                if runs[0] >= self.scale.repeat_below_s and not self.smoke:
                    break
            rec["runs_s"] = runs
            rec["run_s"] = min(runs[1:] or runs)  # the first run pays cuDNN/cuBLAS start-up
            rec["first_run_s"] = runs[0]
            rec["outputs_finite"] = bool(all(torch.isfinite(v.float()).all() for k, v in out.items()
                                             if k not in ("images", "pose_enc_list") and torch.is_tensor(v)))
            if cuda:
                rec["peak_memory_bytes"] = int(torch.cuda.max_memory_allocated())
            del out
        except torch.cuda.OutOfMemoryError as err:
            rec["error"] = f"out of memory: {str(err)[:300]}"
            torch.cuda.empty_cache()
        self.rep.put("torch", f"{impl}@{frames}", rec)
        log(f"torch {impl}@{frames}: {json.dumps({k: rec.get(k) for k in ('run_s', 'error', 'peak_memory_bytes')})}")
        return None


if __name__ == "__main__":
    sys.exit(main())
